"""FSN's training objective (Eq. 18): the Dynamic Decoder's loss over the routed sub-decoders, the KL
distillation from each agent's best-scored horizon, and optionally the APM's own loss."""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from fsn_plugin.nn import RoutedGroup, kl_distillation
from fsn_plugin.types import DecoderCall

if TYPE_CHECKING:
    from fsn_plugin.retrofit import FlexiSteps

ROUTES = ("all", "label", "apm")


def fsn_losses(fsn: FlexiSteps, batch, labels: Tensor | None, latent: Tensor, call: DecoderCall, *,
               route: str = "all", lambda_kl: float = 0.5, temperature: float = 1.0,
               apm_weight: float = 0.0) -> dict[str, Tensor]:
    """The FSN training terms on a batch whose latent [N, D] and decoder call are already captured.

    Args:
        labels: [N] long label horizons (-1: none), or None (no KL, label routing impossible).
        route: which sub-decoders train on each agent: ``all`` (every bank horizon, so each one learns
            every agent: Table 1's fixed rows need this), ``label`` (its label's) or ``apm`` (the APM's
            choice, as at inference).
        lambda_kl: weight of the KL term. temperature: its softmax temperature.
        apm_weight: weight of ``L_APM`` (0 keeps a pre-trained APM out of the objective).

    Returns:
        ``{"reg", "cls", "dd", "kl", "apm", "total"}`` with ``dd = reg + cls`` (agent-weighted over the
        sub-decoders run) and ``total = dd + lambda_kl * kl + apm_weight * apm``.
    """
    if route not in ROUTES:
        raise ValueError(f"route: expected one of {ROUTES}, got {route!r}")
    n = latent.shape[0]
    if labels is not None and labels.shape != (n,):
        raise ValueError(f"labels: expected [{n}] label horizons, got shape {tuple(labels.shape)}")
    if route == "label" and labels is None:
        raise ValueError("labels: route 'label' needs label horizons")
    bank, view = fsn.bank, fsn.backbone
    if route == "all":
        everyone = torch.arange(n, device=latent.device)
        groups = [bank.run(f, call, everyone) for f in bank.horizons]
    else:
        wanted = fsn.apm.predict(latent) if route == "apm" else labels
        groups = bank(torch.where(wanted > 0, wanted, bank.horizons[-1]), call, *view.routing())
    reg = cls = latent.new_zeros(())
    routed = sum(len(g.index) for g in groups)
    for group in groups:
        terms = view.loss(batch, group.output, group.index, group.horizon)
        share = len(group.index) / routed
        reg, cls = reg + share * terms["reg"], cls + share * terms["cls"]
    kl = kl_term(fsn, call, groups, labels, temperature) if labels is not None and lambda_kl else latent.new_zeros(())
    apm = fsn.apm.loss(fsn.apm(latent), labels)["total"] if apm_weight and labels is not None \
        else latent.new_zeros(())
    total = reg + cls + lambda_kl * kl + apm_weight * apm
    return {"reg": reg, "cls": cls, "dd": reg + cls, "kl": kl, "apm": apm, "total": total}


def _features(group: RoutedGroup, rows: Tensor) -> Tensor:
    """Hidden features [n, ..., D] of the group's agents at positions ``rows`` of its index."""
    return group.features.index_select(0, rows)


def kl_term(fsn: FlexiSteps, call: DecoderCall, groups: Sequence[RoutedGroup], labels: Tensor,
            temperature: float) -> Tensor:
    """Mean KL, over agent-group pairs, from the features of each agent's label horizon (the teacher,
    detached) to those of every other sub-decoder it ran through (the student). 0 if none."""
    bank = fsn.bank
    best = torch.where(labels > 0, bank.route(labels.clamp(min=1)), -1)
    ran = {g.horizon: g for g in groups if len(g.index) == len(labels)}  # groups that saw every agent
    total, count = labels.new_zeros((), dtype=torch.float32), 0
    for group in groups:
        teacher_h = best[group.index]
        for f in torch.unique(teacher_h).tolist():
            if f < 0 or f == group.horizon:
                continue
            rows = torch.nonzero(teacher_h == f).squeeze(1)
            agents = group.index[rows]
            if f in ran:
                teacher = _features(ran[f], agents)
            else:
                with torch.no_grad():
                    teacher = bank.run_agents(f, call, agents, len(labels), *fsn.backbone.routing()).features
            total = total + kl_distillation(_features(group, rows), teacher, temperature) * len(rows)
            count += len(rows)
    return total / max(count, 1)
