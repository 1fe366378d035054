"""``rm``: random history truncation during training, the simple baseline FLN and LaKD compare with."""
from __future__ import annotations

from fsn_plugin.strategies.base import Harness, Strategy, Trained, backbone_predictor, backbone_step, check_min_length


class RandomMasking(Strategy):
    """``orig`` fine-tuned on histories cut to a random length (``rm.min_length``..H, one draw per sample and
    step) with the backbone's own loss."""

    name = "rm"
    section = "rm"
    defaults = {"min_length": 2}

    def check(self, harness: Harness) -> None:
        check_min_length(harness, "rm", self.options(harness)["min_length"])

    def train(self, harness: Harness, seed: int) -> Trained:
        view = harness.copy(harness.orig())
        harness.finetune(f"rm_s{seed}", seed, [view.model], rm_step(harness, view, self.options(harness)["min_length"]))
        return backbone_predictor(harness, view)


def rm_step(harness: Harness, view, low: int):
    """The backbone's own training step on histories cut to a random length in ``low``..H per sample."""
    return backbone_step(harness, view, lambda batch, samples: harness.random_lengths(view, batch, low, samples))
