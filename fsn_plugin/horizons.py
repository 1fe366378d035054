"""Horizon sets: which output lengths (in steps) a bank, an APM or a table uses."""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import Tensor


def parse_horizons(spec: str | int | Iterable[int], future_steps: int, name: str = "horizons") -> tuple[int, ...]:
    """A sorted tuple of distinct horizons in 1..future_steps.

    ``spec`` is a list of ints, one int, or a range string ``"5..30"`` (every step) or ``"5..30:5"``
    (every fifth step). ``name`` is the config key named in errors.
    """
    if isinstance(spec, str):
        body, _, stride = spec.partition(":")
        lo, sep, hi = body.partition("..")
        try:
            values = range(int(lo), int(hi) + 1, int(stride or 1)) if sep else [int(body)]
        except ValueError:
            raise ValueError(f"{name}: cannot read {spec!r}; use a list, 'A..B' or 'A..B:STEP'") from None
    elif isinstance(spec, int):
        values = [spec]
    else:
        values = list(spec)
    if not values:
        raise ValueError(f"{name}: empty horizon set")
    for value in values:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name}: horizon {value!r} is not an integer")
        if not 1 <= value <= future_steps:
            raise ValueError(f"{name}: horizon {value} outside 1..{future_steps}")
    return tuple(sorted(set(values)))


def round_up(horizon: Tensor, horizons: Sequence[int], name: str = "horizon") -> Tensor:
    """Map each horizon [N] to the smallest entry of ``horizons`` that is >= it.

    Raises ValueError naming ``name`` when a horizon is below 1 or beyond the largest entry.
    """
    table = torch.as_tensor(horizons, device=horizon.device)
    if horizon.numel() and (horizon.min() < 1 or horizon.max() > table[-1]):
        bad = horizon[(horizon < 1) | (horizon > table[-1])][0].item()
        raise ValueError(f"{name}: {bad} outside 1..{table[-1].item()} (the horizon set is {tuple(horizons)})")
    return table[torch.searchsorted(table, horizon)]


def horizon_index(horizon: Tensor, horizons: Sequence[int], name: str = "labels") -> Tensor:
    """Class index [N] of each horizon in ``horizons``; -1 stays -1 (ignored). Errors on other values."""
    table = torch.as_tensor(horizons, device=horizon.device)
    index = torch.searchsorted(table, horizon.clamp(min=table[0]))
    known = (index < len(horizons)) & (table[index.clamp(max=len(horizons) - 1)] == horizon)
    ignored = horizon == -1
    if not bool((known | ignored).all()):
        bad = horizon[~(known | ignored)][0].item()
        raise ValueError(f"{name}: horizon {bad} is not in the horizon set {tuple(horizons)}")
    return torch.where(ignored, -1, index)
