"""The run manifest: config and its hash, seed, package versions and the status of every stage."""
from __future__ import annotations

import json
import os
import platform
import re
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from fsn_plugin.config import DEFAULTS, PRESENTATION, ConfigError, config_hash, get, leaves, strategy_sections
from fsn_plugin.io import atomic_write_json

PACKAGES = ("fsn-plugin", "torch", "torch-geometric", "numpy", "numba", "pluggy")


def stage_packages(adapter: str) -> list[str]:
    """The packages whose code a stage runs: ``fsn_plugin`` and the package of adapter ``adapter`` (a
    registered name)."""
    from fsn_plugin.plugins import get_registry

    registered = get_registry().adapters.get(adapter)
    module = registered.value.__module__.split(".")[0] if registered else "fsn_plugin"
    return list(dict.fromkeys(["fsn_plugin", module]))


def code_fingerprint(packages: list[str]) -> str:
    """16 hex digits of the SHA-256 of the Python sources of ``packages`` (importable names), each file
    named by its path within its package."""
    import hashlib
    import importlib

    digest = hashlib.sha256()
    for name in packages:
        root = Path(importlib.import_module(name).__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{name}/{path.relative_to(root).as_posix()}\0".encode() + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def machine() -> str:
    """The machine a run started on, in words: OS, CPU architecture and cores, the GPU if one is visible."""
    import torch

    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{platform.platform(terse=True)}, {platform.machine()} with {os.cpu_count()} cores{gpu}"


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


# the keys that determine the output of a stage; any other stage depends on every key but PRESENTATION
DATA_KEYS = ("data.format", "data.train", "data.val", "data.map_dir", "data.radius_m", "data.window_stride", "data.max_train",
             "data.max_val", "data.lenient", "data.cache", "converge.dev_fraction")
BACKBONE_KEYS = DATA_KEYS + ("seed", "device", "adapter", "model", "backbone_stage", "horizons.future", "train",
                             "converge")  # IR, IT


# what only the comparison's evaluation reads: no training stage depends on them
MATRIX_KEYS = ("strategies", "compare.lengths", "compare.reference")


def stage_keys(stage: str, config: dict) -> dict[str, Any]:
    """``{dotted key: value}`` of the keys that determine the output of ``stage`` (a section names its keys).

    A strategy's section (``lakd.*``) determines only the stages named after it (``lakd_s0``,
    ``lakd_s0_labels``, ...) and the comparison's ``matrix``; :data:`MATRIX_KEYS` only ``matrix``.
    """
    names = DATA_KEYS if stage == "data" else BACKBONE_KEYS if re.fullmatch(r"ir(_s\d+)?|it\d+", stage) else None
    owner = stage.split("_")[0]
    foreign = () if stage == "matrix" else \
        MATRIX_KEYS + tuple(section for section in strategy_sections() if section != owner)
    keys = [k for k in leaves(config) if k not in PRESENTATION and
            (names is None or any(k == n or k.startswith(n + ".") for n in names)) and
            not any(k == n or k.startswith(n + ".") for n in foreign)]
    return {k: get(config, k) for k in keys}


class Manifest:
    """``<run>/manifest.json``, rewritten atomically on every change.

    Each stage records the values of the config keys that determine it (:func:`stage_keys`)
    and the fingerprint of the code that ran it (:func:`code_fingerprint`). Reopening a run folder with
    another config keeps the stages whose keys are unchanged (a key added to the defaults since a stage ran
    counts as unchanged at its default) and runs the others again, each named in one line; a finished run
    (``eval`` done) of another config is refused, so no result is lost. A stage run by other code stops
    the reopening with a one-line error naming it, unless ``output.reuse_stale`` keeps it (logged).
    """

    def __init__(self, run_dir: Path, config: dict, log: Callable[[str], None] = print, writer: bool = True) -> None:
        """Open (or start) the run folder's manifest for ``config``; ``writer`` False: read it as another rank
        of a data-parallel run does (rank 0 writes), keeping the same record in memory."""
        self.path, self.config, self.writer = run_dir / "manifest.json", config, writer
        self.code = code_fingerprint(stage_packages(config["adapter"]))
        digest = config_hash(config)
        if self.path.exists():
            try:
                self.data = json.loads(self.path.read_text())
            except ValueError:
                raise ConfigError(f"{self.path}: unreadable manifest; move the run folder away to start over") from None
            self._reuse(run_dir, log)
            self.data.update(config=config, config_hash=digest, seed=config["seed"])
        else:
            self.data = {"config": config, "config_hash": digest, "seed": config["seed"],
                         "versions": package_versions(), "machine": machine(),
                         "created": time.strftime("%Y-%m-%d %H:%M:%S"),
                         "stages": {}}
        self.save()

    def _reuse(self, run_dir: Path, log: Callable[[str], None]) -> None:
        """Forget the stages whose keys changed (refused if the run is finished)."""
        changed = {stage: difference for stage, entry in self.data["stages"].items()
                   if (difference := self._changed_key(stage, entry))}
        if changed and (self.done("eval") or self.done("matrix")):
            stage, (key, old, new) = next(iter(changed.items()))
            raise ConfigError(f"{run_dir}: holds a finished run of another config (its stage {stage} ran with "
                              f"{key}={old!r}, this config has {new!r}); choose another name (-o name=...)")
        for stage, (key, old, new) in changed.items():
            del self.data["stages"][stage]
            if self.writer:
                log(f"[{stage}] runs again: {key} was {old!r}, now {new!r}")
                (run_dir / "checkpoints" / f"{stage}.partial").unlink(missing_ok=True)  # no resuming across configs
        stale = [stage for stage, entry in self.data["stages"].items() if entry.get("code") != self.code]
        if stale and not get(self.config, "output.reuse_stale"):
            then = self.data["stages"][stale[0]].get("code") or "not recorded"
            raise ConfigError(f"{run_dir}: stage {stale[0]} ran with other code (fingerprint {then}, now {self.code}); "
                              "-o output.reuse_stale=true keeps it anyway, -o name=... starts a new run")
        for stage in stale:
            if self.writer:
                log(f"[{stage}] kept although it ran with other code (output.reuse_stale)")

    def _changed_key(self, stage: str, entry: dict) -> tuple[str, Any, Any] | None:
        """The first key of ``stage`` whose value differs from the one it ran with, as (key, then, now)."""
        recorded = entry.get("keys")
        if recorded is None:  # recorded by a version that kept only the folder's config
            recorded = {key: get(self.data["config"], key) for key in leaves(self.data["config"])}
        for key, now in _plain(stage_keys(stage, self.config)).items():
            then = recorded[key] if key in recorded else _plain(get(DEFAULTS, key))  # a key added since
            if then != now:
                return key, then, now
        return None

    @classmethod
    def existing(cls, run_dir: Path) -> Manifest:
        """The manifest of a run folder as it is (for evaluating a finished run; no config to compare)."""
        manifest = cls.__new__(cls)
        manifest.path, manifest.writer = run_dir / "manifest.json", True
        try:
            manifest.data = json.loads(manifest.path.read_text())
        except OSError:
            raise ConfigError(f"{run_dir}: no run here (no readable manifest.json)") from None
        except ValueError:
            raise ConfigError(f"{manifest.path}: unreadable manifest") from None
        return manifest

    def save(self) -> None:
        if self.writer:
            atomic_write_json(self.path, self.data)

    def done(self, stage: str) -> bool:
        return self.data["stages"].get(stage, {}).get("status") == "done"

    def start(self, stage: str) -> None:
        entry = self.data["stages"].setdefault(stage, {})
        entry.update(status="running", keys=_plain(stage_keys(stage, self.config)), code=self.code,
                     started=entry.get("started", time.strftime("%Y-%m-%d %H:%M:%S")))
        self.save()

    def progress(self, stage: str, **info) -> None:
        self.data["stages"][stage].update(info)
        self.save()

    def finish(self, stage: str, **info) -> None:
        self.data["stages"][stage].update(status="done", finished=time.strftime("%Y-%m-%d %H:%M:%S"), **info)
        self.save()


def _plain(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists), for comparing with recorded keys."""
    return json.loads(json.dumps(value, default=str))
