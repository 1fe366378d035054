"""``fsn bench frechet``: the exact Fréchet kernel against other libraries and against the machine's ceiling.

Every contender is timed the same way (:func:`~fsn_plugin.bench._common.best_of`: one warm-up call,
then the fastest of several). The ceiling is measured in the same run: a streaming min/max over the
same cells, with the DP kernel's lane layout and threads but no dependence between cells, so "% of
ceiling" says how close the DP comes to what this machine does with those cells at all.

The labelling time is measured on real Argoverse 1 futures with the protocol's agent count (every
agent observed in the history is labelled) and extrapolated to the whole train split.
"""
from __future__ import annotations

import os
import time

import numba
import numpy as np
import torch

from fsn_plugin.bench._common import AV1_TRAIN_SEQUENCES, best_of, shared_data_root
from fsn_plugin.score.frechet import LANES, frechet_distance, keeping_torch_threads
from fsn_plugin.score.scores import horizon_labels, horizon_scores
from fsn_plugin.score.soft import soft_frechet_distance

HORIZONS = tuple(range(5, 31))
MODES = 6
LABEL_GOAL_S = 120.0  # labels for all of Argoverse 1 train in under 2 minutes


def _ceiling(x, y, out):
    """:func:`_stream_min_max` launched as the Fréchet kernel is, leaving torch's thread count alone."""
    with keeping_torch_threads():
        return _stream_min_max(x, y, out)


@numba.njit(parallel=True, boundscheck=False, error_model="numpy", cache=True)
def _stream_min_max(x, y, out):  # pragma: no cover - compiled
    """x [B, n, 2], y [B, m, 2] -> out [B, 2]: min and max squared point distance over all n x m cells.

    The DP kernel's work per cell (a squared distance, a min and a max) in its lane layout, without
    the dependence of each cell on its neighbours: the ceiling for the DP on this machine.
    """
    total, n, m = x.shape[0], x.shape[1], y.shape[1]
    for chunk in numba.prange((total + LANES - 1) // LANES):
        b0 = chunk * LANES
        width = min(total, b0 + LANES) - b0
        xs = np.zeros((n, 2, LANES), x.dtype)
        ys = np.zeros((m, 2, LANES), x.dtype)
        for b in range(width):
            for i in range(n):
                xs[i, 0, b], xs[i, 1, b] = x[b0 + b, i, 0], x[b0 + b, i, 1]
            for j in range(m):
                ys[j, 0, b], ys[j, 1, b] = y[b0 + b, j, 0], y[b0 + b, j, 1]
        low = np.full(LANES, np.inf, x.dtype)
        high = np.zeros(LANES, x.dtype)
        for i in range(n):
            xi0, xi1 = xs[i, 0], xs[i, 1]
            for j in range(m):
                yj0, yj1 = ys[j, 0], ys[j, 1]
                for b in range(LANES):
                    dx, dy = xi0[b] - yj0[b], xi1[b] - yj1[b]
                    cost = dx * dx + dy * dy
                    low[b] = cost if cost < low[b] else low[b]
                    high[b] = cost if cost > high[b] else high[b]
        for b in range(width):
            out[b0 + b, 0], out[b0 + b, 1] = low[b], high[b]
    return out


def _walks(rng: np.random.Generator, count: int, steps: int) -> np.ndarray:
    return np.cumsum(rng.normal(size=(count, steps, 2)), axis=1)


def _python_libraries() -> dict:
    """Pairwise functions of the installed pure-Python reference libraries."""
    found = {}
    try:
        import frechetdist
        found["frechetdist"] = frechetdist.frdist
    except ImportError:
        pass
    try:
        import similaritymeasures
        found["similaritymeasures"] = similaritymeasures.frechet_dist
    except ImportError:
        pass
    return found


def _kernel_table(rng: np.random.Generator, quick: bool) -> tuple[list[str], dict]:
    lines = ["| size | implementation | pairs timed | pairs/s | ours / it | Mcells/s | % of ceiling | max abs diff |",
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
        x_np, y_np, bounds = x.numpy(), y.numpy(), np.empty((pairs, 2))
        results = {"streaming min/max (the ceiling)": (best_of(lambda: _ceiling(x_np, y_np, bounds), 5), pairs, None),
                   "fsn-plugin (numba)": (best_of(lambda: frechet_distance(x, y), 5), pairs, 0.0)}
        torch_values = frechet_distance(x, y, backend="torch").numpy()
        results["fsn-plugin (torch backend)"] = (best_of(lambda: frechet_distance(x, y, backend="torch")), pairs,
                                                 float(np.abs(torch_values - ours).max()))
        try:
            import traj_dist_rs

            metric = traj_dist_rs.Metric.discret_frechet(type_d="euclidean")
            listed_a, listed_b = list(a), list(b)
            matrix = np.asarray(traj_dist_rs.cdist(listed_a, listed_b, metric=metric, parallel=True))
            seconds = best_of(lambda: traj_dist_rs.cdist(listed_a, listed_b, metric=metric, parallel=True))
            results["traj-dist-rs cdist (parallel)"] = (seconds, pairs, float(np.abs(matrix.ravel() - ours).max()))
        except ImportError:
            pass
        subset = min(pairs, 200 if steps == 30 else 20)
        for name, fn in _python_libraries().items():
            values = np.array([fn(x_np[k], y_np[k]) for k in range(subset)])
            seconds = best_of(lambda: [fn(x_np[k], y_np[k]) for k in range(subset)])
            results[name] = (seconds, subset, float(np.abs(values - ours[:subset]).max()))
        ceiling = pairs / results["streaming min/max (the ceiling)"][0]
        our_rate = pairs / results["fsn-plugin (numba)"][0]
        for name, (seconds, timed, diff) in results.items():
            rate = timed / seconds
            ratios[(steps, name)] = our_rate / rate
            lines.append(f"| {steps}x{steps} | {name} | {timed} | {rate:,.0f} | {our_rate / rate:.2f}x | "
                         f"{rate * steps * steps / 1e6:,.0f} | {100 * rate / ceiling:.1f} | "
                         f"{'' if diff is None else f'{diff:.1e}'} |")
    return lines, ratios


def _soft_table(rng: np.random.Generator, quick: bool) -> list[str]:
    soft_x = torch.from_numpy(_walks(rng, 2000 if not quick else 200, 30)).requires_grad_()
    soft_y = torch.from_numpy(_walks(rng, len(soft_x), 30))
    soft = best_of(lambda: soft_frechet_distance(soft_x, soft_y).sum().backward())
    exact = best_of(lambda: frechet_distance(soft_x.detach(), soft_y))
    return ["| 30x30, fp64, pairs/s | exact forward | soft forward + backward (delta 0.1) |", "|---|---|---|",
            f"| {len(soft_x)} pairs | {len(soft_x) / exact:,.0f} | {len(soft_x) / soft:,.0f} |"]


def _agent_futures(count: int | None) -> tuple[list[tuple[np.ndarray, np.ndarray]], int]:
    """The labelled agents' futures of the shared Argoverse 1 train files: per sequence, positions
    [A, 30, 2] (NaN where not observed) and valid [A, 30] of every agent observed in the history (the
    agents the protocol labels); and the number of files read."""
    from fsn_plugin.data.argoverse1 import Argoverse1Reader

    root = shared_data_root() / "argoverse1"
    reader = Argoverse1Reader(root / "map_centerlines")
    files = reader.files(root / "forecasting" / "train" / "data")[:count]
    futures = []
    for path in files:
        scene = reader.read_scene(path)
        seen = scene.valid[:, :20].any(1)
        futures.append((scene.positions[seen, 20:50], scene.valid[seen, 20:50]))
    return futures, len(files)


def _label_batches(futures, batch: int, rng: np.random.Generator) -> list[dict]:
    """Batches as the protocol labels them: float32 ground truth, IT predictions [N, K, f, 2] (one
    model per horizon) and one IR prediction [N, K, 30, 2], near the truth."""
    out = []
    for start in range(0, len(futures), batch):
        positions = np.concatenate([p for p, _ in futures[start: start + batch]])
        valid = torch.from_numpy(np.concatenate([v for _, v in futures[start: start + batch]]))
        gt = torch.from_numpy(positions).float()  # NaN where not observed (the Scene convention)
        near = gt.nan_to_num(0.0).unsqueeze(1)
        noise = lambda steps: torch.from_numpy(rng.normal(scale=0.5, size=(len(gt), MODES, steps, 2))).float()  # noqa: E731
        out.append({"gt": gt, "valid": valid, "it": {f: near[:, :, :f] + noise(f) for f in HORIZONS},
                    "ir": near + noise(30), "probs": torch.full((len(gt), MODES), 1 / MODES)})
    return out


def _label(batches: list[dict], source: str) -> None:
    """Label every agent of every batch the protocol's way: one horizon_scores call per batch (IT: one
    kernel launch for all the horizons' models; IR: one prefix DP gives every horizon)."""
    for b in batches:
        pred = b["it"] if source == "it" else {f: b["ir"] for f in HORIZONS}
        q = horizon_scores(pred, b["gt"], HORIZONS, gt_mask=b["valid"], probs=b["probs"])
        horizon_labels(q, HORIZONS)


def _label_table(rng: np.random.Generator, quick: bool) -> list[str]:
    if not (shared_data_root() / "argoverse1").is_dir():
        return [f"no Argoverse 1 sample at {shared_data_root()} (set FSN_SHARED_DATA): labelling not measured"]
    futures, files = _agent_futures(200 if quick else None)
    per_sequence = sum(len(p) for p, _ in futures) / len(futures)
    timed = futures[: 64 if quick else 256]
    agents = sum(len(p) for p, _ in timed)
    batches = _label_batches(timed, 32, rng)
    total_agents = AV1_TRAIN_SEQUENCES * per_sequence
    cores = os.cpu_count() or 1
    lines = [f"agents labelled per sequence: {per_sequence:.1f} (every agent observed in the history, mean over "
             f"{files} shared train files)", "",
             f"| labelling Argoverse 1 train ({AV1_TRAIN_SEQUENCES:,} sequences x {per_sequence:.1f} agents x "
             f"{MODES} modes x {len(HORIZONS)} horizons, fp32) | DPs per agent | measured on "
             f"{len(timed)} sequences, {agents} agents: wall / CPU (s) | extrapolated: wall / CPU over {cores} cores (s) "
             "| goal |", "|---|---|---|---|---|"]
    cells = {"it": sum(f * f for f in HORIZONS), "ir": 30 * 30}
    extrapolated = {}
    for source, label in (("it", f"IT source (one model per horizon: one {HORIZONS[0]}..{HORIZONS[-1]}-step DP each)"),
                          ("ir", "IR source (one 30-step prefix DP gives every horizon)")):
        wall = best_of(lambda: _label(batches, source))
        cpu = best_of(lambda: _label(batches, source), clock=time.process_time)
        scale = total_agents / agents
        extrapolated[source] = (wall * scale, cpu * scale / cores)
        lines.append(f"| {label} | {MODES * (len(HORIZONS) if source == 'it' else 1)} ({cells[source]:,} cells per "
                     f"mode) | {wall:.2f} / {cpu:.2f} | {wall * scale:.0f} / {cpu * scale / cores:.0f} | "
                     f"{'< 120 s' if source == 'it' else ''} |")
    wall, ideal = extrapolated["it"]
    lines += ["", f"goal: IT labels for Argoverse 1 train in < {LABEL_GOAL_S:.0f} s -> extrapolated {wall:.0f} s wall-clock "
              f"({'met' if wall < LABEL_GOAL_S else 'missed'}); {ideal:.0f} s from the CPU time spread over {cores} "
              f"cores, what an otherwise idle machine would take ({'met' if ideal < LABEL_GOAL_S else 'missed'})"]
    return lines


def bench_frechet(quick: bool = False) -> str:
    """The kernel table, the soft Fréchet rates and the labelling extrapolation, as markdown text."""
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()[0]
    kernel, ratios = _kernel_table(rng, quick)
    lines = kernel + [""] + _soft_table(rng, quick) + [""] + _label_table(rng, quick)
    goal = ratios.get((30, "traj-dist-rs cdist (parallel)"))
    lines += ["", f"goal: >= 3x traj-dist-rs at 30x30 -> measured {goal:.1f}x" if goal else
              "traj-dist-rs not installed (pip install 'fsn-plugin[bench]')",
              f"threads: torch {torch.get_num_threads()}, numba {numba.get_num_threads()}, cores {os.cpu_count()}; "
              f"1-minute load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after "
              f"(above {os.cpu_count()}: other jobs shared the cores)"]
    return "\n".join(lines)
