"""HiVT: the official state_dict layout, the data transform, the adapter, and the official checkout (optional)."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from fsn_hivt.model import HiVT, load_hivt_checkpoint
from fsn_hivt.plugin import OPTIONS, agent_frame_future
from fsn_hivt.transform import hivt_transform
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.plugins import AdapterManager
from fsn_plugin.retrofit import retrofit
from fsn_plugin.testing import check_adapter

SPEC = Path(__file__).resolve().parents[2] / "shared" / "design" / "hivt64_state_dict.txt"


@pytest.fixture(scope="module")
def av1_scenes(real_data):
    reader = Argoverse1Reader(real_data / "argoverse1" / "map_centerlines")
    return [reader.read_scene(f) for f in reader.files(real_data / "argoverse1" / "forecasting" / "val" / "data")[:4]]


@pytest.fixture(scope="module")
def hivt_batch(av1_scenes):
    return Batch.from_data_list([hivt_transform(s, OPTIONS) for s in av1_scenes])


def test_state_dict_is_the_official_hivt64():
    if not SPEC.exists():
        pytest.skip(f"no {SPEC}")
    listed = [line.split("\t") for line in SPEC.read_text().splitlines() if line and not line.startswith("#")]
    expected = {key: tuple(int(d) for d in shape.strip("()").split(",") if d.strip()) for key, shape in listed}
    model = HiVT(embed_dim=64)
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == expected
    assert sum(p.numel() for p in model.parameters()) == 653_369
    wide = HiVT(embed_dim=128).state_dict()
    assert set(wide) == set(expected) and wide["decoder.loc.3.weight"].shape == (60, 128)


def test_transform_frames_and_masks(av1_scenes, hivt_batch):
    scene, data = av1_scenes[0], hivt_transform(av1_scenes[0], OPTIONS)
    seen = scene.valid[:, :20].any(1)
    assert data.num_nodes == seen.sum() and data.edge_index.shape[1] == data.num_nodes * (data.num_nodes - 1)
    av = data.av_index
    assert torch.allclose(data.positions[av, 19], torch.zeros(2), atol=1e-4)  # AV-centred
    assert abs(float(data.positions[av, 18, 1])) < 1e-3 and float(data.positions[av, 18, 0]) < 0  # heading on +x
    rows = np.flatnonzero(seen)
    original = scene.positions[rows]
    gap = np.linalg.norm(original[:, 10] - original[:, 19], axis=-1)
    moved = np.linalg.norm((data.positions[:, 10] - data.positions[:, 19]).numpy(), axis=-1)
    both = scene.valid[rows, 10] & scene.valid[rows, 19]
    assert np.allclose(gap[both], moved[both], atol=1e-3)  # a rigid transform
    steps = ~(data.padding_mask[:, 1:20] | data.padding_mask[:, :19])
    assert torch.allclose(data.x[:, 1:][steps], (data.positions[:, 1:20] - data.positions[:, :19])[steps], atol=1e-5)
    agent = data.agent_index
    assert scene.object_types[rows[agent]] == "AGENT" and not data.padding_mask[agent].any()
    assert (data.lane_actor_vectors.norm(dim=-1) < 50).all()
    assert hivt_batch.lane_actor_index[0].max() < hivt_batch.lane_vectors.shape[0]
    assert hivt_batch.lane_actor_index[1].max() < hivt_batch.num_nodes


def test_adapter_conformance_and_target_frame(hivt_batch):
    torch.manual_seed(0)
    model = HiVT(**OPTIONS)
    check_adapter("hivt", model, hivt_batch)
    manager = AdapterManager("hivt")
    target = manager.hook.fsn_targets(model=model, batch=hivt_batch)
    index = torch.arange(hivt_batch.num_nodes)
    local, valid = agent_frame_future(hivt_batch, index, 30)
    y_hat = torch.cat([local, torch.ones_like(local)], -1).unsqueeze(0).repeat(6, 1, 1, 1)
    pred = manager.hook.fsn_prediction(model=model, batch=hivt_batch, output=(y_hat, torch.zeros(len(index), 6)),
                                       index=index)
    assert torch.allclose(pred.traj[:, 0][valid], target.future[valid], atol=1e-4)
    terms = manager.hook.fsn_loss(model=model, batch=hivt_batch, output=(y_hat, torch.zeros(len(index), 6)),
                                  index=index, horizon=30)
    assert terms["reg"].item() == pytest.approx(float(np.log(2)), abs=1e-5)  # |error| = 0, scale 1: log 2
    assert terms["cls"].item() == pytest.approx(float(np.log(6)), abs=1e-5)  # six equal modes


def test_retrofit_hivt_warm_start_matches_the_backbone(hivt_batch):
    torch.manual_seed(0)
    model = HiVT(**OPTIONS).eval()
    fsn = retrofit(model, "hivt", horizons=(10, 20, 30)).eval()
    fsn.fsn.warm_start_bank()
    own = fsn.fsn.backbone.backbone_prediction(hivt_batch)
    out = fsn(hivt_batch, horizon=10)
    assert torch.allclose(out.prediction.traj[:, :, :10], own.traj[:, :, :10], atol=1e-5)
    terms = fsn.losses(hivt_batch, torch.full((hivt_batch.num_nodes,), 20), route="all")
    # warm-started sub-decoders share aggr_embed (it does not depend on the horizon): nothing to distil yet
    assert torch.isfinite(terms["total"]) and terms["kl"].item() == pytest.approx(0.0, abs=1e-7)


def test_checkpoints_load_strictly(tmp_path):
    torch.manual_seed(0)
    model = HiVT(embed_dim=32, num_heads=4)
    lightning_like = {"state_dict": model.state_dict(), "hyper_parameters": {"embed_dim": 32, "num_heads": 4,
                                                                             "lr": 5e-4, "T_max": 64}}
    torch.save(lightning_like, tmp_path / "epoch=63.ckpt")
    torch.save(model.state_dict(), tmp_path / "bare.pt")
    for name in ("epoch=63.ckpt", "bare.pt"):
        loaded = load_hivt_checkpoint(tmp_path / name, num_heads=4)
        assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    from fsn_plugin.io import CheckpointError

    torch.save({"state_dict": {"decoder.loc.0.weight": torch.zeros(32, 32)}}, tmp_path / "partial.ckpt")
    with pytest.raises(CheckpointError, match="partial.ckpt: not a HiVT state_dict"):
        load_hivt_checkpoint(tmp_path / "partial.ckpt")
    (tmp_path / "broken.ckpt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="broken.ckpt: corrupt or unreadable"):
        load_hivt_checkpoint(tmp_path / "broken.ckpt")


@pytest.fixture(scope="module")
def official():
    repo = os.environ.get("FSN_HIVT_REPO")
    if not repo:
        pytest.skip("set FSN_HIVT_REPO to an official HiVT checkout to test against it")
    pytest.importorskip("lightning")
    from fsn_hivt.official import import_official

    return import_official(repo)


def test_official_checkout_imports_in_isolation(official):
    import sys

    assert not {"models", "utils", "losses", "metrics"} & set(sys.modules)
    assert official.HiVT.__module__.startswith("fsn_hivt_official.")


def test_official_and_ours_give_the_same_outputs(official, hivt_batch, tmp_path):
    from fsn_hivt.official import official_hparams

    torch.manual_seed(0)
    theirs = official.HiVT(**official_hparams()).eval()
    ours = HiVT(**OPTIONS).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    with torch.no_grad():
        a = ours(hivt_batch)
        b = theirs(hivt_batch.clone())
    assert torch.allclose(a[0], b[0], atol=1e-5) and torch.allclose(a[1], b[1], atol=1e-5)
    check_adapter("hivt", theirs, hivt_batch)
    torch.save({"state_dict": theirs.state_dict(), "hyper_parameters": dict(theirs.hparams)}, tmp_path / "hivt.ckpt")
    assert torch.equal(load_hivt_checkpoint(tmp_path / "hivt.ckpt").eval()(hivt_batch)[0], b[0])
    fsn = retrofit(theirs, "hivt", horizons=(10, 30)).eval()
    fsn.fsn.warm_start_bank()
    out = fsn(hivt_batch, horizon=30)
    assert torch.allclose(out.prediction.traj, fsn.fsn.backbone.backbone_prediction(hivt_batch).traj, atol=1e-5)
    samples = [official.TemporalData(**{k: v for k, v in hivt_batch.get_example(i).to_dict().items()})
               for i in range(2)]
    Batch.from_data_list(samples)  # the official TemporalData batches on PyG 2 (its __inc__ is fixed)
