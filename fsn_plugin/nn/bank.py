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
        features: the hidden feature captured inside the sub-decoder (agent dim as the adapter says).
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
    """

    def __init__(self, factory: Callable[[int], nn.Module], horizons: Sequence[int],
                 feature_path: str | None = None) -> None:
        super().__init__()
        self.horizons = tuple(sorted(horizons))
        self.decoders = nn.ModuleDict({str(f): factory(f) for f in self.horizons})
        self.feature_path = feature_path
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
        return RoutedGroup(horizon, index, output, recording["features"])

    def forward(self, horizon: Tensor, call: DecoderCall,
                select: Callable[[DecoderCall, Tensor], DecoderCall]) -> list[RoutedGroup]:
        """Route agents to sub-decoders; each chosen sub-decoder runs once, on its agents only.

        Args:
            horizon: [N] long, each agent's requested horizon.
            call: the decoder call of all N agents.
            select: ``select(call, index)`` cuts the call down to the agents ``index``.

        Returns:
            One :class:`RoutedGroup` per bank horizon that received agents, shortest first.
        """
        bank = self.route(horizon)
        groups = []
        for f in torch.unique(bank).tolist():
            index = torch.nonzero(bank == f).squeeze(1)
            groups.append(self.run(f, select(call, index) if index.numel() < bank.numel() else call, index))
        return groups
