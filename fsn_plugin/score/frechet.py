"""Exact discrete Fréchet distance (Eiter & Mannila 1994), batched and masked.

``R[i, j] = max(d(x_i, y_j), min(R[i-1, j], R[i, j-1], R[i-1, j-1]))`` and ``d_F = R[n-1, m-1]``.
The DP runs on squared distances and takes one square root at the end (the same value, fewer roots).

Two backends compute the same numbers:
- ``numba`` (CPU, planar curves d = 2): the pairs of a chunk are laid side by side, one SIMD lane each, and the table is
  swept row by row with fixed-width inner loops; chunks run in parallel on all cores. The fast path for
  labelling whole datasets.
- ``torch`` (any device, CUDA included, any point dimension d): the table is swept by anti-diagonals with whole-batch
  tensor operations.
"""
from __future__ import annotations

import numba
import numpy as np
import torch
from torch import Tensor

from fsn_plugin.score._curves import (CurvePairs, end_cells, pair_cells, pairwise_sq_dist, prefix_cells,
                                      prepare_pairs, read_cells, skew, wavefront)

BACKENDS = ("auto", "numba", "torch")
_LANES = 16  # pairs per chunk of the numba kernel: fixed-width inner loops vectorise fully


@numba.njit(parallel=True, boundscheck=False, error_model="numpy", cache=True)
def _frechet_cells(x, y, x_index, y_index, rows, cols, out):  # pragma: no cover - compiled
    """Squared Fréchet DP values of B pairs of planar curves at query cells.

    Args:
        x: [Gx, n, 2] and y: [Gy, m, 2] curves; pair b is ``(x[x_index[b]], y[y_index[b]])``.
        rows: [Gx, Q] and cols: [Gy, Q]: query q of pair b reads DP cell
            ``(rows[x_index[b], q], cols[y_index[b], q])``; -1 marks an empty curve. Each row of
            ``rows`` must be nondecreasing in q (true of last-cell and prefix queries).
        out: [B, Q] filled with the squared distances; left untouched (``inf``) at empty queries.

    The pairs of a chunk are laid side by side, one SIMD lane each; each chunk sweeps only the rows
    and columns its queries reach, so short pairs cost their own cells, not the longest pair's.
    """
    total, queries = x_index.shape[0], rows.shape[1]
    for chunk in numba.prange((total + _LANES - 1) // _LANES):
        b0 = chunk * _LANES
        width = min(total, b0 + _LANES) - b0
        n_used, m_used = 0, 0  # the rows and columns this chunk's queries reach
        for b in range(width):
            for q in range(queries):
                r, c = rows[x_index[b0 + b], q], cols[y_index[b0 + b], q]
                if r >= 0 and c >= 0:
                    n_used, m_used = max(n_used, r + 1), max(m_used, c + 1)
        if n_used == 0:
            continue
        xs = np.zeros((n_used, 2, _LANES), x.dtype)  # the chunk's curves, one SIMD lane per pair
        ys = np.zeros((m_used, 2, _LANES), x.dtype)
        for b in range(width):
            xb, yb = x[x_index[b0 + b]], y[y_index[b0 + b]]
            for i in range(n_used):
                xs[i, 0, b], xs[i, 1, b] = xb[i, 0], xb[i, 1]
            for j in range(m_used):
                ys[j, 0, b], ys[j, 1, b] = yb[j, 0], yb[j, 1]
        table = np.empty((m_used, _LANES), x.dtype)  # row i of the DP table
        corner = np.empty(_LANES, x.dtype)  # R[i-1, j-1] while row i is swept
        answered = np.zeros(_LANES, np.int64)  # queries of each pair answered so far
        for i in range(n_used):
            xi0, xi1 = xs[i, 0], xs[i, 1]
            if i == 0:
                for j in range(m_used):
                    yj0, yj1 = ys[j, 0], ys[j, 1]
                    for b in range(_LANES):
                        dx, dy = xi0[b] - yj0[b], xi1[b] - yj1[b]
                        cost = dx * dx + dy * dy
                        if j > 0:
                            left = table[j - 1, b]
                            cost = cost if cost > left else left
                        table[j, b] = cost
            else:
                y00, y01 = ys[0, 0], ys[0, 1]
                for b in range(_LANES):
                    dx, dy = xi0[b] - y00[b], xi1[b] - y01[b]
                    cost, up = dx * dx + dy * dy, table[0, b]
                    corner[b] = up
                    table[0, b] = cost if cost > up else up
                for j in range(1, m_used):
                    yj0, yj1 = ys[j, 0], ys[j, 1]
                    here, left = table[j], table[j - 1]
                    for b in range(_LANES):
                        dx, dy = xi0[b] - yj0[b], xi1[b] - yj1[b]
                        cost = dx * dx + dy * dy
                        up, lf, dg = here[b], left[b], corner[b]
                        best = up if up < lf else lf
                        best = dg if dg < best else best
                        corner[b] = up
                        here[b] = cost if cost > best else best
            for b in range(width):
                xi, yi = x_index[b0 + b], y_index[b0 + b]
                while answered[b] < queries and rows[xi, answered[b]] <= i:
                    q = answered[b]
                    if rows[xi, q] == i and cols[yi, q] >= 0:
                        out[b0 + b, q] = table[cols[yi, q], b]
                    answered[b] += 1
    return out


def _numba_sq(pairs: CurvePairs, rows: Tensor, cols: Tensor) -> Tensor:
    """[Q, B] squared distances at per-curve query cells (rows [Gx, Q], cols [Gy, Q])."""
    x, y = pairs.x_curves.contiguous().numpy(), pairs.y_curves.contiguous().numpy()
    out = np.full((pairs.x_index.shape[0], rows.shape[1]), np.inf, dtype=x.dtype)
    _frechet_cells(x, y, pairs.x_index.numpy(), pairs.y_index.numpy(), rows.numpy(), cols.numpy(), out)
    return torch.from_numpy(out).t()


def _exact_step(up: Tensor, left: Tensor, corner: Tensor, cost: Tensor) -> Tensor:
    return torch.maximum(cost, torch.minimum(torch.minimum(up, left), corner))


def _torch_sq(pairs: CurvePairs, rows: Tensor, cols: Tensor) -> Tensor:
    table = wavefront(skew(pairwise_sq_dist(pairs.x, pairs.y), float("inf")), _exact_step, float("inf"))
    return read_cells(table, *pair_cells(pairs, rows, cols), float("inf"))


def _solve(pairs: CurvePairs, rows: Tensor, cols: Tensor, backend: str) -> Tensor:
    """[Q, B] distances at per-curve query cells (rows [Gx, Q], cols [Gy, Q])."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    on_cpu, dims = pairs.x_curves.device.type == "cpu", pairs.x_curves.shape[-1]
    if backend == "numba" and not on_cpu:
        raise ValueError(f"backend: 'numba' runs on the CPU, the curves are on {pairs.x_curves.device}")
    if backend == "numba" and dims != 2:
        raise ValueError(f"backend: 'numba' takes planar curves (d = 2), got d = {dims}; use 'torch' or 'auto'")
    use_numba = backend == "numba" or (backend == "auto" and on_cpu and dims == 2)
    with torch.no_grad():
        squared = _numba_sq(pairs, rows, cols) if use_numba else _torch_sq(pairs, rows, cols)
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
    return _solve(pairs, *end_cells(pairs), backend)[0].reshape(pairs.batch_shape)


def frechet_prefix_distances(x: Tensor, y: Tensor, x_mask: Tensor | None = None,
                             y_mask: Tensor | None = None, *, backend: str = "auto") -> Tensor:
    """Fréchet distances of every prefix pair from one DP: out[..., t] = d_F(x[..., :t+1], y[..., :t+1]).

    The DP table of the full pair holds each prefix pair at cell (t, t) (with masks, at the last valid
    points of the two prefixes), so all horizons of an intercepted prediction cost one DP.

    Args:
        x, y: [..., T, d] curves with the same step count T; leading dimensions broadcast.
        x_mask, y_mask: optional [..., T] validity masks.

    Returns:
        [..., T] distances; ``inf`` where a prefix has no valid step.
    """
    pairs = prepare_pairs(x, y, x_mask, y_mask)
    return _solve(pairs, *prefix_cells(pairs), backend).t().reshape(*pairs.batch_shape, -1)
