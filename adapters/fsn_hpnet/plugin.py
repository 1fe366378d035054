"""The HPNet adapter (name ``hpnet``): FSN on HPNet, its rows read from the stage a config names
(``backbone_stage``), through hook contract v2. It serves this package's HPNet and the authors' (an
official checkout, :func:`fsn_hpnet.official.import_official`) alike: both have the same module tree, and
the adapter reads only their modules and hyper-parameters.

- Latent: the tokens of the last proposal-stage attention (``Backbone.m2m_s_attn_layers.<last>``),
  [N·H·K, D] (agent, historical step, mode); ``fsn_latent`` takes the last historical step and averages
  the K modes: [N, D].
- Decoder: ``Backbone.traj_propose`` (a per-token MLP, D -> F·2).
- Stage ``propose`` (the paper's, the default): every row is a proposal. Each sub-decoder is that head
  built for f steps (agent-separable; laid out step by step, so the default warm start, the leading rows,
  reproduces the proposal's first f steps); the IT / IR baselines are the backbone's proposals, trained
  with the proposal term of HPNet's loss; the forward ends at ``traj_propose``. No mode scores (uniform).
- Stage ``refine`` (past the paper): every row is a refined trajectory. Each sub-decoder
  (:class:`RefiningDecoder`) has its own proposal head, ``proposal_to_anchor``, ``traj_refine`` and (the
  Argoverse variant) ``prob_decoder`` for f steps, the anchor at step f // 2; the refinement's attentions
  and edge embeddings are the backbone's, shared by every horizon. ``fsn_decoder_call`` hands them, the
  batch, the map encoder's output and the agent-history embeddings (``captures``) to the sub-decoder. The
  baselines are the model's refined output (``fsn_backbone_prediction``), trained with HPNet's whole loss.
- Loss (both stages, :func:`fsn_hpnet.model.hpnet_terms`): HPNet's own, on the modes HPNet trains
  (Argoverse: per agent and historical step; INTERACTION: one joint mode per scene over its agents to
  predict).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from fsn_hpnet.model import (DEFAULTS, HPNet, TwoLayerMLP, hpnet_terms, hpnet_variant, proposal_of,
                             refine, scene_edges, to_global)
from fsn_hpnet.transform import hpnet_argoverse_transform, hpnet_interaction_transform, truncate_history
from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.types import AdapterSpec, DecoderCall, Prediction, Target, checked_history_steps

OPTIONS = {"variant": "argoverse", "future_steps": 30, **{k: v for k, v in DEFAULTS["argoverse"].items()
                                                         if k != "num_future_steps"},
           "max_agents": None, "lane_topology": "auto"}
TRANSFORM_KEYS = ("num_historical_steps", "max_agents", "lane_topology")
STAGES = ("propose", "refine")


def _shape(model: HPNet) -> tuple[int, int, int]:
    return model.num_historical_steps, model.num_modes, model.Backbone.hidden_dim


def _focal(data, n: int, device) -> Tensor:
    """[N] bool: each scene's focal agent (``agent.agent_index`` is local to its scene)."""
    agent = data["agent"]
    local = torch.as_tensor(agent["agent_index"], device=device).view(-1)
    offsets = agent["ptr"][:-1].to(device) if "ptr" in agent else torch.zeros(1, dtype=torch.long, device=device)
    focal = torch.zeros(n, dtype=torch.bool, device=device)
    focal[local + offsets] = True
    return focal


def _global_proposal(model: HPNet, batch, output: Tensor, index: Tensor) -> Tensor:
    """A proposal head's output [n·H·K, f·2] for the agents ``index`` -> [n, H, K, f, 2], the input's frame."""
    H, K, _ = _shape(model)
    local = output.view(len(index), H, K, -1, 2)
    agent = batch["agent"]
    position, heading = agent["position"][index, :H], agent["heading"][index, :H]
    return to_global(local, position[:, :, None].expand(-1, -1, K, 2), heading[:, :, None].expand(-1, -1, K))


def _refined(model: HPNet, output: tuple[Tensor, ...]) -> Prediction:
    """The refined trajectories (and, Argoverse, probabilities) at the last historical step of a model's or a
    refining sub-decoder's output."""
    refined = output[1][:, -1]  # [n, K, f, 2], the input's frame
    n = refined.shape[0]
    horizon = torch.full((n,), refined.shape[2], device=refined.device)
    if hpnet_variant(model) == "argoverse":
        return Prediction(refined, output[2][:, -1], horizon, scores="probs")
    return Prediction(refined, refined.new_zeros(n, refined.shape[1]), horizon, scores="none")


def _loss_terms(terms: dict, points: Tensor, rows: Tensor) -> dict:
    reg = terms["propose"] + terms.get("refine", 0.0)
    cls = terms.get("prob", reg * 0.0)
    return {"reg": reg, "cls": cls, "counts": {"reg": points, "cls": rows if "prob" in terms else 0}}


class RefiningDecoder(nn.Module):
    """HPNet's two stages for f steps, one sub-decoder of the bank at stage ``refine``.

    Owns the heads built for f steps (names and layouts as the backbone's): ``traj_propose`` (D -> f·2),
    ``proposal_to_anchor`` (f·2 -> D), ``traj_refine`` (D -> f·2) and, with ``probabilities``,
    ``prob_decoder`` (D -> 1). The refinement's attentions and edge embeddings are the backbone's, handed
    in the call (shared by every horizon, not owned).

    ``forward(m_embs [N·H·K, D], data, scene, t_embs [N·H, D], l_embs [M, D], backbone)`` ->
    ``(traj_propose, traj_output[, prob])``, [N, H, K, f, 2] in the input frame ([N, H, K] probabilities),
    the form of HPNet's own output.
    """

    def __init__(self, dim: int, horizon: int, probabilities: bool) -> None:
        super().__init__()
        if horizon < 2:
            raise ValueError(f"RefiningDecoder: horizon {horizon}: the refinement's anchor needs 2 steps or more")
        self.traj_propose = TwoLayerMLP(dim, dim, horizon * 2)
        self.proposal_to_anchor = TwoLayerMLP(horizon * 2, dim, dim)
        self.traj_refine = TwoLayerMLP(dim, dim, horizon * 2)
        self.prob_decoder = TwoLayerMLP(dim, dim, 1) if probabilities else None

    def forward(self, m_embs: Tensor, data, scene, t_embs: Tensor, l_embs: Tensor, backbone: nn.Module):
        proposal = proposal_of(self.traj_propose(m_embs), scene)
        traj_output, prob = refine(backbone, data, scene, t_embs, l_embs, proposal, self.proposal_to_anchor,
                                   self.traj_refine, self.prob_decoder)
        return (proposal, traj_output) if prob is None else (proposal, traj_output, prob)


class HPNetAdapter:
    """Teaches fsn-plugin HPNet, this package's or an official checkout's (Argoverse and INTERACTION variants),
    at stage ``propose`` or ``refine``."""

    @hookimpl
    def fsn_spec(self, model, stage):
        backbone = model.Backbone
        refining = stage == "refine"
        probabilities = refining and hpnet_variant(model) == "argoverse"
        return AdapterSpec(latent_path=f"Backbone.m2m_s_attn_layers.{backbone.num_attn_layers - 1}",
                           decoder_path="Backbone.traj_propose",
                           feature_path="traj_propose.mlp.1" if refining else "mlp.1",
                           latent_dim=backbone.hidden_dim, future_steps=model.num_future_steps,
                           num_modes=model.num_modes, mode_scores="probs" if probabilities else "none",
                           stages=STAGES, agent_separable=not refining,
                           captures={"t_embs": "Backbone.a_emb_layer", "l_embs": "MapEncoder"} if refining else {})

    @hookimpl
    def fsn_latent(self, model, batch, captured):
        H, K, D = _shape(model)
        return captured.view(-1, H, K, D)[:, -1].mean(1)

    @hookimpl
    def fsn_kl_features(self, model, features):
        H, K, D = _shape(model)
        return features.view(-1, H * K, D)

    @hookimpl
    def fsn_decoder_call(self, model, batch, call, captured, stage):
        if stage != "refine":
            return None
        backbone = model.Backbone
        return DecoderCall(call.args, {"data": batch, "scene": scene_edges(backbone, batch),
                                       "t_embs": captured["t_embs"].reshape(-1, backbone.hidden_dim),
                                       "l_embs": captured["l_embs"], "backbone": backbone})

    @hookimpl
    def fsn_build_decoder(self, model, horizon, stage):
        D = model.Backbone.hidden_dim
        if stage == "refine":
            return RefiningDecoder(D, horizon, hpnet_variant(model) == "argoverse")
        return TwoLayerMLP(D, D, horizon * 2)

    @hookimpl
    def fsn_warm_start(self, model, decoder, horizon, stage):
        """At ``refine``: each head from the backbone's of that name, its leading part (the first f steps'
        output rows of ``traj_propose`` and ``traj_refine``, the first f steps' input columns of
        ``proposal_to_anchor``). At f = F the sub-decoder is the backbone's two stages."""
        if stage != "refine":
            return None
        source = model.Backbone.state_dict()
        for key, value in decoder.state_dict().items():
            full = source[key]
            value.copy_(full[tuple(slice(0, size) for size in value.shape)])
        return True

    @hookimpl
    def fsn_select_agents(self, model, call, index):
        H, K, _ = _shape(model)
        rows = (index[:, None] * (H * K) + torch.arange(H * K, device=index.device)).flatten()
        return DecoderCall((call.args[0][rows],), {})

    @hookimpl
    def fsn_select_output(self, model, output, index):
        return tuple(part[index] for part in output)

    @hookimpl
    def fsn_prediction(self, model, batch, output, index, stage):
        if stage == "refine":
            return _refined(model, output)
        traj = _global_proposal(model, batch, output, index)[:, -1]  # [n, K, f, 2] at the last historical step
        return Prediction(traj, traj.new_zeros(traj.shape[:2]), torch.full((len(index),), traj.shape[2],
                                                                            device=traj.device), scores="none")

    @hookimpl
    def fsn_backbone_prediction(self, model, batch, output):
        return _refined(model, output)

    @hookimpl
    def fsn_targets(self, model, batch):
        agent = batch["agent"]
        H = model.num_historical_steps
        n = agent["position"].shape[0]
        device = agent["position"].device
        scene = agent["batch"] if "batch" in agent else torch.zeros(n, dtype=torch.long, device=device)
        interaction = hpnet_variant(model) == "interaction"
        eval_mask = agent["category"] == 1 if interaction else _focal(batch, n, device)
        size = torch.stack([agent["length"], agent["width"]], -1) if interaction else None  # boxes for the CCR (m)
        valid = agent["visible_mask"]
        return Target(future=agent["position"][:, H:], valid=valid[:, H:].bool(), eval_mask=eval_mask, scene=scene,
                      heading=agent["heading"][:, H - 1], size=size, history=agent["position"][:, :H],
                      history_valid=valid[:, :H].bool())

    @hookimpl
    def fsn_loss(self, model, batch, output, index, horizon, stage):
        """HPNet's loss for f = ``horizon`` steps (:func:`fsn_hpnet.model.hpnet_terms`) on the modes HPNet
        trains: at ``propose`` its proposal term, at ``refine`` the proposal and refinement terms
        (``reg``) and, Argoverse, the probabilities' cross-entropy (``cls``). At f = F on all agents it is
        HPNet's own loss of that stage."""
        parts = output if stage == "refine" else (_global_proposal(model, batch, output, index),)
        return _loss_terms(*hpnet_terms(model, batch, parts, index, horizon))

    @hookimpl
    def fsn_backbone_loss(self, model, batch, output, horizon):
        return _loss_terms(*hpnet_terms(model, batch, output))

    @hookimpl
    def fsn_truncate_history(self, model, batch, steps):
        position = batch["agent"]["position"]
        H = model.num_historical_steps
        return truncate_history(batch, checked_history_steps(steps, position.shape[0], H, position.device), H,
                                hpnet_variant(model))

    @hookimpl
    def fsn_length_specific(self, model):
        """HPNet has no positional encoding: its history attentions read the step gap as an edge feature.
        The LayerNorms of those (both stages): the agent-history attention (t2m, t2n) and the historical
        prediction attention (m2m_h, n2n_h), and of the embeddings of their edges (step gaps)."""
        temporal = ("t2m_emb_layer", "m2m_h_emb_layer", "t2m_attn_layer", "m2m_h_attn_layers", "t2n_attn_layer",
                    "n2n_h_attn_layers")
        return [f"Backbone.{name}" for name, module in model.Backbone.named_modules()
                if isinstance(module, nn.LayerNorm) and name.split(".")[0] in temporal]

    @hookimpl
    def fsn_model_options(self):
        return dict(OPTIONS)

    @hookimpl
    def fsn_build_model(self, options, horizon):
        variant = options["variant"]
        hparams = {k: v for k, v in options.items() if k in DEFAULTS[variant] and k != "num_future_steps"}
        return HPNet(variant, **hparams, num_future_steps=horizon)

    @hookimpl
    def fsn_transform(self, scene, options):
        settings = {k: options[k] for k in TRANSFORM_KEYS if options.get(k) is not None}
        settings["num_future_steps"] = options["future_steps"]
        if options["variant"] == "interaction":
            return hpnet_interaction_transform(scene, {**settings, "lane_topology": options["lane_topology"]
                                                       if options["lane_topology"] != "auto" else "map"})
        return hpnet_argoverse_transform(scene, settings)

    @hookimpl
    def fsn_collate(self, samples):
        return Batch.from_data_list(samples)


@hookimpl
def fsn_register_adapters(register):
    register("hpnet", HPNetAdapter)
