"""Benchmarks that measure side by side in one run and print ratios (``fsn bench frechet|data``).

``frechet``: the exact fp64 Fréchet distance against frechetdist, similaritymeasures and traj-dist-rs
(the ``bench`` extra) on the same seeded random walks; the soft Fréchet; the time to label Argoverse 1.
``data``: Argoverse 1 preprocessing and cached loading on the shared sample (see ``bench_data``).
``overhead``: FSN's training-step, memory and inference cost over a backbone (see ``bench_overhead``).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

ROOFLINE_CELLS_PER_S = 6e9  # this 2-core machine: about 3 G DP cells per second per core
AV1_TRAIN_SEQUENCES = 205_942


def _best_of(fn, repeats: int = 3) -> float:
    """The fastest of ``repeats`` timed calls (s), after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        fn()
        times.append(time.perf_counter() - began)
    return min(times)


def _walks(rng: np.random.Generator, count: int, steps: int) -> np.ndarray:
    return np.cumsum(rng.normal(size=(count, steps, 2)), axis=1)


def _baselines():
    """(name, pairwise function or None, how it is called) of the installed reference libraries."""
    found = {}
    try:
        import frechetdist
        found["frechetdist"] = lambda a, b: frechetdist.frdist(a, b)
    except ImportError:
        pass
    try:
        import similaritymeasures
        found["similaritymeasures"] = lambda a, b: similaritymeasures.frechet_dist(a, b)
    except ImportError:
        pass
    return found


def bench_frechet(quick: bool = False) -> str:
    from fsn_plugin.score.frechet import frechet_distance
    from fsn_plugin.score.soft import soft_frechet_distance

    rng = np.random.default_rng(0)
    lines = ["| size | implementation | pairs timed | pairs/s | ours / it | Mcells/s | % of roofline | max abs diff |",
             "|---|---|---|---|---|---|---|---|"]
    ratios = {}
    for steps, rows, cols in ((30, 100, 100), (100, 25, 40)):  # 10,000 and 1,000 pairs
        if quick:
            rows, cols = rows // 5, cols // 5
        a, b = _walks(rng, rows, steps), _walks(rng, cols, steps)
        x = torch.from_numpy(np.repeat(a, cols, axis=0))  # pair (i, j) at row i * cols + j
        y = torch.from_numpy(np.tile(b, (rows, 1, 1)))
        pairs = rows * cols
        ours = frechet_distance(x, y).numpy()
        results = {"fsn-plugin (numba)": (_best_of(lambda: frechet_distance(x, y)), pairs, 0.0)}
        torch_time = _best_of(lambda: frechet_distance(x, y, backend="torch"), repeats=1)
        results["fsn-plugin (torch backend)"] = (torch_time, pairs,
                                                 float(np.abs(frechet_distance(x, y, backend="torch").numpy() - ours).max()))
        try:
            import traj_dist_rs

            metric = traj_dist_rs.Metric.discret_frechet(type_d="euclidean")
            listed_a, listed_b = list(a), list(b)
            matrix = np.asarray(traj_dist_rs.cdist(listed_a, listed_b, metric=metric, parallel=True))
            seconds = _best_of(lambda: traj_dist_rs.cdist(listed_a, listed_b, metric=metric, parallel=True))
            results["traj-dist-rs cdist (parallel)"] = (seconds, pairs, float(np.abs(matrix.ravel() - ours).max()))
        except ImportError:
            pass
        for name, fn in _baselines().items():
            subset = min(pairs, 200 if steps == 30 else 20)
            began = time.perf_counter()
            values = np.array([fn(x[k].numpy(), y[k].numpy()) for k in range(subset)])
            results[name] = (time.perf_counter() - began, subset, float(np.abs(values - ours[:subset]).max()))
        our_rate = pairs / results["fsn-plugin (numba)"][0]
        for name, (seconds, timed, diff) in results.items():
            rate = timed / seconds
            ratios[(steps, name)] = our_rate / rate
            lines.append(f"| {steps}x{steps} | {name} | {timed} | {rate:,.0f} | {our_rate / rate:.1f}x | "
                         f"{rate * steps * steps / 1e6:,.0f} | {100 * rate * steps * steps / ROOFLINE_CELLS_PER_S:.1f} | "
                         f"{diff:.1e} |")

    soft_x = torch.from_numpy(_walks(rng, 2000 if not quick else 200, 30)).requires_grad_()
    soft_y = torch.from_numpy(_walks(rng, len(soft_x), 30))
    soft = _best_of(lambda: soft_frechet_distance(soft_x, soft_y).sum().backward(), repeats=2)
    exact = _best_of(lambda: frechet_distance(soft_x.detach(), soft_y))
    lines += ["", "| 30x30, fp64, pairs/s | exact forward | soft forward + backward (delta 0.1) |", "|---|---|---|",
              f"| {len(soft_x)} pairs | {len(soft_x) / exact:,.0f} | {len(soft_x) / soft:,.0f} |"]

    agents = 1000 if not quick else 100  # labelling as the protocol does it: 26 horizons x 6 modes per agent
    from fsn_plugin.score.scores import horizon_scores

    horizons = list(range(5, 31))
    gt = torch.from_numpy(_walks(rng, agents, 30))
    per_horizon = {f: torch.from_numpy(_walks(rng, agents * 6, f)).view(agents, 6, f, 2) for f in horizons}
    cut = torch.from_numpy(_walks(rng, agents * 6, 30)).view(agents, 6, 30, 2)
    it_time = _best_of(lambda: horizon_scores(per_horizon, gt, horizons), repeats=1)
    ir_time = _best_of(lambda: horizon_scores(cut, gt, horizons), repeats=1)
    scale = AV1_TRAIN_SEQUENCES / agents
    lines += ["", f"| labelling Argoverse 1 train ({AV1_TRAIN_SEQUENCES:,} sequences x 26 horizons x 6 modes) | "
              "measured on | extrapolated |", "|---|---|---|",
              f"| IT predictions (one DP per horizon: 26 x 6 per sequence) | {agents} sequences: {it_time:.2f} s | "
              f"{it_time * scale:.0f} s |",
              f"| IR predictions (one prefix DP per mode: 6 per sequence) | {agents} sequences: {ir_time:.2f} s | "
              f"{ir_time * scale:.0f} s |"]
    goal = ratios.get((30, "traj-dist-rs cdist (parallel)"))
    lines += ["", f"goal: >= 3x traj-dist-rs at 30x30 -> measured {goal:.1f}x" if goal else
              "traj-dist-rs not installed (pip install 'fsn-plugin[bench]')",
              f"threads: torch {torch.get_num_threads()}, numba {_numba_threads()}, cores {os.cpu_count()}"]
    return "\n".join(lines)


def _numba_threads() -> int:
    import numba

    return numba.get_num_threads()


def run(what: str, args) -> None:
    if what == "frechet":
        print(bench_frechet(quick=args.quick))
    elif what == "data":
        from fsn_plugin.bench_data import bench_data

        print(bench_data(quick=args.quick))
    elif what == "overhead":
        from fsn_plugin.bench_overhead import bench_overhead

        print(bench_overhead(args.adapter, quick=args.quick, device=args.device))
    else:  # argparse restricts the choices
        raise ValueError(what)


def shared_data_root() -> Path:
    """``$FSN_SHARED_DATA`` or ``../shared/data`` beside the working directory."""
    return Path(os.environ.get("FSN_SHARED_DATA", Path.cwd().parent / "shared" / "data"))
