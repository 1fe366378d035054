"""HiVT: the official state_dict layout, the data transform, the adapter, and the official checkout (optional)."""
import io
import os
import pickle
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from fsn_hivt.model import HiVT, load_hivt_checkpoint
from fsn_hivt.official import official_hparams
from fsn_hivt.plugin import OPTIONS, agent_frame_future
from fsn_hivt.transform import hivt_transform
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.maps import city_index
from fsn_plugin.plugins import AdapterManager
from fsn_plugin.retrofit import retrofit
from fsn_plugin.testing import check_adapter
from conftest import read_av1, shared_design

SPEC = shared_design() / "hivt64_state_dict.txt"


@pytest.fixture(scope="module")
def av1_scenes(real_data):
    return read_av1(real_data, "val", 4)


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


def test_official_arithmetic_takes_the_scene_angle_from_float32_city_coordinates(av1_scenes):
    for scene in av1_scenes:
        av = scene.positions[scene.av_index]
        official = hivt_transform(scene, {**OPTIONS, "official_arithmetic": True})
        now, before = (torch.tensor(av[t], dtype=torch.float32) for t in (19, 18))
        assert torch.equal(official.origin[0], now)
        assert torch.equal(official.theta, torch.atan2(*(now - before).flip(0)))
        default = hivt_transform(scene, OPTIONS)
        assert float(default.theta) == pytest.approx(float(np.arctan2(*(av[19] - av[18])[::-1])), abs=1e-6)
    # in 2.csv the AV moves 0.3 mm in its last step: float32 rounding turns its heading by 0.26 rad
    gap = float(hivt_transform(av1_scenes[1], {**OPTIONS, "official_arithmetic": True}).theta
                - hivt_transform(av1_scenes[1], OPTIONS).theta)
    assert av1_scenes[1].scene_id == "2" and abs(gap) > 0.2


def test_official_arithmetic_option_is_a_bool(av1_scenes):
    with pytest.raises(ValueError, match="model option official_arithmetic: expected true or false, got 'yes'"):
        hivt_transform(av1_scenes[0], {**OPTIONS, "official_arithmetic": "yes"})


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
                                       index=index, stage=None)
    assert torch.allclose(pred.traj[:, 0][valid], target.future[valid], atol=1e-4)
    terms = manager.hook.fsn_loss(model=model, batch=hivt_batch, output=(y_hat, torch.zeros(len(index), 6)),
                                  index=index, horizon=30, stage=None)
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


def test_import_official_names_what_is_wrong_with_the_checkout(tmp_path):
    from fsn_hivt.official import OfficialHiVTError, import_official

    with pytest.raises(OfficialHiVTError, match="not a HiVT checkout"):
        import_official(tmp_path)
    pytest.importorskip("lightning")
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "__init__.py").write_text("")
    (tmp_path / "models" / "hivt.py").write_text("raise RuntimeError('a broken checkout')\n")
    (tmp_path / "utils.py").write_text("")
    path = list(sys.path)
    with pytest.raises(OfficialHiVTError, match="importing models.hivt failed: RuntimeError..a broken checkout"):
        import_official(tmp_path)
    assert sys.path == path and not {"models", "utils", "argoverse"} & set(sys.modules)


@pytest.fixture(scope="module")
def official():
    repo = os.environ.get("FSN_HIVT_REPO")
    if not repo:
        pytest.skip("set FSN_HIVT_REPO to an official HiVT checkout to test against it")
    pytest.importorskip("lightning")
    from fsn_hivt.official import import_official

    return import_official(repo)


def perturbed(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """``model`` with every parameter moved by seeded Gaussian noise of a trained model's scale: standard
    deviation 0.05 plus half the parameter's own spread (LayerNorm gains 1 +- 0.05, zero biases +- 0.05)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            spread = parameter.std() if parameter.numel() > 1 else torch.tensor(0.0)
            parameter.add_(torch.randn(parameter.shape, generator=generator) * (0.05 + 0.5 * spread))
    return model


def outputs(model, batch) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        return model(batch.clone())


def assert_same_outputs(ours, theirs) -> None:
    """``(y_hat, pi)`` of both implementations agree to 1e-5; prints the largest differences (``-rP``)."""
    gaps = [float((a - b).abs().max()) for a, b in zip(ours, theirs)]
    print(f"max |ours - official|: y_hat {gaps[0]:.3g}, pi {gaps[1]:.3g}")
    assert max(gaps) <= 1e-5


def test_official_checkout_imports_in_isolation(official):
    assert not {"models", "utils", "losses", "metrics", "datasets", "argoverse"} & set(sys.modules)
    assert official.HiVT.__module__ == f"{official.package}.models.hivt"
    assert sys.modules[official.HiVT.__module__].HiVT is official.HiVT


def round_trip(hivt, scene) -> None:
    """A model and a sample of checkout ``hivt`` pickle and come back as its classes."""
    torch.manual_seed(0)
    model = perturbed(hivt.HiVT(**official_hparams(embed_dim=16, num_heads=2))).eval()
    buffer = io.BytesIO()
    torch.save(model, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=False)  # a whole pickled module, written just above
    assert type(loaded) is hivt.HiVT
    assert torch.equal(outputs(loaded, scene)[0], outputs(model, scene)[0])
    sample = hivt.TemporalData(**scene.get_example(0).to_dict())
    assert type(pickle.loads(pickle.dumps(sample))) is hivt.TemporalData


def test_official_objects_pickle_and_more_checkouts_keep_the_first(official, hivt_batch, tmp_path):
    from fsn_hivt.official import import_official

    scene = Batch.from_data_list([hivt_batch.get_example(0)])
    round_trip(official, scene)
    copies = [tmp_path / f"HiVT-copy{i}" for i in range(2)]
    for copy in copies:
        shutil.copytree(official.repo, copy, ignore=shutil.ignore_patterns("checkpoints", "assets", ".git"))
    with ThreadPoolExecutor(2) as pool:  # two imports at once
        others = list(pool.map(import_official, copies))
    for hivt, copy in zip([official, *others], [official.repo, *copies]):
        assert sys.modules[hivt.HiVT.__module__].HiVT is hivt.HiVT
        assert Path(sys.modules[hivt.HiVT.__module__].__file__) == copy / "models" / "hivt.py"
    assert len({hivt.package for hivt in [official, *others]}) == 3
    for hivt in [*others, official]:
        round_trip(hivt, scene)


def test_official_and_ours_give_the_same_outputs(official, hivt_batch, tmp_path):
    torch.manual_seed(0)
    theirs = official.HiVT(**official_hparams()).eval()
    fresh = outputs(theirs, hivt_batch)
    perturbed(theirs)
    ours = HiVT(**OPTIONS).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    a, b = outputs(ours, hivt_batch), outputs(theirs, hivt_batch)
    assert (b[0][..., :2] - fresh[0][..., :2]).abs().max() > 1.0  # the perturbation moves the predictions
    assert_same_outputs(a, b)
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


@pytest.mark.parametrize("option", [{"rotate": False}, {"parallel": True}], ids=["rotate=False", "parallel=True"])
def test_official_options_run_and_match_ours(official, hivt_batch, option):
    torch.manual_seed(0)
    size = {"embed_dim": 32, "num_heads": 4}
    theirs = perturbed(official.HiVT(**official_hparams(**size, **option))).eval()
    ours = HiVT(**{**OPTIONS, **size, **option}).eval()  # ours runs the steps as one graph whatever `parallel` says
    ours.load_state_dict(theirs.state_dict(), strict=True)
    assert_same_outputs(outputs(ours, hivt_batch), outputs(theirs, hivt_batch))


class CenterlineMap:
    """Stands in for argoverse-api's ``ArgoverseMap`` in the official preprocessing, on the shared lane
    centerlines. A lane query returns the lanes with a point within the range of the point (the reader's
    rule, so that both pipelines see the same lanes; argoverse-api intersects lane bounding boxes); lanes
    have no attributes (as the centerline files). ``visited`` records the order in which lanes are read."""

    def __init__(self, map_dir: Path) -> None:
        self.map_dir, self.visited = map_dir, []

    def _lanes(self, city: str):
        return city_index(str(self.map_dir / f"{city}_centerlines.npz"))

    def get_lane_ids_in_xy_bbox(self, x, y, city, radius):
        index = self._lanes(city)
        return index.lanes.lane_ids[index.near(np.array([[float(x), float(y)]]), radius)].tolist()

    def get_lane_segment_centerline(self, lane_id, city):
        lanes = self._lanes(city).lanes
        self.visited.append(lane_id)
        line = lanes.centerline(int(np.flatnonzero(lanes.lane_ids == lane_id)[0]))
        return np.column_stack([line, np.zeros(len(line))])  # x, y, z as argoverse-api

    def lane_is_in_intersection(self, lane_id, city):
        return False

    def get_lane_turn_direction(self, lane_id, city):
        return "NONE"

    def lane_has_traffic_control_measure(self, lane_id, city):
        return False


def test_official_arithmetic_reproduces_the_official_preprocessing(official, real_data):
    pytest.importorskip("pandas")
    maps = real_data / "argoverse1" / "map_centerlines"
    reader = Argoverse1Reader(maps)
    options = {**OPTIONS, "official_arithmetic": True}
    heading_gap = 0.0
    for path in reader.files(real_data / "argoverse1" / "forecasting" / "val" / "data")[:8]:
        standin = CenterlineMap(maps)
        theirs = official.process_argoverse("val", str(path), standin, OPTIONS["local_radius"])
        scene = reader.read_scene(path)
        ours = hivt_transform(scene, options)
        # the same lanes, read in another order: permute our lane segments into the official order
        segments = np.diff(scene.lanes.offsets) - 1
        first = dict(zip(scene.lanes.lane_ids.tolist(), np.cumsum(segments) - segments))
        count = dict(zip(scene.lanes.lane_ids.tolist(), segments))
        assert sorted(standin.visited) == sorted(first)
        order = torch.as_tensor(np.concatenate([np.arange(first[k], first[k] + count[k]) for k in standin.visited]))
        for key in ("lane_vectors", "is_intersections", "turn_directions", "traffic_controls"):
            assert torch.equal(ours[key][order], theirs[key]), (path.name, key)

        def edges(index, vectors):  # lane-actor edges in (lane, actor) order
            key = index[0] * ours.num_nodes + index[1]
            sort = torch.argsort(key)
            return key[sort], vectors[sort]

        mine = edges(torch.stack([torch.argsort(order)[ours.lane_actor_index[0]], ours.lane_actor_index[1]]),
                     ours.lane_actor_vectors)
        official_edges = edges(theirs["lane_actor_index"], theirs["lane_actor_vectors"])
        assert torch.equal(mine[0], official_edges[0]) and torch.equal(mine[1], official_edges[1]), path.name
        for key in ("x", "positions", "y", "edge_index", "padding_mask", "bos_mask", "rotate_angles", "origin",
                    "theta"):
            assert ours[key].dtype == theirs[key].dtype and torch.equal(ours[key], theirs[key]), (path.name, key)
        for key in ("num_nodes", "av_index", "agent_index", "city"):
            assert ours[key] == theirs[key], (path.name, key)
        assert int(ours.seq_id) == theirs["seq_id"]
        default = hivt_transform(scene, OPTIONS)
        heading_gap = max(heading_gap, float((default.rotate_angles - theirs["rotate_angles"]).abs().max()))
    print(f"largest agent heading gap without official_arithmetic: {heading_gap:.3g} rad")
    assert heading_gap > 1.0  # without the option, a heading decided by rounding noise comes out otherwise


def test_interaction_scenes_score_every_track_to_predict_with_its_box(real_data):
    # INTERACTION is scored jointly: the targets mark the dataset's tracks to predict (not one focal
    # agent) and carry each track's length and width, which the cross collision rate needs
    from fsn_plugin.data.interaction import InteractionReader
    from fsn_plugin.plugins import AdapterManager

    source = real_data / "interaction-testscenario"
    scenes = InteractionReader(source, location="TestScenarioForScripts").read(source / "vehicle_tracks_000.csv").scenes
    two = next(scene for scene in scenes if scene.scored[scene.valid[:, :10].any(1)].sum() == 2)  # two to predict
    seen = two.valid[:, :10].any(1)
    options = {**OPTIONS, "historical_steps": 10}
    batch = Batch.from_data_list([hivt_transform(scene, options) for scene in (two, scenes[0])])
    manager = AdapterManager("hivt")
    model = HiVT(**options).eval()
    target = manager.hook.fsn_targets(model=model, batch=batch)
    first = target.scene == 0
    assert target.eval_mask[first].tolist() == two.scored[seen].tolist() and int(target.eval_mask[first].sum()) == 2
    assert target.size.shape == (batch.num_nodes, 2) and bool((target.size[target.eval_mask] > 0.5).all())
    check_adapter("hivt", model, batch)
