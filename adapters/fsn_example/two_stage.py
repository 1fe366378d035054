"""A two-stage predictor shaped like HPNet, and its adapter (name ``example_two_stage``): the tutorial's
second worked example, for a model whose decoder is not a module returning the model's output.

- The latent module emits one token per (agent, mode), [N·K, D]; ``fsn_latent`` pools them to [N, D].
- The decoder (``propose``) attends across the agents of a scene (not agent-separable), then predicts a
  proposal [N, K, f, 2] and mode probabilities [N, K] (probabilities, not logits). Its output layer is
  laid out coordinate-major (all x, then all y), so ``fsn_warm_start`` picks the rows of the first f steps.
- The model refines the proposal (an offset predicted from the detached proposal and the agent's encoding:
  F is hard-wired there) and returns a dict.
- Two stages (``AdapterSpec.stages``). ``propose`` (the default): every row is a proposal; the baselines
  are the decoder's output, trained with ``fsn_loss``, the forward ends at the decoder. ``refine``: every
  row is refined; each sub-decoder (:class:`TwoStageDecoder`) is both stages for f steps, called with the
  agents' encodings besides the decoder's arguments (``captures`` and ``fsn_decoder_call``); the
  baselines read the model's output (``fsn_backbone_prediction``, trained with ``fsn_backbone_loss``).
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


class Refinement(nn.Module):
    """Proposals [N, K, f, 2] (agent frame, m) and the agents' encodings [N, D] -> refined proposals: the
    detached proposal plus an offset predicted from it (laid out step by step) and the encoding."""

    def __init__(self, dim: int, horizon: int) -> None:
        super().__init__()
        self.hidden = mlp(2 * horizon + dim, dim)  # input [x_1, y_1, ..., x_f, y_f, encoding]
        self.offset = nn.Linear(dim, 2 * horizon)

    def forward(self, proposal: Tensor, context: Tensor) -> Tensor:
        proposal = proposal.detach()
        n, k = proposal.shape[:2]
        inputs = torch.cat([proposal.flatten(2) / POSITION_SCALE_M, context[:, None].expand(n, k, -1)], -1)
        return proposal + self.offset(self.hidden(inputs)).view_as(proposal) * POSITION_SCALE_M


class TwoStageDecoder(nn.Module):
    """Both stages for f steps, a sub-decoder of the bank at stage ``refine``:
    ``forward(tokens [N·K, D], scene [N], context [N, D])`` -> the model's output form for f steps."""

    def __init__(self, dim: int, heads: int, horizon: int, num_modes: int) -> None:
        super().__init__()
        self.propose = ProposalStage(dim, heads, horizon, num_modes)
        self.refine = Refinement(dim, horizon)

    def forward(self, tokens: Tensor, scene: Tensor, context: Tensor) -> dict:
        proposal, probs = self.propose(tokens, scene)
        return {"proposal": proposal, "refined": self.refine(proposal, context), "probs": probs}


class TwoStageNet(nn.Module):
    """``forward(batch) -> {"proposal" [N, K, F, 2], "refined" [N, K, F, 2], "probs" [N, K]}`` (agent frames)."""

    def __init__(self, dim: int = 64, heads: int = 4, history: int = 20, horizon: int = 30, num_modes: int = 6,
                 social_radius_m: float = 50.0) -> None:
        super().__init__()
        self.dim, self.num_modes, self.horizon = dim, num_modes, horizon
        self.encoder = ExampleEncoder(dim, history, heads, social_radius_m)
        self.tokens = ModeTokens(dim, num_modes)
        self.propose = ProposalStage(dim, heads, horizon, num_modes)
        self.refine = Refinement(dim, horizon)

    def forward(self, batch) -> dict:
        context = self.encoder(batch)
        tokens = self.tokens(context)
        scene = batch.batch if getattr(batch, "batch", None) is not None else torch.zeros_like(batch.theta, dtype=torch.long)
        proposal, probs = self.propose(tokens, scene)
        return {"proposal": proposal, "refined": self.refine(proposal, context), "probs": probs}


def _terms(output: dict, future: Tensor, valid: Tensor, refined: bool) -> dict:
    """SmoothL1 of each agent's best proposal mode (summed L2 over valid steps), with ``refined`` that of the
    refined trajectory of the same mode too, and the probabilities' cross-entropy with that mode; output
    fields [n, K, f, 2] and [n, K] (agent frames), ``future`` [n, f, 2], ``valid`` [n, f]."""
    proposal, probs = output["proposal"], output["probs"]
    if not bool(valid.any()):
        zero = proposal.sum() * 0.0
        return {"reg": zero, "cls": zero}
    best = ((proposal - future[:, None]).norm(dim=-1) * valid[:, None]).sum(-1).argmin(1)
    rows = torch.arange(len(best), device=best.device)
    chosen = [proposal] + ([output["refined"]] if refined else [])
    reg = sum(F.smooth_l1_loss(traj[rows, best][valid], future[valid], reduction="none").sum(-1).mean() for traj in chosen)
    has = valid.any(1)
    return {"reg": reg, "cls": F.nll_loss(probs[has].clamp(min=1e-9).log(), best[has]),
            "counts": {"reg": valid.sum(), "cls": has.sum()}}


class TwoStageAdapter(ExampleAdapter):
    """The contract-v2 hooks on top of the example adapter (same batch, frames, targets and transform)."""

    @hookimpl
    def fsn_spec(self, model, stage):
        refining = stage == "refine"
        return AdapterSpec(latent_path="tokens", decoder_path="propose", feature_path="propose.hidden" if refining
                           else "hidden", latent_dim=model.dim, future_steps=model.horizon,
                           num_modes=model.num_modes, agent_separable=False, mode_scores="probs",
                           stages=("propose", "refine"), captures={"context": "encoder"} if refining else {})

    @hookimpl
    def fsn_latent(self, model, batch, captured):
        return captured.view(-1, model.num_modes, model.dim).mean(1)

    @hookimpl
    def fsn_decoder_call(self, model, batch, call, captured, stage):
        if stage != "refine":
            return None
        return DecoderCall(call.args, {"context": captured["context"]})

    @hookimpl
    def fsn_build_decoder(self, model, horizon, stage):
        heads = model.propose.interact.num_heads
        if stage == "refine":
            return TwoStageDecoder(model.dim, heads, horizon, model.num_modes)
        return ProposalStage(model.dim, heads, horizon, model.num_modes)

    @hookimpl
    def fsn_select_agents(self, model, call, index):
        tokens, scene = call.args
        rows = (index[:, None] * model.num_modes + torch.arange(model.num_modes, device=index.device)).flatten()
        return DecoderCall((tokens[rows], scene[index]), {})

    @hookimpl
    def fsn_select_output(self, model, output, index):
        if isinstance(output, dict):
            return {key: value[index] for key, value in output.items()}
        proposal, probs = output
        return proposal[index], probs[index]

    @hookimpl
    def fsn_warm_start(self, model, decoder, horizon, stage):
        """The proposal head's rows of the first f steps ([x_1..x_F, y_1..y_F] -> [x_1..x_f, y_1..y_f]); at
        ``refine`` also the refinement's: its input columns of the first f steps and the encoding, its
        offset's rows of the first f steps (both laid out step by step)."""
        steps = model.horizon
        proposal = decoder.propose if stage == "refine" else decoder
        source = model.propose.state_dict()
        for key, value in proposal.state_dict().items():
            if key.startswith("traj."):
                value.copy_(source[key].view(2, steps, *value.shape[1:])[:, :horizon].reshape(value.shape))
            else:
                value.copy_(source[key])
        if stage == "refine":
            first, offset = model.refine.hidden[0], model.refine.offset
            hidden = decoder.refine.hidden
            hidden[0].weight.copy_(torch.cat([first.weight[:, : 2 * horizon], first.weight[:, 2 * steps:]], 1))
            hidden[0].bias.copy_(first.bias)
            hidden[1].load_state_dict(model.refine.hidden[1].state_dict())
            decoder.refine.offset.weight.copy_(offset.weight[: 2 * horizon])
            decoder.refine.offset.bias.copy_(offset.bias[: 2 * horizon])
        return True

    @hookimpl
    def fsn_prediction(self, model, batch, output, index, stage):
        traj, probs = (output["refined"], output["probs"]) if stage == "refine" else output
        scene = to_scene_frame(traj, batch.theta[index], batch.origin[index])
        return Prediction(scene, probs, torch.full((len(index),), traj.shape[2], device=probs.device), scores="probs")

    @hookimpl
    def fsn_backbone_prediction(self, model, batch, output):
        refined = output["refined"]
        scene = to_scene_frame(refined, batch.theta, batch.origin)
        return Prediction(scene, output["probs"], torch.full((len(refined),), refined.shape[2], device=refined.device),
                          scores="probs")

    @hookimpl
    def fsn_loss(self, model, batch, output, index, horizon, stage):
        if stage != "refine":
            output = {"proposal": output[0], "probs": output[1]}
        return _terms(output, batch.fut[index, :horizon], batch.fut_valid[index, :horizon], stage == "refine")

    @hookimpl
    def fsn_backbone_loss(self, model, batch, output, horizon):
        return _terms(output, batch.fut[:, :horizon], batch.fut_valid[:, :horizon], refined=True)

    @hookimpl
    def fsn_build_model(self, options, horizon):
        return TwoStageNet(dim=options["dim"], heads=options["heads"], history=options["history_steps"],
                           horizon=horizon, num_modes=options["num_modes"], social_radius_m=options["social_radius_m"])


@hookimpl
def fsn_register_adapters(register):
    register("example_two_stage", TwoStageAdapter)
