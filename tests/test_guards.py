"""Regression guards on real Argoverse 1 data: a briefly trained base model beats constant velocity, on held-back
sequences and on its own training sequences, scored through the evaluation path the tables use.

Only the example backbone learns fast enough for the suite (150 steps, seconds). HiVT needs over a thousand
steps to pass constant velocity on this sample (docs/results/hivt_av1_cpu.md) and HPNet minutes per hundred
steps; for them ``check_adapter`` (in their tests) checks the frames directly, and ``tools/ir_probe.py`` is
the training guard, run on the CPU configs.
"""
import pytest
import torch

from fsn_plugin.backbone import BackboneView
from fsn_plugin.baselines import constant_velocity
from fsn_plugin.metrics import agent_errors
from fsn_plugin.plugins import AdapterManager
from conftest import read_av1

HORIZONS = [5, 10, 30]


def focal_min_fde(view: BackboneView, manager: AdapterManager, samples: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean minFDE [3] (m) at HORIZONS over the focal agents of ``samples``: the model's and constant velocity's."""
    with torch.no_grad():
        batch = manager.hook.fsn_collate(samples=samples)
        target, pred = view.targets(batch), view.backbone_prediction(batch)
        cv = constant_velocity(target.history, target.history_valid, 30)
        ours = agent_errors(pred.traj, target.future, HORIZONS, target.valid, pred.probs)["minFDE"]
        theirs = agent_errors(cv, target.future, HORIZONS, target.valid)["minFDE"]
    return ours[target.eval_mask].nanmean(0), theirs[target.eval_mask].nanmean(0)


@pytest.fixture(scope="module")
def example_av1(real_data):
    manager = AdapterManager("example")
    options = manager.hook.fsn_model_options()
    transform = lambda scenes: [manager.hook.fsn_transform(scene=s, options=options) for s in scenes]  # noqa: E731
    return manager, options, transform(read_av1(real_data, "train", 200)), transform(read_av1(real_data, "val", 100))


def test_the_example_backbone_briefly_trained_beats_constant_velocity(example_av1):
    manager, options, train, val = example_av1
    torch.manual_seed(0)
    model = manager.hook.fsn_build_model(options=options, horizon=30)
    view = BackboneView(model, manager)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    order = torch.Generator().manual_seed(0)
    for _ in range(150):
        batch = manager.hook.fsn_collate(samples=[train[i] for i in torch.randint(len(train), (16,), generator=order)])
        loss = view.training_loss(batch, 30)["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    for split, samples in (("val", val), ("train", train[:100])):  # held back, and its own training data
        ours, cv = focal_min_fde(view, manager, samples)
        print(split, "model", ours.tolist(), "constant velocity", cv.tolist())
        assert (ours < 0.8 * cv).all(), (split, ours.tolist(), cv.tolist())
