"""The HPNet adapter (name ``hpnet``): FSN on HPNet's proposal stage, through hook contract v2. It serves
this package's HPNet and the authors' (an official checkout, :func:`fsn_hpnet.official.import_official`)
alike: both have the same module tree, and the adapter reads only their modules and hyper-parameters.

- Latent: the tokens of the last proposal-stage attention (``Backbone.m2m_s_attn_layers.<last>``),
  [N·H·K, D] (agent, historical step, mode); ``fsn_latent`` takes the last historical step and averages
  the K modes: [N, D].
- Decoder: ``Backbone.traj_propose`` (a per-token MLP, D -> F·2, so agent-separable); each sub-decoder
  of the bank is that head built for f steps (its output is laid out step by step, so the default warm
  start, the leading rows, reproduces the proposal's first f steps). The refinement stage (the offset
  head, ``proposal_to_anchor`` and the probability head, where F is hard-wired) is the backbone's own and
  not part of FSN's rows, as in the paper ("the propose stage only").
- The IT / IR baselines come from the model's forward: the refined trajectory at the last historical step
  (``fsn_backbone_prediction``), trained with HPNet's own loss (``fsn_backbone_loss``).
- Mode scores: the proposal stage has none (``mode_scores="none"``: uniform for FSN's rows); the Argoverse
  variant's baseline has the probabilities of its head.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from fsn_hpnet.model import (DEFAULTS, HPNet, TwoLayerMLP, future_targets, hpnet_loss, hpnet_variant, huber,
                             predict_mask, to_global, trained_modes)
from fsn_hpnet.transform import hpnet_argoverse_transform, hpnet_interaction_transform, truncate_history
from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.types import AdapterSpec, DecoderCall, Prediction, Target, checked_history_steps

OPTIONS = {"variant": "argoverse", "future_steps": 30, **{k: v for k, v in DEFAULTS["argoverse"].items()
                                                         if k != "num_future_steps"},
           "max_agents": None, "lane_topology": "auto"}
TRANSFORM_KEYS = ("num_historical_steps", "max_agents", "lane_topology")


def _shape(model: HPNet) -> tuple[int, int, int]:
    return model.num_historical_steps, model.num_modes, model.Backbone.hidden_dim


def _last_step(model: HPNet, data, index: Tensor) -> tuple[Tensor, Tensor]:
    """Position [n, 2] and heading [n] of agents ``index`` at the last historical step."""
    t = model.num_historical_steps - 1
    agent = data["agent"]
    return agent["position"][index, t], agent["heading"][index, t]


def _proposal(model: HPNet, output: Tensor, n: int) -> Tensor:
    """A sub-decoder's output [n·H·K, f·2] -> [n, H, K, f, 2] (frames of each agent and step)."""
    H, K, _ = _shape(model)
    return output.view(n, H, K, -1, 2)


def _focal(data, n: int, device) -> Tensor:
    """[N] bool: each scene's focal agent (``agent.agent_index`` is local to its scene)."""
    agent = data["agent"]
    local = torch.as_tensor(agent["agent_index"], device=device).view(-1)
    offsets = agent["ptr"][:-1].to(device) if "ptr" in agent else torch.zeros(1, dtype=torch.long, device=device)
    focal = torch.zeros(n, dtype=torch.bool, device=device)
    focal[local + offsets] = True
    return focal


class HPNetAdapter:
    """Teaches fsn-plugin HPNet, this package's or an official checkout's (Argoverse and INTERACTION variants)."""

    @hookimpl
    def fsn_spec(self, model):
        backbone = model.Backbone
        return AdapterSpec(latent_path=f"Backbone.m2m_s_attn_layers.{backbone.num_attn_layers - 1}",
                           decoder_path="Backbone.traj_propose", feature_path="mlp.1",
                           latent_dim=backbone.hidden_dim, future_steps=model.num_future_steps,
                           num_modes=model.num_modes, mode_scores="none", stages=("propose",))

    @hookimpl
    def fsn_latent(self, model, batch, captured):
        H, K, D = _shape(model)
        return captured.view(-1, H, K, D)[:, -1].mean(1)

    @hookimpl
    def fsn_kl_features(self, model, features):
        H, K, D = _shape(model)
        return features.view(-1, H * K, D)

    @hookimpl
    def fsn_build_decoder(self, model, horizon):
        D = model.Backbone.hidden_dim
        return TwoLayerMLP(D, D, horizon * 2)

    @hookimpl
    def fsn_select_agents(self, model, call, index):
        H, K, _ = _shape(model)
        rows = (index[:, None] * (H * K) + torch.arange(H * K, device=index.device)).flatten()
        return DecoderCall((call.args[0][rows],), {})

    @hookimpl
    def fsn_prediction(self, model, batch, output, index):
        local = _proposal(model, output, len(index))[:, -1]  # [n, K, f, 2] at the last historical step
        position, heading = _last_step(model, batch, index)
        traj = to_global(local, position[:, None].expand(-1, local.shape[1], 2), heading[:, None].expand(-1, local.shape[1]))
        return Prediction(traj, traj.new_zeros(traj.shape[:2]), torch.full((len(index),), traj.shape[2],
                                                                            device=traj.device), scores="none")

    @hookimpl
    def fsn_backbone_prediction(self, model, batch, output):
        refined = output[1][:, -1]  # [N, K, F, 2], the input's frame
        n = refined.shape[0]
        horizon = torch.full((n,), refined.shape[2], device=refined.device)
        if hpnet_variant(model) == "argoverse":
            return Prediction(refined, output[2][:, -1], horizon, scores="probs")
        return Prediction(refined, refined.new_zeros(n, refined.shape[1]), horizon, scores="none")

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
    def fsn_loss(self, model, batch, output, index, horizon):
        """HPNet's proposal loss for f = ``horizon`` steps: Huber on the mode HPNet trains (Argoverse: each
        (agent, historical step)'s best by the summed L2 of the proposal; INTERACTION: one per scene and step
        for its agents to predict among ``index``, the only agents trained there), at the steps HPNet
        trains (``num_visible_steps`` visible). At f = F on all agents it is HPNet's own ``propose`` term."""
        agent = batch["agent"]
        H = model.num_historical_steps
        proposal = _proposal(model, output, len(index))  # [n, H, K, f, 2], frames of (agent, step)
        position, heading = agent["position"][index, :H], agent["heading"][index, :H]
        K = proposal.shape[2]
        traj = to_global(proposal, position[:, :, None].expand(-1, -1, K, 2), heading[:, :, None].expand(-1, -1, K))
        target, mask = future_targets(agent["position"][index], agent["visible_mask"][index], H, model.num_future_steps)
        target, mask = target[:, :, :horizon], mask[:, :, :horizon]
        errors = (torch.norm(traj - target.unsqueeze(2), dim=-1) * mask.unsqueeze(2)).sum(-1)  # [n, H, K]
        kept, best = trained_modes(model, batch, errors, index)
        traj, target, mask = traj[kept], target[kept], mask[kept]
        keep = predict_mask(agent["visible_mask"][index[kept], :H], model.num_visible_steps)
        chosen = torch.take_along_dim(traj, best[..., None, None, None], 2).squeeze(2)  # [n, H, f, 2]
        points = mask[keep]
        zero = traj.sum() * 0.0
        if not bool(points.any()):
            return {"reg": zero, "cls": zero, "counts": {"reg": 0, "cls": 0}}
        return {"reg": huber(chosen[keep][points], target[keep][points]), "cls": zero,
                "counts": {"reg": points.sum(), "cls": 0}}

    @hookimpl
    def fsn_backbone_loss(self, model, batch, output, horizon):
        terms = hpnet_loss(model, batch, output)
        return {"reg": terms["propose"] + terms["refine"], "cls": terms.get("prob", terms["propose"] * 0.0)}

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
