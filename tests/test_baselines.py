"""The constant-velocity reference on closed-form tracks."""
import pytest
import torch

from fsn_plugin.baselines import constant_velocity


def test_constant_velocity_continues_the_last_observed_motion():
    t = torch.arange(20, dtype=torch.float64)
    history = torch.stack([torch.stack([t * 1.5, t * -0.5], -1), torch.zeros(20, 2, dtype=torch.float64)])
    valid = torch.ones(2, 20, dtype=torch.bool)
    valid[1, :19] = False  # seen once: stays put
    pred = constant_velocity(history, valid, 30, window=2)
    assert pred.shape == (2, 1, 30, 2)
    future = torch.arange(20, 50, dtype=torch.float64)
    assert torch.allclose(pred[0, 0], torch.stack([future * 1.5, future * -0.5], -1))
    assert torch.allclose(pred[1, 0], torch.zeros(30, 2, dtype=torch.float64))


def test_constant_velocity_across_gaps_and_a_missing_present():
    history = torch.zeros(1, 20, 2)
    history[0, 15] = torch.tensor([0.0, 0.0])
    history[0, 17] = torch.tensor([2.0, 0.0])  # 1 m per step over a gap of two steps
    valid = torch.zeros(1, 20, dtype=torch.bool)
    valid[0, [15, 17]] = True  # last seen two steps before the present
    pred = constant_velocity(history, valid, 3, window=2)
    assert torch.allclose(pred[0, 0, :, 0], torch.tensor([5.0, 6.0, 7.0]))


def test_mean_velocity_over_the_window_equals_the_mean_of_its_steps():
    torch.manual_seed(0)
    history = torch.randn(3, 20, 2, dtype=torch.float64).cumsum(1)
    valid = torch.ones(3, 20, dtype=torch.bool)
    for window in (2, 5, 20):
        pred = constant_velocity(history, valid, 4, window=window)
        mean_step = torch.diff(history[:, -window:], dim=1).mean(1)  # the mean of the window's displacements
        expected = history[:, -1, None] + mean_step[:, None] * torch.arange(1, 5, dtype=torch.float64)[None, :, None]
        assert torch.allclose(pred[:, 0], expected)


def test_a_window_below_two_steps_is_refused():
    with pytest.raises(ValueError, match="window"):
        constant_velocity(torch.zeros(1, 20, 2), torch.ones(1, 20, dtype=torch.bool), 3, window=1)
