"""Readers on the real samples in ../shared/data (Argoverse 1 and 2) and the INTERACTION test scenario."""
import csv

import numpy as np
import pytest

from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.argoverse2 import Argoverse2Reader
from fsn_plugin.data.interaction import InteractionReader, load_lanelet_map, project_from_origin


@pytest.fixture(scope="module")
def av1(real_data):
    return Argoverse1Reader(real_data / "argoverse1" / "map_centerlines")


def segment_distance(points: np.ndarray, lanes) -> np.ndarray:
    """Distance of each point [M, 2] to the nearest centerline segment of ``lanes``."""
    best = np.full(len(points), np.inf)
    for k in range(len(lanes)):
        line = lanes.centerline(k)
        a, b = line[:-1], line[1:]
        v, w = b - a, points[:, None] - a[None]
        t = np.clip((w * v).sum(-1) / np.maximum((v * v).sum(-1), 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(w - t[..., None] * v, axis=-1).min(1))
    return best


def test_every_argoverse1_file_has_a_50_step_agent_and_the_tracks_of_its_csv(av1, real_data):
    folders = [real_data / "argoverse1" / "forecasting" / s / "data" for s in ("train", "val")]
    folders.append(real_data / "argoverse1" / "forecasting_sample" / "data")
    files = [f for folder in folders for f in av1.files(folder)]
    assert len(files) == 1205
    for path in files:
        scene = av1.read_scene(path)
        with open(path) as handle:
            rows = list(csv.DictReader(handle))
        assert len(scene.track_ids) == len({r["TRACK_ID"] for r in rows}), path
        assert scene.valid.sum() == len(rows)
        agent = np.flatnonzero(scene.focal)
        assert len(agent) == 1 and scene.valid[agent[0]].sum() == 50 and scene.num_steps == 50
        assert scene.object_types[agent[0]] == "AGENT" and scene.city in ("MIA", "PIT")
        assert scene.av_index >= 0 and scene.object_types[scene.av_index] == "AV"


def test_argoverse1_lanes_lie_along_the_focal_tracks(av1, real_data):
    medians = []
    for path in av1.files(real_data / "argoverse1" / "forecasting" / "train" / "data"):
        scene = av1.read_scene(path)
        agent = np.flatnonzero(scene.focal)[0]
        medians.append(np.median(segment_distance(scene.positions[agent], scene.lanes)))
        assert np.isin(scene.lanes.lane_ids, np.load(real_data / "argoverse1" / "map_centerlines" /
                                                     f"{scene.city}_centerlines.npz")["lane_ids"]).all()
    assert np.median(medians) < 1.0
    assert np.mean(np.array(medians) < 3.0) > 0.95


def test_argoverse2_scenarios(real_data):
    reader = Argoverse2Reader()
    root = real_data / "argoverse2"
    for split in ("train", "val", "av2-api-test"):
        (path,) = reader.files(root / split)
        scene = reader.read_scene(path)
        assert scene.num_steps == 110 and scene.num_observed == 50 and scene.focal.sum() == 1
        focal = np.flatnonzero(scene.focal)[0]
        assert scene.valid[focal].all() and scene.scored[focal]
        assert scene.heading is not None and np.isfinite(scene.heading[scene.valid]).all()
        distance = segment_distance(scene.positions[focal], scene.lanes)
        assert np.median(distance) < 1.0, split
        assert len(scene.lanes.successors) > 0
    (test,) = reader.files(root / "test")
    scene = reader.read_scene(test)
    assert scene.num_steps == 50 and not scene.has_future and scene.focal.sum() == 1


def test_interaction_test_scenario_against_lanelet2(real_data):
    folder = real_data / "interaction-testscenario"
    lanes = load_lanelet_map(str(folder / "TestScenarioForScripts.osm"))
    # the scenario is drawn in metres: its nodes project to (1, 1), (101, 1), (1, 4), ... (1 mm)
    x, y = project_from_origin(np.array([0.00000903483, 0.00006324382]), np.array([0.00000897435, 0.00090640957]))
    assert np.allclose(x, [1.0, 101.0], atol=1e-3) and np.allclose(y, [1.0, 7.0], atol=1e-3)
    by_id = {int(i): lanes.centerline(k) for k, i in enumerate(lanes.lane_ids)}
    assert np.allclose(by_id[20], [[1, 2.5], [101, 2.5]], atol=1e-3)  # driven towards +x
    assert np.allclose(by_id[21], [[101, 5.5], [1, 5.5]], atol=1e-3)  # its left bound lies at y = 4: towards -x
    lanelet2 = pytest.importorskip("lanelet2")
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    reference, errors = lanelet2.io.loadRobust(str(folder / "TestScenarioForScripts.osm"), UtmProjector(Origin(0, 0)))
    assert not errors
    for lanelet in reference.laneletLayer:
        ours = by_id[lanelet.id]
        theirs = np.array([[p.x, p.y] for p in lanelet.centerline])
        assert np.allclose(ours[0], theirs[0], atol=1e-3) and np.allclose(ours[-1], theirs[-1], atol=1e-3)
    scenes = InteractionReader(folder, location="TestScenarioForScripts").read(folder / "vehicle_tracks_000.csv")
    assert len(scenes.scenes) > 0 and all(s.num_steps == 40 and s.scored.any() for s in scenes.scenes)
