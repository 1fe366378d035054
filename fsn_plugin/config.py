"""Run configs: YAML on top of defaults, dotted ``key=value`` overrides, strict key checking.

Every key a config may set is in :data:`DEFAULTS` (``model:`` takes the adapter's own options, checked
by the protocol against ``fsn_model_options``). Paths may use ``${VAR}`` or ``${VAR:-default}``.
"""
from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from fsn_plugin.horizons import parse_horizons

# the engine's choices (fsn_plugin.protocol.engine reads them from here: the config is below the protocol)
STRATEGIES = ("auto", "ddp", "ddp_spawn")
PRECISIONS = ("32", "64", "bf16-mixed", "16-mixed")
ACCELERATORS = ("auto", "cpu", "cuda", "gpu")

DEFAULTS: dict[str, Any] = {
    "name": "run",
    "seed": 0,  # IR, IT, labels and the pre-trained APM
    "seeds": None,  # IR+ft and Table 1's FSN (with its APM refit) repeat under each; default [seed]
    # base_seeds: the base (IR; orig in a comparison) trains under each of seeds too, and each seed's
    # control and models start from that seed's base (the intervals then include the base's variance)
    "base_seeds": False,
    "device": "cpu",
    "adapter": "example",
    "model": {},
    # a multi-stage backbone's stage that every row (IT, IR, IR+ft, FSN, labels) is read from: one of its
    # adapter's AdapterSpec.stages (hpnet: propose); null: the adapter's first; a one-stage backbone has none
    "backbone_stage": None,
    "data": {
        "format": "argoverse1",
        "train": None,  # a folder or a list of folders
        "val": None,
        "map_dir": None,
        "radius_m": 50.0,
        "window_stride": 10,  # INTERACTION recordings: frames between the starts of consecutive windows
        "max_train": None,
        "max_val": None,
        "lenient": False,
        "workers": 2,
        "cache": None,  # default: <run>/cache
        "in_memory": True,  # transform every sample once up front (else on the fly in the loader's workers)
    },
    "horizons": {
        "future": 30,
        "table": [5, 10, 15, 20, 25, 30],
        "it": [5, 10, 15, 20, 25, 30],
        "labels": [5, 10, 15, 20, 25, 30],
        "bank": [5, 10, 15, 20, 25, 30],
    },
    "train": {
        "epochs": 8,
        "batch_size": 32,
        "accumulate": 1,  # micro-batches per optimizer step: batch_size is cut into this many, gradients summed
        "lr": 5.0e-4,
        "weight_decay": 1.0e-4,
        "grad_clip": 5.0,
        "num_workers": 0,
        # the processes every training runs on (fsn_plugin/protocol/engine.py): batch_size is per device
        "devices": 1,
        "num_nodes": 1,
        "strategy": "auto",  # auto, ddp (starts the other ranks as new runs of the command), ddp_spawn
        "precision": "32",  # 32, 64, bf16-mixed, 16-mixed
        "accelerator": "auto",  # auto (the device key's type), cpu, cuda, gpu
        "loggers": ["csv"],  # per-step loss terms under <run>/logs: csv, tensorboard (needs tensorboardX)
    },
    # full_future_only: the APM trains on agents whose ground truth covers all F future steps (a track that
    # ends early bounds its label from above)
    "labels": {"source": "it", "score": "frechet", "reduction": "min", "full_future_only": True},
    # refit: each FSN variant's APM is refit on its final frozen encoder (else the pre-trained APM is used)
    "apm": {"epochs": 20, "lr": 1.0e-3, "hidden": None, "batch_size": 256, "refit": True},
    # warm_start: every sub-decoder of the bank starts as a copy of the trained backbone decoder
    "fsn": {"epochs": 8, "lambda_kl": 0.5, "temperature": 1.0, "route": "all", "lr": None, "warm_start": True},
    # seeds: the seeds of the Table 2 rows other than Table 1's FSN (default: ``seeds``; a subset of it)
    "ablation": {"scores": ["frechet", "fde", "ade"], "kl": [True, False], "seeds": None},
    # when every training stage stops (fsn_plugin/protocol/training.py; docs/protocol.md, "When a stage
    # stops"): dev_fraction of the train scenes (by a hash of the scene id, the same for every seed) are
    # held out as the dev split each stage selects its epoch on; the reported split is never used
    "converge": {"dev_fraction": 0.1, "patience": 4, "min_delta": 0.005, "lr_patience": 2, "lr_factor": 0.5,
                 "warmup_epochs": 1},
    # cv_window: the constant-velocity reference continues the mean velocity of this many last observations;
    # metrics: marginal (per agent), joint (per scene, also), auto (joint for INTERACTION data; eval_metrics)
    "eval": {"batch_size": 64, "miss_threshold_m": 2.0, "cv_window": 20, "metrics": "auto"},
    # reuse_stale: keep stages trained by other code (another fsn_plugin or adapter source) instead of stopping
    "output": {"root": "runs", "plots": True, "scene_figures": 4, "reuse_stale": False},
    # a comparison run (fsn_plugin/protocol/harness.py; docs/strategies.md): the strategies compared, each
    # fine-tuned from the shared orig model for compare.epochs (at fsn.lr, else train.lr) and evaluated at
    # every observation length of compare.lengths (default 2..H) and horizon of horizons.table; None: the
    # paper's protocol (Table 1 and 2). Each registered strategy with a section adds its keys (e.g. lakd:).
    "strategies": None,
    "compare": {"epochs": 2, "lengths": None, "reference": "orig"},
}

CHOICES = {
    "labels.source": ("it", "ir", "bank"),
    "labels.reduction": ("min", "top1", "all", "scene"),
    "fsn.route": ("all", "label", "apm"),
    "data.format": ("argoverse1", "argoverse2", "interaction"),
    "eval.metrics": ("auto", "marginal", "joint"),
    "train.strategy": STRATEGIES,
    "train.precision": PRECISIONS,
    "train.accelerator": ACCELERATORS,
}
LOGGERS = ("csv", "tensorboard")
PRESENTATION = ("output.root", "output.plots", "output.scene_figures", "output.reuse_stale", "data.workers",
                "train.num_workers", "train.strategy", "train.loggers")


class ConfigError(ValueError):
    """A config that cannot be used; the message names the key or file."""


def _number(kind: type, low: float, above: bool = False, optional: bool = False) -> Callable[[Any], str | None]:
    """A rule: a finite ``kind`` (int; float also takes ints) >= ``low`` (> with ``above``), or null if ``optional``."""
    what = {(int, 0): "a non-negative integer", (int, 1): "a positive integer"}.get((kind, low)) if kind is int \
        else None
    what = (what or f"{'an integer' if kind is int else 'a number'} {'>' if above else '>='} {low:g}") + \
        " or null" * optional

    def check(value: Any) -> str | None:
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int if kind is int else (int, float)) or \
                not math.isfinite(value) or value < low or (above and value == low):
            return f"must be {what}"
        return None
    return check


def _flag(value: Any) -> str | None:
    return None if isinstance(value, bool) else "must be true or false"


def _text(optional: bool = False) -> Callable[[Any], str | None]:
    return lambda value: None if isinstance(value, str) or (optional and value is None) else \
        f"must be a string{' or null' * optional}"


def _flags(value: Any) -> str | None:
    ok = isinstance(value, list) and value and all(isinstance(v, bool) for v in value)
    return None if ok else "must be a non-empty list of true/false"


# the rule of every key that CHOICES and the checks in _validate do not cover
RULES: dict[str, Callable[[Any], str | None]] = {
    "seed": _number(int, 0), "base_seeds": _flag,
    "adapter": _text(), "backbone_stage": _text(optional=True),
    "data.train": lambda value: None if value is None or isinstance(value, str) or (
        isinstance(value, list) and value and all(isinstance(v, str) for v in value)) else
    "must be a folder or a non-empty list of folders",
    "data.val": _text(optional=True), "data.map_dir": _text(optional=True),
    "data.cache": _text(optional=True),
    "data.radius_m": _number(float, 0, above=True), "data.window_stride": _number(int, 1),
    "data.max_train": _number(int, 1, optional=True), "data.max_val": _number(int, 1, optional=True),
    "data.lenient": _flag, "data.in_memory": _flag, "data.workers": _number(int, 1),
    "horizons.future": _number(int, 1),
    "converge.dev_fraction": lambda value: None if isinstance(value, (int, float)) and not isinstance(value, bool)
    and 0 < value < 0.5 else "must be a share of the train scenes in (0, 0.5)",
    "converge.patience": _number(int, 1), "converge.min_delta": _number(float, 0),
    "converge.lr_patience": _number(int, 1), "converge.warmup_epochs": _number(int, 0),
    "converge.lr_factor": lambda value: None if isinstance(value, (int, float)) and not isinstance(value, bool)
    and 0 < value <= 1 else "must be a number in (0, 1]",
    "train.epochs": _number(int, 1), "train.batch_size": _number(int, 1), "train.accumulate": _number(int, 1), "train.lr": _number(float, 0, above=True),
    "train.weight_decay": _number(float, 0), "train.grad_clip": _number(float, 0, above=True, optional=True),
    "train.num_workers": _number(int, 0), "train.devices": _number(int, 1),
    "train.num_nodes": _number(int, 1),
    "train.loggers": lambda value: None if isinstance(value, list) and all(v in LOGGERS for v in value) else
    f"must be a list of {LOGGERS}",
    "labels.full_future_only": _flag,
    "apm.epochs": _number(int, 1), "apm.lr": _number(float, 0, above=True), "apm.hidden": _number(int, 1, optional=True),
    "apm.batch_size": _number(int, 1), "apm.refit": _flag,
    "fsn.epochs": _number(int, 1), "fsn.lambda_kl": _number(float, 0), "fsn.temperature": _number(float, 0, above=True),
    "fsn.lr": _number(float, 0, above=True, optional=True), "fsn.warm_start": _flag,
    "ablation.kl": _flags,
    "eval.batch_size": _number(int, 1), "eval.miss_threshold_m": _number(float, 0, above=True),
    "eval.cv_window": _number(int, 1),
    "compare.epochs": _number(int, 1), "compare.reference": _text(),
    "output.root": _text(), "output.plots": _flag, "output.scene_figures": _number(int, 0),
    "output.reuse_stale": _flag,
}
# keys with checks of their own in _validate
CHECKED_APART = ("name", "seeds", "device", "model", "horizons.table", "horizons.it", "horizons.labels",
                 "horizons.bank", "labels.score", "ablation.scores", "ablation.seeds", "strategies", "compare.lengths")


def leaves(config: dict, prefix: str = "") -> list[str]:
    """Every dotted key of ``config`` (``model`` counts as one key: it holds the adapter's options)."""
    out = []
    for key, value in config.items():
        dotted = f"{prefix}{key}"
        out += leaves(value, dotted + ".") if isinstance(value, dict) and dotted != "model" else [dotted]
    return out


def _expand(dotted: str, value: str) -> str:
    def sub(match):
        name, has_default, default = match.group(1).partition(":-")
        if name not in os.environ and not has_default:
            raise ConfigError(f"config: '{dotted}' uses ${{{name}}}, which is not set")
        return os.environ.get(name, default)
    return re.sub(r"\$\{([^}]+)\}", sub, value)


def _merge(base: dict, update: dict, prefix: str = "") -> None:
    for key, value in update.items():
        dotted = f"{prefix}{key}"
        if key not in base:
            near = difflib.get_close_matches(key, list(base), n=1)
            hint = f" (did you mean '{prefix}{near[0]}'?)" if near else ""
            raise ConfigError(f"config: unknown key '{dotted}'{hint}")
        if isinstance(base[key], dict) and dotted != "model":
            if not isinstance(value, dict):
                raise ConfigError(f"config: '{dotted}' must be a mapping, got {value!r}")
            _merge(base[key], value, dotted + ".")
        elif dotted == "model":
            if not isinstance(value, dict):
                raise ConfigError(f"config: 'model' must be a mapping, got {value!r}")
            base[key].update(value)
        else:
            base[key] = value


def _override(config: dict, item: str) -> None:
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise ConfigError(f"override {item!r}: expected key=value")
    try:
        value = yaml.safe_load(raw) if raw else None
    except yaml.YAMLError as error:
        raise ConfigError(f"override {item!r}: not valid YAML: {_yaml_problem(error)}") from None
    nested: dict = {}
    cursor = nested
    parts = key.split(".")
    for part in parts[:-1]:
        cursor = cursor.setdefault(part, {})
    cursor[parts[-1]] = value
    _merge(config, nested)


def get(config: dict, dotted: str) -> Any:
    value = config
    for part in dotted.split("."):
        value = value[part]
    return value


def eval_metrics(config: dict) -> str:
    """``eval.metrics`` resolved: ``auto`` (also a config written before the key existed) is ``joint`` for
    ``data.format: interaction`` (its challenge scores scenes jointly) and ``marginal`` for the others."""
    chosen = config["eval"].get("metrics", "auto")
    if chosen != "auto":
        return chosen
    return "joint" if config["data"]["format"] == "interaction" else "marginal"


def _validate(config: dict) -> None:
    if config["train"]["precision"] in (32, 64):  # YAML reads an unquoted 32 as a number
        config["train"]["precision"] = str(config["train"]["precision"])
    for dotted, options in CHOICES.items():
        if get(config, dotted) not in options:
            raise ConfigError(f"config: '{dotted}' must be one of {options}, got {get(config, dotted)!r}")
    for dotted, rule in RULES.items():
        problem = rule(get(config, dotted))
        if problem:
            raise ConfigError(f"config: '{dotted}' {problem}, got {get(config, dotted)!r}")
    if config["train"]["accumulate"] > config["train"]["batch_size"]:
        raise ConfigError(f"config: 'train.accumulate' ({config['train']['accumulate']}) must not exceed "
                          f"'train.batch_size' ({config['train']['batch_size']}): every micro-batch needs a sample")
    if config["eval"]["cv_window"] < 2:
        raise ConfigError(f"config: 'eval.cv_window' must be at least 2 observed steps, got {config['eval']['cv_window']}")
    _validate_seeds(config)
    future = config["horizons"]["future"]
    for key in ("table", "it", "labels", "bank"):
        try:
            config["horizons"][key] = list(parse_horizons(config["horizons"][key], future, f"horizons.{key}"))
        except ValueError as error:
            raise ConfigError(f"config: {error}") from None
    if config["horizons"]["labels"][-1] > config["horizons"]["bank"][-1]:
        raise ConfigError("config: horizons.labels reaches beyond the largest horizons.bank entry")
    for dotted in ("data.train", "data.val", "data.map_dir", "data.cache"):
        section, key = dotted.split(".")
        if isinstance(config[section][key], str):
            config[section][key] = _expand(dotted, config[section][key])
        elif isinstance(config[section][key], list):
            config[section][key] = [_expand(dotted, v) for v in config[section][key]]
    if not isinstance(config["name"], str) or not re.fullmatch(r"[A-Za-z0-9._-]+", config["name"]):
        raise ConfigError(f"config: 'name' must be letters, digits, '.', '_' or '-', got {config['name']!r}")
    _check_future(config)
    _check_scores(config)
    _check_strategies(config)
    _check_device(config["device"])


def _check_future(config: dict) -> None:
    from fsn_plugin.data.cache import reader_class

    steps = reader_class(config["data"]["format"]).NUM_FUTURE
    if config["horizons"]["future"] > steps:
        raise ConfigError(f"config: 'horizons.future' is {config['horizons']['future']}, but {config['data']['format']} "
                          f"scenes hold {steps} future steps")


def _check_scores(config: dict) -> None:
    from fsn_plugin.plugins import get_registry

    known = get_registry().scores
    named = config["ablation"]["scores"]
    if not isinstance(named, list) or not named:
        raise ConfigError(f"config: 'ablation.scores' must be a non-empty list of score names, got {named!r}")
    for dotted, names in (("labels.score", [config["labels"]["score"]]), ("ablation.scores", named)):
        unknown = [n for n in names if not isinstance(n, str) or n not in known]
        if unknown:
            raise ConfigError(f"config: '{dotted}' names the unknown score {unknown[0]!r} (registered: "
                              f"{', '.join(sorted(known))})")


def strategy_sections() -> dict[str, dict]:
    """The config sections of the registered strategies, with their defaults (``{section: {key: default}}``).

    A strategy whose factory fails, or whose section would replace a core one, is refused by name."""
    from fsn_plugin.plugins import PluginError, get_registry

    sections = {}
    for registered in get_registry().strategies.values():
        try:
            strategy = registered.value()
        except Exception as error:  # a third-party factory may fail in any way
            raise PluginError(f"strategy {registered.name!r} from {registered.source} failed to build: {error!r}") from None
        if strategy.section in DEFAULTS:
            raise PluginError(f"strategy {registered.name!r} from {registered.source}: its config section "
                              f"{strategy.section!r} is a core section")
        if strategy.section:
            sections[strategy.section] = copy.deepcopy(strategy.defaults)
    return sections


def _same_kind(value: Any, default: Any) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(default, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and math.isfinite(value)
    if isinstance(default, list):
        return isinstance(value, list) and (all(_same_kind(v, default[0]) for v in value) if default else True)
    return isinstance(value, type(default))


def _check_strategies(config: dict) -> None:
    from fsn_plugin.plugins import get_registry

    chosen = config["strategies"]
    if chosen is None:
        return
    known = get_registry().strategies
    if not isinstance(chosen, list) or not chosen or len(set(map(str, chosen))) != len(chosen):
        raise ConfigError(f"config: 'strategies' must be a non-empty list of distinct strategy names, got {chosen!r}")
    for name in chosen:
        if not isinstance(name, str) or (name not in known and not CONTROL.fullmatch(name)):
            raise ConfigError(f"config: 'strategies' names the unknown strategy {name!r} (registered: "
                              f"{', '.join(sorted(known))}; controls: orig+ft, orig+ft<p>x)")
    if config["horizons"]["future"] not in config["horizons"]["table"]:
        raise ConfigError(f"config: a comparison reads 'horizons.table' at F = {config['horizons']['future']} "
                          f"(its full-history and averaged columns); add it, got {config['horizons']['table']}")
    reference = config["compare"]["reference"]
    if reference not in chosen:
        raise ConfigError(f"config: 'compare.reference' is {reference!r}, not one of 'strategies' {chosen}")
    lengths = config["compare"]["lengths"]
    if lengths is not None and (not isinstance(lengths, list) or not lengths
                                or any(isinstance(n, bool) or not isinstance(n, int) or n < 2 for n in lengths)):
        raise ConfigError(f"config: 'compare.lengths' must be a list of observation lengths (steps >= 2: the "
                          f"current heading needs two), got {lengths!r}")
    for section, defaults in strategy_sections().items():
        for key, default in defaults.items():
            if not _same_kind(config[section][key], default):
                raise ConfigError(f"config: '{section}.{key}' must be like its default {default!r}, got "
                                  f"{config[section][key]!r}")


def _check_device(name: Any) -> None:
    import torch

    try:
        device = torch.device(name) if isinstance(name, str) else None
    except (RuntimeError, TypeError):
        device = None
    if device is None:
        raise ConfigError(f"config: 'device' must be cpu, cuda, cuda:<index> or mps, got {name!r}")
    if device.type == "cuda":
        count = torch.cuda.device_count()
        if (device.index or 0) >= count:
            raise ConfigError(f"config: 'device' is {name!r}, but this machine has {count} CUDA device(s)")
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ConfigError(f"config: 'device' is {name!r}, but MPS is not available here")
    elif device.type != "cpu":
        raise ConfigError(f"config: 'device' must be cpu, cuda, cuda:<index> or mps, got {name!r}")


def _yaml_problem(error: yaml.YAMLError) -> str:
    """The one-line gist of a YAML error (its position is reported apart)."""
    return getattr(error, "problem", None) or str(error).strip().splitlines()[0]


def _validate_seeds(config: dict) -> None:
    for dotted in ("seeds", "ablation.seeds"):
        value = get(config, dotted)
        if value is None:
            continue
        if (not isinstance(value, list) or not value or len(set(value)) != len(value)
                or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in value)):
            raise ConfigError(f"config: '{dotted}' must be a non-empty list of distinct non-negative integers, "
                              f"got {value!r}")
    seeds = config["seeds"] or [config["seed"]]
    extra = sorted(set(config["ablation"]["seeds"] or []) - set(seeds))
    if extra:
        raise ConfigError(f"config: 'ablation.seeds' has {extra}, not in 'seeds' {seeds} (IR+ft, the control, "
                          "runs under 'seeds' only)")


def load_config(source: str | Path | dict | None = None, overrides: list[str] = ()) -> dict:
    """The resolved config: DEFAULTS, then ``source`` (a YAML path or a dict), then ``overrides``."""
    config = copy.deepcopy(DEFAULTS) | strategy_sections()
    if isinstance(source, (str, Path)):
        path = Path(source)
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except OSError as error:
            raise ConfigError(f"config: cannot read {path}: {error.strerror}") from None
        except yaml.YAMLError as error:
            mark = getattr(error, "problem_mark", None)
            where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
            raise ConfigError(f"config: {where}: not valid YAML: {_yaml_problem(error)}") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"config: {path} must hold a mapping")
        _merge(config, loaded)
    elif isinstance(source, dict):
        _merge(config, copy.deepcopy(source))
    for item in overrides:
        _override(config, item)
    _validate(config)
    return config


# the equal-compute controls a comparison may name: orig+ft (1 pass) and orig+ft<p>x, p >= 2
CONTROL = re.compile(r"orig\+ft(?:([2-9]|[1-9]\d+)x)?")

def config_hash(config: dict) -> str:
    """A short hash of everything that changes results (not presentation or parallelism keys)."""
    relevant = copy.deepcopy(config)
    for dotted in PRESENTATION:
        section, key = dotted.split(".")
        relevant[section].pop(key, None)
    return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()[:16]
