"""Conformance checks for adapter authors: ``check_adapter(adapter, model, batch)``.

Run it in your adapter's tests on one real batch; each failed check says which hook broke its contract.
"""
from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from fsn_plugin.plugins import AdapterManager
from fsn_plugin.retrofit import Adapted
from fsn_plugin.types import AdapterSpec, Prediction, Target


def _close(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return a.shape == b.shape and torch.allclose(a, b, atol=1e-5, rtol=1e-5)
    return type(a) is type(b) and len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))


def check_adapter(adapter: str | Any, model: nn.Module, batch: Any) -> None:
    """Assert that ``adapter`` serves ``model`` on ``batch`` as the hook specifications say.

    ``model`` is put in eval mode (dropout off) for the comparisons. Raises AssertionError naming the
    hook at fault.
    """
    model.eval()
    adapted = Adapted(model, adapter if isinstance(adapter, AdapterManager) else AdapterManager(adapter))
    spec = adapted.spec
    assert isinstance(spec, AdapterSpec), "fsn_spec: must return an AdapterSpec"
    with torch.no_grad():
        own = model(copy.copy(batch))
        output, index = adapted.own_output(batch)
        latent, call = adapted.tap.captured()
        assert _close(own, output), "fsn_spec.decoder_path: re-running the captured decoder call must " \
                                    "reproduce the model's own output"
        n = len(index)
        assert latent.shape == (n, spec.latent_dim), f"fsn_spec.latent_path: latent must be [N, D=" \
                                                     f"{spec.latent_dim}], got {tuple(latent.shape)}"
        target = adapted.targets(batch)
        assert isinstance(target, Target) and target.future.shape == (n, spec.future_steps, 2), \
            f"fsn_targets: future must be [N={n}, F={spec.future_steps}, 2]"
        assert target.valid.shape == (n, spec.future_steps) and target.valid.dtype == torch.bool, "fsn_targets: valid"
        assert target.eval_mask.shape == (n,) and target.scene.shape == (n,), "fsn_targets: eval_mask / scene"
        pred = adapted.prediction(batch, output, index)
        assert isinstance(pred, Prediction) and pred.traj.shape == (n, spec.num_modes, spec.future_steps, 2), \
            f"fsn_prediction: traj must be [N, K={spec.num_modes}, F, 2], got {tuple(pred.traj.shape)}"
        assert pred.logits.shape == (n, spec.num_modes), "fsn_prediction: logits must be [N, K]"
        some = torch.arange(0, n, 2, device=latent.device)
        part = adapted.prediction(batch, adapted.tap.decoder(*adapted.select(call, some).args,
                                                              **adapted.select(call, some).kwargs), some)
        assert torch.allclose(part.traj, pred.traj[some], atol=1e-4), \
            "fsn_select_agents: the decoder on a selection must give those agents' rows of the full output"
        short = max(1, spec.future_steps // 3)
        decoder = adapted.build_decoder(short).to(latent.device).eval()
        shorter = adapted.prediction(batch, decoder(*call.args, **call.kwargs), index)
        assert shorter.traj.shape == (n, spec.num_modes, short, 2), \
            f"fsn_build_decoder: a decoder for {short} steps must predict {short} steps"
        decoder.get_submodule(spec.feature_path)
    terms = adapted.loss(batch, *adapted.own_output(batch), spec.future_steps)
    assert set(terms) >= {"reg", "cls"}, "fsn_loss: must return {'reg', 'cls'}"
    total = terms["reg"] + terms["cls"]
    assert total.dim() == 0 and torch.isfinite(total) and total.requires_grad, "fsn_loss: a finite scalar with grad"
    adapted.tap.remove()
