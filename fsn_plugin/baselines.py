"""Reference predictors that need no training."""
from __future__ import annotations

import torch
from torch import Tensor


def constant_velocity(history: Tensor, history_valid: Tensor, steps: int) -> Tensor:
    """Continue each agent's last observed velocity: [N, H, 2] history -> [N, 1, steps, 2] (one mode).

    The velocity is the displacement between the last two valid observed steps divided by their gap in
    steps; an agent with fewer than two valid steps stays where it was last seen.
    """
    n, h = history_valid.shape
    order = torch.arange(h, device=history.device).expand(n, h)
    last = torch.where(history_valid, order, -1).max(1).values.clamp(min=0)
    before = torch.where(history_valid & (order < last[:, None]), order, -1).max(1).values
    rows = torch.arange(n, device=history.device)
    here = history[rows, last]
    velocity = torch.where((before >= 0)[:, None], (here - history[rows, before.clamp(min=0)]) /
                           (last - before).clamp(min=1)[:, None], torch.zeros_like(here))
    ahead = h - 1 - last  # steps between the last valid observation and the present
    t = torch.arange(1, steps + 1, device=history.device, dtype=history.dtype)
    return (here[:, None] + velocity[:, None] * (ahead[:, None] + t[None, :])[..., None]).unsqueeze(1)
