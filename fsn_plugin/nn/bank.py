"""The Dynamic Decoder: one sub-decoder per horizon, each agent routed to one of them (Sec. 3.5)."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from fsn_plugin import capture
from fsn_plugin.capture import Recording
from fsn_plugin.horizons import round_up
from fsn_plugin.types import DecoderCall


@dataclass
class RoutedGroup:
    """The agents one sub-decoder ran for.

    Attributes:
        horizon: the sub-decoder's horizon f (a bank entry).
        index: [n] long, the agents (rows of the batch) it ran for.
        output: the sub-decoder's output for them (the backbone's decoder output form).
        features: [n, ..., D] the hidden feature captured inside the sub-decoder, agents first.
    """

    horizon: int
    index: Tensor
    output: Any
    features: Tensor | None


class DynamicDecoderBank(nn.Module):
    """A bank of sub-decoders, ``decoders[str(f)]`` for each horizon f of ``horizons``.

    Args:
        factory: ``factory(f)`` builds the sub-decoder for f steps (an adapter hands the backbone's
            own decoder built for f steps).
        horizons: the bank's horizons, e.g. 5..30 or a coarse set 5, 10, ..., 30. A requested horizon
            rounds up to the next bank entry.
        feature_path: dotted name of the submodule inside each sub-decoder whose output is kept as
            the group's hidden feature (for the KL term), or None.
        layout: turns that output into [n, ..., D], agents first (default: as it is).
    """

    def __init__(self, factory: Callable[[int], nn.Module], horizons: Sequence[int],
                 feature_path: str | None = None, layout: Callable[[Tensor], Tensor] | None = None) -> None:
        super().__init__()
        self.horizons = tuple(sorted(horizons))
        self.decoders = nn.ModuleDict({str(f): factory(f) for f in self.horizons})
        self.feature_path, self.layout = feature_path, layout
        if feature_path:
            for f, decoder in self.decoders.items():
                try:
                    capture.install(decoder.get_submodule(feature_path))
                except AttributeError:
                    raise ValueError(f"fsn_spec.feature_path: the sub-decoder for {f} steps has no submodule "
                                     f"{feature_path!r}") from None

    def route(self, horizon: Tensor) -> Tensor:
        """[N] requested horizons -> [N] bank horizons (rounded up); errors outside 1..max."""
        return round_up(horizon, self.horizons, name="horizon")

    def run(self, horizon: int, call: DecoderCall, index: Tensor) -> RoutedGroup:
        """Run the sub-decoder of bank entry ``horizon`` on ``call``, whose agents are ``index`` [n]."""
        decoder = self.decoders[str(horizon)]
        if not self.feature_path:
            return RoutedGroup(horizon, index, decoder(*call.args, **call.kwargs), None)
        recording = Recording({"features": decoder.get_submodule(self.feature_path)}, owner="fsn_spec.feature_path")
        with recording.active():
            output = decoder(*call.args, **call.kwargs)
        features = recording["features"]
        return RoutedGroup(horizon, index, output, self.layout(features) if self.layout else features)

    def run_agents(self, horizon: int, call: DecoderCall, index: Tensor, n: int,
                   select: Callable[[DecoderCall, Tensor], DecoderCall],
                   select_output: Callable[[Any, Tensor], Any] | None = None) -> RoutedGroup:
        """Sub-decoder ``horizon`` for the agents ``index`` [m] of a call of ``n`` agents (see :meth:`forward`)."""
        if index.numel() == n:
            return self.run(horizon, call, index)
        if select_output is None:
            return self.run(horizon, select(call, index), index)
        full = self.run(horizon, call, torch.arange(n, device=index.device))
        return RoutedGroup(horizon, index, select_output(full.output, index),
                           None if full.features is None else full.features[index])

    def forward(self, horizon: Tensor, call: DecoderCall, select: Callable[[DecoderCall, Tensor], DecoderCall],
                select_output: Callable[[Any, Tensor], Any] | None = None) -> list[RoutedGroup]:
        """Route agents to sub-decoders; each chosen sub-decoder runs once.

        Args:
            horizon: [N] long, each agent's requested horizon.
            call: the decoder call of all N agents.
            select: ``select(call, index)`` cuts the call down to the agents ``index`` (an
                agent-separable decoder runs on its agents only).
            select_output: for a decoder that is not agent-separable, ``select_output(output, index)``
                cuts the output of its run on all N agents down to ``index``.

        Returns:
            One :class:`RoutedGroup` per bank horizon that received agents, shortest first.
        """
        bank = self.route(horizon)
        return [self.run_agents(f, call, torch.nonzero(bank == f).squeeze(1), len(bank), select, select_output)
                for f in torch.unique(bank).tolist()]
