"""The scene cache: columnar packs of scenes, written atomically, memory-mapped for loading.

``prepare`` reads the input files with a reader (:func:`make_reader`) in chunks of ``pack_files`` files.
Each chunk becomes one *pack*: a folder holding, for every scene field, the field's values of all its
scenes concatenated (``<field>.npy``) and where each scene's part lies (``<field>.meta.npy``). A pack
is written under a temporary name and renamed into place, so a crash leaves no half-written entry,
and a rerun only does the chunks whose pack is missing. ``index.json`` lists the packs last.

Loading maps the packs into memory (``np.load(mmap_mode="r")``): a scene is a handful of slices (copied,
so its arrays are ordinary writable ones), so loading costs microseconds and memory stays bounded however
large the split is.

By default the first bad record stops ``prepare`` with an error naming the file and record; with
``lenient`` it is skipped and counted. The summary always gives records read, kept and skipped per
reason, over the whole split (packs made by earlier runs included).
"""
from __future__ import annotations

import hashlib
import json
import mmap
import multiprocessing
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from torch.utils.data import Dataset
from tqdm import tqdm

from fsn_plugin.data.scene import DataError, Scene
from fsn_plugin.io import atomic_write_json

INDEX = "index.json"
PACK_FILES = 512
_MAX_DIMS = 4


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
    """Counts over a split: records read, kept, skipped (per reason), repairs, and packs already cached."""

    read: int = 0
    kept: int = 0
    cached: int = 0
    skipped: Counter = field(default_factory=Counter)
    notes: Counter = field(default_factory=Counter)

    def add(self, counts: dict) -> None:
        self.read += counts["read"]
        self.kept += counts["kept"]
        self.skipped.update(counts["skipped"])
        self.notes.update(counts["notes"])

    def line(self) -> str:
        reasons = ", ".join(f"{reason}: {n}" for reason, n in sorted(self.skipped.items())) or "none"
        notes = "".join(f"; {n} {note}" for note, n in sorted(self.notes.items()))
        return (f"{self.read} records read, {self.kept} kept, {sum(self.skipped.values())} skipped "
                f"({reasons}){notes}; {self.cached} packs already cached")


def write_pack(scenes: list[Scene], folder: Path, counts: dict) -> None:
    """Write ``scenes`` as one pack at ``folder`` (temporary folder, then one rename)."""
    tmp = folder.parent / f".tmp-{folder.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    arrays = [scene.to_arrays() for scene in scenes]
    for key in sorted(set().union(*arrays)) if arrays else []:
        parts = [a[key].reshape(-1) if key in a else np.zeros(0, dtype=np.float64) for a in arrays]
        meta = np.full((len(arrays), 3 + _MAX_DIMS), -1, dtype=np.int64)  # start, stop, ndim, shape...
        sizes = np.cumsum([0] + [len(p) for p in parts])
        meta[:, 0], meta[:, 1] = sizes[:-1], sizes[1:]
        for i, a in enumerate(arrays):
            if key in a:
                meta[i, 2] = a[key].ndim
                meta[i, 3: 3 + a[key].ndim] = a[key].shape
        present = [p for a, p in zip(arrays, parts) if key in a]
        np.save(tmp / f"{key}.npy", np.concatenate(present))
        np.save(tmp / f"{key}.meta.npy", meta)
    (tmp / "counts.json").write_text(json.dumps(counts | {"scenes": len(scenes)}))
    os.replace(tmp, folder)


def _pack_job(job: tuple) -> dict:
    reader, paths, folder, lenient = job
    scenes, counts = [], {"read": 0, "kept": 0, "skipped": Counter(), "notes": Counter()}
    for path in paths:
        result = reader.read(path, lenient=lenient)
        scenes.extend(result.scenes)
        counts["read"] += len(result.scenes) + len(result.skipped)
        counts["kept"] += len(result.scenes)
        counts["skipped"].update(error.reason for error in result.skipped)
        counts["notes"].update(result.notes)
    write_pack(scenes, folder, counts)
    return counts


def _pack_name(number: int, paths: list[Path]) -> str:
    digest = hashlib.sha1("\n".join(str(p) for p in paths).encode()).hexdigest()[:10]
    return f"{number:05d}-{digest}"


def prepare(reader: Any, files: list[Path], cache_dir: str | Path, *, workers: int = 1, lenient: bool = False,
            progress: bool = True, log: Callable[[str], None] = print, pack_files: int = PACK_FILES) -> Summary:
    """Fill ``cache_dir`` with the scenes of ``files``; return the summary (also printed through ``log``)."""
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    for stale in cache_dir.glob(".tmp-*"):  # left by a crash
        shutil.rmtree(stale, ignore_errors=True)
    files = [Path(f) for f in files]
    chunks = [files[i: i + pack_files] for i in range(0, len(files), pack_files)]
    names = [_pack_name(k, chunk) for k, chunk in enumerate(chunks)]
    summary = Summary()
    jobs = []
    for name, chunk in zip(names, chunks):
        if (cache_dir / name).is_dir():
            summary.cached += 1
            summary.add(json.loads((cache_dir / name / "counts.json").read_text()))
        else:
            jobs.append((reader, chunk, cache_dir / name, lenient))
    bar = tqdm(total=sum(len(job[1]) for job in jobs), desc=f"prepare {cache_dir.name}", disable=not progress,
               unit="file")
    pool = multiprocessing.get_context("fork").Pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        for job, counts in zip(jobs, pool.imap(_pack_job, jobs) if pool else map(_pack_job, jobs)):
            summary.add(counts)
            bar.update(len(job[1]))
    finally:
        bar.close()
        if pool:
            pool.terminate()
    packs = [{"name": name, "scenes": json.loads((cache_dir / name / "counts.json").read_text())["scenes"]}
             for name in names]
    atomic_write_json(cache_dir / INDEX, {"packs": packs, "summary": {
        "read": summary.read, "kept": summary.kept, "skipped": dict(summary.skipped), "notes": dict(summary.notes)}})
    log(f"{cache_dir}: {summary.line()}")
    return summary


class _Pack:
    """The memory-mapped columns of one pack."""

    def __init__(self, folder: Path) -> None:
        self.columns = {}
        for path in folder.glob("*.meta.npy"):
            key = path.name[: -len(".meta.npy")]
            mapped = np.load(folder / f"{key}.npy", mmap_mode="r")
            if getattr(mapped, "_mmap", None) is not None:
                mapped._mmap.madvise(mmap.MADV_WILLNEED)  # read ahead: fewer page faults on first touch
            self.columns[key] = (mapped.view(np.ndarray), np.load(path).tolist())  # plain views slice fast

    def scene(self, i: int) -> Scene:
        arrays = {}
        for key, (data, meta) in self.columns.items():
            start, stop, ndim, *shape = meta[i]
            if ndim >= 0:
                arrays[key] = data[start:stop].reshape(shape[:ndim]).copy() if ndim else data[start]
        return Scene.from_arrays(arrays)


class SceneCache(Dataset):
    """The scenes of a prepared cache, in the order of its input files: ``cache[i]`` is a Scene."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.cache_dir = Path(cache_dir)
        try:
            packs = json.loads((self.cache_dir / INDEX).read_text())["packs"]
        except (OSError, ValueError, KeyError):
            raise DataError(self.cache_dir, "no cache index", f"no {INDEX}: run `fsn data prepare` first") from None
        self.entries = [(pack["name"], i) for pack in packs for i in range(pack["scenes"])]
        self._open: dict[str, _Pack] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Scene:
        name, i = self.entries[index]
        if name not in self._open:
            self._open[name] = _Pack(self.cache_dir / name)
        return self._open[name].scene(i)
