"""This project's HiVT and HPNet against the official code, without the checkouts, from the files that
``tools/make_official_fixtures.py`` writes from them into ``tests/fixtures/``: HiVT's whole pipeline (raw
Argoverse 1 CSV -> reader -> transform -> model -> adapter prediction in the city frame) and both HPNet
variants' outputs on this project's batches, each with one training step's loss and gradients."""
from pathlib import Path

import pytest
import torch
from torch_geometric.data import Batch

from fsn_hivt.model import HiVT
from fsn_hivt.plugin import OPTIONS
from fsn_hivt.transform import hivt_transform
from fsn_plugin.backbone import BackboneView
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.plugins import AdapterManager

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def official():
    return torch.load(FIXTURES / "official_hivt.pt", weights_only=True)


def flat_grads(model: torch.nn.Module) -> torch.Tensor:
    """As the fixtures store them: flattened, joined in the order of the parameters' names."""
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
                      for _, p in sorted(model.named_parameters())])


def ours(official, real_data, arithmetic: bool):
    """Our model with the fixture's weights, its view, and the batch of the fixture's sequences."""
    maps = real_data / "argoverse1" / "map_centerlines"
    folder = real_data / "argoverse1" / "forecasting" / "val" / "data"
    reader = Argoverse1Reader(maps)
    options = {**OPTIONS, **official["hparams"], "official_arithmetic": arithmetic}
    batch = Batch.from_data_list([hivt_transform(reader.read_scene(folder / name), options) for name in official["files"]])
    model = HiVT(**options).eval()
    model.load_state_dict(official["state_dict"], strict=True)
    return BackboneView(model, AdapterManager("hivt")), batch


def city(prediction: torch.Tensor, batch) -> torch.Tensor:
    """Scene-frame (AV-centred) predictions [N, K, F, 2] -> city frame, with each sample's origin and theta."""
    theta, origin = batch.theta[batch.batch].double(), batch.origin[batch.batch].double()
    c, s = torch.cos(theta)[:, None, None], torch.sin(theta)[:, None, None]
    x, y = prediction[..., 0].double(), prediction[..., 1].double()
    return torch.stack([c * x - s * y, s * x + c * y], -1) + origin[:, None, None]


def test_the_whole_pipeline_predicts_what_the_official_one_does(official, real_data):
    view, batch = ours(official, real_data, arithmetic=True)
    with torch.no_grad():
        pred = view.backbone_prediction(batch)
    gap = (city(pred.traj, batch) - official["city_traj"]).norm(dim=-1).max()
    print(f"largest position gap to the official pipeline: {float(gap):.3g} m")
    assert gap <= 1e-4
    torch.testing.assert_close(pred.probs, official["probs"], atol=1e-5, rtol=1e-5)


def test_one_training_step_has_the_official_loss_and_gradients(official, real_data):
    view, batch = ours(official, real_data, arithmetic=True)
    terms = view.training_loss(batch, 30)
    terms["total"].backward()
    assert float(terms["total"]) == pytest.approx(float(official["loss"]), abs=1e-5)
    named = sorted(view.model.named_parameters())
    expected = official["grads"].split([p.numel() for _, p in named])
    for (name, parameter), theirs in zip(named, expected, strict=True):
        scale = float(theirs.abs().max())  # the Laplace scale head's gradients reach thousands
        gap = float((parameter.grad.flatten() - theirs).abs().max())
        assert gap <= 1e-5 + 1e-4 * scale, (name, gap, scale)


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_hpnet_outputs_loss_and_gradients_are_the_official_ones(real_data, variant):
    from fsn_hpnet.model import HPNet
    from test_hpnet import _double, hpnet_batches

    official = torch.load(FIXTURES / f"official_hpnet_{variant}.pt", weights_only=True)
    model = HPNet(variant, **official["hparams"])
    model.load_state_dict(official["state_dict"], strict=True)
    model = model.double().eval()
    batch = _double(hpnet_batches(real_data)[variant])
    with torch.no_grad():
        outputs = model(batch.clone())
    assert len(outputs) == len(official["outputs"])
    for ours, theirs in zip(outputs, official["outputs"]):  # the first and the last historical step were kept
        torch.testing.assert_close(ours[:, [0, -1]].float(), theirs, atol=1e-5, rtol=1e-5)
    loss = model.loss(batch.clone())["total"]
    loss.backward()
    assert float(loss) == pytest.approx(float(official["loss"]), rel=1e-9)
    torch.testing.assert_close(flat_grads(model).float(), official["grads"], atol=1e-6, rtol=1e-5)
