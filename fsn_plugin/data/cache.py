"""The scene cache: one ``.npz`` shard per input file, written atomically, and a Dataset over it.

``prepare`` reads every input file with a reader (:data:`READERS`), writes each file's scenes to
``<cache>/<file stem>.npz`` (temporary name, then rename: a crash leaves no half-written entry) and
finishes with ``index.json``. A rerun only reads the files whose shard is missing. By default the first
bad record stops it with an error naming the file and record; ``lenient`` skips and counts instead.
"""
from __future__ import annotations

import io
import json
import multiprocessing
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from torch.utils.data import Dataset
from tqdm import tqdm

from fsn_plugin.data.scene import DataError, Scene
from fsn_plugin.io import atomic_write_bytes, atomic_write_json

INDEX = "index.json"


def make_reader(fmt: str, **options) -> Any:
    """A reader of a data format: ``argoverse1``, ``argoverse2`` or ``interaction``."""
    if fmt == "argoverse1":
        from fsn_plugin.data.argoverse1 import Argoverse1Reader
        return Argoverse1Reader(**options)
    if fmt == "argoverse2":
        from fsn_plugin.data.argoverse2 import Argoverse2Reader
        return Argoverse2Reader(**options)
    if fmt == "interaction":
        from fsn_plugin.data.interaction import InteractionReader
        return InteractionReader(**options)
    raise DataError(fmt, "unknown format", "expected argoverse1, argoverse2 or interaction")


@dataclass
class Summary:
    """Counts of a prepare run: records read, kept, skipped (per reason), shards already cached."""

    read: int = 0
    kept: int = 0
    cached: int = 0
    skipped: Counter = field(default_factory=Counter)

    def line(self) -> str:
        reasons = ", ".join(f"{reason}: {n}" for reason, n in sorted(self.skipped.items())) or "none"
        return (f"{self.read} records read, {self.kept} kept, {sum(self.skipped.values())} skipped "
                f"({reasons}); {self.cached} files already cached")


def _read_file(reader: Any, path: Path, lenient: bool) -> tuple[list[Scene], list[DataError], int]:
    """Scenes of one file, the skipped records' errors (lenient only) and the records read."""
    skipped: list[DataError] = []
    try:
        scenes = reader.read(path, skip=skipped.append if lenient else None)
    except DataError as error:
        if not lenient:
            raise
        return [], [error], 1
    return scenes, skipped, len(scenes) + len(skipped)


def _shard_bytes(scenes: list[Scene]) -> bytes:
    arrays = {"count": np.array(len(scenes))}
    for i, scene in enumerate(scenes):
        arrays.update({f"{i}/{key}": value for key, value in scene.to_arrays().items()})
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _work(job: tuple) -> tuple[str, int, int, list[tuple[str, str]]]:
    reader, path, shard, lenient = job
    scenes, errors, read = _read_file(reader, path, lenient)
    atomic_write_bytes(shard, _shard_bytes(scenes), durable=False)
    return shard.name, len(scenes), read, [(e.reason, str(e)) for e in errors]


def prepare(reader: Any, files: list[Path], cache_dir: str | Path, *, workers: int = 1, lenient: bool = False,
            progress: bool = True, log: Callable[[str], None] = print) -> Summary:
    """Fill ``cache_dir`` with the scenes of ``files``; return the summary (also printed through ``log``)."""
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    summary = Summary()
    stems = [Path(f).stem for f in files]
    if len(set(stems)) != len(stems):
        raise DataError(cache_dir, "duplicate file names", "two input files share a stem")
    jobs = []
    for path in files:
        shard = cache_dir / f"{Path(path).stem}.npz"
        if shard.exists():
            summary.cached += 1
        else:
            jobs.append((reader, Path(path), shard, lenient))
    bar = tqdm(total=len(jobs), desc=f"prepare {cache_dir.name}", disable=not progress, unit="file")
    pool = multiprocessing.get_context("fork").Pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        results = pool.imap_unordered(_work, jobs, chunksize=8) if pool else map(_work, jobs)
        for _, kept, read, errors in results:
            summary.read += read
            summary.kept += kept
            summary.skipped.update(reason for reason, _ in errors)
            bar.update()
    finally:
        bar.close()
        if pool:
            pool.terminate()
    counts = {}
    for stem in stems:
        with np.load(cache_dir / f"{stem}.npz") as shard:
            counts[f"{stem}.npz"] = int(shard["count"])
    atomic_write_json(cache_dir / INDEX, {"shards": counts})
    log(f"{cache_dir}: {summary.line()}")
    return summary


class SceneCache(Dataset):
    """The scenes of a prepared cache, in the order of its input files: ``cache[i]`` is a Scene."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.cache_dir = Path(cache_dir)
        try:
            shards = json.loads((self.cache_dir / INDEX).read_text())["shards"]
        except (OSError, ValueError, KeyError):
            raise DataError(self.cache_dir, "no cache index", f"no {INDEX}: run `fsn data prepare` first") from None
        self.entries = [(name, i) for name, count in shards.items() for i in range(count)]

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Scene:
        name, i = self.entries[index]
        with np.load(self.cache_dir / name) as shard:
            prefix = f"{i}/"
            return Scene.from_arrays({key[len(prefix):]: shard[key] for key in shard.files if key.startswith(prefix)})
