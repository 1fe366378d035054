"""A tiny encoder-decoder whose decoder returns a dict (with a string in it), and its adapter: the subject of
the capture and check_adapter tests. Variants: a decoder called twice, a backbone catching ``Exception``."""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.types import AdapterSpec, DecoderCall, Prediction, Target

DIM, MODES, STEPS = 8, 3, 12


@dataclass
class TinyBatch:
    x: Tensor  # [N, 4]
    fut: Tensor  # [N, F, 2]

    def to(self, device):
        return replace(self, x=self.x.to(device), fut=self.fut.to(device))


def tiny_batch(n: int, seed: int = 0) -> TinyBatch:
    g = torch.Generator().manual_seed(seed)
    return TinyBatch(torch.randn(n, 4, generator=g), torch.randn(n, STEPS, 2, generator=g).cumsum(1))


class TinyDecoder(nn.Module):
    def __init__(self, steps: int = STEPS) -> None:
        super().__init__()
        self.steps = steps
        self.hidden = nn.Linear(DIM, MODES * DIM)
        self.traj = nn.Linear(DIM, steps * 2)
        self.logit = nn.Linear(DIM, 1)

    def forward(self, latent: Tensor) -> dict:
        h = torch.relu(self.hidden(latent)).view(len(latent), MODES, DIM)
        return {"traj": self.traj(h).view(len(latent), MODES, self.steps, 2), "logits": self.logit(h).squeeze(-1),
                "kind": "tiny"}


class TinyNet(nn.Module):
    """``forward(batch) -> dict``; ``on_latent`` (if set) runs between the encoder and the decoder."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(4, DIM), nn.LayerNorm(DIM))
        self.decoder = TinyDecoder()
        self.on_latent = None

    def forward(self, batch: TinyBatch) -> dict:
        latent = self.encoder(batch.x)
        if self.on_latent is not None:
            self.on_latent()
        return self.decoder(latent)


class TwiceNet(TinyNet):
    """Runs its decoder twice: on the latent, then on the latent plus one (the output of the second call)."""

    def forward(self, batch: TinyBatch) -> dict:
        latent = self.encoder(batch.x)
        self.decoder(latent)
        return self.decoder(latent + 1.0)


class CatchingNet(TinyNet):
    """Wraps its decoder call in ``except Exception`` (records whether that branch ran)."""

    caught = False

    def forward(self, batch: TinyBatch) -> dict:
        latent = self.encoder(batch.x)
        try:
            return self.decoder(latent)
        except Exception:
            self.caught = True
            raise


class TinyAdapter:
    repeated_calls = "error"

    @hookimpl
    def fsn_spec(self, model):
        return AdapterSpec(latent_path="encoder", decoder_path="decoder", feature_path="hidden", latent_dim=DIM,
                           future_steps=model.decoder.steps, num_modes=MODES, repeated_calls=self.repeated_calls)

    @hookimpl
    def fsn_build_decoder(self, model, horizon):
        return TinyDecoder(horizon)

    @hookimpl
    def fsn_select_agents(self, model, call, index):
        latent = call.kwargs["latent"] if "latent" in call.kwargs else call.args[0]
        return DecoderCall((latent[index],), {})

    @hookimpl
    def fsn_prediction(self, model, batch, output, index):
        traj = output["traj"]
        return Prediction(traj, output["logits"], torch.full((len(index),), traj.shape[2]))

    @hookimpl
    def fsn_targets(self, model, batch):
        n = len(batch.x)
        return Target(future=batch.fut, valid=torch.ones(n, STEPS, dtype=torch.bool),
                      eval_mask=torch.ones(n, dtype=torch.bool), scene=torch.arange(n))

    @hookimpl
    def fsn_loss(self, model, batch, output, index, horizon):
        err = (output["traj"] - batch.fut[index, None, :horizon]).square().sum(-1).mean((-1,))  # [n, K]
        best = err.argmin(1)
        return {"reg": err.min(1).values.mean(), "cls": nn.functional.cross_entropy(output["logits"], best)}
