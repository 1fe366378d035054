"""The constant-velocity reference on closed-form tracks."""
import torch

from fsn_plugin.baselines import constant_velocity


def test_constant_velocity_continues_the_last_observed_motion():
    t = torch.arange(20, dtype=torch.float64)
    history = torch.stack([torch.stack([t * 1.5, t * -0.5], -1), torch.zeros(20, 2, dtype=torch.float64)])
    valid = torch.ones(2, 20, dtype=torch.bool)
    valid[1, :19] = False  # seen once: stays put
    pred = constant_velocity(history, valid, 30)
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
    pred = constant_velocity(history, valid, 3)
    assert torch.allclose(pred[0, 0, :, 0], torch.tensor([5.0, 6.0, 7.0]))
