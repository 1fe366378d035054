"""Regenerate ``tests/fixtures/official_*.pt`` from official checkouts (ZikangZhou/HiVT, XiaolongTang23/HPNet).

    FSN_HIVT_REPO=/path/to/HiVT FSN_HPNET_REPO=/path/to/HPNet python tools/make_official_fixtures.py [--shared DIR]

HiVT (``official_hivt.pt``, with ``FSN_HIVT_REPO``): the official pipeline end to end on the first real
Argoverse 1 val sequences of the shared sample: its ``process_argoverse`` (on the shared lane centerlines,
through the stand-in map of ``tests/test_hivt.py``'s rule), its HiVT (HiVT-16, seeded and perturbed to a
trained model's weight scale), its predictions turned back into the city frame, and its training loss
(HiVT's ``training_step`` arithmetic, dropout off) with the gradient of every parameter.

HPNet (``official_hpnet_<variant>.pt``, with ``FSN_HPNET_REPO``): both official variants (hidden 16,
perturbed as ``tests/test_hpnet.py`` does) in float64 on the batches of ``tests/test_hpnet.py`` (two real
Argoverse 1 train scenes; three windows of the shared INTERACTION scenario, two of them turned): every output,
``training_step``'s loss and every parameter's gradient.

``tests/test_official_fixtures.py`` checks this project's code against the files on every run, without the
checkouts. The files hold weights, sequence ids and model outputs only, never the data.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch_geometric.data import Batch

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
FIXTURE = FIXTURES / "official_hivt.pt"
SEQUENCES = 4
SIZE = {"embed_dim": 16, "num_heads": 2}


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


def flat_grads(model: torch.nn.Module) -> torch.Tensor:
    """Every parameter's gradient, flattened and joined in the order of the parameters' names (implementations
    register them in different orders; zeros where a parameter has no gradient)."""
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
                      for _, p in sorted(model.named_parameters())])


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


def hpnet_fixtures(repo: str, shared: Path) -> None:
    """``official_hpnet_<variant>.pt`` for both variants (see the module docstring)."""
    from fsn_hpnet.official import import_official, official_hparams
    from test_hpnet import SMALL, _double, _perturbed, hpnet_batches

    for variant, batch in hpnet_batches(shared).items():
        torch.manual_seed(0)
        model = _perturbed(import_official(repo, variant).HPNet(**official_hparams(variant, **SMALL))).double().eval()
        model.log = lambda *args, **kwargs: None  # training_step logs through a Trainer
        wide = _double(batch)
        with torch.no_grad():
            outputs = model(wide.clone())
        loss = model.training_step(wide.clone(), 0)
        loss.backward()
        path = FIXTURES / f"official_hpnet_{variant}.pt"
        # stored in float32 (the weights were float32 before .double(): exact), outputs at the first and the
        # last historical step (dimension 1), to keep the file small
        torch.save({"hparams": SMALL, "state_dict": {k: v.float() for k, v in model.state_dict().items()},
                    "outputs": [o[:, [0, -1]].float() for o in outputs], "loss": loss.detach(),
                    "grads": flat_grads(model).float()}, path)
        print(f"{path}: loss {float(loss):.9f}, {path.stat().st_size / 1024:.0f} KiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", default=os.environ.get("FSN_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    args = parser.parse_args()
    hivt, hpnet = os.environ.get("FSN_HIVT_REPO"), os.environ.get("FSN_HPNET_REPO")
    if not hivt and not hpnet:
        sys.exit("set FSN_HIVT_REPO and/or FSN_HPNET_REPO to official checkouts")
    sys.path.insert(0, str(REPO / "tests"))
    FIXTURES.mkdir(exist_ok=True)
    if hpnet:
        hpnet_fixtures(hpnet, Path(args.shared))
    if hivt:
        hivt_fixture(hivt, Path(args.shared))


def hivt_fixture(repo: str, shared: Path) -> None:
    """``official_hivt.pt`` (see the module docstring)."""
    from fsn_hivt.official import import_official, official_hparams
    from fsn_plugin.data.argoverse1 import Argoverse1Reader
    from test_hivt import CenterlineMap, perturbed

    official = import_official(repo)
    maps = shared / "argoverse1" / "map_centerlines"
    files = Argoverse1Reader(maps).files(shared / "argoverse1" / "forecasting" / "val" / "data")[:SEQUENCES]
    samples = [official.process_argoverse("val", str(path), CenterlineMap(maps), 50) for path in files]
    batch = Batch.from_data_list([official.TemporalData(**sample) for sample in samples])
    torch.manual_seed(0)
    model = perturbed(official.HiVT(**official_hparams(**SIZE))).eval()
    with torch.no_grad():
        y_hat, pi = model(batch.clone())
    loss = official_loss(model, batch.clone())
    loss.backward()
    fixture = {"hparams": {**SIZE, "local_radius": 50.0}, "files": [path.name for path in files],
               "state_dict": model.state_dict(),  # float32, as the model
               "city_traj": to_city(y_hat[..., :2], batch), "probs": F.softmax(pi, -1), "loss": loss.detach(),
               "grads": flat_grads(model)}
    torch.save(fixture, FIXTURE)
    print(f"{FIXTURE}: {len(files)} sequences ({batch.num_nodes} agents), loss {float(loss):.6f}, "
          f"{FIXTURE.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
