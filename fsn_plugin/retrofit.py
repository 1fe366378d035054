"""Retrofit FSN onto a backbone without touching its source: forward hooks, an APM and a decoder bank.

    fsn = retrofit(model, adapter="hivt", horizons=range(5, 31))
    out = fsn(batch)                 # each agent at its APM horizon
    out = fsn(batch, horizon=10)     # every agent through sub-decoder 10 (Table 1's fixed rows)

The hooks sit on the two submodules the adapter names: a forward hook on the latent module records the
APM input, a forward pre-hook on the decoder records its call. They do nothing unless a
:class:`LatentTap` is capturing, so the model's own forward is unchanged.
"""
from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from fsn_plugin.nn import APMHead, DynamicDecoderBank, RoutedGroup, kl_distillation
from fsn_plugin.plugins import AdapterManager
from fsn_plugin.types import AdapterSpec, DecoderCall, Prediction

ROUTES = ("all", "label", "apm")


class _Stop(Exception):
    """Raised by the decoder pre-hook to end the backbone's forward once its decoder call is known."""


class LatentTap:
    """Hooks on a backbone that capture its latent [N, D] and its decoder call.

    Args:
        model: the backbone.
        spec: where the latent and the decoder are (:class:`~fsn_plugin.types.AdapterSpec`).
    """

    def __init__(self, model: nn.Module, spec: AdapterSpec) -> None:
        self.model = model
        self.decoder = model.get_submodule(spec.decoder_path)
        self.mode: str | None = None  # None: hooks idle; "observe": record; "stop": record, cut forward
        self.latent: Tensor | None = None
        self.call: DecoderCall | None = None
        self._handles = [
            model.get_submodule(spec.latent_path).register_forward_hook(self._on_latent),
            self.decoder.register_forward_pre_hook(self._on_decoder, with_kwargs=True),
        ]

    def _on_latent(self, module: nn.Module, args: tuple, output: Tensor) -> None:
        if self.mode:
            self.latent = output

    def _on_decoder(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if self.mode:
            self.call = DecoderCall(tuple(args), dict(kwargs))
            if self.mode == "stop":
                raise _Stop

    @contextlib.contextmanager
    def observe(self) -> Iterator[LatentTap]:
        """Record the latent and decoder call of whatever backbone forward runs inside (it runs whole)."""
        self.mode, self.latent, self.call = "observe", None, None
        try:
            yield self
        finally:
            self.mode = None

    def captured(self) -> tuple[Tensor, DecoderCall]:
        """The latent and decoder call recorded by the last forward."""
        if self.latent is None or self.call is None:
            raise RuntimeError("adapter: the backbone's forward did not run both the latent module and the "
                               "decoder named by fsn_spec")
        return self.latent, self.call

    def encode(self, batch: Any) -> tuple[Tensor, DecoderCall]:
        """Run the backbone up to its decoder; return the latent and the decoder call."""
        self.mode, self.latent, self.call = "stop", None, None
        try:
            self.model(batch if isinstance(batch, Tensor) else copy.copy(batch))  # a forward may edit its batch
        except _Stop:
            pass
        finally:
            self.mode = None
        return self.captured()

    def remove(self) -> None:
        """Detach the hooks."""
        for handle in self._handles:
            handle.remove()


class Adapted:
    """A backbone seen through its adapter: its tap and the adapter hooks bound to it.

    The protocol runs the IT and IR baselines through this, and :class:`FlexiSteps` its bank.
    """

    def __init__(self, model: nn.Module, adapter: str | Any | AdapterManager) -> None:
        self.model = model
        self.manager = adapter if isinstance(adapter, AdapterManager) else AdapterManager(adapter)
        self.spec: AdapterSpec = self.manager.hook.fsn_spec(model=model)
        self.tap = LatentTap(model, self.spec)

    def own_output(self, batch: Any) -> tuple[Any, Tensor]:
        """The backbone's own decoder output on ``batch`` and the agents [N] it covers."""
        latent, call = self.tap.encode(batch)
        output = self.tap.decoder(*call.args, **call.kwargs)
        return output, torch.arange(latent.shape[0], device=latent.device)

    def own_prediction(self, batch: Any) -> Prediction:
        """The backbone's own prediction of every agent (the IT / IR baselines)."""
        return self.prediction(batch, *self.own_output(batch))

    def prediction(self, batch: Any, output: Any, index: Tensor) -> Prediction:
        return self.manager.hook.fsn_prediction(model=self.model, batch=batch, output=output, index=index)

    def loss(self, batch: Any, output: Any, index: Tensor, horizon: int) -> dict[str, Tensor]:
        return self.manager.hook.fsn_loss(model=self.model, batch=batch, output=output, index=index,
                                          horizon=horizon)

    def select(self, call: DecoderCall, index: Tensor) -> DecoderCall:
        return self.manager.hook.fsn_select_agents(model=self.model, call=call, index=index)

    def targets(self, batch: Any):
        return self.manager.hook.fsn_targets(model=self.model, batch=batch)

    def build_decoder(self, horizon: int) -> nn.Module:
        return self.manager.hook.fsn_build_decoder(model=self.model, horizon=horizon)


@dataclass
class FSNOutput:
    """What :class:`FlexiSteps` returns for a batch.

    Attributes:
        prediction: every agent at its horizon, padded with NaN to F steps (target frame).
        horizon: [N] long, the horizon each agent was predicted for.
        groups: the sub-decoder runs (raw backbone outputs per horizon).
        latent: [N, D] the APM input.
        apm_logits: [N, H] the APM's logits over its horizon set.
    """

    prediction: Prediction
    horizon: Tensor
    groups: list[RoutedGroup]
    latent: Tensor
    apm_logits: Tensor


class FlexiSteps(nn.Module):
    """FSN's parts for one backbone: the APM, the Dynamic Decoder bank, and the hooks that feed them.

    The backbone is referenced (through ``adapted``), not owned as a submodule, so a backbone may own
    its FlexiSteps (the trainer mixin does) without a module cycle.

    Args:
        model: the backbone.
        adapter: an adapter name or object.
        horizons: the APM's classes and, by default, the bank's horizons.
        bank_horizons: the bank's horizons when they differ (a coarse bank, say).
        apm_hidden: width of the APM's hidden layer (default D).
    """

    def __init__(self, model: nn.Module, adapter: str | Any, horizons: Iterable[int],
                 bank_horizons: Iterable[int] | None = None, apm_hidden: int | None = None) -> None:
        super().__init__()
        adapted = Adapted(model, adapter)
        spec = adapted.spec
        horizons = tuple(sorted(horizons))
        bank_horizons = tuple(sorted(bank_horizons)) if bank_horizons is not None else horizons
        for name, values in (("horizons", horizons), ("bank_horizons", bank_horizons)):
            if not values or values[0] < 1 or values[-1] > spec.future_steps:
                raise ValueError(f"{name}: {values} must lie in 1..{spec.future_steps}, the backbone's horizon")
        self.adapted, self.spec = adapted, spec  # plain attributes: the backbone is referenced, not owned
        self.apm = APMHead(spec.latent_dim, horizons, hidden=apm_hidden)
        self.bank = DynamicDecoderBank(adapted.build_decoder, bank_horizons, spec.feature_path)

    @torch.no_grad()
    def warm_start_bank(self) -> None:
        """Start every sub-decoder from the backbone's own decoder.

        Tensors of the same shape are copied; an output layer with fewer rows (a shorter horizon) takes
        the leading rows, which are its first steps when outputs are laid out step by step (true of HiVT's
        and the example's decoders). Other tensors keep their fresh initialisation.
        """
        source = self.adapted.tap.decoder.state_dict()
        for decoder in self.bank.decoders.values():
            for key, value in decoder.state_dict().items():
                src = source.get(key)
                if src is None or src.dim() != value.dim():
                    continue
                if src.shape == value.shape:
                    value.copy_(src)
                elif value.dim() and src.shape[1:] == value.shape[1:] and src.shape[0] >= value.shape[0]:
                    value.copy_(src[: value.shape[0]])

    # ------------------------------------------------------------------ inference

    def forward(self, batch: Any, horizon: int | Tensor | None = None) -> FSNOutput:
        """Predict a batch: each agent at its APM horizon (``horizon=None``), at a fixed horizon (int), or
        at given per-agent horizons ([N] long)."""
        latent, call = self.adapted.tap.encode(batch)
        return self.decode(batch, latent, call, horizon)

    def requested(self, latent: Tensor, horizon: int | Tensor | None) -> Tensor:
        """[N] long horizons for a forward's ``horizon`` argument."""
        n = latent.shape[0]
        if horizon is None:
            return self.apm.predict(latent)
        if isinstance(horizon, int):
            return torch.full((n,), horizon, dtype=torch.long, device=latent.device)
        if horizon.shape != (n,):
            raise ValueError(f"horizon: expected an int or [{n}] tensor, got shape {tuple(horizon.shape)}")
        return horizon.to(latent.device, torch.long)

    def decode(self, batch: Any, latent: Tensor, call: DecoderCall, horizon: int | Tensor | None = None) -> FSNOutput:
        """The bank and APM on an already captured latent and decoder call."""
        requested = self.requested(latent, horizon)
        groups = self.bank(requested, call, self.adapted.select)
        return FSNOutput(self.assemble(batch, groups, requested), requested, groups, latent, self.apm(latent))

    def assemble(self, batch: Any, groups: Sequence[RoutedGroup], requested: Tensor) -> Prediction:
        """One padded prediction [N, K, F, 2] from the groups, cut to each agent's requested horizon."""
        n, steps = requested.shape[0], self.spec.future_steps
        traj = logits = None
        for group in groups:
            part = self.adapted.prediction(batch, group.output, group.index)
            if traj is None:
                traj = part.traj.new_full((n, part.traj.shape[1], steps, 2), float("nan"))
                logits = part.logits.new_zeros(n, part.logits.shape[1])
            traj[group.index, :, : part.traj.shape[2]] = part.traj
            logits[group.index] = part.logits
        past = torch.arange(steps, device=requested.device) >= requested[:, None]  # [N, F]
        return Prediction(traj.masked_fill(past[:, None, :, None], float("nan")), logits, requested)

    # ------------------------------------------------------------------ training

    def observe(self):
        """Context manager: record the latent and decoder call of the backbone forward run inside it."""
        return self.adapted.tap.observe()

    def losses(self, batch: Any, labels: Tensor | None, *, route: str = "all", lambda_kl: float = 0.5,
               temperature: float = 1.0, apm_weight: float = 0.0, captured: LatentTap | None = None
               ) -> dict[str, Tensor]:
        """The FSN training terms on a batch (Eq. 18 plus, optionally, the APM's own loss).

        Args:
            batch: the backbone's batch.
            labels: [N] long label horizons (-1: none), or None (no KL, label routing impossible).
            route: which sub-decoders train on each agent: ``all`` (every bank horizon, so each one
                learns every agent: Table 1's fixed rows need this), ``label`` (its label's) or ``apm``
                (the APM's choice, as at inference).
            lambda_kl: weight of the KL term. temperature: its softmax temperature.
            apm_weight: weight of ``L_APM`` (0 keeps a pre-trained APM out of the objective).
            captured: the tap of an :meth:`observe` block whose forward already ran (the mixin's case);
                by default the backbone is run up to its decoder here.

        Returns:
            ``{"reg", "cls", "dd", "kl", "apm", "total"}`` with ``dd = reg + cls`` (agent-weighted over
            the sub-decoders run) and ``total = dd + lambda_kl * kl + apm_weight * apm``.
        """
        if route not in ROUTES:
            raise ValueError(f"route: expected one of {ROUTES}, got {route!r}")
        latent, call = captured.captured() if captured is not None else self.adapted.tap.encode(batch)
        n = latent.shape[0]
        if labels is not None and labels.shape != (n,):
            raise ValueError(f"labels: expected [{n}] label horizons, got shape {tuple(labels.shape)}")
        if route == "label" and labels is None:
            raise ValueError("labels: route 'label' needs label horizons")
        everyone = torch.arange(n, device=latent.device)
        if route == "all":
            groups = [self.bank.run(f, call, everyone) for f in self.bank.horizons]
        else:
            wanted = self.apm.predict(latent) if route == "apm" else labels
            wanted = torch.where(wanted > 0, wanted, self.bank.horizons[-1])
            groups = self.bank(wanted, call, self.adapted.select)
        reg = cls = latent.new_zeros(())
        for group in groups:
            terms = self.adapted.loss(batch, group.output, group.index, group.horizon)
            share = len(group.index) / sum(len(g.index) for g in groups)
            reg, cls = reg + share * terms["reg"], cls + share * terms["cls"]
        kl = self._kl(call, groups, labels, temperature) if labels is not None and lambda_kl else latent.new_zeros(())
        apm = self.apm.loss(self.apm(latent), labels)["total"] if apm_weight and labels is not None \
            else latent.new_zeros(())
        total = reg + cls + lambda_kl * kl + apm_weight * apm
        return {"reg": reg, "cls": cls, "dd": reg + cls, "kl": kl, "apm": apm, "total": total}

    def _features(self, group: RoutedGroup, rows: Tensor) -> Tensor:
        """Hidden features of the group's agents at positions ``rows`` of its index, agents first."""
        dim = self.spec.feature_agent_dim
        return group.features.index_select(dim, rows).movedim(dim, 0)

    def _kl(self, call: DecoderCall, groups: Sequence[RoutedGroup], labels: Tensor, temperature: float) -> Tensor:
        """KL from each agent's best-scored (label) horizon's features to those of the horizon it ran at."""
        best = torch.where(labels > 0, self.bank.route(labels.clamp(min=1)), -1)
        ran = {g.horizon: g for g in groups if len(g.index) == len(labels)}  # groups that saw every agent
        total, count = labels.new_zeros((), dtype=torch.float32), 0
        for group in groups:
            teacher_h = best[group.index]
            for f in torch.unique(teacher_h).tolist():
                if f < 0 or f == group.horizon:
                    continue
                rows = torch.nonzero(teacher_h == f).squeeze(1)
                agents = group.index[rows]
                if f in ran:
                    teacher = self._features(ran[f], agents)
                else:
                    with torch.no_grad():
                        teacher = self._features(self.bank.run(f, self.adapted.select(call, agents), agents),
                                                 torch.arange(len(agents), device=agents.device))
                student = self._features(group, rows)
                total = total + kl_distillation(student, teacher, temperature) * len(rows)
                count += len(rows)
        return total / max(count, 1)


class FSNModel(nn.Module):
    """A backbone with FSN attached: ``fsn(batch, horizon=None)`` -> :class:`FSNOutput`."""

    def __init__(self, backbone: nn.Module, flexisteps: FlexiSteps) -> None:
        super().__init__()
        self.backbone = backbone
        self.fsn = flexisteps

    def forward(self, batch: Any, horizon: int | Tensor | None = None) -> FSNOutput:
        return self.fsn(batch, horizon)

    def losses(self, batch: Any, labels: Tensor | None, **options) -> dict[str, Tensor]:
        """See :meth:`FlexiSteps.losses`."""
        return self.fsn.losses(batch, labels, **options)


def retrofit(model: nn.Module, adapter: str | Any, horizons: Iterable[int] = range(5, 31),
             bank_horizons: Iterable[int] | None = None, apm_hidden: int | None = None) -> FSNModel:
    """Attach FSN to ``model`` (left unchanged) through ``adapter`` (a registered name or an object).

    Returns:
        An :class:`FSNModel` whose ``backbone`` is ``model`` and whose ``fsn`` holds the APM and bank.
    """
    return FSNModel(model, FlexiSteps(model, adapter, horizons, bank_horizons, apm_hidden))
