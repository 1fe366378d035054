"""Reference predictors that need no training."""
from __future__ import annotations

import torch
from torch import Tensor


def constant_velocity(history: Tensor, history_valid: Tensor, steps: int, window: int = 20) -> Tensor:
    """Continue each agent's mean observed velocity: [N, H, 2] history -> [N, 1, steps, 2] (one mode).

    The Argoverse baseline's constant velocity: the velocity is the mean over the last ``window`` valid
    observations, i.e. the displacement between the first and the last of them divided by their gap in
    steps (``window=2``: the last two observations). An agent seen once stays where it was last seen.
    """
    if window < 2:
        raise ValueError(f"window: expected at least 2 observed steps, got {window}")
    n, h = history_valid.shape
    order = torch.arange(h, device=history.device).expand(n, h)
    last = torch.where(history_valid, order, -1).max(1).values.clamp(min=0)
    from_end = history_valid.flip(1).cumsum(1).flip(1)  # valid observations at or after each step
    inside = history_valid & (from_end <= window) & (order < last[:, None])
    first = torch.where(inside, order, h).min(1).values
    rows = torch.arange(n, device=history.device)
    here = history[rows, last]
    seen = first < h
    velocity = torch.where(seen[:, None], (here - history[rows, first.clamp(max=h - 1)]) /
                           (last - first).clamp(min=1)[:, None], torch.zeros_like(here))
    ahead = h - 1 - last  # steps between the last valid observation and the present
    t = torch.arange(1, steps + 1, device=history.device, dtype=history.dtype)
    return (here[:, None] + velocity[:, None] * (ahead[:, None] + t[None, :])[..., None]).unsqueeze(1)
