"""Exact discrete Fréchet distance against a brute-force recursion and closed forms."""
import os
import subprocess
import sys
from functools import lru_cache

import numpy as np
import pytest
import torch

from fsn_plugin.score.frechet import frechet_cut_distances, frechet_distance, frechet_prefix_distances

BACKENDS = ["numba", "torch"]


def brute_force(x: np.ndarray, y: np.ndarray) -> float:
    """Eiter & Mannila's recursion, memoised: the textbook definition."""
    @lru_cache(None)
    def c(i, j):
        d = float(np.linalg.norm(x[i] - y[j]))
        if i == 0 and j == 0:
            return d
        if i == 0:
            return max(d, c(0, j - 1))
        if j == 0:
            return max(d, c(i - 1, 0))
        return max(d, min(c(i - 1, j), c(i, j - 1), c(i - 1, j - 1)))
    return c(len(x) - 1, len(y) - 1)


def walks(generator, *shape):
    return torch.randn(*shape, dtype=torch.float64, generator=generator).cumsum(-2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_brute_force_with_unequal_lengths(backend):
    g = torch.Generator().manual_seed(0)
    x, y = walks(g, 40, 7, 2), walks(g, 40, 11, 2)
    expected = torch.tensor([brute_force(a.numpy(), b.numpy()) for a, b in zip(x, y)], dtype=torch.float64)
    assert torch.allclose(frechet_distance(x, y, backend=backend), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("dims", [1, 2, 3])
def test_any_point_dimension_matches_brute_force(backend, dims):
    g = torch.Generator().manual_seed(10 + dims)
    x, y = walks(g, 37, 9, dims), walks(g, 37, 6, dims)  # 37 pairs: a partial last chunk of lanes
    expected = torch.tensor([brute_force(a.numpy(), b.numpy()) for a, b in zip(x, y)], dtype=torch.float64)
    assert torch.allclose(frechet_distance(x, y, backend=backend), expected, rtol=0, atol=1e-12)
    x2, y2 = walks(g, 37, 8, dims), walks(g, 37, 8, dims)
    prefix = frechet_prefix_distances(x2, y2, backend=backend)
    for t in (0, 4, 7):
        expected = [brute_force(a[: t + 1].numpy(), b[: t + 1].numpy()) for a, b in zip(x2, y2)]
        assert np.allclose(prefix[:, t].numpy(), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_masks_remove_steps(backend):
    g = torch.Generator().manual_seed(1)
    x, y = walks(g, 30, 9, 2), walks(g, 30, 8, 2)
    xm, ym = torch.rand(30, 9, generator=g) > 0.3, torch.rand(30, 8, generator=g) > 0.4
    xm[:, 3], ym[:, 5] = True, True
    x[~xm] = float("nan")  # masked steps may hold NaN
    expected = [brute_force(a[m].numpy(), b[n].numpy()) for a, b, m, n in zip(x, y, xm, ym)]
    out = frechet_distance(x, y, xm, ym, backend=backend)
    assert np.allclose(out.numpy(), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_closed_forms(backend):
    t = torch.linspace(0, 10, 21, dtype=torch.float64)
    line = torch.stack([t, torch.zeros_like(t)], -1)
    parallel = line + torch.tensor([0.0, 2.5], dtype=torch.float64)
    assert frechet_distance(line, parallel, backend=backend).item() == pytest.approx(2.5, abs=1e-12)
    assert frechet_distance(line, line, backend=backend).item() == 0.0
    # against its reverse, the two ends must be matched across: the distance is the segment's length
    assert frechet_distance(line, line.flip(0), backend=backend).item() == pytest.approx(10.0, abs=1e-12)
    point = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    origin = torch.zeros(1, 2, dtype=torch.float64)
    assert frechet_distance(point, origin, backend=backend).item() == pytest.approx(5.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_prefix_distances_equal_separate_dps(backend):
    g = torch.Generator().manual_seed(2)
    x, y = walks(g, 12, 15, 2), walks(g, 12, 15, 2)
    ym = torch.rand(12, 15, generator=g) > 0.2
    ym[:, 0] = True
    prefix = frechet_prefix_distances(x, y, None, ym, backend=backend)
    for t in range(15):
        separate = frechet_distance(x[:, : t + 1], y[:, : t + 1], None, ym[:, : t + 1], backend=backend)
        assert torch.allclose(prefix[:, t], separate, rtol=0, atol=1e-12)
    chosen = frechet_prefix_distances(x, y, None, ym, steps=[2, 9, 15], backend=backend)
    assert torch.equal(chosen, prefix[:, [1, 8, 14]])
    # each pair its own prefixes (a [..., Q] tensor): one launch, the same cells
    own = torch.randint(1, 16, (12, 2), generator=g)
    per_pair = frechet_prefix_distances(x, y, None, ym, steps=own, backend=backend)
    assert torch.equal(per_pair, prefix.gather(1, own - 1))
    shared_rows = frechet_prefix_distances(x, y, None, ym, steps=torch.tensor([[4, 15]]), backend=backend)
    assert torch.equal(shared_rows, prefix[:, [3, 14]])


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_cut_distances_score_each_batch_at_its_own_cut(backend):
    # one prediction batch per horizon (the IT models), each against the masked truth cut at its
    # horizon; the numba path lays the cut curves end to end, the torch path pads them
    g = torch.Generator().manual_seed(8)
    cuts = [2, 5, 9, 12]
    gt = walks(g, 7, 1, 12, 2)  # 7 agents, broadcast over 3 modes
    mask = torch.rand(7, 1, 12, generator=g) > 0.25
    mask[3] = False  # never observed: infinite at every cut
    mask[4, 0, 2:] = False  # leaves before the later cuts
    preds = [walks(g, 7, 3, f + extra, 2) for f, extra in zip(cuts, (0, 3, 0, 0))]
    preds[1][:, :, 5:] = float("nan")  # past its cut: never read
    preds[2].requires_grad_()  # a model's output: labels need no gradient
    out = frechet_cut_distances(preds, gt.masked_fill(~mask.unsqueeze(-1), float("nan")), mask, cuts,
                                backend=backend)
    assert out.shape == (4, 7, 3)
    for c, f in enumerate(cuts):
        for n in range(7):
            truth = gt[n, 0, :f][mask[n, 0, :f]]
            for k in range(3):
                want = brute_force(preds[c][n, k, :f].detach().numpy(), truth.numpy()) if len(truth) else float("inf")
                assert out[c, n, k].item() == pytest.approx(want, rel=0, abs=1e-12)


def test_cut_distances_broadcast_a_truth_with_more_leading_dimensions():
    g = torch.Generator().manual_seed(9)
    x, y = [walks(g, 3, 6, 2) for _ in range(4)], walks(g, 4, 3, 6, 2)  # x [K, T, 2] per cut, y [C=4, K, T, 2]
    mask = torch.rand(4, 3, 6, generator=g) > 0.2
    mask[..., 0] = True
    cuts = [3, 4, 5, 6]
    numba, torch_ = (frechet_cut_distances(x, y, mask, cuts, backend=b) for b in ("auto", "torch"))
    assert numba.shape == torch_.shape == (4, 4, 3) and torch.allclose(numba, torch_, rtol=0, atol=1e-12)
    truth = y[2, 1, :4][mask[2, 1, :4]]
    assert numba[1, 2, 1].item() == pytest.approx(brute_force(x[1][1, :4].numpy(), truth.numpy()), abs=1e-12)


def test_cut_distances_bad_input():
    x, y = [torch.zeros(3, 4, 2), torch.zeros(3, 6, 2)], torch.zeros(3, 6, 2)
    with pytest.raises(ValueError, match="one curve batch per cut, got 2 and 1"):
        frechet_cut_distances(x, y, None, [4])
    with pytest.raises(ValueError, match="x: expected curves .* for cuts \\[5, 6\\]"):
        frechet_cut_distances(x, y, None, [5, 6])
    with pytest.raises(ValueError, match="x: expected curves .* one leading shape"):
        frechet_cut_distances([torch.zeros(3, 4, 2), torch.zeros(2, 6, 2)], y, None, [4, 6])
    with pytest.raises(ValueError, match="cuts: expected step counts in 1..6"):
        frechet_cut_distances([torch.zeros(3, 7, 2)], y, None, [7])
    with pytest.raises(ValueError, match="backend"):
        frechet_cut_distances(x, y, None, [4, 6], backend="gpu")
    x[1][1, 2] = float("nan")
    for backend in ("auto", "torch"):
        with pytest.raises(ValueError, match="x: NaN coordinates at valid steps"):
            frechet_cut_distances(x, y, None, [4, 6], backend=backend)
        assert torch.equal(frechet_cut_distances(x, y, None, [4, 2], backend=backend), torch.zeros(2, 3))  # past cut 2


def test_broadcasting_float32_and_backends_agree():
    g = torch.Generator().manual_seed(3)
    pred = walks(g, 5, 6, 30, 2).float()  # agents x modes
    gt = walks(g, 5, 1, 30, 2).float()
    a = frechet_distance(pred, gt, backend="numba")
    b = frechet_distance(pred, gt, backend="torch")
    assert a.shape == (5, 6) and a.dtype == torch.float32
    assert torch.allclose(a, b, rtol=1e-6, atol=1e-6)
    reference = frechet_distance(pred.double(), gt.double(), backend="numba")
    assert torch.allclose(a.double(), reference, rtol=1e-5, atol=1e-4)


def test_empty_curve_is_infinite():
    x = torch.zeros(2, 4, 2, dtype=torch.float64)
    mask = torch.tensor([[True] * 4, [False] * 4])
    out = frechet_distance(x, x, mask, None)
    assert out[0] == 0 and torch.isinf(out[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = torch.Generator().manual_seed(4)
    x, y = walks(g, 64, 30, 2), walks(g, 64, 30, 2)
    assert torch.allclose(frechet_distance(x.cuda(), y.cuda()).cpu(), frechet_distance(x, y), atol=1e-12)


@pytest.mark.parametrize("args, message", [
    ((torch.zeros(3, 5, 2), torch.zeros(3, 5, 3)), "point dimensions"),
    ((torch.zeros(3, 5, 2), torch.zeros(4, 5, 2)), "do not broadcast"),
    ((torch.zeros(0, 5, 2), torch.zeros(0, 5, 2)), "empty batch"),
    ((torch.zeros(3, 5, 2), torch.zeros(3, 0, 2)), "y: a curve needs at least one step"),
    ((torch.zeros(3, 5, 2, dtype=torch.long), torch.zeros(3, 5, 2)), "x: expected a floating-point"),
    ((torch.full((3, 5, 2), float("nan")), torch.zeros(3, 5, 2)), "x: NaN coordinates"),
])
def test_bad_input_names_the_argument(args, message):
    with pytest.raises((ValueError, TypeError), match=message):
        frechet_distance(*args)


def test_bad_mask_and_backend():
    x = torch.zeros(3, 5, 2)
    with pytest.raises(ValueError, match="x_mask: shape"):
        frechet_distance(x, x, torch.ones(3, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="y_mask: expected a bool"):
        frechet_distance(x, x, None, torch.ones(3, 5))
    with pytest.raises(ValueError, match="backend"):
        frechet_distance(x, x, backend="cuda")
    with pytest.raises(ValueError, match="equal step counts"):
        frechet_prefix_distances(x, torch.zeros(3, 6, 2))
    with pytest.raises(ValueError, match="steps: expected increasing step counts in 1..5"):
        frechet_prefix_distances(x, x, steps=[3, 2])
    with pytest.raises(ValueError, match="steps: expected increasing step counts in 1..5"):
        frechet_prefix_distances(x, x, steps=[6])
    with pytest.raises(ValueError, match="steps: expected step counts in 1..5, got 0..5"):
        frechet_prefix_distances(x, x, steps=torch.tensor([[0], [5], [1]]))
    with pytest.raises(ValueError, match="steps: leading shape .4,. does not broadcast"):
        frechet_prefix_distances(x, x, steps=torch.ones(4, 1, dtype=torch.long))
    with pytest.raises(ValueError, match="steps: expected an integer tensor"):
        frechet_prefix_distances(x, x, steps=torch.ones(3, 1))
    for dims in (1, 3):  # the numba kernel is planar; auto takes torch for these
        with pytest.raises(ValueError, match=f"'numba' takes planar curves .* got d = {dims}"):
            frechet_distance(torch.zeros(3, 5, dims), torch.zeros(3, 5, dims), backend="numba")


def test_concurrent_calls_from_threads_agree_with_serial_ones():
    from concurrent.futures import ThreadPoolExecutor

    g = torch.Generator().manual_seed(6)
    cases = [(walks(g, 300, 30, 2), walks(g, 300, 30, 2)) for _ in range(6)]
    serial = [frechet_prefix_distances(x, y) for x, y in cases]
    with ThreadPoolExecutor(3) as pool:
        threaded = list(pool.map(lambda pair: frechet_prefix_distances(*pair), cases))
    assert all(torch.equal(a, b) for a, b in zip(serial, threaded))


def test_a_kernel_launch_leaves_torchs_thread_count_alone():
    # numba's OpenMP layer sets the team size of the calling thread to numba's thread count; torch reads
    # the same setting, so a run that labelled in-process trained on more threads than a resumed one
    # (different float rounding: a resumed run did not reproduce an uninterrupted one)
    code = ("import torch; from fsn_plugin.score.frechet import frechet_distance; torch.set_num_threads(1); "
            "frechet_distance(torch.randn(64, 12, 2), torch.randn(64, 12, 2), backend='numba'); "
            "print(torch.get_num_threads())")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "1"
