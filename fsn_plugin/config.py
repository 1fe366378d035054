"""Run configs: YAML on top of defaults, dotted ``key=value`` overrides, strict key checking.

Every key a config may set is in :data:`DEFAULTS` (``model:`` takes the adapter's own options, checked
by the protocol against ``fsn_model_options``). Paths may use ``${VAR}`` or ``${VAR:-default}``.
"""
from __future__ import annotations

import copy
import difflib
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import yaml

from fsn_plugin.horizons import parse_horizons

DEFAULTS: dict[str, Any] = {
    "name": "run",
    "seed": 0,  # IR, IT, labels and the pre-trained APM
    "seeds": None,  # IR+ft and every FSN variant (with its APM refit) repeat under each; default [seed]
    "device": "cpu",
    "adapter": "example",
    "model": {},
    "data": {
        "format": "argoverse1",
        "train": None,
        "val": None,
        "map_dir": None,
        "radius_m": 50.0,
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
        "lr": 5.0e-4,
        "weight_decay": 1.0e-4,
        "grad_clip": 5.0,
        "num_workers": 0,
    },
    # full_future_only: the APM trains on agents whose ground truth covers all F future steps (a track that
    # ends early bounds its label from above)
    "labels": {"source": "it", "score": "frechet", "reduction": "min", "full_future_only": True},
    # refit: each FSN variant's APM is refit on its final frozen encoder (else the pre-trained APM is used)
    "apm": {"epochs": 20, "lr": 1.0e-3, "hidden": None, "batch_size": 256, "refit": True},
    # warm_start: every sub-decoder of the bank starts as a copy of the trained backbone decoder
    "fsn": {"epochs": 8, "lambda_kl": 0.5, "temperature": 1.0, "route": "all", "lr": None, "warm_start": True},
    # seeds: the seeds of the Table 2 variants other than Table 1's FSN (default: ``seeds``; a subset of it)
    "ablation": {"scores": ["frechet", "fde", "ade"], "kl": [True, False], "seeds": None},
    # cv_window: the constant-velocity reference continues the mean velocity of this many last observations
    "eval": {"batch_size": 64, "miss_threshold_m": 2.0, "cv_window": 20},
    "output": {"root": "runs", "plots": True, "scene_figures": 4},
}

CHOICES = {
    "labels.source": ("it", "ir", "bank"),
    "labels.reduction": ("min", "top1", "all"),
    "fsn.route": ("all", "label", "apm"),
    "data.format": ("argoverse1", "argoverse2", "interaction"),
}
POSITIVE_INTS = ("train.epochs", "train.batch_size", "apm.epochs", "apm.batch_size", "eval.batch_size",
                 "horizons.future", "eval.cv_window")
PRESENTATION = ("output.plots", "output.scene_figures", "data.workers", "train.num_workers")


class ConfigError(ValueError):
    """A config that cannot be used; the message names the key or file."""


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
    value = yaml.safe_load(raw) if raw else None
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


def _validate(config: dict) -> None:
    for dotted, options in CHOICES.items():
        if get(config, dotted) not in options:
            raise ConfigError(f"config: '{dotted}' must be one of {options}, got {get(config, dotted)!r}")
    for dotted in POSITIVE_INTS:
        value = get(config, dotted)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"config: '{dotted}' must be a positive integer, got {value!r}")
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
    if not isinstance(config["name"], str) or not re.fullmatch(r"[A-Za-z0-9._-]+", config["name"]):
        raise ConfigError(f"config: 'name' must be letters, digits, '.', '_' or '-', got {config['name']!r}")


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
    config = copy.deepcopy(DEFAULTS)
    if isinstance(source, (str, Path)):
        path = Path(source)
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except OSError as error:
            raise ConfigError(f"config: cannot read {path}: {error.strerror}") from None
        except yaml.YAMLError as error:
            raise ConfigError(f"config: {path} is not valid YAML: {error}") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"config: {path} must hold a mapping")
        _merge(config, loaded)
    elif isinstance(source, dict):
        _merge(config, copy.deepcopy(source))
    for item in overrides:
        _override(config, item)
    _validate(config)
    return config


def config_hash(config: dict) -> str:
    """A short hash of everything that changes results (not presentation or parallelism keys)."""
    relevant = copy.deepcopy(config)
    for dotted in PRESENTATION:
        section, key = dotted.split(".")
        relevant[section].pop(key, None)
    return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()[:16]
