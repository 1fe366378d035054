"""Retrofit FSN onto an existing model and add FSN's losses to a plain torch training loop.

    python examples/retrofit_and_train.py [--steps 20]

Uses the example backbone on a few generated scenes; swap in your model and its adapter name.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from torch_geometric.data import Batch

import fsn_plugin
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.synthetic import generate_dataset
from fsn_plugin.plugins import AdapterManager

HORIZONS = (5, 10, 15, 20, 25, 30)


def main(steps: int) -> None:
    torch.manual_seed(0)
    manager = AdapterManager("example")
    options = manager.hook.fsn_model_options()
    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(tmp, num_train=64, num_val=0, seed=1, workers=1)
        reader = Argoverse1Reader(Path(tmp) / "map_files")
        scenes = [reader.read_scene(f) for f in reader.files(Path(tmp) / "train" / "data")]
    samples = [manager.hook.fsn_transform(scene=s, options=options) for s in scenes]
    batches = [Batch.from_data_list(samples[i: i + 16]) for i in range(0, len(samples), 16)]

    model = manager.hook.fsn_build_model(options=options, horizon=30)  # "your" model, unchanged
    fsn = fsn_plugin.retrofit(model, adapter="example", horizons=HORIZONS)
    fsn.fsn.warm_start_bank()
    optimizer = torch.optim.AdamW(fsn.parameters(), lr=1e-3)
    for step in range(steps):
        batch = batches[step % len(batches)]
        # labels: the best horizon of each agent under the model's own predictions (Eq. 8)
        labels = fsn_plugin.batch_labels(fsn.fsn.backbone, batch, HORIZONS)
        with fsn.fsn.observe() as seen:  # your own forward and loss, as they are
            traj, logits = model(batch)
            own_loss = ((traj - batch.fut.unsqueeze(1)) ** 2).mean()
        terms = fsn.losses(batch, labels, captured=seen, apm_weight=1.0)
        loss = own_loss + terms["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 5 == 0 or step == steps - 1:
            print(f"step {step:3d}  own {own_loss.item():8.3f}  dd {terms['dd'].item():7.3f}  "
                  f"kl {terms['kl'].item():.4f}  apm {terms['apm'].item():.3f}")
    fsn.eval()
    with torch.no_grad():
        out = fsn(batches[0])  # adaptive: each agent at its APM horizon
        fixed = fsn(batches[0], horizon=10)
    print("adaptive horizons of the first 10 agents:", out.horizon[:10].tolist())
    print("fixed 10-step prediction:", tuple(fixed.prediction.traj[:, :, :10].shape))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20)
    main(parser.parse_args().steps)
