"""A two-stage predictor shaped like HPNet, and its adapter (name ``example_two_stage``): the tutorial's
second worked example, for a model whose decoder is not a module returning the model's output.

- The latent module emits one token per (agent, mode), [N·K, D]; ``fsn_latent`` pools them to [N, D].
- The decoder (``propose``) attends across the agents of a scene (not agent-separable), then predicts a
  proposal [N, K, f, 2] and mode probabilities [N, K] (probabilities, not logits). Its output layer is
  laid out coordinate-major (all x, then all y), so ``fsn_warm_start`` picks the rows of the first f steps.
- The model refines the proposal (an offset predicted from the detached proposal: F is hard-wired there)
  and returns a dict: the IT / IR baselines read it through ``fsn_backbone_prediction`` and train with
  ``fsn_backbone_loss``; FSN's sub-decoders replace the proposal stage only.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsn_example.model import POSITION_SCALE_M, ExampleEncoder, mlp
from fsn_example.plugin import ExampleAdapter, to_scene_frame
from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.types import AdapterSpec, DecoderCall, Prediction


class ModeTokens(nn.Module):
    """Agent latents [N, D] -> one token per agent and mode, [N·K, D] (agent-major)."""

    def __init__(self, dim: int, num_modes: int) -> None:
        super().__init__()
        self.modes = nn.Parameter(torch.randn(num_modes, dim) * 0.1)
        self.norm = nn.LayerNorm(dim)

    def forward(self, latent: Tensor) -> Tensor:
        return self.norm(latent[:, None] + self.modes).flatten(0, 1)


class ProposalStage(nn.Module):
    """Tokens [N·K, D] and scene ids [N] -> proposals [N, K, f, 2] (agent frame, m), probabilities [N, K].

    Each token attends to the tokens of the same mode of the other agents in its scene (``interact``),
    so the stage is not agent-separable.
    """

    def __init__(self, dim: int, heads: int, horizon: int, num_modes: int) -> None:
        super().__init__()
        self.horizon, self.num_modes = horizon, num_modes
        self.interact = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.hidden = mlp(dim, dim)
        self.traj = nn.Linear(dim, 2 * horizon)  # [x_1..x_f, y_1..y_f]
        self.score = nn.Linear(dim, 1)

    def forward(self, tokens: Tensor, scene: Tensor) -> tuple[Tensor, Tensor]:
        n = len(scene)
        modes = tokens.view(n, self.num_modes, -1).transpose(0, 1)  # [K, N, D]
        other_scene = scene[:, None] != scene[None, :]
        mixed, _ = self.interact(modes, modes, modes, attn_mask=other_scene)
        hidden = self.hidden((modes + mixed).transpose(0, 1))  # [N, K, D]
        xy = self.traj(hidden).view(n, self.num_modes, 2, self.horizon).transpose(-1, -2)
        return xy * POSITION_SCALE_M, self.score(hidden).squeeze(-1).softmax(-1)


class TwoStageNet(nn.Module):
    """``forward(batch) -> {"proposal" [N, K, F, 2], "refined" [N, K, F, 2], "probs" [N, K]}`` (agent frames)."""

    def __init__(self, dim: int = 64, heads: int = 4, history: int = 20, horizon: int = 30, num_modes: int = 6,
                 social_radius_m: float = 50.0) -> None:
        super().__init__()
        self.dim, self.num_modes, self.horizon = dim, num_modes, horizon
        self.encoder = ExampleEncoder(dim, history, heads, social_radius_m)
        self.tokens = ModeTokens(dim, num_modes)
        self.propose = ProposalStage(dim, heads, horizon, num_modes)
        self.refine = nn.Sequential(mlp(2 * horizon, dim), nn.Linear(dim, 2 * horizon))

    def forward(self, batch) -> dict:
        tokens = self.tokens(self.encoder(batch))
        scene = batch.batch if getattr(batch, "batch", None) is not None else torch.zeros_like(batch.theta, dtype=torch.long)
        proposal, probs = self.propose(tokens, scene)
        offset = self.refine(proposal.detach().flatten(2) / POSITION_SCALE_M)
        refined = proposal.detach() + offset.view_as(proposal) * POSITION_SCALE_M
        return {"proposal": proposal, "refined": refined, "probs": probs}


def _best_mode_terms(traj: Tensor, future: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-agent best mode (summed L2 over valid steps) and its SmoothL1 regression; traj [n, K, f, 2]."""
    l2 = ((traj - future[:, None]).norm(dim=-1) * valid[:, None]).sum(-1)
    best = l2.argmin(1)
    chosen = traj[torch.arange(len(traj)), best]
    return best, F.smooth_l1_loss(chosen[valid], future[valid], reduction="none").sum(-1).mean(), valid.any(1)


class TwoStageAdapter(ExampleAdapter):
    """The contract-v2 hooks on top of the example adapter (same batch, frames, targets and transform)."""

    @hookimpl
    def fsn_spec(self, model):
        return AdapterSpec(latent_path="tokens", decoder_path="propose", feature_path="hidden",
                           latent_dim=model.dim, future_steps=model.horizon, num_modes=model.num_modes,
                           agent_separable=False, mode_scores="probs")

    @hookimpl
    def fsn_latent(self, model, batch, captured):
        return captured.view(-1, model.num_modes, model.dim).mean(1)

    @hookimpl
    def fsn_build_decoder(self, model, horizon):
        return ProposalStage(model.dim, model.propose.interact.num_heads, horizon, model.num_modes)

    @hookimpl
    def fsn_select_agents(self, model, call, index):
        tokens, scene = call.args
        rows = (index[:, None] * model.num_modes + torch.arange(model.num_modes, device=index.device)).flatten()
        return DecoderCall((tokens[rows], scene[index]), {})

    @hookimpl
    def fsn_select_output(self, model, output, index):
        proposal, probs = output
        return proposal[index], probs[index]

    @hookimpl
    def fsn_warm_start(self, model, decoder, horizon):
        source = model.propose.state_dict()
        weights = decoder.state_dict()
        for key, value in weights.items():
            if key.startswith("traj."):  # rows [x_1..x_F, y_1..y_F] -> [x_1..x_f, y_1..y_f]
                full = source[key].view(2, model.horizon, *value.shape[1:])
                value.copy_(full[:, :horizon].reshape(value.shape))
            else:
                value.copy_(source[key])
        return True

    @hookimpl
    def fsn_prediction(self, model, batch, output, index):
        proposal, probs = output
        scene = to_scene_frame(proposal, batch.theta[index], batch.origin[index])
        return Prediction(scene, probs, torch.full((len(index),), proposal.shape[2], device=probs.device),
                          scores="probs")

    @hookimpl
    def fsn_backbone_prediction(self, model, batch, output):
        refined = output["refined"]
        scene = to_scene_frame(refined, batch.theta, batch.origin)
        return Prediction(scene, output["probs"], torch.full((len(refined),), refined.shape[2], device=refined.device),
                          scores="probs")

    @hookimpl
    def fsn_loss(self, model, batch, output, index, horizon):
        proposal, probs = output
        future, valid = batch.fut[index, :horizon], batch.fut_valid[index, :horizon]
        if not bool(valid.any()):
            zero = proposal.sum() * 0.0
            return {"reg": zero, "cls": zero}
        best, reg, has = _best_mode_terms(proposal, future, valid)
        return {"reg": reg, "cls": F.nll_loss(probs[has].clamp(min=1e-9).log(), best[has]),
                "counts": {"reg": valid.sum(), "cls": has.sum()}}

    @hookimpl
    def fsn_backbone_loss(self, model, batch, output, horizon):
        future, valid = batch.fut[:, :horizon], batch.fut_valid[:, :horizon]
        if not bool(valid.any()):
            zero = output["proposal"].sum() * 0.0
            return {"reg": zero, "cls": zero}
        best, reg_proposal, has = _best_mode_terms(output["proposal"], future, valid)
        chosen = output["refined"][torch.arange(len(best)), best]
        reg_refined = F.smooth_l1_loss(chosen[valid], future[valid], reduction="none").sum(-1).mean()
        cls = F.nll_loss(output["probs"][has].clamp(min=1e-9).log(), best[has])
        return {"reg": reg_proposal + reg_refined, "cls": cls, "counts": {"reg": valid.sum(), "cls": has.sum()}}

    @hookimpl
    def fsn_build_model(self, options, horizon):
        return TwoStageNet(dim=options["dim"], heads=options["heads"], history=options["history_steps"],
                           horizon=horizon, num_modes=options["num_modes"], social_radius_m=options["social_radius_m"])


@hookimpl
def fsn_register_adapters(register):
    register("example_two_stage", TwoStageAdapter)
