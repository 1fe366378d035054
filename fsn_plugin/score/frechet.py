"""Exact discrete Fréchet distance (Eiter & Mannila 1994), batched and masked.

``R[i, j] = max(d(x_i, y_j), min(R[i-1, j], R[i, j-1], R[i-1, j-1]))`` and ``d_F = R[n-1, m-1]``.
The DP runs on squared distances and takes one square root at the end (the same value, fewer roots).

Two backends compute the same numbers:
- ``numba`` (CPU, planar curves d = 2): the curves are read end to end from flat points (ragged
  curves need no padding), the pairs of a chunk are laid side by side, one SIMD lane each, and the table
  is swept row by row with fixed-width inner loops; chunks run in parallel on all cores. The fast path
  for labelling whole datasets.
- ``torch`` (any device, CUDA included, any point dimension d): the table is swept by anti-diagonals
  with whole-batch tensor operations.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence

import numba
import numpy as np
import torch
from torch import Tensor

from fsn_plugin.score._curves import (CurvePairs, end_steps, pair_cells, pairwise_sq_dist, prefix_steps,
                                      prepare_pairs, read_cells, skew, wavefront)

# numba's OpenMP workers spin-wait between launches by default; labelling launches the kernel many times
# per batch, and on a busy machine spinning workers lose their time slices (docs/benchmarks.md). Wait
# passively unless the user chose a policy. numba starts its pool at the first launch, after this line;
# torch's pool read the environment when torch was imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

BACKENDS = ("auto", "numba", "torch")
LANES = 32  # pairs per chunk of the numba kernel: fixed-width inner loops vectorise fully


@numba.njit(boundscheck=False, cache=True)
def _gather(points, valid, start, steps, lanes, count, b):  # pragma: no cover - compiled
    """Copy the valid points among ``points[start: start + steps]`` ([P, 2], curves end to end) to the
    front of lane b of ``lanes`` [T, 2, LANES] and their running count to ``count[:steps + 1, b]``;
    ``valid`` [P] (beside ``points``) or [0]: all valid."""
    k = 0
    for i in range(steps):
        if valid.shape[0] == 0 or valid[start + i]:
            lanes[k, 0, b], lanes[k, 1, b] = points[start + i, 0], points[start + i, 1]
            k += 1
        count[i + 1, b] = k


@numba.njit(parallel=True, boundscheck=False, error_model="numpy", cache=True)
def _frechet_cells(x, y, x_valid, y_valid, x_start, y_start, x_index, y_index, x_steps, y_steps, n, m,
                   threads, out):  # pragma: no cover
    """Squared Fréchet distances of B pairs of planar curves, at Q prefix queries each.

    Args:
        x: [Px, 2] and y: [Py, 2] the points of each side's distinct curves, end to end (any value at
            invalid steps); x_valid [Px] and y_valid [Py] their validity ([0]: every step valid). Curve
            g of x starts at point ``x_start[g]`` (y: ``y_start[g]``); pair b is the curves
            ``(x_index[b], y_index[b])``.
        x_steps, y_steps: [P, Q] query q of pair b is the pair of the curves' valid points among their
            first ``x_steps[p, q]`` and ``y_steps[p, q]`` steps, p = b (P = B: per pair) or 0 (P = 1).
            A curve needs only the steps its queries reach: at most n (x) and m (y).
        threads: how many threads share the chunks (numba's thread count).
        out: [B, Q] filled with the squared distances; left untouched (``inf``) where a query's curve
            has no valid point.

    The pairs of a chunk are laid side by side, one SIMD lane each, their valid points moved to the
    front; each chunk sweeps only the rows and columns its queries reach, so short pairs cost their own
    cells, not the longest pair's. Query answers are read off the row buffer as each row is finished.
    Each thread allocates its buffers once and takes every ``threads``-th chunk.
    """
    total, queries = x_index.shape[0], x_steps.shape[1]
    per_pair = x_steps.shape[0] > 1
    chunks = (total + LANES - 1) // LANES
    for thread in numba.prange(threads):  # buffers once per thread; chunks dealt out in turn
        xs = np.zeros((n, 2, LANES), x.dtype)  # the chunk's valid points, one SIMD lane per pair
        ys = np.zeros((m, 2, LANES), x.dtype)
        x_count = np.zeros((n + 1, LANES), np.int64)  # valid points among the first s steps
        y_count = np.zeros((m + 1, LANES), np.int64)
        starts = np.empty(n + 1, np.int64)
        event_lane = np.empty(LANES * queries, np.int64)
        event_query = np.empty(LANES * queries, np.int64)
        event_col = np.empty(LANES * queries, np.int64)
        table = np.empty((m, LANES), x.dtype)  # row i of the DP table
        corner = np.empty(LANES, x.dtype)  # R[i-1, j-1] while row i is swept
        for chunk in range(thread, chunks, threads):
            b0 = chunk * LANES
            width = min(total, b0 + LANES) - b0
            for b in range(width):  # each lane's curves, as far as its queries reach
                p = b0 + b if per_pair else 0
                x_reach, y_reach = 0, 0
                for q in range(queries):
                    x_reach, y_reach = max(x_reach, x_steps[p, q]), max(y_reach, y_steps[p, q])
                _gather(x, x_valid, x_start[x_index[b0 + b]], x_reach, xs, x_count, b)
                _gather(y, y_valid, y_start[y_index[b0 + b]], y_reach, ys, y_count, b)
            # the queries of the chunk as events per DP row (a counting sort by row)
            starts[:] = 0
            n_used, m_used = 0, 0
            for b in range(width):
                for q in range(queries):
                    p = b0 + b if per_pair else 0
                    r, c = x_count[x_steps[p, q], b] - 1, y_count[y_steps[p, q], b] - 1
                    if r >= 0 and c >= 0:
                        starts[r + 1] += 1
                        n_used, m_used = max(n_used, r + 1), max(m_used, c + 1)
            if n_used == 0:
                continue
            for i in range(n):
                starts[i + 1] += starts[i]
            cursor = starts.copy()
            for b in range(width):
                for q in range(queries):
                    p = b0 + b if per_pair else 0
                    r, c = x_count[x_steps[p, q], b] - 1, y_count[y_steps[p, q], b] - 1
                    if r >= 0 and c >= 0:
                        e = cursor[r]
                        event_lane[e], event_query[e], event_col[e] = b, q, c
                        cursor[r] += 1
            for i in range(n_used):
                xi0, xi1 = xs[i, 0], xs[i, 1]
                if i == 0:
                    for j in range(m_used):
                        yj0, yj1 = ys[j, 0], ys[j, 1]
                        for b in range(LANES):
                            dx, dy = xi0[b] - yj0[b], xi1[b] - yj1[b]
                            cost = dx * dx + dy * dy
                            if j > 0:
                                left = table[j - 1, b]
                                cost = cost if cost > left else left
                            table[j, b] = cost
                else:
                    y00, y01 = ys[0, 0], ys[0, 1]
                    for b in range(LANES):
                        dx, dy = xi0[b] - y00[b], xi1[b] - y01[b]
                        cost, up = dx * dx + dy * dy, table[0, b]
                        corner[b] = up
                        table[0, b] = cost if cost > up else up
                    for j in range(1, m_used):  # plain indexing: no array views in the hot loop
                        for b in range(LANES):
                            dx, dy = xi0[b] - ys[j, 0, b], xi1[b] - ys[j, 1, b]
                            cost = dx * dx + dy * dy
                            up, dg = table[j, b], corner[b]
                            best = up if up < dg else dg  # the left cell, just written, enters last
                            lf = table[j - 1, b]
                            best = lf if lf < best else best
                            corner[b] = up
                            table[j, b] = cost if cost > best else best
                for e in range(starts[i], starts[i + 1]):
                    out[b0 + event_lane[e], event_query[e]] = table[event_col[e], event_lane[e]]
    return out


def _run_kernel(x: Tensor, y: Tensor, x_valid: Tensor | None, y_valid: Tensor | None, x_start: Tensor,
                y_start: Tensor, x_index: Tensor, y_index: Tensor, x_steps: Tensor, y_steps: Tensor,
                n: int, m: int) -> Tensor:
    """[B, Q] squared distances from :func:`_frechet_cells` (its arguments, as CPU tensors)."""
    array = lambda t: t.contiguous().numpy()  # noqa: E731
    no_mask = np.empty(0, bool)
    out = np.full((x_index.shape[0], x_steps.shape[1]), np.inf, dtype=array(x).dtype)
    with keeping_torch_threads():  # numba.get_num_threads() already starts numba's threading layer
        _frechet_cells(array(x), array(y), no_mask if x_valid is None else array(x_valid),
                       no_mask if y_valid is None else array(y_valid), array(x_start), array(y_start),
                       array(x_index), array(y_index), array(x_steps), array(y_steps), n, m,
                       numba.get_num_threads(), out)
    return torch.from_numpy(out)


@contextlib.contextmanager
def keeping_torch_threads():
    """Torch's thread count as it was before the block (which launches a parallel numba kernel): numba's
    OpenMP layer sets this thread's team size, which torch reads as its own thread count."""
    torch_threads = torch.get_num_threads()
    try:
        yield
    finally:
        if torch.get_num_threads() != torch_threads:
            torch.set_num_threads(torch_threads)


def _numba_sq(pairs: CurvePairs, x_steps: Tensor, y_steps: Tensor) -> Tensor:
    """[Q, B] squared distances of the queries (x_steps, y_steps) [1 or B, Q]."""
    (gx, n, _), (gy, m, _) = pairs.x_curves.shape, pairs.y_curves.shape
    flat = lambda valid: None if valid is None else valid.reshape(-1)  # noqa: E731
    return _run_kernel(pairs.x_curves.reshape(-1, 2), pairs.y_curves.reshape(-1, 2), flat(pairs.x_valid),
                       flat(pairs.y_valid), torch.arange(gx) * n, torch.arange(gy) * m, pairs.x_index,
                       pairs.y_index, x_steps, y_steps, n, m).t()


def _exact_step(up: Tensor, left: Tensor, corner: Tensor, cost: Tensor) -> Tensor:
    return torch.maximum(cost, torch.minimum(torch.minimum(up, left), corner))


def _torch_sq(pairs: CurvePairs, x_steps: Tensor, y_steps: Tensor) -> Tensor:
    table = wavefront(skew(pairwise_sq_dist(pairs.x, pairs.y), float("inf")), _exact_step, float("inf"))
    return read_cells(table, *pair_cells(pairs, x_steps, y_steps), float("inf"))


def _solve(pairs: CurvePairs, x_steps: Tensor, y_steps: Tensor, backend: str) -> Tensor:
    """[Q, B] distances of the prefix queries (x_steps, y_steps) [1 or B, Q]."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    on_cpu, dims = pairs.x_curves.device.type == "cpu", pairs.x_curves.shape[-1]
    if backend == "numba" and not on_cpu:
        raise ValueError(f"backend: 'numba' runs on the CPU, the curves are on {pairs.x_curves.device}")
    if backend == "numba" and dims != 2:
        raise ValueError(f"backend: 'numba' takes planar curves (d = 2), got d = {dims}; use 'torch' or 'auto'")
    use_numba = backend == "numba" or (backend == "auto" and on_cpu and dims == 2)
    with torch.no_grad():
        squared = (_numba_sq if use_numba else _torch_sq)(pairs, x_steps, y_steps)
    return squared.sqrt()


def frechet_distance(x: Tensor, y: Tensor, x_mask: Tensor | None = None, y_mask: Tensor | None = None,
                     *, backend: str = "auto") -> Tensor:
    """Exact discrete Fréchet distance between two batches of curves.

    Args:
        x: [..., n, d] curves (metres).
        y: [..., m, d] curves; leading dimensions broadcast with ``x``'s.
        x_mask, y_mask: [..., n] / [..., m] bool, True at valid steps; masked steps are removed from
            their curve, so curves of different valid lengths share one tensor.
        backend: ``auto`` (numba for planar curves on the CPU, torch otherwise), ``numba`` (d = 2,
            CPU) or ``torch`` (any d, any device).

    Returns:
        [...] distances in the curves' units and dtype; ``inf`` where a curve has no valid step.
        Not differentiable (labels need none): use :func:`fsn_plugin.score.soft.soft_frechet_distance`.
    """
    pairs = prepare_pairs(x, y, x_mask, y_mask)
    return _solve(pairs, *end_steps(pairs), backend)[0].reshape(pairs.batch_shape)


def frechet_prefix_distances(x: Tensor, y: Tensor, x_mask: Tensor | None = None,
                             y_mask: Tensor | None = None, *, steps: Sequence[int] | Tensor | None = None,
                             backend: str = "auto") -> Tensor:
    """Fréchet distances of prefix pairs from one DP: out[..., q] = d_F(x[..., :s], y[..., :s]), s = steps[q].

    The DP table of the full pair holds each prefix pair at cell (s-1, s-1) (with masks, at the last
    valid points of the two prefixes), so all horizons of an intercepted prediction cost one DP.

    Args:
        x, y: [..., T, d] curves with the same step count T; leading dimensions broadcast.
        x_mask, y_mask: optional [..., T] validity masks.
        steps: increasing prefix lengths in 1..T shared by every pair (default: all, 1..T), or an
            integer tensor [..., Q] of each pair's own prefix lengths (leading dimensions broadcast with
            the curves'; one kernel launch for pairs cut at different lengths).

    Returns:
        [..., Q] distances (Q = len(steps), default T); ``inf`` where a prefix has no valid step.
    """
    pairs = prepare_pairs(x, y, x_mask, y_mask)
    return _solve(pairs, *prefix_steps(pairs, steps), backend).t().reshape(*pairs.batch_shape, -1)


def frechet_cut_distances(x: Sequence[Tensor], y: Tensor, y_mask: Tensor | None, cuts: Sequence[int], *,
                          backend: str = "auto") -> Tensor:
    """out[c] = d_F(x[c][..., :cuts[c], :], y[..., :cuts[c], :]): one batch of curves per cut, one launch.

    The IT models' labels: one prediction per horizon, each scored at its own horizon. On the numba
    backend the cut curves are laid end to end (no padded stack); elsewhere they are stacked, padded.

    Args:
        x: C tensors [..., >= cuts[c], d] with one leading shape; steps past a cut are never read (they
            may hold NaN).
        y: [..., T, d] curves whose leading dimensions broadcast with x's; y_mask [..., T] or None.
        cuts: C step counts in 1..T.

    Returns:
        [C, ...] distances; ``inf`` where a cut curve of ``y`` has no valid step.
    """
    if len(x) != len(cuts) or not cuts:
        raise ValueError(f"x and cuts: expected one curve batch per cut, got {len(x)} and {len(cuts)}")
    steps = max(cuts)
    if {tuple(c.shape[:-2]) for c in x} != {tuple(x[0].shape[:-2])} or any(c.shape[-2] < f for c, f in zip(x, cuts)):
        raise ValueError("x: expected curves [..., >= cut, d] with one leading shape, got "
                         f"{[tuple(c.shape) for c in x]} for cuts {list(cuts)}")
    if min(cuts) < 1 or steps > y.shape[-2]:
        raise ValueError(f"cuts: expected step counts in 1..{y.shape[-2]}, got {list(cuts)}")
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    dims = x[0].shape[-1]
    on_numba = backend != "torch" and dims == 2 and x[0].device.type == "cpu"
    with torch.no_grad():
        return (_cuts_end_to_end if on_numba else _cuts_padded)(x, y, y_mask, cuts, backend)


def _cuts_padded(x: Sequence[Tensor], y: Tensor, y_mask: Tensor | None, cuts: Sequence[int],
                 backend: str) -> Tensor:
    """:func:`frechet_cut_distances` on any backend: the cut curves stacked, zero padded, [C, ..., T, d]."""
    steps, dims = max(cuts), x[0].shape[-1]
    rank = max(x[0].dim(), y.dim())  # both to one rank first, so that the new leading C meets y's new 1
    lead = (1,) * (rank - x[0].dim()) + tuple(x[0].shape[:-2])
    y, y_mask = (None if t is None else t.reshape((1,) * (rank - y.dim() + 1) + tuple(t.shape)) for t in (y, y_mask))
    padded = x[0].new_empty(len(x), *lead, steps, dims)
    for c, (curve, f) in enumerate(zip(x, cuts)):
        padded[c, ..., :f, :] = curve[..., :f, :].reshape(*lead, f, dims)
        padded[c, ..., f:, :] = 0.0
    cut = torch.as_tensor(cuts, device=y.device).reshape(-1, *[1] * (padded.dim() - 2))  # [C, 1.., 1]
    mask = None if y_mask is None else y_mask[..., :steps]
    return frechet_prefix_distances(padded, y[..., :steps, :], None, mask, steps=cut, backend=backend).squeeze(-1)


def _cuts_end_to_end(x: Sequence[Tensor], y: Tensor, y_mask: Tensor | None, cuts: Sequence[int],
                     backend: str) -> Tensor:
    """:func:`frechet_cut_distances` on the numba kernel: the cut curves end to end, no padding."""
    steps, dims = max(cuts), x[0].shape[-1]
    lead, count = x[0].shape[:-2], x[0].shape[:-2].numel()
    # the broadcast pairs (and y's checks) from x's first steps; x itself goes end to end below
    pairs = prepare_pairs(x[0][..., :1, :], y[..., :steps, :], None, None if y_mask is None else y_mask[..., :steps])
    per_cut = torch.as_tensor(cuts).repeat_interleave(count)  # [C * G] each curve's step count, in order
    x_start = torch.cumsum(per_cut, 0) - per_cut
    points = x[0].new_empty(int(per_cut.sum()), dims, dtype=pairs.y_curves.dtype)
    offset = 0
    for curve, f in zip(x, cuts):
        points[offset: offset + count * f].view(*lead, f, dims).copy_(curve[..., :f, :])
        offset += count * f
    if not bool(torch.isfinite(points.sum())) and bool(torch.isnan(points).any()):
        raise ValueError("x: NaN coordinates at valid steps (within a cut)")
    x_index = (pairs.x_index + count * torch.arange(len(cuts))[:, None]).reshape(-1)  # pair (c, b) -> curve
    query = per_cut[x_index][:, None]
    y_start = torch.arange(pairs.y_curves.shape[0]) * steps
    y_valid = None if pairs.y_valid is None else pairs.y_valid.reshape(-1)
    squared = _run_kernel(points, pairs.y_curves.reshape(-1, 2), None, y_valid, x_start, y_start, x_index,
                          pairs.y_index.repeat(len(cuts)), query, query, steps, steps)
    return squared.sqrt().reshape(len(cuts), *pairs.batch_shape)
