"""The backbone alone: ``orig`` (trained at F on full histories), ``it`` (one model per horizon) and the
equal-compute controls ``orig+ft`` / ``orig+ft<p>x`` (``orig`` fine-tuned with its own loss, p x as long)."""
from __future__ import annotations

import torch

from fsn_plugin.horizons import round_up
from fsn_plugin.strategies.base import Harness, Strategy, Trained, backbone_predictor, backbone_step


class Orig(Strategy):
    """The backbone as its authors train it: at F, on full histories (the shared model every strategy starts from)."""

    name = "orig"
    shared_only = True
    base = True

    def train(self, harness: Harness, seed: int) -> Trained:
        return backbone_predictor(harness, harness.orig())


class IT(Strategy):
    """IT (the paper's Isolated Training): one backbone per horizon of ``horizons.it``, each trained at it; a
    horizon is predicted by the model of the smallest trained horizon reaching it."""

    name = "it"
    shared_only = True

    def train(self, harness: Harness, seed: int) -> Trained:
        trained = sorted(set(harness.cfg["horizons"]["it"]) | {harness.F})
        views = {f: harness.backbone_at(f) for f in trained}
        horizons = harness.cfg["horizons"]["table"]
        serves = {f: [h for h in horizons if int(round_up(torch.tensor([h]), trained)[0]) == f] for f in trained}

        def predict(batch, length):
            return [(views[f].backbone_prediction(harness.truncate(views[f], batch, length)), serves[f])
                    for f in trained if serves[f]]
        return Trained(predict, harness.orig())

    def cost(self, harness: Harness) -> float:
        return float(harness.cfg["train"]["epochs"] * len(set(harness.cfg["horizons"]["it"]) | {harness.F}))


class Finetuned(Strategy):
    """The equal-compute control of a strategy of ``passes`` sample-passes per epoch: ``orig`` fine-tuned
    ``passes`` x ``compare.epochs`` epochs on full histories with its own loss, in the same data order."""

    def __init__(self, factor: int = 1) -> None:
        self.factor = factor
        self.name = control_name(factor)

    def passes(self, harness: Harness) -> int:
        return self.factor

    def train(self, harness: Harness, seed: int) -> Trained:
        view = harness.copy(harness.orig())
        harness.finetune(f"{self.name}_s{seed}", seed, [view.model], backbone_step(harness, view), repeat=self.factor)
        return backbone_predictor(harness, view)


def control_name(passes: int) -> str:
    """The name of the equal-compute control of a strategy with ``passes`` sample-passes per epoch."""
    return "orig+ft" if passes == 1 else f"orig+ft{passes}x"
