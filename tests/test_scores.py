"""The FSN score q = d / f and the horizon labels on hand-built cases."""
import pytest
import torch

from fsn_plugin.score.scores import horizon_labels, horizon_scores

HORIZONS = [5, 10, 15, 20, 25, 30]


def straight(n_steps=30, speed=1.0, heading=(1.0, 0.0)):
    t = torch.arange(1, n_steps + 1, dtype=torch.float64)[:, None]
    return t * speed * torch.tensor(heading, dtype=torch.float64)


def test_constant_error_prefers_the_longest_horizon():
    gt = straight().unsqueeze(0)  # [1, 30, 2]
    pred = (gt + torch.tensor([0.0, 0.4], dtype=torch.float64)).unsqueeze(1)  # 0.4 m off everywhere
    q = horizon_scores(pred, gt, HORIZONS)
    assert torch.allclose(q, 0.4 / torch.tensor(HORIZONS, dtype=torch.float64))
    assert horizon_labels(q, HORIZONS).tolist() == [30]


def test_diverging_prediction_prefers_a_short_horizon():
    gt = straight().unsqueeze(0)
    t = torch.arange(1, 31, dtype=torch.float64)
    # error 0.05 m for 5 steps, then growing quadratically: d/f is smallest at f = 5
    error = torch.where(t <= 5, 0.05, 0.05 + 0.02 * (t - 5) ** 2)
    pred = (gt + torch.stack([torch.zeros_like(t), error], -1)).unsqueeze(1)
    for score in ("frechet", "fde", "ade", "soft_frechet"):
        q = horizon_scores(pred, gt, HORIZONS, score=score)
        assert horizon_labels(q, HORIZONS).tolist() == [5], score


def test_fdk_score_grows_with_the_error():
    # the FDK as printed averages over alignments, so it is no Fréchet distance (it labels the case above
    # 30); it still ranks predictions of one horizon by their error
    gt = straight().unsqueeze(0)
    offsets = torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=torch.float64)
    pred = gt.unsqueeze(1) + torch.stack([torch.zeros_like(offsets), offsets], -1)[None, :, None, :]
    q = torch.stack([horizon_scores(pred[:, k: k + 1], gt, [10], score="fdk")[0, 0] for k in range(4)])
    assert (q.diff() > 0).all()


def test_mode_reductions_and_per_horizon_predictions():
    gt = straight().unsqueeze(0)
    good = gt + torch.tensor([0.0, 0.1], dtype=torch.float64)
    bad = gt + torch.tensor([0.0, 3.0], dtype=torch.float64)
    pred = torch.stack([bad, good], 1)  # [1, 2, 30, 2]
    probs = torch.tensor([[0.9, 0.1]], dtype=torch.float64)
    f = torch.tensor(HORIZONS, dtype=torch.float64)
    assert torch.allclose(horizon_scores(pred, gt, HORIZONS, reduction="min"), 0.1 / f)
    assert torch.allclose(horizon_scores(pred, gt, HORIZONS, reduction="top1", probs=probs), 3.0 / f)
    assert torch.allclose(horizon_scores(pred, gt, HORIZONS, reduction="all"), 1.55 / f)
    # one prediction per horizon (IT): each scored on its own
    per_horizon = {h: (gt + torch.tensor([0.0, h / 10], dtype=torch.float64)).unsqueeze(1)[:, :, :h] for h in HORIZONS}
    assert torch.allclose(horizon_scores(per_horizon, gt, HORIZONS), torch.full((1, 6), 0.1, dtype=torch.float64))


def test_missing_ground_truth_is_never_a_label():
    gt = straight().expand(2, 30, 2).clone()
    pred = (gt + 0.2).unsqueeze(1)
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[0, 20:] = False  # agent 0 leaves after 2 s
    mask[1] = False  # agent 1 has no future
    q = horizon_scores(pred, gt, HORIZONS, gt_mask=mask)
    assert torch.isinf(q[0, 4:]).all() and torch.isfinite(q[0, :4]).all()
    assert horizon_labels(q, HORIZONS).tolist() == [20, -1]


def test_bad_input():
    gt = straight().unsqueeze(0)
    pred = gt.unsqueeze(1)
    with pytest.raises(ValueError, match="horizons: 31 outside"):
        horizon_scores(pred, gt, [5, 31])
    with pytest.raises(ValueError, match="pred: expected"):
        horizon_scores(pred[:, :, :10], gt, HORIZONS)
    with pytest.raises(ValueError, match="pred: no prediction for horizons"):
        horizon_scores({5: pred}, gt, [5, 10])
    with pytest.raises(ValueError, match="gt: expected a non-empty"):
        horizon_scores(pred[:0], gt[:0], HORIZONS)
    with pytest.raises(ValueError, match="reduction"):
        horizon_scores(pred, gt, HORIZONS, reduction="median")
    with pytest.raises(ValueError, match="probs"):
        horizon_scores(pred, gt, HORIZONS, reduction="top1")
    with pytest.raises(Exception, match="score 'hausdorff' is not registered"):
        horizon_scores(pred, gt, HORIZONS, score="hausdorff")
    with pytest.raises(ValueError, match="x: NaN coordinates"):
        horizon_scores(pred * float("nan"), gt, HORIZONS)
    with pytest.raises(ValueError, match="scores: expected"):
        horizon_labels(torch.zeros(3, 4), HORIZONS)
