"""HiVT (Zhou et al., CVPR 2022) on current PyTorch and PyTorch Geometric.

An implementation of "HiVT: Hierarchical Vector Transformer for Multi-Agent Motion Prediction" whose
module tree, state_dict keys and tensor shapes are those of the authors' code (Apache-2.0,
github.com/ZikangZhou/HiVT), so an official checkpoint loads with ``strict=True``. It differs from that
code only in how it computes, never in what: the local encoder runs all historical steps as one graph,
attention is a plain grouped softmax over edges, and the batch is never modified.

Shapes: N agents, T historical steps, F future steps, K modes, D embed_dim, L lane vectors.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.utils import scatter, softmax


def init_weights(module: nn.Module) -> None:
    """HiVT's initialisation: Xavier-uniform linear layers, unit LayerNorms, zero biases."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.MultiheadAttention):
        bound = math.sqrt(6.0 / (2 * module.embed_dim))
        nn.init.uniform_(module.in_proj_weight, -bound, bound)
        nn.init.zeros_(module.in_proj_bias)
        nn.init.xavier_uniform_(module.out_proj.weight)
        nn.init.zeros_(module.out_proj.bias)


def rotation_matrices(angles: Tensor) -> Tensor:
    """[N, 2, 2] matrices R with ``v @ R`` turning scene-frame row vectors into each agent's frame."""
    cos, sin = torch.cos(angles), torch.sin(angles)
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)


def frames_of(angles: Tensor) -> Tensor:
    """[N, 2] (cos, sin) of each agent's heading: the compact form of :func:`rotation_matrices`."""
    return torch.stack([torch.cos(angles), torch.sin(angles)], -1)


def rotate(vectors: Tensor, frames: Tensor) -> Tensor:
    """Scene-frame row vectors [E, 2] into the frames [E, 2] (cos, sin): ``v @ R``."""
    cos, sin = frames[:, 0], frames[:, 1]
    x, y = vectors[:, 0], vectors[:, 1]
    return torch.stack([x * cos + y * sin, y * cos - x * sin], -1)


def pick(values: Tensor, index: Tensor) -> Tensor:
    """``values[index]`` along dim 0 (index_select: its backward is much faster on CPU than indexing's)."""
    return values.index_select(0, index)


class SingleInputEmbedding(nn.Module):
    """Three Linear-LayerNorm(-ReLU) layers: [*, in_channel] -> [*, out_channel]."""

    def __init__(self, in_channel: int, out_channel: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(in_channel, out_channel), nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel))
        self.apply(init_weights)

    def forward(self, x: Tensor) -> Tensor:
        return self.embed(x)


class MultipleInputEmbedding(nn.Module):
    """One MLP per continuous input, summed with categorical embeddings, then a shared MLP."""

    def __init__(self, in_channels: list[int], out_channel: int) -> None:
        super().__init__()
        self.module_list = nn.ModuleList(
            nn.Sequential(nn.Linear(c, out_channel), nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
                          nn.Linear(out_channel, out_channel)) for c in in_channels)
        self.aggr_embed = nn.Sequential(nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
                                        nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel))
        self.apply(init_weights)

    def forward(self, continuous: list[Tensor], categorical: list[Tensor] | None = None) -> Tensor:
        total = sum(mlp(x) for mlp, x in zip(self.module_list, continuous))
        if categorical:
            total = total + sum(categorical)
        return self.aggr_embed(total)


def _feed_forward(dim: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim * 4), nn.ReLU(inplace=True), nn.Dropout(dropout),
                         nn.Linear(dim * 4, dim), nn.Dropout(dropout))


class GatedAttentionBlock(nn.Module):
    """Pre-norm attention from edge features to their target nodes with HiVT's gated update, then an MLP.

    Subclasses own the query, key and value projections (their names differ between HiVT's layers).
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.attn_drop = nn.Dropout(dropout)
        self.lin_self = nn.Linear(embed_dim, embed_dim)
        self.lin_ih = nn.Linear(embed_dim, embed_dim)
        self.lin_hh = nn.Linear(embed_dim, embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.proj_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.mlp = _feed_forward(embed_dim, dropout)

    def attend(self, node: Tensor, query: Tensor, key: Tensor, value: Tensor, target: Tensor) -> Tensor:
        """node [N, D] (normed) and its projected query [N, D]; key/value [E, D] per edge; target [E]
        -> updated [N, D]."""
        heads, width = self.num_heads, self.embed_dim // self.num_heads
        query = pick(query, target).view(-1, heads, width)
        alpha = (query * key.view(-1, heads, width)).sum(-1) / width ** 0.5  # [E, H]
        alpha = self.attn_drop(softmax(alpha, target, num_nodes=len(node)))
        gathered = scatter(value.view(-1, heads, width) * alpha.unsqueeze(-1), target, dim=0, dim_size=len(node),
                           reduce="sum").view(-1, self.embed_dim)
        gate = torch.sigmoid(self.lin_ih(gathered) + self.lin_hh(node))
        return self.proj_drop(self.out_proj(gathered + gate * (self.lin_self(node) - gathered)))

    def residual(self, x: Tensor, attention) -> Tensor:
        x = x + attention(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class AAEncoder(GatedAttentionBlock):
    """Agent-agent attention at every historical step, each agent in its own rotated frame."""

    def __init__(self, historical_steps: int, node_dim: int, edge_dim: int, embed_dim: int, num_heads: int = 8,
                 dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.historical_steps = historical_steps
        self.center_embed = SingleInputEmbedding(node_dim, embed_dim)
        self.nbr_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self.lin_q = nn.Linear(embed_dim, embed_dim)
        self.lin_k = nn.Linear(embed_dim, embed_dim)
        self.lin_v = nn.Linear(embed_dim, embed_dim)
        self.bos_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        nn.init.normal_(self.bos_token, mean=0.0, std=0.02)
        self.apply(init_weights)

    def forward(self, x: Tensor, bos_mask: Tensor, frames: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        """x [T, N, 2] displacements, bos_mask [T, N], frames [N, 2], edges over the T*N nodes
        (node t*N + i), edge_attr [E, 2] scene-frame offsets source - target -> [T, N, D]."""
        steps, n = x.shape[:2]
        frames = frames.repeat(steps, 1)  # [T*N, 2], agent i's frame at every step
        flat = x.reshape(-1, 2)
        center = self.center_embed(rotate(flat, frames)).view(steps, n, -1)
        center = torch.where(bos_mask.unsqueeze(-1), self.bos_token.unsqueeze(1), center).reshape(steps * n, -1)
        source, target = edge_index
        target_frames = pick(frames, target)
        neighbour = self.nbr_embed([rotate(pick(flat, source), target_frames), rotate(edge_attr, target_frames)])
        out = self.residual(center, lambda node: self.attend(node, self.lin_q(node), self.lin_k(neighbour),
                                                             self.lin_v(neighbour), target))
        return out.view(steps, n, -1)


class TemporalEncoderLayer(nn.Module):
    """A pre-norm transformer layer over the time axis ([T+1, N, D])."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dim, num_heads, dropout=dropout)
        self.linear1 = nn.Linear(embed_dim, embed_dim * 4)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(embed_dim * 4, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, attn_mask: Tensor) -> Tensor:
        h = self.norm1(x)
        x = x + self.dropout1(self.self_attn(h, h, h, attn_mask=attn_mask, need_weights=False)[0])
        return x + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x))))))


class TransformerStack(nn.Module):
    """``layers`` then a final ``norm`` (the keys of ``nn.TransformerEncoder``)."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float, num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(TemporalEncoderLayer(embed_dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(embed_dim)

    def forward(self, x: Tensor, attn_mask: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, attn_mask)
        return self.norm(x)


class TemporalEncoder(nn.Module):
    """A causal transformer over each agent's T step embeddings plus a learned CLS token -> [N, D]."""

    def __init__(self, historical_steps: int, embed_dim: int, num_heads: int = 8, num_layers: int = 4,
                 dropout: float = 0.1) -> None:
        super().__init__()
        self.transformer_encoder = TransformerStack(embed_dim, num_heads, dropout, num_layers)
        self.padding_token = nn.Parameter(torch.empty(historical_steps, 1, embed_dim))
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.empty(historical_steps + 1, 1, embed_dim))
        causal = torch.ones(historical_steps + 1, historical_steps + 1).tril().bool()
        self.register_buffer("attn_mask", torch.zeros(causal.shape).masked_fill(~causal, float("-inf")))
        for token in (self.padding_token, self.cls_token, self.pos_embed):
            nn.init.normal_(token, mean=0.0, std=0.02)
        self.apply(init_weights)

    def forward(self, x: Tensor, padding_mask: Tensor) -> Tensor:
        """x [T, N, D], padding_mask [N, T] -> [N, D] (the CLS token's output)."""
        x = torch.where(padding_mask.t().unsqueeze(-1), self.padding_token, x)
        x = torch.cat([x, self.cls_token.expand(-1, x.shape[1], -1)], 0) + self.pos_embed
        return self.transformer_encoder(x, self.attn_mask)[-1]


class ALEncoder(GatedAttentionBlock):
    """Agent-lane attention: each agent reads the lane vectors near it, in its own frame."""

    def __init__(self, node_dim: int, edge_dim: int, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.lane_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self.lin_q = nn.Linear(embed_dim, embed_dim)
        self.lin_k = nn.Linear(embed_dim, embed_dim)
        self.lin_v = nn.Linear(embed_dim, embed_dim)
        self.is_intersection_embed = nn.Parameter(torch.empty(2, embed_dim))
        self.turn_direction_embed = nn.Parameter(torch.empty(3, embed_dim))
        self.traffic_control_embed = nn.Parameter(torch.empty(2, embed_dim))
        for table in (self.is_intersection_embed, self.turn_direction_embed, self.traffic_control_embed):
            nn.init.normal_(table, mean=0.0, std=0.02)
        self.apply(init_weights)

    def forward(self, lane_vectors: Tensor, actor: Tensor, edge_index: Tensor, edge_attr: Tensor,
                is_intersections: Tensor, turn_directions: Tensor, traffic_controls: Tensor,
                frames: Tensor) -> Tensor:
        """lane_vectors [L, 2], actor [N, D], lane -> actor edges [2, E] with offsets [E, 2], frames [N, 2]
        -> [N, D]."""
        lane, target = edge_index
        frames = pick(frames, target)
        embedded = self.lane_embed(
            [rotate(pick(lane_vectors, lane), frames), rotate(edge_attr, frames)],
            [pick(self.is_intersection_embed, pick(is_intersections.long(), lane)),
             pick(self.turn_direction_embed, pick(turn_directions.long(), lane)),
             pick(self.traffic_control_embed, pick(traffic_controls.long(), lane))])
        return self.residual(actor, lambda node: self.attend(node, self.lin_q(node), self.lin_k(embedded),
                                                             self.lin_v(embedded), target))


class LocalEncoder(nn.Module):
    """Agent-agent attention per step, the temporal transformer, then agent-lane attention -> [N, D]."""

    def __init__(self, historical_steps: int, node_dim: int, edge_dim: int, embed_dim: int, num_heads: int = 8,
                 dropout: float = 0.1, num_temporal_layers: int = 4, local_radius: float = 50) -> None:
        super().__init__()
        self.historical_steps, self.local_radius = historical_steps, local_radius
        self.aa_encoder = AAEncoder(historical_steps, node_dim, edge_dim, embed_dim, num_heads, dropout)
        self.temporal_encoder = TemporalEncoder(historical_steps, embed_dim, num_heads, num_temporal_layers, dropout)
        self.al_encoder = ALEncoder(node_dim, edge_dim, embed_dim, num_heads, dropout)

    def step_edges(self, data, padding: Tensor) -> tuple[Tensor, Tensor]:
        """Edges of the T*N step graph: agents seen at step t, within the local radius at t."""
        steps, n = self.historical_steps, data.num_nodes
        source, target = data.edge_index
        offsets = data.positions[source, :steps] - data.positions[target, :steps]  # [E, T, 2]
        seen = ~padding[:, :steps]
        keep = seen[source] & seen[target] & (offsets.norm(dim=-1) < self.local_radius)  # [E, T]
        edge, step = keep.nonzero(as_tuple=True)
        graph = torch.stack([step * n + source[edge], step * n + target[edge]])
        return graph, offsets[edge, step]

    def forward(self, data, frames: Tensor) -> Tensor:
        padding = data.padding_mask
        graph, offsets = self.step_edges(data, padding)
        x = data.x[:, : self.historical_steps].transpose(0, 1)  # [T, N, 2]
        steps = self.aa_encoder(x, data.bos_mask.t(), frames, graph, offsets)
        out = self.temporal_encoder(steps, padding[:, : self.historical_steps])
        near = data.lane_actor_vectors.norm(dim=-1) < self.local_radius
        return self.al_encoder(data.lane_vectors, out, data.lane_actor_index[:, near], data.lane_actor_vectors[near],
                               data.is_intersections, data.turn_directions, data.traffic_controls, frames)


class GlobalInteractorLayer(GatedAttentionBlock):
    """Agent-agent attention at the last observed step with relative-pose edge features."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.lin_q_node = nn.Linear(embed_dim, embed_dim)
        self.lin_k_node = nn.Linear(embed_dim, embed_dim)
        self.lin_k_edge = nn.Linear(embed_dim, embed_dim)
        self.lin_v_node = nn.Linear(embed_dim, embed_dim)
        self.lin_v_edge = nn.Linear(embed_dim, embed_dim)

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        source, target = edge_index

        def attention(node):
            key = pick(self.lin_k_node(node), source) + self.lin_k_edge(edge_attr)
            value = pick(self.lin_v_node(node), source) + self.lin_v_edge(edge_attr)
            return self.attend(node, self.lin_q_node(node), key, value, target)
        return self.residual(x, attention)


class GlobalInteractor(nn.Module):
    """Scene-level interaction of the local embeddings; ``norm``'s output [N, D] is the mode-agnostic
    latent, ``multihead_proj`` spreads it over K modes -> [K, N, D]."""

    def __init__(self, historical_steps: int, embed_dim: int, edge_dim: int, num_modes: int = 6, num_heads: int = 8,
                 num_layers: int = 3, dropout: float = 0.1, rotate: bool = True) -> None:
        super().__init__()
        self.historical_steps, self.embed_dim, self.num_modes = historical_steps, embed_dim, num_modes
        self.rel_embed = MultipleInputEmbedding([edge_dim, edge_dim], embed_dim) if rotate else \
            SingleInputEmbedding(edge_dim, embed_dim)
        self.global_interactor_layers = nn.ModuleList(
            GlobalInteractorLayer(embed_dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(embed_dim)
        self.multihead_proj = nn.Linear(embed_dim, num_modes * embed_dim)
        self.apply(init_weights)

    def forward(self, data, local_embed: Tensor, frames: Tensor | None) -> Tensor:
        now = self.historical_steps - 1
        source, target = data.edge_index
        seen = ~data.padding_mask[:, now]
        keep = seen[source] & seen[target]
        source, target = source[keep], target[keep]
        offset = data.positions[source, now] - data.positions[target, now]
        if frames is None:
            relative = self.rel_embed(offset)
        else:
            turn = data.rotate_angles[source] - data.rotate_angles[target]
            relative = self.rel_embed([rotate(offset, frames[target]),
                                       torch.stack([torch.cos(turn), torch.sin(turn)], -1)])
        x = local_embed
        for layer in self.global_interactor_layers:
            x = layer(x, torch.stack([source, target]), relative)
        x = self.norm(x)
        return self.multihead_proj(x).view(-1, self.num_modes, self.embed_dim).transpose(0, 1)


class MLPDecoder(nn.Module):
    """(local [N, D], global [K, N, D]) -> Laplace location and scale [K, N, F, 4] and mode logits [N, K].

    ``aggr_embed``'s output [K, N, D] is the hidden feature the FSN KL term distils.
    """

    def __init__(self, local_channels: int, global_channels: int, future_steps: int, num_modes: int,
                 uncertain: bool = True, min_scale: float = 1e-3) -> None:
        super().__init__()
        self.input_size, self.hidden_size = global_channels, local_channels
        self.future_steps, self.num_modes, self.uncertain, self.min_scale = future_steps, num_modes, uncertain, min_scale
        hidden = local_channels
        self.aggr_embed = nn.Sequential(nn.Linear(global_channels + hidden, hidden), nn.LayerNorm(hidden),
                                        nn.ReLU(inplace=True))
        self.loc = nn.Sequential(nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, future_steps * 2))
        if uncertain:
            self.scale = nn.Sequential(nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                       nn.Linear(hidden, future_steps * 2))
        self.pi = nn.Sequential(nn.Linear(hidden + global_channels, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                nn.Linear(hidden, 1))
        self.apply(init_weights)

    def forward(self, local_embed: Tensor, global_embed: Tensor) -> tuple[Tensor, Tensor]:
        local = local_embed.expand(self.num_modes, *local_embed.shape)
        pi = self.pi(torch.cat([local, global_embed], -1)).squeeze(-1).t()
        hidden = self.aggr_embed(torch.cat([global_embed, local], -1))
        loc = self.loc(hidden).view(self.num_modes, -1, self.future_steps, 2)
        if not self.uncertain:
            return loc, pi
        scale = F.elu(self.scale(hidden), alpha=1.0).view(self.num_modes, -1, self.future_steps, 2) + 1.0
        return torch.cat([loc, scale + self.min_scale], -1), pi


class HiVT(nn.Module):
    """HiVT: ``forward(batch) -> (y_hat [K, N, F, 4], pi [N, K])``.

    ``y_hat[..., :2]`` are positions relative to each agent's last observed position in its rotated
    frame, ``y_hat[..., 2:]`` Laplace scales. Arguments as the authors' ``HiVT`` (embed 64: HiVT-64).
    """

    def __init__(self, historical_steps: int = 20, future_steps: int = 30, num_modes: int = 6, rotate: bool = True,
                 node_dim: int = 2, edge_dim: int = 2, embed_dim: int = 64, num_heads: int = 8, dropout: float = 0.1,
                 num_temporal_layers: int = 4, num_global_layers: int = 3, local_radius: float = 50,
                 **unused) -> None:
        super().__init__()
        self.historical_steps, self.future_steps, self.num_modes, self.rotate = \
            historical_steps, future_steps, num_modes, rotate
        self.embed_dim = embed_dim
        self.local_encoder = LocalEncoder(historical_steps, node_dim, edge_dim, embed_dim, num_heads, dropout,
                                          num_temporal_layers, local_radius)
        self.global_interactor = GlobalInteractor(historical_steps, embed_dim, edge_dim, num_modes, num_heads,
                                                  num_global_layers, dropout, rotate)
        self.decoder = MLPDecoder(embed_dim, embed_dim, future_steps, num_modes, uncertain=True)

    def forward(self, data) -> tuple[Tensor, Tensor]:
        angles = data.rotate_angles if self.rotate else torch.zeros_like(data.rotate_angles)
        frames = frames_of(angles)
        local_embed = self.local_encoder(data, frames)
        global_embed = self.global_interactor(data, local_embed, frames if self.rotate else None)
        return self.decoder(local_embed=local_embed, global_embed=global_embed)


# the type of each architecture hyper-parameter of HiVT (a checkpoint's are checked before building)
HPARAM_KINDS = {"historical_steps": int, "future_steps": int, "num_modes": int, "rotate": bool, "node_dim": int,
                "edge_dim": int, "embed_dim": int, "num_heads": int, "dropout": float, "num_temporal_layers": int,
                "num_global_layers": int, "local_radius": float}


_KIND_WORDS = {int: "a positive integer", float: "a non-negative number", bool: "true or false"}


def _bad_hparam(value, kind: type) -> bool:
    if kind is bool:
        return not isinstance(value, bool)
    if isinstance(value, bool) or not isinstance(value, (int, float) if kind is float else int):
        return True
    return value < 1 if kind is int else not 0 <= value < math.inf


def load_hivt_checkpoint(path, map_location="cpu", **overrides) -> HiVT:
    """A :class:`HiVT` with the weights of a checkpoint of the authors' code or of this one.

    Reads ``torch.load(path, weights_only=True)``: a Lightning checkpoint (``state_dict`` and
    ``hyper_parameters``, e.g. ``HiVT-64/checkpoints/epoch=63-step=411903.ckpt``) or a bare state_dict;
    the architecture comes from the checkpoint's hyper-parameters, then ``overrides``, and the weights
    load with ``strict=True``.
    """
    from fsn_plugin.io import CheckpointError, load_checkpoint

    saved = load_checkpoint(path, map_location)
    state = saved.get("state_dict", saved) if isinstance(saved, dict) else None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: holds no state_dict")
    hparams = saved.get("hyper_parameters", {}) if "state_dict" in saved else {}
    if not isinstance(hparams, dict):
        raise CheckpointError(f"{path}: hyper_parameters is a {type(hparams).__name__}, not a mapping")
    hparams = dict(hparams)
    if "embed_dim" not in hparams and "decoder.loc.0.weight" in state:
        hparams["embed_dim"] = state["decoder.loc.0.weight"].shape[0]
    hparams.update(overrides)
    bad = next((key for key, kind in HPARAM_KINDS.items() if key in hparams and _bad_hparam(hparams[key], kind)), None)
    if bad:
        raise CheckpointError(f"{path}: hyper_parameters[{bad!r}] = {hparams[bad]!r} is not "
                              f"{_KIND_WORDS[HPARAM_KINDS[bad]]}")
    if hparams.get("embed_dim", 64) % hparams.get("num_heads", 8):
        raise CheckpointError(f"{path}: hyper_parameters embed_dim {hparams.get('embed_dim', 64)} is not a multiple "
                              f"of num_heads {hparams.get('num_heads', 8)}")
    model = HiVT(**hparams)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: not a HiVT state_dict ({str(error).splitlines()[0]})") from None
    return model
