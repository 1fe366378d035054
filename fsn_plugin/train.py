"""Add FSN's losses to a training step you already have, without editing it.

A LightningModule (or any class with ``training_step(batch, batch_idx)`` returning its loss):

    class FSNHiVT(FSNTrainingMixin, HiVT):
        def __init__(self, **hparams):
            super().__init__(**hparams)
            self.attach_fsn("hivt", horizons=range(5, 31), lambda_kl=0.5)

        def fsn_labels(self, batch):          # label horizons [N] of the batch's agents
            return batch.fsn_labels

A plain torch loop:

    fsn = retrofit(model, adapter="example", horizons=range(5, 31, 5))
    with fsn.fsn.observe() as seen:
        own_loss = my_loss(model(batch), batch)      # your forward, unchanged, runs once
    loss = own_loss + fsn.losses(batch, labels, captured=seen)["total"]
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from torch import Tensor

from fsn_plugin.retrofit import FlexiSteps


class FSNTrainingMixin:
    """Mixin that wraps ``training_step``: the host's own loss plus FSN's terms.

    The host's forward runs once, unchanged; the hooks record its latent and decoder call, and the
    FSN terms (DD with the backbone's own loss, λ·KL, optionally the APM loss) are computed from those.
    ``self.fsn_terms`` keeps the last step's parts: ``own`` and every key of
    :meth:`fsn_plugin.retrofit.FlexiSteps.losses`, with ``loss = own + total``.
    """

    fsn: FlexiSteps

    def attach_fsn(self, adapter: str | Any, horizons: Iterable[int], bank_horizons: Iterable[int] | None = None,
                   apm_hidden: int | None = None, **loss_options) -> FlexiSteps:
        """Create the FSN parts for ``self`` (a submodule ``fsn``); ``loss_options`` go to ``losses()``.

        Without ``apm_weight`` the APM (trained beforehand on the labels, as in the paper) is frozen, so
        that every trainable parameter gets a gradient (DDP requires it).
        """
        self.fsn = FlexiSteps(self, adapter, horizons, bank_horizons, apm_hidden)
        self.fsn.apm.requires_grad_(bool(loss_options.get("apm_weight")))
        self.fsn_loss_options = loss_options
        return self.fsn

    def fsn_labels(self, batch: Any) -> Tensor | None:
        """The batch's label horizons [N] (-1: none); override to read them from your batch. Default: none."""
        return None

    def training_step(self, batch: Any, *args, **kwargs):
        with self.fsn.observe() as seen:
            own = super().training_step(batch, *args, **kwargs)
        own_loss = own["loss"] if isinstance(own, dict) else own
        terms = self.fsn.losses(batch, self.fsn_labels(batch), captured=seen, **self.fsn_loss_options)
        self.fsn_terms = {"own": own_loss, **terms}
        loss = own_loss + terms["total"]
        return {**own, "loss": loss} if isinstance(own, dict) else loss
