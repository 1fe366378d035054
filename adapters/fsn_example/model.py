"""A small real encoder-decoder trajectory predictor: the demo's backbone and the adapter tutorial's subject.

Encoder: each agent's history (in its own frame) through an MLP, attention over its nearest lanes
(PointNet lane tokens), then a graph-attention layer over the agents of its scene; the result is the
latent [N, D]. Decoder: K learned mode queries on the latent give K trajectories of ``horizon`` steps
and K mode logits.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.nn import TransformerConv

POSITION_SCALE_M = 10.0  # inputs and outputs are in tens of metres inside the network


def mlp(*widths: int) -> nn.Sequential:
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
    return nn.Sequential(*layers)


class ExampleEncoder(nn.Module):
    """Agent history + nearby lanes + scene neighbours -> latent [N, D]."""

    def __init__(self, dim: int, history: int, heads: int, social_radius_m: float) -> None:
        super().__init__()
        self.social_radius_m = social_radius_m
        self.history = mlp(history * 5, dim, dim)
        self.lane_points = mlp(4, dim)
        self.lane_attr = nn.ModuleList(nn.Embedding(4, dim) for _ in range(3))  # code + 1: unknown, 0, 1, 2
        self.no_lane = nn.Parameter(torch.zeros(1, 1, dim))
        self.map_attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.social = TransformerConv(dim, dim // heads, heads=heads, edge_dim=4)
        self.norm = nn.LayerNorm(dim)

    def forward(self, batch) -> Tensor:
        hist = batch.hist / POSITION_SCALE_M  # [N, H, 2]
        valid = batch.hist_valid.unsqueeze(-1).float()
        step = torch.diff(hist, dim=1, prepend=hist[:, :1]) * valid
        h = self.history(torch.cat([hist * valid, step, valid], -1).flatten(1))  # [N, D]

        lanes = batch.lanes / POSITION_SCALE_M  # [N, L, P, 2]
        direction = torch.diff(lanes, dim=2, append=lanes[:, :, -1:])
        tokens = self.lane_points(torch.cat([lanes, direction], -1)).max(2).values  # [N, L, D]
        tokens = tokens + sum(embed(batch.lane_attr[..., i]) for i, embed in enumerate(self.lane_attr))
        keys = torch.cat([self.no_lane.expand(len(h), -1, -1), tokens], 1)
        ignore = torch.cat([torch.zeros_like(batch.lane_valid[:, :1]), ~batch.lane_valid], 1)
        context, _ = self.map_attention(h.unsqueeze(1), keys, keys, key_padding_mask=ignore)
        h = h + context.squeeze(1)

        edges, features = self._neighbours(batch)
        return self.norm(h + self.social(h, edges, features))

    def _neighbours(self, batch) -> tuple[Tensor, Tensor]:
        """Edges sender -> receiver between agents of one scene within the radius; features in the
        receiver's frame: relative position (tens of m) and cos/sin of the relative heading."""
        scene = batch.batch if getattr(batch, "batch", None) is not None else torch.zeros_like(batch.theta, dtype=torch.long)
        gap = batch.origin[None, :, :] - batch.origin[:, None, :]  # [recv, send, 2]
        near = (scene[:, None] == scene[None, :]) & (gap.norm(dim=-1) < self.social_radius_m)
        near.fill_diagonal_(False)
        receiver, sender = near.nonzero(as_tuple=True)
        c, s = torch.cos(batch.theta[receiver]), torch.sin(batch.theta[receiver])
        d = gap[receiver, sender]
        local = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1) / POSITION_SCALE_M
        turn = batch.theta[sender] - batch.theta[receiver]
        return torch.stack([sender, receiver]), torch.cat([local, torch.cos(turn)[:, None], torch.sin(turn)[:, None]], -1)


class MultiModalDecoder(nn.Module):
    """Latent [N, D] -> trajectories [N, K, horizon, 2] (agent frame, m) and mode logits [N, K].

    ``hidden`` holds the per-mode hidden feature [N, K, D] (the KL term's feature).
    """

    def __init__(self, dim: int, horizon: int, num_modes: int) -> None:
        super().__init__()
        self.horizon, self.num_modes = horizon, num_modes
        self.modes = nn.Parameter(torch.randn(num_modes, dim) * 0.1)
        self.hidden = mlp(dim, dim, dim)
        self.traj = nn.Linear(dim, horizon * 2)
        self.logit = nn.Linear(dim, 1)

    def forward(self, latent: Tensor) -> tuple[Tensor, Tensor]:
        hidden = self.hidden(latent.unsqueeze(1) + self.modes)  # [N, K, D]
        traj = self.traj(hidden).view(len(latent), self.num_modes, self.horizon, 2) * POSITION_SCALE_M
        return traj, self.logit(hidden).squeeze(-1)


class ExampleNet(nn.Module):
    """The example backbone: ``forward(batch) -> (traj [N, K, f, 2], logits [N, K])``.

    Args:
        dim: latent width D. heads: attention heads. history: observed steps. horizon: output steps f.
        num_modes: K. social_radius_m: neighbours closer than this interact.
    """

    def __init__(self, dim: int = 64, heads: int = 4, history: int = 20, horizon: int = 30, num_modes: int = 6,
                 social_radius_m: float = 50.0) -> None:
        super().__init__()
        self.dim, self.num_modes = dim, num_modes
        self.encoder = ExampleEncoder(dim, history, heads, social_radius_m)
        self.decoder = MultiModalDecoder(dim, horizon, num_modes)

    def forward(self, batch) -> tuple[Tensor, Tensor]:
        return self.decoder(latent=self.encoder(batch))
