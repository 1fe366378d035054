"""Regenerate ``tests/fixtures/official_hivt.pt`` from an official HiVT checkout (ZikangZhou/HiVT).

    FSN_HIVT_REPO=/path/to/HiVT python tools/make_official_fixtures.py [--shared ../shared/data]

The official pipeline end to end on the first real Argoverse 1 val sequences of the shared sample: its
``process_argoverse`` (on the shared lane centerlines, through the stand-in map of ``tests/test_hivt.py``'s
rule), its HiVT (HiVT-16, seeded and perturbed to a trained model's weight scale), its predictions turned back
into the city frame, and its training loss (HiVT's ``training_step`` arithmetic, dropout off) with the
gradient of every parameter. ``tests/test_official_fixtures.py`` checks this project's reader, transform,
model and adapter against the file on every run, without the checkout. The file holds weights, sequence ids
and model outputs only, never the data.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch_geometric.data import Batch

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "official_hivt.pt"
SEQUENCES = 4
SIZE = {"embed_dim": 16, "num_heads": 2}


def perturbed(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Every parameter moved by seeded Gaussian noise: std 0.05 plus half the parameter's own spread."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            spread = parameter.std() if parameter.numel() > 1 else torch.tensor(0.0)
            parameter.add_(torch.randn(parameter.shape, generator=generator) * (0.05 + 0.5 * spread))
    return model


def to_city(local: torch.Tensor, batch) -> torch.Tensor:
    """Official outputs [K, N, F, 2] (each agent's rotated frame, from its last observed position) -> [N, K, F, 2]
    in the city frame (m)."""
    cos, sin = torch.cos(batch.rotate_angles), torch.sin(batch.rotate_angles)
    agent = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # v_agent = v_av @ R
    av = torch.einsum("knfj,nij->nkfi", local.double(), agent.double()) + batch.positions[:, 19, None, None].double()
    theta = batch.theta[batch.batch].double()
    scene = torch.stack([torch.stack([torch.cos(theta), -torch.sin(theta)], -1),
                         torch.stack([torch.sin(theta), torch.cos(theta)], -1)], -2)
    return torch.einsum("nkfj,nij->nkfi", av, scene) + batch.origin[batch.batch].double()[:, None, None]


def official_loss(model, batch) -> torch.Tensor:
    """The arithmetic of the official ``HiVT.training_step`` (its loss modules) on ``batch``."""
    y_hat, pi = model(batch)  # rotates batch.y into the agents' frames, as in training
    reg_mask = ~batch.padding_mask[:, 20:]
    valid_steps = reg_mask.sum(-1)
    cls_mask = valid_steps > 0
    l2 = (torch.norm(y_hat[..., :2] - batch.y, p=2, dim=-1) * reg_mask).sum(-1)
    best = l2.argmin(0)
    y_hat_best = y_hat[best, torch.arange(batch.num_nodes)]
    reg = model.reg_loss(y_hat_best[reg_mask], batch.y[reg_mask])
    soft = F.softmax(-l2[:, cls_mask] / valid_steps[cls_mask], dim=0).t().detach()
    return reg + model.cls_loss(pi[cls_mask], soft)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", default=os.environ.get("FSN_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    repo = os.environ.get("FSN_HIVT_REPO")
    if not repo:
        sys.exit("set FSN_HIVT_REPO to an official HiVT checkout")
    sys.path.insert(0, str(REPO / "tests"))
    from fsn_hivt.official import import_official, official_hparams
    from fsn_plugin.data.argoverse1 import Argoverse1Reader
    from test_hivt import CenterlineMap

    official = import_official(repo)
    maps = Path(args.shared) / "argoverse1" / "map_centerlines"
    files = Argoverse1Reader(maps).files(Path(args.shared) / "argoverse1" / "forecasting" / "val" / "data")[:SEQUENCES]
    samples = [official.process_argoverse("val", str(path), CenterlineMap(maps), 50) for path in files]
    batch = Batch.from_data_list([official.TemporalData(**sample) for sample in samples])
    torch.manual_seed(0)
    model = perturbed(official.HiVT(**official_hparams(**SIZE))).eval()
    with torch.no_grad():
        y_hat, pi = model(batch.clone())
    loss = official_loss(model, batch.clone())
    loss.backward()
    fixture = {"hparams": {**SIZE, "local_radius": 50.0}, "files": [path.name for path in files],
               "state_dict": model.state_dict(),
               "city_traj": to_city(y_hat[..., :2], batch), "probs": F.softmax(pi, -1), "loss": loss.detach(),
               "grads": {name: p.grad.clone() for name, p in model.named_parameters()}}
    FIXTURE.parent.mkdir(exist_ok=True)
    torch.save(fixture, FIXTURE)
    print(f"{FIXTURE}: {len(files)} sequences ({batch.num_nodes} agents), loss {float(loss):.6f}, "
          f"{FIXTURE.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
