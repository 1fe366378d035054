"""``lakd``: Length-agnostic Knowledge Distillation (Li et al., NeurIPS 2024): Algorithm 1 and Eqs. 1-9.

Every batch is trained as M = ``lakd.truncations`` variants, one AdamW update each (Algorithm 1: the
update sits inside the loop over m). Variant m is the batch with every sample's history cut to a random
length (``lakd.min_length``..H, one draw per sample and variant: "random mask"). For variant m:

1. Eq. 1: the forward gives the latent V_m [N, D] and the prediction X̂_m.
2. Eq. 2: per agent D_m = min over modes of sqrt(sum over the valid future steps of |x̂ - x|²) (m).
3. The teacher rule (Sec. 3.3, "if the prediction performance of the current observation trajectory is
   worse than that of a previous 'good' observation trajectory, we begin to distill"): an agent whose D_m
   is larger than that of its good variant distils, Eq. 3: KL(V_m ‖ V_good) between softmax distributions
   over the D latent units (temperature ``lakd.temperature``), V_good detached; an agent whose D_m is not
   larger makes variant m its good one. Variant 1 is every agent's first good variant (nothing to distil).
4. Eq. 9: L = L_reg + α L_cls + β L_kl, α = ``lakd.cls_weight`` and β = ``lakd.lambda_kl`` (1 and 1 in the
   paper), L_kl the mean over the distilling agents.
5. With ``lakd.soft_mask``, between the backward pass and the update (:class:`SoftMask`): ξ from the
   variant's L_reg (Eq. 8, γ = ``lakd.gamma``); every unit's gradient scaled by (1 − Î^(≤m−1) ξ) (Eq. 7),
   Î^(≤m−1) the element-wise max (Eq. 6) of the normalised importances of variants 1..m−1 (Î^(0) = 0); then
   variant m's importance, |∂L/∂g_u| of a virtual gate g_u = 1 on unit u's output (Eq. 4), normalised per
   layer to (tanh((I − µ)/σ) + 1) / 2 (Eq. 5), joins the max for the next variant.

Units (the paper's "neuron units"): the output units of every linear layer of the backbone, the packed
query / key / value rows and the output projection of ``nn.MultiheadAttention`` included.

What the paper leaves open, fixed here (each named in docs/strategies.md):
- Eq. 4 averages |∂L_b/∂g_u| over the samples b of the batch; this takes |∂L/∂g_u| of the batch's mean loss
  (the per-sample absolute values need one backward pass per sample).
- Eq. 2 and the teacher rule act per agent (the paper speaks of a trajectory).
- The distributions Eq. 3 compares (a softmax over the latent units) and their temperature: the paper
  names a KL on latent features only.
- The accumulation of Eq. 6 starts again with every batch (its m is Algorithm 1's variant index and
  Î^(0) = 0); ``lakd.importance_scope: run`` keeps it over the whole training instead.
- Importance is taken at every variant (Algorithm 1; Sec. 3.4 says "when training on a 'good'
  observation trajectory").
- LaKD fine-tunes the shared ``orig`` model for ``compare.epochs`` epochs (the paper trains from scratch).
Under AdamW the masking scales a unit's gradient, not its update: Adam's normalisation absorbs a scale that
stays constant, so the mask bites where importance or ξ change from update to update.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsn_plugin.backbone import BackboneView
from fsn_plugin.config import ConfigError
from fsn_plugin.strategies.base import Harness, Strategy, Trained, backbone_predictor, check_min_length

SCOPES = ("batch", "run")


def unit_layers(model: nn.Module) -> list[tuple[nn.Module, str, str | None]]:
    """``(module, weight name, bias name or None)`` of every layer of units: each ``nn.Linear`` (attention
    output projections included) and each ``nn.MultiheadAttention``'s packed (or separate) input projections."""
    layers: list[tuple[nn.Module, str, str | None]] = []
    for module in model.modules():
        if isinstance(module, nn.Linear):
            layers.append((module, "weight", "bias"))
        elif isinstance(module, nn.MultiheadAttention):
            if module.in_proj_weight is not None:
                layers.append((module, "in_proj_weight", "in_proj_bias"))
            else:  # separate query / key / value projections (their biases stay packed, unmasked)
                layers += [(module, f"{x}_proj_weight", None) for x in "qkv"]
    return layers


class SoftMask(nn.Module):
    """LaKD's dynamic soft-masking (Eqs. 4-8) of the gradients of ``model``'s units (:func:`unit_layers`).

    Buffers ``importance_<k>`` hold Î^(≤m−1) per layer (checkpointed with the model, so a resumed training
    continues with them).
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.layers = unit_layers(model)
        for k, (module, weight, _) in enumerate(self.layers):
            rows = getattr(module, weight).shape[0]
            self.register_buffer(f"importance_{k}", torch.zeros(rows, device=getattr(module, weight).device))

    @staticmethod
    def xi(reg_loss: float, gamma: float) -> float:
        """Eq. 8: the masking strength ``min(gamma * L_reg, 1)`` while ``L_reg < 0``, else 0."""
        return min(gamma * reg_loss, 1.0) if reg_loss < 0 else 0.0

    @staticmethod
    def normalised(importance: Tensor) -> Tensor:
        """Eq. 5: ``(tanh((I - mean) / std) + 1) / 2`` over one layer's units (0.5 where all are equal)."""
        std = importance.std() if importance.numel() > 1 else importance.new_zeros(())
        z = (importance - importance.mean()) / std if float(std) > 0 else torch.zeros_like(importance)
        return (torch.tanh(z) + 1) / 2

    def restart(self) -> None:
        """Î^(0) = 0: a new accumulation (Eq. 6)."""
        for k in range(len(self.layers)):
            getattr(self, f"importance_{k}").zero_()

    @torch.no_grad()
    def apply_(self, xi: float) -> None:
        """Scale every unit's gradient by ``1 - Î^(≤m−1) * xi`` (Eq. 7), then fold this update's normalised
        importances (Eqs. 4, 5; from the gradients before the scaling) into Î (Eq. 6)."""
        for k, (module, weight, bias) in enumerate(self.layers):
            w, b = getattr(module, weight), getattr(module, bias) if bias else None
            b_grad = b.grad if b is not None else None
            if w.grad is None:
                continue
            gate = (w * w.grad).sum(1)  # dL/dg for a gate g = 1 on each output unit: scaling unit j scales row j
            if b_grad is not None:
                gate = gate + b * b_grad
            accumulated = getattr(self, f"importance_{k}")
            if xi != 0.0:
                scale = 1.0 - accumulated * xi
                w.grad.mul_(scale[:, None])
                if b_grad is not None:
                    b_grad.mul_(scale)
            gate = gate.abs()
            if bool(torch.isfinite(gate).all()):  # an overflowing step (mixed precision) teaches nothing
                torch.maximum(accumulated, self.normalised(gate), out=accumulated)


def sequential_teacher(good: Tensor, current: Tensor) -> Tensor:
    """[N] bool: the agents whose current variant distils from their good one (Sec. 3.3): its performance
    ``current`` [N] (Eq. 2, m; inf where the agent has no valid future step) is worse than ``good`` [N]."""
    return torch.isfinite(current) & (current > good)


def trajectory_distance(traj: Tensor, future: Tensor, valid: Tensor) -> Tensor:
    """Eq. 2: [N] min over modes of sqrt(sum over the valid steps of |x̂ - x|²) (m); inf for an agent without a
    valid step. traj [N, K, T, 2], future [N, T', 2], valid [N, T'] (the first min(T, T') steps compared)."""
    steps = min(traj.shape[2], future.shape[1])
    squared = (traj[:, :, :steps] - future[:, None, :steps]).pow(2).sum(-1)  # [N, K, T]
    mask = valid[:, None, :steps]
    distance = (squared.nan_to_num() * mask).sum(-1).sqrt()
    return torch.where(mask.any(-1), distance, torch.full_like(distance, float("inf"))).min(1).values


def latent_kl(p: Tensor, q: Tensor, temperature: float) -> Tensor:
    """[n] KL(softmax(p / T) ‖ softmax(q / T)) over the D latent units, times T²; [n, D] inputs."""
    log_p = F.log_softmax(p / temperature, -1)
    log_q = F.log_softmax(q / temperature, -1)
    return (log_p.exp() * (log_p - log_q)).sum(-1) * temperature ** 2


def lakd_step(harness: Harness, view: BackboneView, options: dict, mask: SoftMask | None = None):
    """LaKD's training step of one variant on ``view`` (and, with ``mask``, the after-backward soft-masking);
    returns ``(step, after_backward)`` for :meth:`Harness.finetune` with ``updates = lakd.truncations``: its
    items are ``(batch, labels, sample indices, m)``, variant m of a batch (0-based) right after m − 1."""
    low, temperature = options["min_length"], options["temperature"]
    good: dict[tuple, tuple[Tensor, Tensor]] = {}  # per micro-batch (its samples): (D_good [N], V_good [N, D])
    variant = [0]

    def step(item, forward):
        batch, _, samples, m = item
        target = view.targets(batch)
        cut = harness.truncate(view, batch, harness.random_lengths(view, batch, low, samples, m))
        loss, latent, output = view.training_step(cut, harness.F, forward=forward, reduce=harness.reduce)
        with torch.no_grad():
            distance = trajectory_distance(view.output_prediction(cut, output).traj, target.future, target.valid)
        key = tuple(samples)
        if m == 0:
            good[key] = (distance, latent.detach())
            distils = torch.zeros_like(distance, dtype=torch.bool)
        else:
            best, teacher = good[key]
            distils = sequential_teacher(best, distance)
            takes_over = torch.isfinite(distance) & ~distils
            good[key] = (torch.where(takes_over, distance, best),
                         torch.where(takes_over[:, None], latent.detach(), teacher))
            if m == options["truncations"] - 1:
                del good[key]
        kl = latent_kl(latent[distils], teacher[distils], temperature).sum() if m else latent.sum() * 0.0
        kl = harness.global_mean(kl, int(distils.sum()))
        variant[0] = m
        return {"reg": loss["reg"], "cls": loss["cls"], "kl": kl,
                "total": loss["reg"] + options["cls_weight"] * loss["cls"] + options["lambda_kl"] * kl}

    def after_backward(terms):  # xi needs the step's global regression loss: known once all its micro-batches ran
        xi = SoftMask.xi(float(harness.reduce_mean(terms["reg"].detach())), options["gamma"]) if mask is not None else 0.0
        terms["xi"] = terms["reg"].new_tensor(xi)  # logged: the masking strength of the update
        if mask is not None:
            if variant[0] == 0 and options["importance_scope"] == "batch":
                mask.restart()
            mask.apply_(xi)
    return step, after_backward


class LaKD(Strategy):
    """LaKD (Algorithm 1): per batch `lakd.truncations` random cuts of every history, one update each; an
    agent whose cut predicts worse than its best earlier cut distils that cut's latent (KL), and the
    gradients are soft-masked by the importance of each unit to the earlier cuts."""

    name = "lakd"
    section = "lakd"
    defaults = {"truncations": 3, "min_length": 2, "gamma": -1.0, "lambda_kl": 1.0, "cls_weight": 1.0,
                "temperature": 1.0, "soft_mask": True, "importance_scope": "batch"}

    def passes(self, harness: Harness) -> int:
        return self.options(harness)["truncations"]  # one forward-backward and one update per cut

    def check(self, harness: Harness) -> None:
        options = self.options(harness)
        check_min_length(harness, "lakd", options["min_length"])
        if options["truncations"] < 2:
            raise ConfigError(f"config: 'lakd.truncations' must be at least 2 (a teacher and a student), got "
                              f"{options['truncations']}")
        if options["temperature"] <= 0:
            raise ConfigError(f"config: 'lakd.temperature' must be > 0, got {options['temperature']}")
        if options["importance_scope"] not in SCOPES:
            raise ConfigError(f"config: 'lakd.importance_scope' must be one of {SCOPES}, got "
                              f"{options['importance_scope']!r}")

    def train(self, harness: Harness, seed: int) -> Trained:
        options = self.options(harness)
        view = harness.copy(harness.orig())
        mask = SoftMask(view.model) if options["soft_mask"] else None
        step, after_backward = lakd_step(harness, view, options, mask)
        harness.finetune(f"lakd_s{seed}", seed, [view.model] + ([mask] if mask is not None else []), step,
                         module=view.train_module, after_backward=after_backward, updates=options["truncations"])
        return backbone_predictor(harness, view)
