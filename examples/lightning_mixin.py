"""Add FSN's losses to an existing LightningModule's training_step without editing it.

    python examples/lightning_mixin.py [--steps 4]

Needs the ``lightning`` extra.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import lightning
import torch
from torch_geometric.loader import DataLoader

from fsn_example.model import ExampleNet
from fsn_example.plugin import OPTIONS
from fsn_example.transform import example_transform
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.synthetic import generate_dataset
from fsn_plugin.train import FSNTrainingMixin

HORIZONS = (5, 10, 15, 20, 25, 30)


class LitNet(ExampleNet, lightning.LightningModule):
    """Somebody's existing LightningModule."""

    def training_step(self, batch, batch_idx):
        traj, _ = self(batch)
        return ((traj - batch.fut.unsqueeze(1)) ** 2).mean()

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=1e-3)


class FSNLitNet(FSNTrainingMixin, LitNet):
    """The same module with FSN: the mixin wraps its training_step."""

    def __init__(self):
        super().__init__()
        self.attach_fsn("example", HORIZONS, lambda_kl=0.5)

    def fsn_labels(self, batch):  # here: every agent labelled 30 steps; the protocol computes real labels
        return torch.full((batch.num_nodes,), 30, device=batch.fut.device)

    def on_train_batch_end(self, outputs, batch, batch_idx):
        parts = {k: round(float(v), 4) for k, v in self.fsn_terms.items()}
        print(f"batch {batch_idx}: loss {float(outputs['loss']):.3f} = own + dd + 0.5 kl {parts}")


def main(steps: int) -> None:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(tmp, num_train=32, num_val=0, seed=2, workers=1)
        reader = Argoverse1Reader(Path(tmp) / "map_files")
        samples = [example_transform(reader.read_scene(f), OPTIONS) for f in reader.files(Path(tmp) / "train" / "data")]
    trainer = lightning.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(FSNLitNet(), DataLoader(samples, batch_size=8, shuffle=True))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=4)
    main(parser.parse_args().steps)
