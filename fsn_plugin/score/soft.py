"""Differentiable Fréchet scores: a DP-form soft Fréchet and the paper's Fréchet distance kernel (FDK).

Both take curves as :func:`fsn_plugin.score.frechet.frechet_distance` does ([..., n, d] and
[..., m, d] with optional masks) and have finite gradients everywhere: point distances are
``sqrt(|x - y|^2 + eps)``, never ``sqrt(0)``, and no ``inf`` enters a computation that autograd sees.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from fsn_plugin.score._curves import (CurvePairs, end_steps, pair_cells, pairwise_sq_dist, prepare_pairs,
                                      read_cells, skew, unskew, wavefront)

_FAR = 1e30  # finite stand-in for +inf: Huber smoothing of a gap this large is exact, so it carries no gradient


def _smooth(a: Tensor, b: Tensor, delta: float, sign: float) -> tuple[Tensor, Tensor]:
    """Huber-smoothed min (sign=-1) or max (sign=+1) of a and b, and the weight d(result)/da.

    ``min(a, b) - relu(delta - |a - b|)^2 / (4 delta)`` (and the mirror for max) is C1 and equals the
    exact min/max once |a - b| >= delta; the weight of b is 1 - weight of a.
    """
    gap = a - b
    pad = torch.relu(delta - gap.abs()).square() / (4 * delta)
    value = torch.maximum(a, b) + pad if sign > 0 else torch.minimum(a, b) - pad
    weight = (0.5 + sign * gap / (2 * delta)).clamp(0.0, 1.0)
    return value, weight


def _soft_cell(up: Tensor, left: Tensor, corner: Tensor, cost: Tensor, delta: float):
    """One anti-diagonal of the soft DP: R = smax(cost, smin(smin(up, left), corner)).

    Returns the values and the partial derivatives of R with respect to (cost, up, left, corner).
    """
    pair, w_up = _smooth(up, left, delta, -1.0)
    best, w_pair = _smooth(pair, corner, delta, -1.0)
    value, w_cost = _smooth(cost, best, delta, +1.0)
    w_best = 1.0 - w_cost
    return value, (w_cost, w_best * w_pair * w_up, w_best * w_pair * (1.0 - w_up), w_best * (1.0 - w_pair))


class _SoftFrechetDP(torch.autograd.Function):
    """Soft Fréchet DP on a [B, n, m] distance table with a reverse-sweep backward (first order only:
    a second derivative through it raises)."""

    @staticmethod
    def forward(ctx, cost: Tensor, rows: Tensor, cols: Tensor, delta: float) -> Tensor:
        diagonals = skew(cost, _FAR)
        table = wavefront(diagonals, lambda u, l, c, s: _soft_cell(u, l, c, s, delta)[0], _FAR)
        ctx.save_for_backward(diagonals, table, rows, cols, cost)
        ctx.delta, ctx.m = delta, cost.shape[-1]
        return read_cells(table, rows, cols, 0.0)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        diagonals, table, rows, cols, cost = ctx.saved_tensors
        with torch.no_grad():
            grad_cost = _reverse_sweep(grad_out, diagonals, table, rows, cols, ctx.delta, ctx.m)
        if torch.is_grad_enabled():  # create_graph=True: tie the gradient to the input so that a
            grad_cost = _FirstOrderOnly.apply(grad_cost, cost)  # second derivative raises
        return grad_cost, None, None, None


def _reverse_sweep(grad_out: Tensor, diagonals: Tensor, table: Tensor, rows: Tensor, cols: Tensor,
                   delta: float, m: int) -> Tensor:
    """[B, n, m] dL/dcost of the soft DP by one reverse sweep over the anti-diagonals."""
    b, k_total, n = diagonals.shape
    seed = torch.zeros_like(table)  # dL/dR seeded at the queried cells, same layout as `table`
    batch = torch.arange(b, device=table.device).expand_as(rows)
    seed.index_put_((batch, (rows + cols).clamp(min=0), rows.clamp(min=0) + 1),
                    grad_out.masked_fill((rows < 0) | (cols < 0), 0.0), accumulate=True)
    # adjoint[k] is dL/dR on diagonal k (column 0 is padding), swept from the last diagonal back
    adjoint = seed
    grad_cost = torch.zeros_like(diagonals)
    for k in range(k_total - 1, -1, -1):
        here = adjoint[:, k, 1:]
        if k == 0:
            grad_cost[:, 0] = here
            break
        corner = table[:, k - 2, :n] if k >= 2 else torch.full_like(here, _FAR)
        _, (w_cost, w_up, w_left, w_corner) = _soft_cell(
            table[:, k - 1, :n], table[:, k - 1, 1:], corner, diagonals[:, k], delta)
        grad_cost[:, k] = here * w_cost
        adjoint[:, k - 1, :n] += here * w_up  # cell (i-1, j) sits at column i on diagonal k-1
        adjoint[:, k - 1, 1:] += here * w_left
        if k >= 2:
            adjoint[:, k - 2, :n] += here * w_corner
    return unskew(grad_cost, m)


class _FirstOrderOnly(torch.autograd.Function):
    """Passes the soft DP's gradient on unchanged; differentiating it again raises.

    ``once_differentiable`` is not enough here: the incoming gradient needs no grad, so it would let
    a second derivative through with the DP's own term silently missing.
    """

    @staticmethod
    def forward(ctx, grad: Tensor, source: Tensor) -> Tensor:
        return grad.clone()

    @staticmethod
    def backward(ctx, _):
        raise RuntimeError("soft_frechet_distance has no second derivative: double backward through its "
                           "hand-written DP backward is not supported")


def _point_distances(pairs: CurvePairs, eps: float) -> Tensor:
    """[B, n, m] point distances sqrt(d^2 + eps) (metres), smooth at d = 0."""
    return (pairwise_sq_dist(pairs.x, pairs.y) + eps).sqrt()


def soft_frechet_distance(x: Tensor, y: Tensor, x_mask: Tensor | None = None, y_mask: Tensor | None = None,
                          *, delta: float = 0.1, eps: float = 1e-12) -> Tensor:
    """DP-form soft Fréchet distance with Huber-smoothed min and max.

    The exact recursion with ``min`` and ``max`` replaced by their Huber-smoothed versions (C1); it
    converges to the exact discrete Fréchet distance as ``delta`` and ``eps`` go to zero (each smoothed
    step moves the value by at most ``delta / 4``). The backward pass is one reverse sweep.

    Args:
        x, y: [..., n, d] and [..., m, d] curves (metres), leading dimensions broadcast.
        x_mask, y_mask: optional validity masks [..., n] / [..., m].
        delta: smoothing width (metres).
        eps: added to squared point distances before the root, so gradients stay finite at d = 0.

    Returns:
        [...] soft distances (metres); 0 where a curve has no valid step.
    """
    if delta <= 0:
        raise ValueError(f"delta: must be positive, got {delta}")
    pairs = prepare_pairs(x, y, x_mask, y_mask)
    rows, cols = pair_cells(pairs, *end_steps(pairs))
    value = _SoftFrechetDP.apply(_point_distances(pairs, eps), rows, cols, float(delta))
    return value[0].reshape(pairs.batch_shape)


def huber(z: Tensor, delta: float) -> Tensor:
    """Eq. 3: ``z^2 / 2`` for ``|z| <= delta``, else ``delta (|z| - delta / 2)``."""
    return torch.where(z.abs() <= delta, 0.5 * z.square(), delta * (z.abs() - 0.5 * delta))


@functools.lru_cache(maxsize=8)
def _log_path_counts(n: int, m: int) -> Tensor:
    """[n, m] float64 log of the number of monotone alignments from cell (0, 0) to each cell (Delannoy)."""
    table = np.zeros((n, m))
    for i in range(1, n):
        for j in range(1, m):
            table[i, j] = np.logaddexp.reduce((table[i - 1, j], table[i, j - 1], table[i - 1, j - 1]))
    return torch.from_numpy(table)


def fdk_similarity(x: Tensor, y: Tensor, x_mask: Tensor | None = None, y_mask: Tensor | None = None,
                   *, gamma: float = 1.0, beta: float = 10.0, delta: float = 0.1, epsilon: float = 1e-3,
                   eps: float = 1e-12) -> Tensor:
    """The paper's Fréchet distance kernel (Eqs. 3-5), a similarity in (0, e^epsilon].

    ``phi = exp(-d / gamma)``; each cell of an alignment A is weighted by ``exp(-beta H(phi, delta))``
    (Eq. 4's Huber-weighted smooth-min), its value is ``phi~ = exp(-d / gamma + epsilon [x_i = y_j])``,
    and Eq. 5 sums over all alignments. The normaliser is read as ``sum_A Z_A`` with Z_A the
    alignment's weight sum, so the kernel is the Z_A-weighted mean of Eq. 4 over alignments. A cell then
    counts once per alignment through it, which a DP gives (Delannoy path counts to and from the cell);
    nothing is enumerated. As printed, Eq. 5 averages over alignments and does not converge to the
    Fréchet distance; :func:`soft_frechet_distance` does.

    Args:
        x, y, x_mask, y_mask: curves as in :func:`soft_frechet_distance`.
        gamma: distance scale of phi (metres). beta: sharpness of the smooth-min. delta: Huber
            threshold (0.1 in the paper). epsilon: weight of the coincidence term of phi~.

    Returns:
        [...] kernel values (dimensionless), differentiable.
    """
    pairs = prepare_pairs(x, y, x_mask, y_mask)
    dist = _point_distances(pairs, eps)  # [B, n, m]
    _, n, m = dist.shape
    counts = _log_path_counts(n, m).to(dist)
    i = torch.arange(n, device=dist.device).view(1, n, 1)
    j = torch.arange(m, device=dist.device).view(1, 1, m)
    rest_i = (pairs.x_len.view(-1, 1, 1) - 1 - i).clamp(min=0)
    rest_j = (pairs.y_len.view(-1, 1, 1) - 1 - j).clamp(min=0)
    through = counts.view(1, n, m) + counts[rest_i, rest_j]  # log #alignments through each cell
    inside = (i < pairs.x_len.view(-1, 1, 1)) & (j < pairs.y_len.view(-1, 1, 1))
    phi = torch.exp(-dist / gamma)
    log_weight = (through - beta * huber(phi, delta)).masked_fill(~inside, -math.inf)
    weight = torch.softmax(log_weight.flatten(1), -1).view_as(dist).nan_to_num(0.0)
    coincide = (pairwise_sq_dist(pairs.x, pairs.y) == 0).to(dist.dtype)
    value = (weight * torch.exp(-dist / gamma + epsilon * coincide)).sum((-2, -1))
    return value.reshape(pairs.batch_shape)


def fdk_distance(x: Tensor, y: Tensor, x_mask: Tensor | None = None, y_mask: Tensor | None = None,
                 *, gamma: float = 1.0, **kernel_args) -> Tensor:
    """FDK turned back into metres, ``-gamma log FDK`` (phi = exp(-d / gamma) inverted), for scoring."""
    return -gamma * torch.log(fdk_similarity(x, y, x_mask, y_mask, gamma=gamma, **kernel_args))
