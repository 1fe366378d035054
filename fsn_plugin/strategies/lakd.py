"""``lakd``: Length-agnostic Knowledge Distillation (Li et al., NeurIPS 2024; method.md, "FLN and LaKD").

Each step cuts every sample's history to ``lakd.truncations`` (M) random lengths (``lakd.min_length``..H);
per agent, the cut whose prediction has the lowest min-over-modes ADE is the teacher, and the other cuts'
latents are pulled towards its (detached) latent by KL between their softmax over the D latent units.
Between backward and the optimizer step, every linear layer's output-unit gradient is scaled by
``1 - importance * xi`` (:class:`SoftMask`). Loss: the mean over cuts of the backbone's reg + cls, plus
``lakd.lambda_kl`` x KL (the paper's L = L_reg + L_cls + L_kl). Unstated in the paper and chosen here: the
teacher is chosen per agent (the paper says per sample), the KL temperature (1), that importance is the
gradient of the step's whole loss (the paper: of the teacher's prediction, which needs per-agent losses the
adapter hooks do not give), normalised by the layer's largest, and that LaKD fine-tunes the shared ``orig``
model for ``compare.epochs`` epochs (the paper trains from scratch). Under AdamW the masking scales a unit's
gradient, not its update: Adam's normalisation absorbs a scale that stays constant, so the mask bites where
importance or xi change from step to step.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsn_plugin.backbone import BackboneView
from fsn_plugin.config import ConfigError
from fsn_plugin.strategies.base import Harness, Strategy, Trained, backbone_predictor, check_min_length


class SoftMask(nn.Module):
    """LaKD's dynamic soft-masking of the gradients of ``model``'s linear layers, unit by unit.

    A unit's importance is |dL/dg| for a gate g = 1 on its output, i.e. ``|sum_i W_ji dL/dW_ji + b_j dL/db_j|``
    (exact for a linear layer: scaling unit j's output scales row j of W and b_j), divided by the layer's
    largest, and kept as a running max over steps (buffers: checkpointed with the model, so a resumed
    training continues with the same importances).
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.layers = [m for m in model.modules() if isinstance(m, nn.Linear)]
        for k, layer in enumerate(self.layers):
            self.register_buffer(f"importance_{k}", torch.zeros(layer.out_features, device=layer.weight.device))

    @staticmethod
    def xi(reg_loss: float, gamma: float) -> float:
        """The masking strength: ``min(gamma * L_reg, 1)`` while ``L_reg < 0``, else 0."""
        return min(gamma * reg_loss, 1.0) if reg_loss < 0 else 0.0

    @torch.no_grad()
    def apply_(self, xi: float) -> None:
        """Update every unit's importance from the current gradients, then scale them by ``1 - importance * xi``."""
        for k, layer in enumerate(self.layers):
            weight, bias = layer.weight, layer.bias
            if weight.grad is None:
                continue
            gate = (weight * weight.grad).sum(1)
            if bias is not None and bias.grad is not None:
                gate = gate + bias * bias.grad
            gate = gate.abs()
            if not bool(torch.isfinite(gate).all()):  # an overflowing step (mixed precision) teaches nothing
                continue
            importance = getattr(self, f"importance_{k}")
            torch.maximum(importance, gate / gate.max().clamp(min=torch.finfo(gate.dtype).tiny), out=importance)
            if xi != 0.0:
                scale = 1.0 - importance * xi
                weight.grad.mul_(scale[:, None])
                if bias is not None and bias.grad is not None:
                    bias.grad.mul_(scale)


def min_ade(traj: Tensor, future: Tensor, valid: Tensor) -> Tensor:
    """[N] min over modes of the mean L2 error over valid steps (m); inf for an agent without a valid step.
    traj [N, K, T, 2], future [N, T', 2], valid [N, T'] (the first min(T, T') steps are compared)."""
    steps = min(traj.shape[2], future.shape[1])
    error = (traj[:, :, :steps] - future[:, None, :steps]).norm(dim=-1)  # [N, K, T]
    mask = valid[:, None, :steps].to(error.dtype)
    count = mask.sum(-1)
    ade = (error.nan_to_num() * mask).sum(-1) / count.clamp(min=1)
    return torch.where(count > 0, ade, torch.full_like(ade, float("inf"))).min(1).values


def latent_kl(teacher: Tensor, student: Tensor, temperature: float) -> Tensor:
    """[n] KL(softmax(teacher / T) || softmax(student / T)) over the D latent units, times T^2; [n, D] inputs."""
    t = F.log_softmax(teacher / temperature, -1)
    s = F.log_softmax(student / temperature, -1)
    return (t.exp() * (t - s)).sum(-1) * temperature ** 2


def lakd_step(harness: Harness, view: BackboneView, options: dict, mask: SoftMask | None = None):
    """LaKD's training step on ``view`` (and, with ``mask``, the after-backward soft-masking); returns
    ``(step, after_backward)`` for :meth:`Harness.finetune`."""
    cuts, low, temperature = options["truncations"], options["min_length"], options["temperature"]

    def step(item, forward):
        batch, _, samples = item
        target = view.targets(batch)
        terms, latents, errors = [], [], []
        for draw in range(cuts):
            cut = harness.truncate(view, batch, harness.random_lengths(view, batch, low, samples, draw))
            loss, latent, output = view.training_step(cut, harness.F, forward=forward, reduce=harness.reduce)
            with torch.no_grad():
                errors.append(min_ade(view.output_prediction(cut, output).traj, target.future, target.valid))
            terms.append(loss)
            latents.append(latent)
        errors, latents = torch.stack(errors), torch.stack(latents)  # [M, N], [M, N, D]
        teacher = errors.argmin(0)
        agents = torch.arange(latents.shape[1], device=latents.device)
        best = latents[teacher, agents].detach()
        counted = torch.isfinite(errors[0])
        students = [(teacher != m) & counted for m in range(cuts)]
        kl = sum(latent_kl(best[s], latents[m][s], temperature).sum() for m, s in enumerate(students))
        kl = harness.global_mean(kl, sum(int(s.sum()) for s in students))  # over (student cut, agent) pairs
        reg = sum(t["reg"] for t in terms) / cuts
        cls = sum(t["cls"] for t in terms) / cuts
        return {"reg": reg, "cls": cls, "kl": kl, "total": reg + cls + options["lambda_kl"] * kl}

    def after_backward(terms):  # xi needs the step's global regression loss: known once all its micro-batches ran
        xi = SoftMask.xi(float(harness.reduce_mean(terms["reg"].detach())), options["gamma"]) if mask is not None else 0.0
        terms["xi"] = terms["reg"].new_tensor(xi)  # logged: the masking strength of the step
        if mask is not None:
            mask.apply_(xi)
    return step, after_backward


class LaKD(Strategy):
    """LaKD: `orig` fine-tuned on `lakd.truncations` random cuts per sample, the best cut's latent distilled
    into the others (KL), gradients soft-masked by unit importance."""

    name = "lakd"
    section = "lakd"
    defaults = {"truncations": 3, "min_length": 2, "gamma": -1.0, "lambda_kl": 1.0, "temperature": 1.0,
                "soft_mask": True}

    def passes(self, harness: Harness) -> int:
        return self.options(harness)["truncations"]  # one forward-backward per cut

    def check(self, harness: Harness) -> None:
        options = self.options(harness)
        check_min_length(harness, "lakd", options["min_length"])
        if options["truncations"] < 2:
            raise ConfigError(f"config: 'lakd.truncations' must be at least 2 (a teacher and a student), got "
                              f"{options['truncations']}")
        if options["temperature"] <= 0:
            raise ConfigError(f"config: 'lakd.temperature' must be > 0, got {options['temperature']}")

    def train(self, harness: Harness, seed: int) -> Trained:
        options = self.options(harness)
        view = harness.copy(harness.orig())
        mask = SoftMask(view.model) if options["soft_mask"] else None
        step, after_backward = lakd_step(harness, view, options, mask)
        harness.finetune(f"lakd_s{seed}", seed, [view.model] + ([mask] if mask is not None else []), step,
                         module=view.model, after_backward=after_backward)
        return backbone_predictor(harness, view)
