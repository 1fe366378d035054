"""Soft Fréchet and FDK: convergence, gradients, and the FDK's DP against enumerating alignments."""
import math

import numpy as np
import pytest
import torch

from fsn_plugin.score.frechet import frechet_distance
from fsn_plugin.score.soft import fdk_distance, fdk_similarity, huber, soft_frechet_distance


def walks(seed, *shape):
    return torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)).cumsum(-2)


def test_soft_converges_to_exact():
    x, y = walks(0, 25, 8, 2), walks(1, 25, 11, 2)
    exact = frechet_distance(x, y)
    errors = [(soft_frechet_distance(x, y, delta=d) - exact).abs().max().item() for d in (1.0, 1e-2, 1e-4, 1e-6)]
    assert errors == sorted(errors, reverse=True)
    # each smoothed step moves the value by at most delta/4; a path has at most n + m - 1 steps
    assert errors[-1] <= (8 + 11) * 1e-6 / 4 + 1e-9


def test_soft_gradcheck_with_masks():
    x = walks(2, 3, 4, 2).requires_grad_()
    y = walks(3, 3, 5, 2).requires_grad_()
    mask = torch.tensor([[True, True, False, True], [True, True, True, True], [True, False, True, False]])
    assert torch.autograd.gradcheck(lambda a, b: soft_frechet_distance(a, b, mask, delta=0.5), (x, y))


def test_soft_double_backward_is_refused():
    # the reverse sweep is hand-written and has no derivative of its own: a second derivative through
    # it must raise, not come back silently wrong
    x = walks(8, 2, 5, 2).requires_grad_()
    y = walks(9, 2, 5, 2)
    (grad,) = torch.autograd.grad(soft_frechet_distance(x, y).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|double backward|twice"):
        torch.autograd.grad(grad.square().sum(), x)


def test_soft_gradient_matches_exact_away_from_ties():
    # with one dominant cell, the soft gradient is that cell's distance gradient
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([[0.0, 0.5], [1.0, 3.0], [2.0, 0.5]], dtype=torch.float64)
    soft_frechet_distance(x, y, delta=1e-3).backward()
    assert torch.allclose(x.grad, torch.tensor([[0, 0], [0, -1], [0, 0]], dtype=torch.float64), atol=1e-6)


@pytest.mark.parametrize("fn", [soft_frechet_distance, fdk_similarity, fdk_distance])
def test_finite_gradients_on_degenerate_cases(fn):
    city = torch.tensor([[3000.0, -1500.0]], dtype=torch.float64) + walks(4, 6, 2) * 0.01
    cases = [
        (walks(5, 6, 2), None),  # identical curves: d = 0 at every diagonal cell
        (torch.zeros(6, 2, dtype=torch.float64), None),  # zero-length steps
        (city, city + 0.3),  # coordinates in the thousands of metres
    ]
    for x, y in cases:
        x = x.clone().requires_grad_()
        y = x.detach().clone() if y is None else y
        value = fn(x, y)
        value.backward()
        assert torch.isfinite(value) and torch.isfinite(x.grad).all()


def test_soft_float32_large_batch_runs():
    x, y = walks(6, 200, 30, 2).float(), walks(7, 200, 30, 2).float()
    x.requires_grad_()
    soft_frechet_distance(x, y).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_huber_closed_form():
    z = torch.tensor([0.0, 0.05, 0.1, 0.5, -2.0])
    assert torch.allclose(huber(z, 0.1), torch.tensor([0.0, 0.00125, 0.005, 0.045, 0.195]))


def alignments(n, m):
    """Every monotone alignment of (0,0)..(n-1,m-1) with steps (1,0), (0,1), (1,1)."""
    def walk(i, j):
        if (i, j) == (n - 1, m - 1):
            yield [(i, j)]
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < n and j + dj < m:
                for rest in walk(i + di, j + dj):
                    yield [(i, j)] + rest
    return list(walk(0, 0))


def fdk_by_enumeration(x, y, gamma, beta, delta, epsilon):
    """Eq. 5 with the normaliser sum_A Z_A, summed over explicitly enumerated alignments."""
    d = np.linalg.norm(x[:, None] - y[None], axis=-1)
    phi = np.exp(-d / gamma)
    weight = np.exp(-beta * np.where(np.abs(phi) <= delta, 0.5 * phi ** 2, delta * (np.abs(phi) - delta / 2)))
    value = np.exp(-d / gamma + epsilon * (d == 0))
    numerator = denominator = 0.0
    for path in alignments(len(x), len(y)):
        cells = tuple(np.array(path).T)
        numerator += (value[cells] * weight[cells]).sum()
        denominator += weight[cells].sum()
    return numerator / denominator


def test_fdk_dp_equals_enumeration():
    assert len(alignments(3, 3)) == 13 and len(alignments(4, 5)) == 129  # Delannoy D(2,2), D(3,4)
    for seed, (n, m) in enumerate([(3, 3), (4, 5), (5, 2)]):
        x, y = walks(10 + seed, n, 2), walks(20 + seed, m, 2)
        y[0] = x[0]  # one coincident pair exercises the epsilon term
        got = fdk_similarity(x, y, gamma=2.0, beta=5.0, delta=0.1, epsilon=0.01, eps=0.0).item()
        assert got == pytest.approx(fdk_by_enumeration(x.numpy(), y.numpy(), 2.0, 5.0, 0.1, 0.01), rel=1e-10)


def test_fdk_masked_equals_cut_curves_and_distance_units():
    x, y = walks(30, 6, 2), walks(31, 7, 2)
    mask = torch.tensor([True, True, True, False, True, True])
    masked = fdk_similarity(x, y, mask, None)
    assert masked.item() == pytest.approx(fdk_similarity(x[mask], y).item(), rel=1e-12)
    gamma = 3.0
    assert fdk_distance(x, y, gamma=gamma).item() == pytest.approx(-gamma * math.log(fdk_similarity(x, y, gamma=gamma)))


def test_bad_delta():
    with pytest.raises(ValueError, match="delta"):
        soft_frechet_distance(walks(0, 3, 2), walks(1, 3, 2), delta=0.0)
