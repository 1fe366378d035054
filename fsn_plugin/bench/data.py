"""``fsn bench data``: Argoverse 1 preprocessing and cached loading on the shared sample, side by side, and
INTERACTION recordings (the project's generator writes the dataset's layout) packed as one pack against
one pack per recording.

Preprocessing is the reader (CSV, city-map lane query) plus writing the cache; loading is reading every
scene back from the cache (after one ``np.load`` has paid the process's one-time cost of numpy's
loader). Peak memory is that of the whole process tree of a fresh preprocessing process, its workers
included (summed PSS, sampled every 20 ms; the summed RSS beside it counts shared pages once per
process); for 100 and 1,000 sequences it must stay flat (packs are written as they fill).
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fsn_plugin.bench._common import AV1_TRAIN_SEQUENCES, run_with_tree_memory, shared_data_root

_PREPARE = """
import json, sys, time
from fsn_plugin.data.cache import make_reader, prepare
reader = make_reader("argoverse1", map_dir=sys.argv[1])
files = reader.files(sys.argv[2])[: int(sys.argv[3])]
began = time.perf_counter()
prepare(reader, files, sys.argv[4], workers=int(sys.argv[5]), progress=False, log=lambda m: None)
print(json.dumps({"seconds": time.perf_counter() - began}))
"""


_PREPARE_INTERACTION = """
import json, sys, time
from fsn_plugin.data.cache import make_reader, prepare
reader = make_reader("interaction", map_dir=sys.argv[1])
files = reader.files(sys.argv[2])
began = time.perf_counter()
summary = prepare(reader, files, sys.argv[3], workers=int(sys.argv[4]), progress=False, log=lambda m: None,
                  pack_files=int(sys.argv[5]) or None)
print(json.dumps({"seconds": time.perf_counter() - began, "windows": summary.kept, "files": len(files)}))
"""
REAL_INTERACTION_WINDOWS = 44_107  # the count of windows over the dataset's 167 recordings


def bench_interaction_prepare(quick: bool = False) -> str:
    """INTERACTION recordings prepared as one pack (every file) against a pack per file, 1 and 2 workers."""
    from fsn_plugin.data.synthetic_interaction import generate_interaction_dataset

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "interaction"
        generate_interaction_dataset(data, num_train=120 if quick else 600, num_val=0, seed=0, workers=1)
        runs = []
        for label, workers, pack_files in (("one pack of every file", 1, 10 ** 6), ("a pack per file", 1, 0),
                                           ("a pack per file", 2, 0)):
            command = [sys.executable, "-c", _PREPARE_INTERACTION, str(data / "maps"), str(data / "recorded_trackfiles"),
                       str(Path(tmp) / f"cache{len(runs)}"), str(workers), str(pack_files)]
            stdout, pss, rss = run_with_tree_memory(command)
            runs.append((label, workers, json.loads(stdout.strip().splitlines()[-1]) | {"pss": pss, "rss": rss}))
    lines = ["| INTERACTION recordings | workers | files | windows | seconds | peak memory, PSS (RSS sum) (MB) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {label} | {w} | {r['files']} | {r['windows']} | {r['seconds']:.1f} | {r['pss']:.0f} ({r['rss']:.0f}) |"
              for label, w, r in runs]
    whole, per_file = runs[0][2], runs[1][2]
    per_window = max(whole["pss"] - per_file["pss"], 0.0) / whole["windows"]
    lines += ["", f"one pack holds every window in memory until it is written: {per_window * 1000:.0f} kB per window "
              f"over the per-file peak, so the dataset's {REAL_INTERACTION_WINDOWS:,} windows in one pack would add "
              f"about {per_window * REAL_INTERACTION_WINDOWS / 1000:.1f} GB; a pack per file stays at its largest "
              "recording's, whatever the number of files"]
    return "\n".join(lines)


def _prepare_in_process(maps: Path, folder: Path, count: int, out: Path, workers: int) -> dict:
    """Preprocess ``count`` sequences in a fresh process: seconds and the peak memory of its process tree."""
    stdout, pss, rss = run_with_tree_memory([sys.executable, "-c", _PREPARE, str(maps), str(folder), str(count),
                                             str(out), str(workers)])
    return json.loads(stdout.strip().splitlines()[-1]) | {"peak_pss_mb": pss, "peak_rss_mb": rss}


def bench_data(quick: bool = False) -> str:
    from fsn_plugin.data.cache import SceneCache

    root = shared_data_root() / "argoverse1"
    maps, folder = root / "map_centerlines", root / "forecasting" / "train" / "data"
    if not folder.is_dir():
        return f"no Argoverse 1 sample at {root} (set FSN_SHARED_DATA)"
    total = 200 if quick else 1000
    lines = ["| step | sequences | seconds | sequences/s | per core | peak memory of the process tree, PSS (RSS sum) (MB) |",
             "|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for workers in (1, 2):
            run = _prepare_in_process(maps, folder, total, Path(tmp) / f"w{workers}", workers)
            results[workers] = run
            rate = total / run["seconds"]
            lines.append(f"| preprocess, {workers} worker(s) | {total} | {run['seconds']:.2f} | {rate:.0f} | "
                         f"{rate / workers:.0f} | {run['peak_pss_mb']:.0f} ({run['peak_rss_mb']:.0f}) |")
        cache = SceneCache(Path(tmp) / "w1")
        np.load(next((Path(tmp) / "w1").glob("*/*.meta.npy")))  # a one-time cost of the process, not per scene
        loads = []
        for label in ("first pass: opens the packs", "second pass"):
            began = time.perf_counter()
            for i in range(len(cache)):
                cache[i]
            loads.append(time.perf_counter() - began)
            lines.append(f"| load from cache, {label} | {len(cache)} | {loads[-1]:.3f} | {len(cache) / loads[-1]:.0f} "
                         f"| {len(cache) / loads[-1]:.0f} | |")
        load = loads[0]
        peaks = {}
        for count in (100, total):
            run = _prepare_in_process(maps, folder, count, Path(tmp) / f"peak{count}", 1)
            peaks[count] = run["peak_pss_mb"]
    per_core = total / results[1]["seconds"]
    two = total / results[2]["seconds"]
    lines += ["",
              f"cached loading vs preprocessing (1 core): first pass {(len(cache) / load) / per_core:.0f}x, "
              f"second pass {(len(cache) / loads[1]) / per_core:.0f}x (goal >= 50x)",
              f"Argoverse 1 train ({AV1_TRAIN_SEQUENCES:,} sequences) extrapolated with 2 workers: "
              f"{AV1_TRAIN_SEQUENCES / two / 60:.1f} min (goal < 30 min)",
              "peak memory (PSS of the process tree) of preprocessing with 1 worker: "
              + ", ".join(f"{n} sequences {mb:.0f} MB" for n, mb in peaks.items())]
    return "\n".join(lines) + "\n\n" + bench_interaction_prepare(quick)
