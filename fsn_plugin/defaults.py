"""The default of every optional adapter hook, as one plugin.

Each :class:`~fsn_plugin.plugins.AdapterManager` registers a :class:`DefaultHooks` beside its adapter, its
implementations marked ``trylast``: an adapter's own implementation answers first, and one that returns
None (HPNet's ``fsn_warm_start`` at its proposal stage, say) falls through to the default here. The defaults
serve a backbone whose model output is its decoder's output, whose latent module outputs [N, D] and whose
decoder's output layer is laid out step by step (HiVT, the example). ``AdapterManager.implements(name)``
tells whether the adapter itself has a hook.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.types import DecoderCall, Prediction

if TYPE_CHECKING:
    from fsn_plugin.plugins import AdapterManager


class DefaultHooks:
    """The defaults, bound to the manager whose adapter they complete (its spec and required hooks)."""

    def __init__(self, manager: AdapterManager) -> None:
        self.manager = manager

    def _everyone(self, model: nn.Module, batch: Any) -> Tensor:
        agents = self.manager.hook.fsn_targets(model=model, batch=batch).scene
        return torch.arange(len(agents), device=agents.device)

    @hookimpl(trylast=True)
    def fsn_latent(self, model, batch, captured):
        """The latent module's output is the latent [N, D]."""
        return captured

    @hookimpl(trylast=True)
    def fsn_kl_features(self, model, features, stage):
        """The agent dimension ``AdapterSpec.feature_agent_dim`` moved to the front."""
        return features.movedim(self.manager.hook.fsn_spec(model=model, stage=stage).feature_agent_dim, 0)

    @hookimpl(trylast=True)
    def fsn_decoder_call(self, model, batch, call, captured, stage) -> DecoderCall:
        """Every sub-decoder gets the decoder's own call."""
        return call

    @hookimpl(trylast=True)
    def fsn_backbone_prediction(self, model, batch, output) -> Prediction:
        """The model's output is its decoder's: ``fsn_prediction`` of every agent."""
        return self.manager.hook.fsn_prediction(model=model, batch=batch, output=output,
                                                index=self._everyone(model, batch), stage=self.manager.stage)

    @hookimpl(trylast=True)
    def fsn_backbone_loss(self, model, batch, output, horizon):
        """The model's output is its decoder's: ``fsn_loss`` of every agent."""
        return self.manager.hook.fsn_loss(model=model, batch=batch, output=output, index=self._everyone(model, batch),
                                          horizon=horizon, stage=self.manager.stage)

    @hookimpl(trylast=True)
    @torch.no_grad()
    def fsn_warm_start(self, model, decoder, horizon, stage) -> bool:
        """Tensors of equal shape are copied from the backbone's decoder; an output layer with fewer rows takes
        the leading rows (its first steps when outputs are laid out step by step, as HiVT's and the example's
        are); other tensors keep their fresh initialisation."""
        path = self.manager.hook.fsn_spec(model=model, stage=stage).decoder_path
        source = model.get_submodule(path).state_dict()
        for key, value in decoder.state_dict().items():
            src = source.get(key)
            if src is None or src.dim() != value.dim():
                continue
            if src.shape == value.shape:
                value.copy_(src)
            elif value.dim() and src.shape[1:] == value.shape[1:] and src.shape[0] >= value.shape[0]:
                value.copy_(src[: value.shape[0]])
        return True
