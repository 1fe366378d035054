"""The Adaptive Prediction Module: a horizon classifier on the encoder latent (Sec. 3.4)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsn_plugin.horizons import horizon_index


class APMHead(nn.Module):
    """An MLP from the per-agent latent to logits over a horizon set.

    Args:
        latent_dim: D, the width of the latent.
        horizons: the horizon set (classes), e.g. 5..30.
        hidden: width of the hidden layer (default D).
        dropout: dropout after the hidden layer.

    Shapes:
        latent [N, D] -> logits [N, H].
    """

    def __init__(self, latent_dim: int, horizons: Sequence[int], hidden: int | None = None,
                 dropout: float = 0.1) -> None:
        super().__init__()
        self.horizons = tuple(horizons)
        self.hidden = hidden  # as given: None means the latent width
        hidden = hidden or latent_dim
        self.mlp = nn.Sequential(nn.Linear(latent_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                                 nn.Dropout(dropout), nn.Linear(hidden, len(self.horizons)))
        self.register_buffer("horizon_values", torch.tensor([float(f) for f in self.horizons]), persistent=False)

    def forward(self, latent: Tensor) -> Tensor:
        return self.mlp(latent)

    @torch.no_grad()
    def predict(self, latent: Tensor) -> Tensor:
        """[N] long: the horizon (in steps) of the largest logit for each agent; deterministic (no dropout)
        in training mode too, so routing by the APM during training is what inference will do."""
        logits = latent
        for layer in self.mlp:
            logits = logits if isinstance(layer, nn.Dropout) else layer(logits)
        return self.horizon_values.long()[logits.argmax(-1)]

    def loss(self, logits: Tensor, labels: Tensor) -> dict[str, Tensor]:
        """``L_APM = L_cls + L_reg`` (Eqs. 11-14).

        ``L_cls`` is the cross-entropy with the label horizon; ``L_reg`` the squared error of the
        expected horizon under the softmax (differentiable, unlike the argmax of Eq. 12), divided by the
        largest horizon F so both terms are O(1).

        Args:
            logits: [N, H] from :meth:`forward`.
            labels: [N] long label horizons (values of the horizon set); -1 marks agents without one.

        Returns:
            ``{"cls", "reg", "total"}`` scalars (0 when no agent has a label).
        """
        if logits.dim() != 2 or logits.shape[1] != len(self.horizons):
            raise ValueError(f"logits: expected [N, {len(self.horizons)}], got {tuple(logits.shape)}")
        if labels.shape != logits.shape[:1]:
            raise ValueError(f"labels: expected [{logits.shape[0]}], got {tuple(labels.shape)}")
        target = horizon_index(labels, self.horizons)
        keep = target >= 0
        if not bool(keep.any()):
            zero = logits.sum() * 0.0
            return {"cls": zero, "reg": zero, "total": zero}
        cls = F.cross_entropy(logits[keep], target[keep])
        expected = logits[keep].softmax(-1) @ self.horizon_values
        reg = ((expected - labels[keep].to(expected.dtype)) / self.horizons[-1]).square().mean()
        return {"cls": cls, "reg": reg, "total": cls + reg}
