"""The run manifest: config and its hash, seed, package versions and the status of every stage."""
from __future__ import annotations

import json
import platform
import time
from importlib import metadata
from pathlib import Path

from fsn_plugin.config import ConfigError, config_hash
from fsn_plugin.io import atomic_write_json

PACKAGES = ("fsn-plugin", "torch", "torch-geometric", "numpy", "numba", "pluggy")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


class Manifest:
    """``<run>/manifest.json``, rewritten atomically on every change.

    A run folder belongs to one config: reopening it with a config of another hash is refused, so
    nothing already written is mixed with or lost to another run.
    """

    def __init__(self, run_dir: Path, config: dict) -> None:
        self.path = run_dir / "manifest.json"
        digest = config_hash(config)
        if self.path.exists():
            try:
                self.data = json.loads(self.path.read_text())
            except ValueError:
                raise ConfigError(f"{self.path}: unreadable manifest; move the run folder away to start over") from None
            if self.data.get("config_hash") != digest:
                raise ConfigError(f"{run_dir}: holds a run of another config (hash {self.data.get('config_hash')}, "
                                  f"this one {digest}); choose another name (-o name=...)")
        else:
            self.data = {"config": config, "config_hash": digest, "seed": config["seed"],
                         "versions": package_versions(), "created": time.strftime("%Y-%m-%d %H:%M:%S"),
                         "stages": {}}
            self.save()

    @classmethod
    def existing(cls, run_dir: Path) -> Manifest:
        """The manifest of a run folder as it is (for evaluating a finished run; no config to compare)."""
        manifest = cls.__new__(cls)
        manifest.path = run_dir / "manifest.json"
        try:
            manifest.data = json.loads(manifest.path.read_text())
        except OSError:
            raise ConfigError(f"{run_dir}: no run here (no readable manifest.json)") from None
        except ValueError:
            raise ConfigError(f"{manifest.path}: unreadable manifest") from None
        return manifest

    def save(self) -> None:
        atomic_write_json(self.path, self.data)

    def done(self, stage: str) -> bool:
        return self.data["stages"].get(stage, {}).get("status") == "done"

    def start(self, stage: str) -> None:
        entry = self.data["stages"].setdefault(stage, {})
        entry.update(status="running", started=entry.get("started", time.strftime("%Y-%m-%d %H:%M:%S")))
        self.save()

    def progress(self, stage: str, **info) -> None:
        self.data["stages"][stage].update(info)
        self.save()

    def finish(self, stage: str, **info) -> None:
        self.data["stages"][stage].update(status="done", finished=time.strftime("%Y-%m-%d %H:%M:%S"), **info)
        self.save()
