"""Scores by name, the FSN score ``q = d / f`` and the horizon labels ``f_gt = argmin_f q``.

A score function gives, for predictions and ground truth cut at each horizon f, a distance in metres:

    score(pred [..., T, 2], gt [..., T, 2], gt_mask [..., T] | None, horizons) -> [..., H]

where entry h compares ``pred[..., :f]`` with ``gt[..., :f]`` for ``f = horizons[h]``. The built-in
scores are :data:`BUILTIN_SCORES`; plugins add theirs through the hook ``fsn_register_scores``, and
:func:`fsn_plugin.plugins.get_score` finds either by name. This module needs no plugin manager.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor

from fsn_plugin.score.frechet import frechet_cut_distances, frechet_prefix_distances
from fsn_plugin.score.soft import fdk_distance, soft_frechet_distance

REDUCTIONS = ("min", "top1", "all", "scene")


def _end_valid(gt_mask: Tensor | None, like: Tensor, horizons: Sequence[int]) -> Tensor:
    """[..., H] whether the ground truth is valid at the last step of each horizon."""
    if gt_mask is None:
        return torch.ones(*like.shape[:-2], len(horizons), dtype=torch.bool, device=like.device)
    return gt_mask[..., [f - 1 for f in horizons]]


def frechet_score(pred: Tensor, gt: Tensor, gt_mask: Tensor | None, horizons: Sequence[int]) -> Tensor:
    """Exact discrete Fréchet distance of each prefix pair, one DP for all horizons."""
    steps = sorted(set(horizons))
    mask = None if gt_mask is None else gt_mask[..., : steps[-1]]
    prefix = frechet_prefix_distances(pred[..., : steps[-1], :], gt[..., : steps[-1], :], None, mask, steps=steps)
    return prefix[..., [steps.index(f) for f in horizons]]


def fde_score(pred: Tensor, gt: Tensor, gt_mask: Tensor | None, horizons: Sequence[int]) -> Tensor:
    """Displacement at the last step of each horizon."""
    ends = [f - 1 for f in horizons]
    error = (pred[..., ends, :] - gt[..., ends, :]).norm(dim=-1)
    return error.masked_fill(~_end_valid(gt_mask, pred, horizons), float("inf"))


def ade_score(pred: Tensor, gt: Tensor, gt_mask: Tensor | None, horizons: Sequence[int]) -> Tensor:
    """Mean displacement over the valid steps of each horizon."""
    error = (pred[..., : max(horizons), :] - gt[..., : max(horizons), :]).norm(dim=-1)
    valid = torch.ones_like(error, dtype=torch.bool) if gt_mask is None else gt_mask[..., : max(horizons)].expand_as(error)
    total = error.masked_fill(~valid, 0.0).cumsum(-1)[..., [f - 1 for f in horizons]]  # invalid steps may hold NaN
    count = valid.cumsum(-1)[..., [f - 1 for f in horizons]]
    return torch.where(count > 0, total / count.clamp(min=1), float("inf"))


def _per_horizon(distance):
    def score(pred: Tensor, gt: Tensor, gt_mask: Tensor | None, horizons: Sequence[int]) -> Tensor:
        columns = []
        for f in horizons:
            mask = None if gt_mask is None else gt_mask[..., :f]
            columns.append(distance(pred[..., :f, :], gt[..., :f, :], None, mask))
        return torch.stack(columns, -1)
    score.__doc__ = f"{distance.__name__} of each horizon's prefix pair (one computation per horizon)."
    return score


BUILTIN_SCORES: dict[str, Callable] = {"frechet": frechet_score, "fdk": _per_horizon(fdk_distance),
                                       "soft_frechet": _per_horizon(soft_frechet_distance), "ade": ade_score,
                                       "fde": fde_score}


def horizon_scores(pred: Tensor | Mapping[int, Tensor], gt: Tensor, horizons: Sequence[int], *,
                   gt_mask: Tensor | None = None, score: str | Callable = "frechet", reduction: str = "min",
                   probs: Tensor | Mapping[int, Tensor] | None = None, scene: Tensor | None = None) -> Tensor:
    """The FSN score ``q[n, h] = d(pred_f, gt_f) / f`` of every agent at every horizon (Eq. 6).

    Args:
        pred: [N, K, T, 2] one K-mode prediction cut to each horizon (the IR baseline), or a mapping
            ``{f: [N, K, f', 2]}`` with one prediction per horizon, f' >= f (the IT baseline).
        gt: [N, T, 2] ground-truth future (same frame and units as ``pred``).
        horizons: the horizon set, e.g. 5..30.
        gt_mask: [N, T] validity of ``gt``; a horizon whose last step is invalid scores ``inf``.
        score: a built-in score's name (``frechet``, ``fdk``, ``soft_frechet``, ``ade``, ``fde``) or a
            score function (a plugin's: ``fsn_plugin.plugins.get_score(name)``).
        reduction: how modes are scored: ``min`` (best mode), ``top1`` (most probable, needs
            ``probs`` [N, K], or ``{f: [N, K]}`` beside a mapping ``pred``), ``all`` (mean over modes) or
            ``scene`` (one mode for all agents of a scene, as joint metrics choose it: at each horizon the
            mode of the smallest mean score over the scene's scorable agents; needs ``scene`` [N]).
        scene: [N] each agent's scene (any integer ids), for ``reduction="scene"``.

    The horizons a prediction serves are scored together (the Fréchet score: one prefix DP); with one
    prediction per horizon the Fréchet score runs every pair in one kernel launch.

    Returns:
        [N, H] scores in metres per step; ``inf`` where an agent cannot be scored at a horizon.
    """
    if isinstance(score, str) and score not in BUILTIN_SCORES:
        raise ValueError(f"score: {score!r} is not built in ({', '.join(BUILTIN_SCORES)}); pass a plugin's "
                         "score as a function, fsn_plugin.plugins.get_score(name)")
    score_fn = BUILTIN_SCORES[score] if isinstance(score, str) else score
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction: expected one of {REDUCTIONS}, got {reduction!r}")
    if gt.dim() != 3 or gt.shape[0] == 0:
        raise ValueError(f"gt: expected a non-empty [N, T, 2] tensor, got {tuple(gt.shape)}")
    if gt_mask is not None and gt_mask.shape != gt.shape[:2]:
        raise ValueError(f"gt_mask: shape {tuple(gt_mask.shape)} does not match gt's {tuple(gt.shape[:2])}")
    if (torch.isnan(gt).any(-1) & (True if gt_mask is None else gt_mask)).any():
        raise ValueError("gt: NaN coordinates at valid steps (mark them invalid in gt_mask)")
    for f in horizons:
        if not 1 <= f <= gt.shape[1]:
            raise ValueError(f"horizons: {f} outside 1..{gt.shape[1]} (the ground truth's steps)")
    steps = {f: pred for f in horizons} if isinstance(pred, Tensor) else pred
    missing = [f for f in horizons if f not in steps]
    if missing:
        raise ValueError(f"pred: no prediction for horizons {missing}")
    for f in horizons:
        p = steps[f]
        if p.dim() != 4 or p.shape[0] != gt.shape[0] or p.shape[2] < f or p.shape[3] != gt.shape[2]:
            raise ValueError(f"pred: expected [N={gt.shape[0]}, K, >={f}, {gt.shape[2]}] at horizon {f}, "
                             f"got {tuple(p.shape)}")
    if len({steps[f].shape[1] for f in horizons}) > 1:
        raise ValueError(f"pred: the horizons' predictions have different mode counts "
                         f"{sorted({steps[f].shape[1] for f in horizons})}")
    target, mask = gt.unsqueeze(1), None if gt_mask is None else gt_mask.unsqueeze(1)  # broadcast over modes
    shared: dict[int, list[int]] = {}  # the horizons each distinct prediction serves
    for f in horizons:
        shared.setdefault(id(steps[f]), []).append(f)
    if len(shared) > 1 and score_fn is frechet_score:
        distances = frechet_cut_distances([steps[f] for f in horizons], target, mask, horizons).movedim(0, -1)  # [N, K, H]
    else:
        columns = {}
        for group in shared.values():
            columns.update(zip(group, score_fn(steps[group[0]], target, mask, group).unbind(-1)))
        distances = torch.stack([columns[f] for f in horizons], -1)  # [N, K, H]
    per_step = distances / torch.as_tensor(horizons, dtype=distances.dtype, device=distances.device)
    if gt_mask is not None:  # a horizon whose last ground-truth step is missing cannot be scored
        per_step = per_step.masked_fill(~gt_mask[:, [f - 1 for f in horizons]].unsqueeze(1), float("inf"))
    if reduction == "min":
        return per_step.min(1).values
    if reduction == "all":
        return per_step.mean(1)
    if reduction == "scene":
        if scene is None or scene.shape != per_step.shape[:1]:
            raise ValueError(f"scene: reduction 'scene' needs each agent's scene [N={per_step.shape[0]}]")
        _, index = torch.unique(scene, return_inverse=True)
        scorable = torch.isfinite(per_step)
        table = per_step.new_zeros(int(index.max()) + 1, *per_step.shape[1:])
        total = table.index_add(0, index, per_step.masked_fill(~scorable, 0.0))
        count = table.index_add(0, index, scorable.to(per_step.dtype))
        joint = torch.where(count > 0, total / count.clamp(min=1), float("inf")).argmin(1)  # [S, H]
        return per_step.gather(1, joint[index].unsqueeze(1)).squeeze(1)
    per_horizon = [probs.get(f) for f in horizons] if isinstance(probs, Mapping) else [probs] * len(horizons)
    if any(p is None or p.shape != per_step.shape[:2] for p in per_horizon):
        raise ValueError(f"probs: reduction 'top1' needs mode probabilities [N, K] = {tuple(per_step.shape[:2])}"
                         " (a mapping: one per horizon)")
    top = torch.stack([p.argmax(1) for p in per_horizon], 1)  # [N, H]
    return per_step.gather(1, top.unsqueeze(1)).squeeze(1)


def horizon_labels(scores: Tensor, horizons: Sequence[int]) -> Tensor:
    """``f_gt = argmin_f q^f`` (Eq. 8) per agent: [N, H] scores -> [N] horizons, -1 where none is finite.

    Ties go to the longest horizon: of the horizons with the minimal score, the agent is labelled with
    the farthest it predicts equally well (a perfect prediction is labelled with the longest horizon).
    Scores must not be NaN (``inf`` marks a horizon that cannot be scored).
    """
    if scores.dim() != 2 or scores.shape[1] != len(horizons):
        raise ValueError(f"scores: expected [N, {len(horizons)}], got {tuple(scores.shape)}")
    nan = torch.isnan(scores).any(1)
    if nan.any():
        raise ValueError(f"scores: NaN for {int(nan.sum())} of {len(scores)} agents (first: row "
                         f"{int(nan.nonzero()[0])}); an unscorable horizon must be inf")
    table = torch.as_tensor(horizons, device=scores.device)
    last_minimum = len(horizons) - 1 - scores.flip(1).argmin(1)  # argmin returns the first minimum
    finite = torch.isfinite(scores).any(1)
    return torch.where(finite, table[last_minimum], -1)
