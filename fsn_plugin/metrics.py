"""Trajectory metrics at several horizons in one pass, as accumulating objects with functional twins.

Conventions (Argoverse): the best mode is the one with the smallest final displacement at the horizon;
minADE is that mode's average displacement; a miss is a best-mode FDE above ``miss_threshold_m``;
Brier-minFDE adds ``(1 - p_best)^2``. Joint metrics (INTERACTION) use one mode index for every scored
agent of a scene. An agent counts at horizon h when it is scored, its ground truth is valid at step h
and its prediction reaches step h; an empty bin reports count 0 and ``None`` values, never NaN.

Shapes: pred [N, K, T, 2] (m; NaN past an agent's horizon), gt [N, T', 2], gt_valid [N, T'] bool,
probs [N, K], scene [N] long.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

DISPLACEMENT_KEYS = ("minADE", "minFDE", "MR", "brier_minFDE")
JOINT_KEYS = ("minJointADE", "minJointFDE", "CCR")


def _check(pred: Tensor, gt: Tensor, gt_valid: Tensor | None, horizons: Sequence[int]) -> Tensor:
    if pred.dim() != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred: expected [N, K, T, 2], got {tuple(pred.shape)}")
    if gt.dim() != 3 or gt.shape[0] != pred.shape[0] or gt.shape[-1] != 2:
        raise ValueError(f"gt: expected [{pred.shape[0]}, T, 2], got {tuple(gt.shape)}")
    if gt_valid is None:
        gt_valid = torch.ones(gt.shape[:2], dtype=torch.bool, device=gt.device)
    if gt_valid.shape != gt.shape[:2]:
        raise ValueError(f"gt_valid: expected {tuple(gt.shape[:2])}, got {tuple(gt_valid.shape)}")
    if (torch.isnan(gt).any(-1) & gt_valid).any():
        raise ValueError("gt: NaN coordinates at valid steps (mark them invalid in gt_valid)")
    longest = min(pred.shape[2], gt.shape[1])
    for h in horizons:
        if not 1 <= h <= longest:
            raise ValueError(f"horizons: {h} outside 1..{longest} (the steps of pred and gt)")
    return gt_valid


def _errors(pred: Tensor, gt: Tensor, gt_valid: Tensor, horizons: Sequence[int]):
    """Per-mode ADE and FDE [N, K, H] and which agents count at each horizon [N, H]."""
    steps = max(horizons)
    ends = [h - 1 for h in horizons]
    pred, gt = pred.detach(), gt.detach()
    err = (pred[:, :, :steps].double() - gt[:, None, :steps].double()).norm(dim=-1)  # [N, K, T]
    valid = gt_valid[:, :steps]
    reaches = torch.isfinite(pred[:, :, :steps]).all(-1).all(1)  # [N, T]: every mode predicted this step
    err = err.masked_fill(~valid[:, None], 0.0).nan_to_num(0.0)  # gt may hold NaN where it is invalid
    total = (err * valid[:, None]).cumsum(-1)[..., ends]
    count = valid.cumsum(-1)[:, ends]
    ade = total / count.clamp(min=1)[:, None]
    fde = err[..., ends]
    counts = valid[:, ends] & reaches.cumprod(-1).bool()[:, ends]
    return ade, fde, counts


def _summarise(sums: dict[str, Tensor], count: Tensor, keys: Sequence[str], horizons) -> dict:
    out = {}
    for h_i, h in enumerate(horizons):
        n = int(count[h_i])
        out[h] = {"count": n}
        for key in keys:
            out[h][key] = float(sums[key][h_i] / n) if n and key in sums else None
    return out


class DisplacementMetrics:
    """minADE / minFDE / MR / Brier-minFDE of scored agents at each horizon.

    Args:
        horizons: the horizons (steps) to report, e.g. (5, 10, ..., 30).
        miss_threshold_m: a best-mode FDE above this (m) is a miss (Argoverse: 2.0).
    """

    def __init__(self, horizons: Sequence[int], miss_threshold_m: float = 2.0) -> None:
        self.horizons = tuple(horizons)
        self.miss_threshold_m = miss_threshold_m
        self.reset()

    def reset(self) -> None:
        zeros = lambda: torch.zeros(len(self.horizons), dtype=torch.float64)  # noqa: E731
        self.sums = {key: zeros() for key in DISPLACEMENT_KEYS}
        self.count = zeros()
        self.has_probs = True

    def update(self, pred: Tensor, gt: Tensor, gt_valid: Tensor | None = None, probs: Tensor | None = None,
               eval_mask: Tensor | None = None) -> None:
        """Add a batch (shapes in the module docstring); ``eval_mask`` [N] picks the scored agents."""
        gt_valid = _check(pred, gt, gt_valid, self.horizons)
        ade, fde, counts = _errors(pred, gt, gt_valid, self.horizons)
        if eval_mask is not None:
            counts &= eval_mask[:, None]
        best = fde.argmin(1, keepdim=True)  # [N, 1, H]
        min_fde = fde.gather(1, best).squeeze(1)
        min_ade = ade.gather(1, best).squeeze(1)
        weight = counts.double()
        self.sums["minADE"] += (min_ade * weight).sum(0).cpu()
        self.sums["minFDE"] += (min_fde * weight).sum(0).cpu()
        self.sums["MR"] += ((min_fde > self.miss_threshold_m) * weight).sum(0).cpu()
        if probs is None:
            self.has_probs = False
        else:
            p_best = probs.detach().double().gather(1, best.squeeze(1))  # [N, H]
            self.sums["brier_minFDE"] += ((min_fde + (1 - p_best).square()) * weight).sum(0).cpu()
        self.count += weight.sum(0).cpu()

    def compute(self) -> dict[int, dict[str, float | int | None]]:
        """``{h: {"count", "minADE", "minFDE", "MR", "brier_minFDE"}}`` (Brier only if every batch had probs)."""
        keys = DISPLACEMENT_KEYS if self.has_probs else DISPLACEMENT_KEYS[:3]
        return _summarise(self.sums, self.count, keys, self.horizons)


def _box_corners_overlap(center_a: Tensor, heading_a: Tensor, size_a: Tensor,
                         center_b: Tensor, heading_b: Tensor, size_b: Tensor) -> Tensor:
    """Whether oriented boxes overlap (separating-axis test); centers [..., 2], headings [...], sizes [..., 2]."""
    def axes(heading):
        c, s = torch.cos(heading), torch.sin(heading)
        return torch.stack([c, s], -1), torch.stack([-s, c], -1)

    ua, va = axes(heading_a)
    ub, vb = axes(heading_b)
    gap = center_b - center_a
    separated = torch.zeros(gap.shape[:-1], dtype=torch.bool, device=gap.device)
    for axis in (ua, va, ub, vb):
        reach_a = 0.5 * (size_a[..., 0] * (ua * axis).sum(-1).abs() + size_a[..., 1] * (va * axis).sum(-1).abs())
        reach_b = 0.5 * (size_b[..., 0] * (ub * axis).sum(-1).abs() + size_b[..., 1] * (vb * axis).sum(-1).abs())
        separated |= (gap * axis).sum(-1).abs() > reach_a + reach_b
    return ~separated


def _headings(pred: Tensor, fallback: Tensor) -> Tensor:
    """[N, K, T] heading of each predicted step from its displacement; ``fallback`` [N] when nearly still."""
    step = torch.diff(pred, dim=2)
    step = torch.cat([step[:, :, :1], step], 2)  # the first step takes the second's direction
    heading = torch.atan2(step[..., 1], step[..., 0])
    still = step.norm(dim=-1) < 0.05
    return torch.where(still, fallback[:, None, None].to(heading.dtype), heading)


class JointMetrics:
    """minJointADE / minJointFDE / cross collision rate of the scored agents of each scene.

    minJointADE (FDE) is the minimum over modes k of the scene's mean ADE (FDE) of mode k. The cross
    collision rate is the share of (scene, mode) pairs, over scenes with two or more scored agents, in
    which the oriented boxes of two scored agents overlap at any step up to the horizon.

    Args:
        horizons: the horizons (steps) to report.
        default_size_m: (length, width) of agents without a size (m).
    """

    def __init__(self, horizons: Sequence[int], default_size_m: tuple[float, float] = (4.5, 1.8)) -> None:
        self.horizons = tuple(horizons)
        self.default_size_m = default_size_m
        self.reset()

    def reset(self) -> None:
        zeros = lambda: torch.zeros(len(self.horizons), dtype=torch.float64)  # noqa: E731
        self.sums = {key: zeros() for key in JOINT_KEYS}
        self.count = zeros()
        self.ccr_count = zeros()

    def update(self, pred: Tensor, gt: Tensor, scene: Tensor, gt_valid: Tensor | None = None,
               eval_mask: Tensor | None = None, heading: Tensor | None = None, size: Tensor | None = None) -> None:
        """Add a batch; ``scene`` [N] groups agents, ``heading`` [N] and ``size`` [N, 2] shape the boxes."""
        gt_valid = _check(pred, gt, gt_valid, self.horizons)
        if scene.shape != pred.shape[:1]:
            raise ValueError(f"scene: expected [{pred.shape[0]}], got {tuple(scene.shape)}")
        ade, fde, counts = _errors(pred, gt, gt_valid, self.horizons)
        if eval_mask is not None:
            counts &= eval_mask[:, None]
        _, scene = torch.unique(scene, return_inverse=True)
        scenes, (_, k, h) = int(scene.max()) + 1 if scene.numel() else 0, ade.shape
        weight = counts.double()[:, None]  # [N, 1, H]
        agents = torch.zeros(scenes, h, dtype=torch.float64, device=ade.device).index_add_(0, scene, counts.double())
        joint = {}
        for key, err in (("minJointADE", ade), ("minJointFDE", fde)):
            total = torch.zeros(scenes, k, h, dtype=torch.float64, device=ade.device).index_add_(0, scene, err * weight)
            joint[key] = (total / agents.clamp(min=1)[:, None]).min(1).values  # [S, H]
        has = agents > 0
        for key in ("minJointADE", "minJointFDE"):
            self.sums[key] += (joint[key] * has).sum(0).cpu()
        self.count += has.double().sum(0).cpu()
        self._collisions(pred, scene, counts, heading, size, agents)

    def _collisions(self, pred, scene, counts, heading, size, agents) -> None:
        scored = torch.nonzero(counts.any(1)).squeeze(1)
        pairs = [torch.empty(2, 0, dtype=torch.long, device=scene.device)]
        for s in torch.unique(scene[scored]).tolist():
            members = scored[scene[scored] == s]
            pairs.append(members[torch.triu_indices(len(members), len(members), 1, device=scene.device)])
        first, second = torch.cat(pairs, 1)
        if size is None:
            size = pred.new_tensor(self.default_size_m).expand(len(scene), 2)
        fallback = heading if heading is not None else pred.new_zeros(len(scene))
        steps = max(self.horizons)
        traj = pred.detach()[:, :, :steps].nan_to_num(0.0)
        yaw = _headings(traj, fallback)
        hit = _box_corners_overlap(traj[first], yaw[first], size[first, None, None],
                                   traj[second], yaw[second], size[second, None, None])  # [P, K, T]
        hit = hit.cummax(-1).values[..., [h - 1 for h in self.horizons]]  # collided by step h
        pair_counts = (counts[first] & counts[second])[:, None]  # [P, 1, H]
        scenes, k = agents.shape[0], pred.shape[1]
        per_scene = torch.zeros(scenes, k, len(self.horizons), dtype=torch.float64, device=pred.device)
        collided = (hit & pair_counts).double()
        per_scene.scatter_reduce_(0, scene[first].view(-1, 1, 1).expand_as(collided), collided, "amax")
        eligible = agents >= 2  # [S, H]
        self.sums["CCR"] += (per_scene.sum(1) * eligible).sum(0).cpu()
        self.ccr_count += (eligible.double() * k).sum(0).cpu()

    def compute(self) -> dict[int, dict[str, float | int | None]]:
        """``{h: {"count" (scenes), "minJointADE", "minJointFDE", "CCR", "ccr_count"}}``."""
        out = _summarise(self.sums, self.count, JOINT_KEYS[:2], self.horizons)
        for h_i, h in enumerate(self.horizons):
            n = int(self.ccr_count[h_i])
            out[h]["CCR"] = float(self.sums["CCR"][h_i] / n) if n else None
            out[h]["ccr_count"] = n
        return out


def displacement_metrics(pred: Tensor, gt: Tensor, horizons: Sequence[int], gt_valid: Tensor | None = None,
                         probs: Tensor | None = None, eval_mask: Tensor | None = None,
                         miss_threshold_m: float = 2.0) -> dict:
    """One-batch twin of :class:`DisplacementMetrics`."""
    metric = DisplacementMetrics(horizons, miss_threshold_m)
    metric.update(pred, gt, gt_valid, probs, eval_mask)
    return metric.compute()


def joint_metrics(pred: Tensor, gt: Tensor, scene: Tensor, horizons: Sequence[int], gt_valid: Tensor | None = None,
                  eval_mask: Tensor | None = None, heading: Tensor | None = None, size: Tensor | None = None,
                  default_size_m: tuple[float, float] = (4.5, 1.8)) -> dict:
    """One-batch twin of :class:`JointMetrics`."""
    metric = JointMetrics(horizons, default_size_m)
    metric.update(pred, gt, scene, gt_valid, eval_mask, heading, size)
    return metric.compute()


class AdaptiveMetrics:
    """Displacement metrics with each agent scored at its own horizon (FSN's adaptive mode).

    ``update(..., horizon [N])``; ``compute()`` gives ``{"count", "minADE", "minFDE", "MR",
    "brier_minFDE", "mean_horizon"}`` over the scored agents (None values when there are none).
    """

    def __init__(self, miss_threshold_m: float = 2.0) -> None:
        self.miss_threshold_m = miss_threshold_m
        self.reset()

    def reset(self) -> None:
        self.bins: dict[int, DisplacementMetrics] = {}

    def update(self, pred: Tensor, gt: Tensor, gt_valid: Tensor | None, probs: Tensor | None,
               eval_mask: Tensor | None, horizon: Tensor) -> None:
        scored = torch.ones_like(horizon, dtype=torch.bool) if eval_mask is None else eval_mask
        for h in torch.unique(horizon[scored]).tolist():
            rows = torch.nonzero(scored & (horizon == h)).squeeze(1)
            metric = self.bins.setdefault(h, DisplacementMetrics([h], self.miss_threshold_m))
            metric.update(pred[rows], gt[rows], None if gt_valid is None else gt_valid[rows],
                          None if probs is None else probs[rows])

    def compute(self) -> dict[str, float | int | None]:
        count = sum(int(m.count[0]) for m in self.bins.values())
        keys = DISPLACEMENT_KEYS if all(m.has_probs for m in self.bins.values()) else DISPLACEMENT_KEYS[:3]
        out: dict = {"count": count}
        for key in keys:
            out[key] = float(sum(m.sums[key][0] for m in self.bins.values()) / count) if count else None
        out["mean_horizon"] = (sum(h * float(m.count[0]) for h, m in self.bins.items()) / count) if count else None
        return out


def agent_errors(pred: Tensor, gt: Tensor, horizons: Sequence[int], gt_valid: Tensor | None = None,
                 probs: Tensor | None = None) -> dict[str, Tensor]:
    """Per-agent twin of :class:`DisplacementMetrics`: ``{"minFDE", "minADE", "p_best"}``, each [N, H] float64.

    Entry [n, h] is agent n's best-mode (by FDE) error at ``horizons[h]`` in metres, and that mode's
    probability (NaN without ``probs``); NaN where the agent does not count at that horizon, so the mean of
    the finite entries over the scored agents is DisplacementMetrics' value.
    """
    gt_valid = _check(pred, gt, gt_valid, horizons)
    ade, fde, counts = _errors(pred, gt, gt_valid, horizons)
    best = fde.argmin(1, keepdim=True)
    out = {"minFDE": fde.gather(1, best).squeeze(1), "minADE": ade.gather(1, best).squeeze(1)}
    out["p_best"] = (probs.detach().double().gather(1, best.squeeze(1)) if probs is not None
                     else torch.full_like(out["minFDE"], float("nan")))
    return {key: value.masked_fill(~counts, float("nan")) for key, value in out.items()}
