"""Reader formats on fixtures, every bad-input case, lenient counting, and the crash-safe cache."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fsn_plugin.cli import main
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.cache import SceneCache, make_reader, prepare
from fsn_plugin.data.interaction import InteractionReader
from fsn_plugin.data.maps import load_vector_map_xml
from fsn_plugin.data.scene import DataError, Scene

VECTOR_MAP = """<?xml version="1.0" encoding="UTF-8"?>
<ArgoverseVectorMap>
 <node id="0" x="0.0" y="0.0" />
 <node id="1" x="10.0" y="0.0" height="1.5" />
 <node id="2" x="20.0" y="0.0" />
 <node id="3" x="0.0" y="3.5" />
 <node id="4" x="10.0" y="3.5" />
 <node id="5" x="20.0" y="10.0" />
 <way lane_id="100">
  <tag k="has_traffic_control" v="False" /><tag k="turn_direction" v="NONE" /><tag k="is_intersection" v="False" />
  <tag k="l_neighbor_id" v="101" /><tag k="r_neighbor_id" v="None" />
  <nd ref="0" /><nd ref="1" />
  <tag k="successor" v="102" /><tag k="successor" v="103" />
 </way>
 <way lane_id="101">
  <tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="100" /><tag k="turn_direction" v="NONE" />
  <tag k="is_intersection" v="False" /><tag k="has_traffic_control" v="False" />
  <nd ref="3" /><nd ref="4" />
 </way>
 <way lane_id="102">
  <tag k="has_traffic_control" v="True" /><tag k="turn_direction" v="NONE" /><tag k="is_intersection" v="True" />
  <tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />
  <nd ref="1" /><nd ref="2" /><tag k="predecessor" v="100" />
 </way>
 <way lane_id="103">
  <tag k="has_traffic_control" v="True" /><tag k="turn_direction" v="LEFT" /><tag k="is_intersection" v="True" />
  <tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" />
  <nd ref="1" /><nd ref="5" /><tag k="predecessor" v="100" /><tag k="successor" v="999" />
 </way>
</ArgoverseVectorMap>
"""


def test_official_vector_map_xml(tmp_path):
    path = tmp_path / "pruned_argoverse_TST_00001_vector_map.xml"
    path.write_text(VECTOR_MAP)
    lanes = load_vector_map_xml(path)
    k = {int(i): n for n, i in enumerate(lanes.lane_ids)}
    assert np.allclose(lanes.centerline(k[103]), [[10, 0], [20, 10]])
    assert lanes.turn_direction[k[103]] == 1 and lanes.is_intersection[k[102]] == 1
    assert lanes.traffic_control.tolist() == [0, 0, 1, 1]
    edges = {(int(lanes.lane_ids[a]), int(lanes.lane_ids[b])) for a, b in lanes.successors}
    assert edges == {(100, 102), (100, 103)}  # successor 999 is not in the map
    assert lanes.left_neighbor[k[100]] == k[101] and lanes.right_neighbor[k[101]] == k[100]
    assert lanes.right_neighbor[k[100]] == -1


@pytest.mark.parametrize("edit, reason", [
    (lambda s: s.replace('v="LEFT"', 'v="UTURN"'), "bad lane attribute"),
    (lambda s: s.replace('<nd ref="5" />', '<nd ref="77" />'), "bad map way"),
    (lambda s: s.replace('v="True" /><tag k="turn_direction" v="NONE"', 'v="yes" /><tag k="turn_direction" v="NONE"'),
     "bad lane attribute"),
    (lambda s: s[:200], "unreadable map"),
])
def test_bad_vector_maps(tmp_path, edit, reason):
    path = tmp_path / "pruned_argoverse_TST_00001_vector_map.xml"
    path.write_text(edit(VECTOR_MAP))
    with pytest.raises(DataError, match=reason):
        load_vector_map_xml(path)


@pytest.fixture
def av1_file(synthetic_data, tmp_path):
    """A copy of one generated sequence and its map folder, to be damaged by a test."""
    shutil.copytree(synthetic_data / "map_files", tmp_path / "maps")
    path = tmp_path / "seq" / "7.csv"
    path.parent.mkdir()
    shutil.copy(synthetic_data / "train" / "data" / "7.csv", path)
    return path, Argoverse1Reader(tmp_path / "maps")


def rewrite(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


@pytest.mark.parametrize("edit, reason, where", [
    (lambda ls: [",".join(l.split(",")[:3] + l.split(",")[4:]) for l in ls], "missing column", "X"),
    (lambda ls: ls[:5] + [ls[5].replace(ls[5].split(",")[4], "abc")] + ls[6:], "non-numeric value", "line 6: Y='abc'"),
    (lambda ls: ls[:3] + [ls[3].replace(ls[3].split(",")[3], "nan")] + ls[4:], "non-finite value", "line 4: X="),
    (lambda ls: ls[:9] + [ls[8]] + ls[9:], "duplicate row", "lines 9 and 10"),
    (lambda ls: [l for l in ls if not l.startswith(ls[-1].split(",")[0])], "too few steps", "49 distinct"),
    (lambda ls: [l.replace(",AGENT,", ",OTHERS,") for l in ls], "no focal agent", "0 AGENT"),
    (lambda ls: [ls[0]] + [l.replace(",SYN", ",XYZ") for l in ls[1:]], "unknown city", "'XYZ'"),
    (lambda ls: ls[:4] + [ls[4] + ",extra"] + ls[5:], "bad row", "line 5"),
])
def test_argoverse1_bad_input_names_file_row_and_problem(av1_file, edit, reason, where):
    path, reader = av1_file
    rewrite(path, edit)
    with pytest.raises(DataError) as caught:
        reader.read_scene(path)
    assert caught.value.reason == reason and str(path) in str(caught.value) and where in str(caught.value)


def test_argoverse1_unreadable_map_and_test_split(av1_file, tmp_path):
    path, reader = av1_file
    scene = reader.read_scene(path)
    stamps = sorted({float(line.split(",")[0]) for line in path.read_text().splitlines()[1:]})
    rewrite(path, lambda ls: ls[:1] + [l for l in ls[1:] if float(l.split(",")[0]) <= stamps[19]])
    test_scene = Argoverse1Reader(reader.map_dir, with_future=False).read_scene(path)
    assert test_scene.num_steps == 20 and not test_scene.has_future
    seen = scene.valid[:, :20].any(1)  # tracks of the test file are those seen in the first 20 steps
    assert np.array_equal(test_scene.positions, scene.positions[seen, :20], equal_nan=True)
    with pytest.raises(DataError, match="too few steps: 20 distinct timestamps, expected 50"):
        reader.read_scene(path)
    xml = next((tmp_path / "maps").glob("*.xml"))
    xml.write_text("<ArgoverseVectorMap><node id=")  # the map changes on disk: it is read again
    with pytest.raises(DataError, match="unreadable map"):
        Argoverse1Reader(tmp_path / "maps", with_future=False).read_scene(path)


def _centerline_npz(path: Path, **edits) -> Path:
    """A two-lane centerline npz in the shared sample's layout (lane ids 7 and 9, 3 and 2 points), edited."""
    arrays = {"lane_ids": np.array([7, 9]), "offsets": np.array([0, 3, 5]),
              "points": np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [0.0, 3.5], [10.0, 3.5]])}
    np.savez(path, **{**arrays, **edits})
    return path


@pytest.mark.parametrize("edit, detail", [
    ({}, None),
    ({"points": np.array([[0.0, 0.0], [5.0, np.nan], [10.0, 0.0], [0.0, 3.5], [10.0, 3.5]])},
     r"lane 7 \(index 0\): point 1 is \[5.0, nan\], not finite"),
    ({"offsets": np.array([0, 5, 5])}, r"lane 9 \(index 1\): offsets must increase, got 5 then 5"),
    ({"lane_ids": np.array([7, 9, 11]), "offsets": np.array([0, 4, 3, 5])},
     r"lane 9 \(index 1\): offsets must increase, got 4 then 3"),
    ({"offsets": np.array([1, 3, 5])}, ".* do not fit together"),
    ({"points": np.zeros((5, 3))}, ".* do not fit together"),
])
def test_centerline_npz_checks(tmp_path, edit, detail):
    from fsn_plugin.data.maps import load_centerlines_npz

    path = _centerline_npz(tmp_path / "MIA_centerlines.npz", **edit)
    if detail is None:
        lanes = load_centerlines_npz(path)
        assert lanes.lane_ids.tolist() == [7, 9] and lanes.centerline(1).tolist() == [[0.0, 3.5], [10.0, 3.5]]
        return
    with pytest.raises(DataError, match=f"{path}: unreadable map: {detail}"):
        load_centerlines_npz(path)


def test_a_truncated_centerline_npz_is_a_one_line_error(tmp_path):
    from fsn_plugin.data.maps import load_centerlines_npz

    path = _centerline_npz(tmp_path / "PIT_centerlines.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DataError, match=f"{path}: unreadable map: BadZipFile"):
        load_centerlines_npz(path)


def write_osm_xy(path: Path) -> None:
    """Two lanelets in metres: 10 -> 11 (11 continues 10), along x, 3.5 m wide."""
    nodes = {1: (0, 0), 2: (50, 0), 3: (100, 0), 4: (0, 3.5), 5: (50, 3.5), 6: (100, 3.5)}
    lines = ['<?xml version="1.0"?>', '<osm version="0.6">']
    lines += [f'<node id="{i}" x="{x}" y="{y}" />' for i, (x, y) in nodes.items()]
    for way, refs in {20: (4, 5), 21: (1, 2), 22: (5, 6), 23: (2, 3)}.items():
        lines += [f'<way id="{way}">'] + [f'<nd ref="{r}" />' for r in refs] + ['<tag k="type" v="line_thin" /></way>']
    for rel, (left, right) in {10: (20, 21), 11: (22, 23)}.items():
        lines += [f'<relation id="{rel}"><member type="way" ref="{left}" role="left" />',
                  f'<member type="way" ref="{right}" role="right" /><tag k="type" v="lanelet" /></relation>']
    path.write_text("\n".join(lines + ["</osm>"]) + "\n")


def case_rows(case, frames, tracks, extra=True):
    rows = []
    for track, (y, predict, interesting) in tracks.items():
        for f in frames:
            row = [case, track, f, f * 100, "car", 2.0 * f, y, 20.0, 0.0, 0.0, 4.5, 1.9]
            rows.append(row + ([predict, interesting] if extra else []))
    return rows


@pytest.fixture
def interaction(tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    write_osm_xy(maps / "DR_TEST_Loc.osm_xy")
    return tmp_path, InteractionReader(maps)


def write_csv(path: Path, header: list[str], rows: list[list]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([",".join(header)] + [",".join(map(str, r)) for r in rows]) + "\n")
    return path


CASE_HEADER = ["case_id", "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad",
               "length", "width", "track_to_predict", "interesting_agent"]


def test_interaction_case_file_with_duplicates_and_flags(interaction):
    root, reader = interaction
    rows = case_rows(1, range(1, 41), {1: (1.75, 1, 1), 2: (1.75 + 3.5, 1, 0), 3: (40.0, 0, 0)})
    rows += case_rows(2, range(5, 45), {7: (1.75, 1, 0)})
    path = write_csv(root / "val" / "DR_TEST_Loc_val.csv", CASE_HEADER, rows + rows)  # every row twice
    result = reader.read(path)
    assert result.notes == {"duplicate rows removed": len(rows)} and not result.skipped
    first, second = result.scenes
    assert first.scene_id == "DR_TEST_Loc_1" and first.city == "DR_TEST_Loc" and first.num_steps == 40
    assert first.scored.tolist() == [True, True, False] and first.focal.tolist() == [True, False, False]
    assert second.focal.tolist() == [True]  # no interesting agent: the first agent to predict
    assert np.allclose(first.size[0], [4.5, 1.9]) and np.allclose(first.heading[0], 0.0)
    assert sorted(map(int, first.lanes.lane_ids)) == [10, 11]
    edges = {(int(first.lanes.lane_ids[a]), int(first.lanes.lane_ids[b])) for a, b in first.lanes.successors}
    assert edges == {(10, 11)}
    test = write_csv(root / "test" / "DR_TEST_Loc_test.csv", CASE_HEADER[:12], [r[:12] for r in rows[:10]])
    (scene,) = reader.read(test).scenes
    assert scene.num_steps == 10 and not scene.has_future and scene.scored.all()


def test_interaction_track_file_windows(interaction):
    root, reader = interaction
    header = CASE_HEADER[1:12]
    long = [r[1:12] for r in case_rows(0, range(1, 101), {1: (1.75, 0, 0)}, extra=False)]
    short = [r[1:12] for r in case_rows(0, range(30, 61), {2: (5.25, 0, 0)}, extra=False)]
    path = write_csv(root / "recorded_trackfiles" / "DR_TEST_Loc" / "vehicle_tracks_000.csv", header, long + short)
    result = reader.read(path)
    starts = [int(s.scene_id.rsplit("_", 1)[1]) for s in result.scenes]
    assert starts == list(range(1, 62, 10))  # windows of 40 frames every 10 frames over frames 1..100
    assert all(s.scored.sum() == 1 and s.scored[s.track_ids.tolist().index("1")] for s in result.scenes)
    assert result.skipped == []


@pytest.mark.parametrize("edit, reason", [
    (lambda rows: rows[:3] + [rows[3][:5] + ["oops"] + rows[3][6:]] + rows[4:], "non-numeric value"),
    (lambda rows: rows + [rows[0][:6] + [9.0] + rows[0][7:]], "duplicate row"),
    (lambda rows: [r for r in rows if r[2] <= 25], "too few steps"),
    (lambda rows: [r[:12] + [0, 0] for r in rows], "no agent to predict"),
])
def test_interaction_bad_cases(interaction, edit, reason):
    root, reader = interaction
    rows = case_rows(1, range(1, 41), {1: (1.75, 1, 1)})
    path = write_csv(root / "train" / "DR_TEST_Loc_train.csv", CASE_HEADER, edit(rows))
    with pytest.raises(DataError) as caught:
        reader.read(path)
    assert caught.value.reason == reason and str(path) in str(caught.value)
    lenient = reader.read(path, lenient=True)
    assert [e.reason for e in lenient.skipped] == [reason] and lenient.scenes == []


def test_interaction_missing_column_and_unknown_map(interaction):
    root, reader = interaction
    rows = case_rows(1, range(1, 41), {1: (1.75, 1, 1)})
    path = write_csv(root / "train" / "DR_TEST_Loc_train.csv", [h for h in CASE_HEADER if h != "y"],
                     [r[:6] + r[7:] for r in rows])
    with pytest.raises(DataError, match="missing column: y"):
        reader.read(path)
    other = write_csv(root / "train" / "DR_NOWHERE_train.csv", CASE_HEADER, rows)
    with pytest.raises(DataError, match="unknown map: no DR_NOWHERE.osm_xy or DR_NOWHERE.osm"):
        reader.read(other)


@pytest.fixture
def av2_scenario(real_data, tmp_path):
    source = next((real_data / "argoverse2" / "train").iterdir())
    target = tmp_path / "train" / source.name
    shutil.copytree(source, target)
    return target


@pytest.mark.parametrize("damage, reason", [
    (lambda t, pa: t.drop(["heading"]), "missing column"),
    (lambda t, pa: pa.concat_tables([t, t.slice(0, 1)]), "duplicate row"),
    (lambda t, pa: t.set_column(t.schema.get_field_index("focal_track_id"), "focal_track_id",
                                pa.array(["nobody"] * len(t))), "no focal agent"),
    (lambda t, pa: t.filter(pa.compute.less(t.column("timestep"), 90)), "too few steps"),
])
def test_argoverse2_bad_input(av2_scenario, damage, reason):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.compute  # noqa: F401
    import pyarrow.parquet as pq

    path = next(av2_scenario.glob("scenario_*.parquet"))
    pq.write_table(damage(pq.read_table(path), pa), path)
    from fsn_plugin.data.argoverse2 import Argoverse2Reader

    with pytest.raises(DataError) as caught:
        Argoverse2Reader().read_scene(path)
    assert caught.value.reason == reason and str(path) in str(caught.value)


def test_argoverse2_missing_map(av2_scenario):
    from fsn_plugin.data.argoverse2 import Argoverse2Reader

    next(av2_scenario.glob("log_map_archive_*.json")).unlink()
    with pytest.raises(DataError, match="unknown map"):
        Argoverse2Reader().read_scene(next(av2_scenario.glob("scenario_*.parquet")))


def test_prepare_is_strict_lenient_crash_safe_and_resumable(synthetic_data, tmp_path):
    folder = tmp_path / "split"
    folder.mkdir()
    for k in range(6):
        shutil.copy(synthetic_data / "train" / "data" / f"{k}.csv", folder / f"{k}.csv")
    rewrite(folder / "3.csv", lambda ls: [l.replace(",AGENT,", ",OTHERS,") for l in ls])
    rewrite(folder / "4.csv", lambda ls: ls[:5] + [ls[5].replace(ls[5].split(",")[4], "abc")] + ls[6:])
    reader = make_reader("argoverse1", map_dir=synthetic_data / "map_files")
    cache = tmp_path / "cache"
    quiet = {"progress": False, "log": lambda m: None, "pack_files": 2}
    with pytest.raises(DataError, match="3.csv: no focal agent"):
        prepare(reader, reader.files(folder), cache, **quiet)
    written = sorted(p.name for p in cache.iterdir())
    assert len(written) == 1 and written[0].startswith("00000-")  # files 0, 1 whole; the failed pack absent
    assert json.loads((cache / written[0] / "counts.json").read_text())["scenes"] == 2
    logged = []
    summary = prepare(reader, reader.files(folder), cache, lenient=True, **(quiet | {"log": logged.append}))
    assert summary.cached == 1 and summary.read == 6 and summary.kept == 4
    assert dict(summary.skipped) == {"no focal agent": 1, "non-numeric value": 1}
    assert "6 records read, 4 kept, 2 skipped (no focal agent: 1, non-numeric value: 1)" in logged[0]
    assert not list(cache.glob(".tmp-*"))
    dataset = SceneCache(cache)
    assert len(dataset) == 4
    direct = reader.read_scene(folder / "5.csv")
    cached = dataset[3]
    assert isinstance(cached, Scene) and cached.scene_id == "5" and cached.city == "SYN"
    for key, value in direct.to_arrays().items():
        got = cached.to_arrays()[key]
        assert got.shape == value.shape and np.array_equal(got, value, equal_nan=value.dtype.kind == "f"), key
    index = json.loads((cache / "index.json").read_text())
    assert [p["scenes"] for p in index["packs"]] == [2, 1, 1] and index["summary"]["kept"] == 4


PREPARE_SCRIPT = """
import sys, time
from fsn_plugin.data.argoverse1 import Argoverse1Reader
from fsn_plugin.data.cache import make_reader, prepare
if sys.argv[4] == "hang":  # a minute after the first column of every pack: its temporary folder half written
    import numpy
    save = numpy.save
    numpy.save = lambda *args: (save(*args), time.sleep(60))
elif sys.argv[4] != "fast":  # slow: 20 ms a file; stall: and a minute on file 50 (in pack 12)
    read = Argoverse1Reader.read_noted
    delay = lambda path: 60 if sys.argv[4] == "stall" and path.stem == "50" else 0.02
    Argoverse1Reader.read_noted = lambda self, path: (time.sleep(delay(path)), read(self, path))[1]
reader = make_reader("argoverse1", map_dir=sys.argv[1])
prepare(reader, reader.files(sys.argv[2]), sys.argv[3], workers=2, progress=False, pack_files=4)
"""


def start_prepare(synthetic_data, cache, speed, log: Path):
    """The prepare script in a process writing to ``log`` (not a pipe: killed, its workers would hold it open)."""
    import subprocess
    import sys

    with open(log, "w") as stream:
        return subprocess.Popen([sys.executable, "-c", PREPARE_SCRIPT, str(synthetic_data / "map_files"),
                                 str(synthetic_data / "train" / "data"), str(cache), speed], stdout=stream,
                                stderr=subprocess.STDOUT)


def running(pid: int) -> bool:
    """Whether process ``pid`` exists and is no zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def packs_in(cache: Path) -> list[Path]:
    return [p for p in cache.glob("0*") if p.is_dir()]


def test_prepare_killed_at_several_points_reruns_to_a_cache_identical_to_a_clean_run(synthetic_data, tmp_path,
                                                                                     capsys):
    """SIGKILL the main process (its pool workers live on for an instant) at several points, each time
    starting the next run at once; a second prepare meanwhile is refused; the last run ends like a clean one."""
    import os
    import signal
    import time

    from fsn_plugin.cli import main

    reader = make_reader("argoverse1", map_dir=synthetic_data / "map_files")
    prepare(reader, reader.files(synthetic_data / "train" / "data"), tmp_path / "clean", progress=False,
            log=lambda m: None, pack_files=4)
    cache = tmp_path / "cache"
    points = [lambda: bool(list(cache.glob(".tmp-*"))) and not packs_in(cache),  # the first packs being written
              lambda: len(packs_in(cache)) >= 12,  # midway
              lambda: len(packs_in(cache)) >= 29]  # the last pack or the index being written
    busy = ["data", "prepare", "--format", "argoverse1", "--input", str(synthetic_data / "train" / "data"),
            "--map-dir", str(synthetic_data / "map_files"), "--out", str(cache), "--quiet"]
    for k, point in enumerate(points):
        process = start_prepare(synthetic_data, cache, ["hang", "stall", "slow"][k], tmp_path / "log")
        deadline = time.time() + 60
        while time.time() < deadline and not (cache.is_dir() and point()) and process.poll() is None:
            time.sleep(0.005)
        assert cache.is_dir() and point(), (tmp_path / "log").read_text()
        if k == 0:
            assert main(busy) == 2  # a second prepare into the busy cache
            err = capsys.readouterr().err.strip()
            assert f"{cache}: cache in use: another prepare (pid {process.pid}) holds" in err, err
            assert len(err.splitlines()) == 1
        assert process.poll() is None or (k == len(points) - 1 and process.returncode == 0), \
            (tmp_path / "log").read_text()
        children = Path(f"/proc/{process.pid}/task/{process.pid}/children")
        workers = [int(p) for p in children.read_text().split()] if children.exists() else []
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        if k == 1:  # the pool workers die with their parent, the one stalled on file 50 too
            assert len(workers) == 2
            deadline = time.time() + 2
            while time.time() < deadline and any(map(running, workers)):
                time.sleep(0.01)
            assert not any(map(running, workers))
    rerun = start_prepare(synthetic_data, cache, "fast", tmp_path / "log")
    rerun.wait()
    out = (tmp_path / "log").read_text()
    assert rerun.returncode == 0, out
    assert snapshot(cache) == snapshot(tmp_path / "clean")
    assert "120 records read, 120 kept" in out and "taking over the lock of pid" in out


def test_a_pack_finished_by_a_worker_of_a_killed_run_is_kept(synthetic_data, tmp_path):
    from fsn_plugin.data.cache import write_pack

    reader = make_reader("argoverse1", map_dir=synthetic_data / "map_files")
    scenes = [reader.read_scene(synthetic_data / "train" / "data" / "0.csv")]
    write_pack(scenes, tmp_path / "00000-pack", {"read": 1})
    before = snapshot(tmp_path)
    write_pack(scenes, tmp_path / "00000-pack", {"read": 1})  # the same pack again: no OSError
    assert snapshot(tmp_path) == before


def test_packs_are_rebuilt_when_what_determines_them_changes(synthetic_data, tmp_path, monkeypatch):
    import os

    from fsn_plugin.data import cache as cache_module

    folder, maps = tmp_path / "split", tmp_path / "maps"
    shutil.copytree(synthetic_data / "map_files", maps)
    folder.mkdir()
    for k in range(6):
        shutil.copy(synthetic_data / "train" / "data" / f"{k}.csv", folder / f"{k}.csv")
    cache = tmp_path / "cache"

    def run(reader, **options):
        summary = prepare(reader, reader.files(folder), cache, progress=False, log=lambda m: None, pack_files=2,
                          **options)
        return summary.cached, sorted(p.name for p in packs_in(cache))

    wide = make_reader("argoverse1", map_dir=maps, radius_m=50.0)
    (cache / "00000-0123456789").mkdir(parents=True)  # a pack of an older version (names hashed paths only)
    cached, first = run(wide)
    assert cached == 0 and len(first) == 3 and "00000-0123456789" not in first
    assert run(wide) == (3, first)
    lanes_wide = len(SceneCache(cache)[0].lanes)
    cached, narrow = run(make_reader("argoverse1", map_dir=maps, radius_m=10.0))  # another radius
    assert cached == 0 and not set(narrow) & set(first) and len(SceneCache(cache)[0].lanes) < lanes_wide
    assert run(wide) == (0, first)  # the old packs were removed; back to the first options
    rewrite(folder / "3.csv", lambda ls: ls)  # the same text written again: another mtime
    os.utime(folder / "3.csv", ns=(1, 1))
    cached, edited = run(wide)
    assert cached == 2 and edited[0] == first[0] and edited[1] != first[1] and edited[2] == first[2]
    os.utime(next(maps.glob("*.xml")), ns=(1, 1))  # a map file changed
    assert run(wide)[0] == 0
    monkeypatch.setattr(cache_module, "FORMAT_VERSION", cache_module.FORMAT_VERSION + 1)
    assert run(wide)[0] == 0
    rewrite(folder / "4.csv", lambda ls: [l.replace(",AGENT,", ",OTHERS,") for l in ls])
    assert run(wide, lenient=True)[0] == 2  # the edited file's pack only
    with pytest.raises(DataError, match="4.csv: no focal agent"):  # strict after lenient: the pack is read again
        run(wide)


def test_scene_cache_without_index(tmp_path):
    with pytest.raises(DataError, match="no cache index"):
        SceneCache(tmp_path)


# ---------------------------------------------------------------- bad inputs built from the shared real samples

@pytest.fixture
def interaction_real(real_data, tmp_path):
    """A copy of the INTERACTION test scenario as a recorded track file with its map, to be damaged by a test."""
    source = real_data / "interaction-testscenario"
    maps = tmp_path / "maps"
    maps.mkdir()
    shutil.copy(source / "TestScenarioForScripts.osm", maps)
    path = tmp_path / "recorded_trackfiles" / "TestScenarioForScripts" / "vehicle_tracks_000.csv"
    path.parent.mkdir(parents=True)
    shutil.copy(source / "vehicle_tracks_000.csv", path)
    return path, InteractionReader(maps)


def set_field(line: str, column: int, value: str) -> str:
    fields = line.split(",")
    fields[column] = value
    return ",".join(fields)


# columns: track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width
INTERACTION_TRACK_DAMAGE = [
    (lambda ls: [",".join(l.split(",")[:5] + l.split(",")[6:]) for l in ls], "missing column", "y"),
    (lambda ls: ls[:4] + [set_field(ls[4], 4, "nan")] + ls[5:], "non-finite value", "line 5: x='nan'"),
    (lambda ls: ls[:4] + [set_field(ls[3], 6, "11")] + ls[4:], "duplicate row", "line 5: track 1 at frame 3"),
    (lambda ls: ls[:-1] + [ls[-1][:9]], "bad row", "line 171: 3 fields, header has 11"),
    (lambda ls: [ls[0]], "empty file", "a header and no rows"),
    (lambda ls: ls[:6] + [set_field(ls[6], 6, "inf")] + ls[7:], "non-finite value", "line 7: vx='inf'"),
    (lambda ls: ls[:6] + [set_field(ls[6], 7, "-inf")] + ls[7:], "non-finite value", "line 7: vy='-inf'"),
    (lambda ls: ls[:6] + [set_field(ls[6], 8, "inf")] + ls[7:], "non-finite value", "line 7: psi_rad='inf'"),
    (lambda ls: ls[:3] + [set_field(ls[3], 1, "3.5")] + ls[4:], "non-integer frame", "line 4: frame_id='3.5'"),
    (lambda ls: ls[:-1] + [ls[-1] + ls[0]] + ls[1:], "bad row", "line 171: 21 fields, header has 11 (the header "
                                                                "follows a row without a line break"),
    (lambda ls: ls + ls, "bad row", "line 172: the header again"),
]


@pytest.mark.parametrize("edit, reason, where", INTERACTION_TRACK_DAMAGE)
def test_interaction_bad_track_file_is_named_or_skipped_and_counted(interaction_real, tmp_path, capsys, edit, reason,
                                                                    where):
    good, reader = interaction_real
    bad = good.with_name("vehicle_tracks_001.csv")
    shutil.copy(good, bad)
    rewrite(bad, edit)
    with pytest.raises(DataError) as caught:
        reader.read(bad)
    message = str(caught.value)
    assert caught.value.reason == reason and message.startswith(str(bad)) and where in message, message
    assert len(message.splitlines()) == 1
    summary = prepare(reader, [good, bad], tmp_path / "cache", lenient=True, progress=False, log=lambda m: None)
    assert summary.kept == 7 and dict(summary.skipped) == {reason: 1}  # 7 windows of 40 frames in 1..100
    assert len(SceneCache(tmp_path / "cache")) == 7
    assert capsys.readouterr().err.strip().startswith(f"skipped 1 record of {bad}: {reason} (first: ")  # one per file
    command = ["data", "prepare", "--format", "interaction", "--input", str(good.parents[1]), "--map-dir",
               str(reader.map_dir), "--out", str(tmp_path / "cli-cache"), "--quiet"]
    assert main(command) == 2  # strict at the command line: one line, exit code 2
    assert capsys.readouterr().err.strip() == f"fsn: error: {message}"
    assert main(command + ["--lenient"]) == 0
    assert f"8 records read, 7 kept, 1 skipped ({reason}: 1)" in capsys.readouterr().out


def test_interaction_location_without_a_map_is_skipped_in_lenient_runs(interaction_real, tmp_path):
    good, reader = interaction_real
    bad = good.parents[1] / "NoSuchPlace" / good.name
    bad.parent.mkdir()
    shutil.copy(good, bad)
    with pytest.raises(DataError, match="unknown map: no NoSuchPlace.osm_xy or NoSuchPlace.osm"):
        reader.read(bad)
    summary = prepare(reader, [bad, good], tmp_path / "cache", lenient=True, progress=False, log=lambda m: None)
    assert summary.kept == 7 and dict(summary.skipped) == {"unknown map": 1}


def test_interaction_case_ids_are_compared_as_numbers(interaction_real, tmp_path):
    track_file, reader = interaction_real
    lines = track_file.read_text().splitlines()
    rows = [l for l in lines[1:] if int(l.split(",")[1]) <= 40]
    header = ["case_id"] + lines[0].split(",")
    clean = write_csv(tmp_path / "val" / "TestScenarioForScripts_val.csv", header, [[f"1,{r}"] for r in rows])
    mixed = write_csv(tmp_path / "train" / "TestScenarioForScripts_train.csv", header,
                      [[f"{('1', '1.0', '01')[k % 3]},{r}"] for k, r in enumerate(rows)])
    (want,), (got,) = reader.read(clean).scenes, reader.read(mixed).scenes
    assert got.scene_id == want.scene_id == "TestScenarioForScripts_1"
    for key, value in want.to_arrays().items():
        if key != "source":
            assert np.array_equal(got.to_arrays()[key], value, equal_nan=value.dtype.kind == "f"), key
    bad = write_csv(tmp_path / "test" / "TestScenarioForScripts_test.csv", header,
                    [[f"1,{r}"] for r in rows] + [[f"1.5,{rows[0]}"]])  # one more row, of a case "1.5"
    line = len(rows) + 2
    with pytest.raises(DataError, match=f"{bad}: bad case id: line {line}: case_id='1.5' is not a whole number"):
        reader.read(bad)
    lenient = reader.read(bad, lenient=True)
    assert [e.reason for e in lenient.skipped] == ["bad case id"] and len(lenient.scenes) == 1


def test_interaction_case_file_of_two_glued_copies(interaction_real, tmp_path):
    """A public case file holds two copies, the second header right after a row without a line break."""
    track_file, reader = interaction_real
    lines = track_file.read_text().splitlines()
    rows = [f"{1 + (int(l.split(',')[1]) - 1) // 40},{l}" for l in lines[1:] if int(l.split(",")[1]) <= 80]
    clean = write_csv(tmp_path / "val" / "TestScenarioForScripts_val.csv", ["case_id"] + lines[0].split(","),
                      [[r] for r in rows])
    expected = reader.read(clean).scenes
    assert len(expected) == 2
    copy = clean.read_text().rstrip("\n")
    glued = clean.with_name("TestScenarioForScripts_train.csv")
    glued.write_text(copy + copy + "\n")
    with pytest.raises(DataError, match=f"bad row: line {len(rows) + 1}: .*the header follows a row without"):
        reader.read(glued)
    result = reader.read(glued, lenient=True)
    assert result.notes == {"duplicate rows removed": len(rows) - 1}
    assert [(e.reason, e.detail.split(":")[0]) for e in result.skipped] == [("bad line", f"line {len(rows) + 1}")]
    assert str(glued) in str(result.skipped[0])
    assert len(result.scenes) == len(expected)
    for got, want in zip(result.scenes, expected):
        for key, value in want.to_arrays().items():
            if key != "source":
                assert np.array_equal(got.to_arrays()[key], value, equal_nan=value.dtype.kind == "f"), key


@pytest.mark.parametrize("edit, reason", [
    (lambda s: s.replace('<relation id="20"', '<relation id="twenty"'), "bad lanelet: relation id 'twenty' is not"),
    (lambda s: s.replace('<relation id="20"', '<relation'), "bad lanelet: relation id None is not an integer"),
    (lambda s: s.replace('<tag k="type" v="lanelet" />', ''), "map without lanelets: no relation of type lanelet"),
    (lambda s: s.replace('lat="0.00003613932"', 'lat="north"'), "bad map node"),
    (lambda s: s[:300], "unreadable map"),
])
def test_interaction_bad_lanelet_maps(interaction_real, edit, reason):
    path, reader = interaction_real
    osm = reader.map_dir / "TestScenarioForScripts.osm"
    osm.write_text(edit(osm.read_text()))
    with pytest.raises(DataError, match=reason) as caught:
        reader.read(path)
    assert str(caught.value).startswith(str(osm)) and len(str(caught.value).splitlines()) == 1
    assert [e.reason for e in reader.read(path, lenient=True).skipped] == [caught.value.reason]


@pytest.fixture
def av1_real(real_data, tmp_path):
    """A copy of one real Argoverse 1 sequence (its AV and AGENT tracks known), to be damaged by a test."""
    source = sorted((real_data / "argoverse1" / "forecasting" / "train" / "data").glob("*.csv"))[0]
    path = tmp_path / "seq" / source.name
    path.parent.mkdir()
    shutil.copy(source, path)
    return path, Argoverse1Reader(real_data / "argoverse1" / "map_centerlines")


def same_scene(a: Scene, b: Scene) -> bool:
    return all(np.array_equal(value, b.to_arrays()[key], equal_nan=value.dtype.kind == "f")
               for key, value in a.to_arrays().items())


@pytest.mark.parametrize("encode", [
    lambda text: "\ufeff" + text,  # a UTF-8 byte-order mark
    lambda text: "\n".join(",".join(f'"{f}"' for f in line.split(",")) for line in text.splitlines()) + "\n",
    lambda text: text.replace("\n", "\r\n"),
])
def test_argoverse1_valid_csv_variants_read_alike(av1_real, encode):
    path, reader = av1_real
    original = reader.read_scene(path)
    path.write_text(encode(path.read_text()), encoding="utf-8")
    assert same_scene(reader.read_scene(path), original)


def test_argoverse1_suspicious_files_are_kept_with_counted_warnings(av1_real, tmp_path):
    path, reader = av1_real
    lines = path.read_text().splitlines()
    others = next(l.split(",")[1] for l in lines[1:] if ",OTHERS," in l)
    agent_rows = [k for k, l in enumerate(lines) if ",AGENT," in l]
    stamps = sorted({l.split(",")[0] for l in lines[1:]}, key=float)
    variants = {
        "two_av": [l.replace(",OTHERS,", ",AV,") if l.split(",")[1] == others else l for l in lines],
        "agent_gap": [l for k, l in enumerate(lines) if not (k in agent_rows and l.split(",")[0] == stamps[5])],
        "far": lines[:1] + [set_field(lines[1], 3, "1e12")] + lines[2:],
    }
    for name, edited in variants.items():
        (path.parent / f"{name}.csv").write_text("\n".join(edited) + "\n")
    files = [path] + [path.parent / f"{name}.csv" for name in variants]
    logged = []
    summary = prepare(reader, files, tmp_path / "cache", progress=False, log=logged.append)
    assert summary.kept == 4 and not summary.skipped
    assert dict(summary.notes) == {"files with several AV tracks (the first is the AV)": 1,
                                   "AGENT tracks missing observed steps": 1, "files with coordinates beyond 1e6 m": 1}
    assert "; 1 files with several AV tracks (the first is the AV)" in logged[0]
    original, two_av = reader.read_scene(path), reader.read_scene(files[1])
    assert original.object_types[original.av_index] == "AV" and two_av.av_index == original.av_index


def test_argoverse1_messages_print_plain_numbers(av1_real):
    path, reader = av1_real
    rewrite(path, lambda ls: ls[:3] + [ls[2]] + ls[3:])
    with pytest.raises(DataError) as caught:
        reader.read_scene(path)
    stamp = path.read_text().splitlines()[2].split(",")[0]
    assert f"at timestamp {float(stamp)}" in str(caught.value) and "np." not in str(caught.value)


def test_interaction_case_files_named_as_the_dataset_names_them(interaction):
    root, reader = interaction
    rows = case_rows(1, range(1, 11), {1: (1.75, 1, 1)})
    obs = write_csv(root / "test" / "DR_TEST_Loc_obs.csv", CASE_HEADER[:12], [r[:12] for r in rows])
    (scene,) = reader.read(obs).scenes  # the test split's _obs suffix: the location's map
    assert scene.city == "DR_TEST_Loc" and not scene.has_future
    odd = write_csv(root / "test" / "DR_TEST_Loc_private.csv", CASE_HEADER[:12], [r[:12] for r in rows])
    with pytest.raises(DataError) as caught:
        reader.read(odd)
    assert str(caught.value) == (f"{odd}: unknown map: no DR_TEST_Loc_private.osm_xy or DR_TEST_Loc_private.osm in "
                                 f"{reader.map_dir} (a case file is named <location>_<split>.csv, split one of "
                                 "train, val, test, obs)")


def test_interaction_focal_agent_without_an_interesting_one_is_the_smallest_numeric_track_id(interaction):
    root, reader = interaction
    rows = case_rows(1, range(1, 41), {11: (1.75, 1, 0), 2: (5.25, 1, 0), 3: (40.0, 0, 0)})
    (scene,) = reader.read(write_csv(root / "val" / "DR_TEST_Loc_val.csv", CASE_HEADER, rows)).scenes
    assert scene.track_ids.tolist() == ["11", "2", "3"]  # string order
    assert scene.track_ids[scene.focal].tolist() == ["2"]


def test_data_window_stride_sets_the_recording_windows_and_is_validated(interaction):
    from fsn_plugin.config import ConfigError, load_config
    from fsn_plugin.protocol.samples import split_reader

    root, reader = interaction
    header = CASE_HEADER[1:12]
    rows = [r[1:12] for r in case_rows(0, range(1, 101), {1: (1.75, 0, 0)}, extra=False)]
    path = write_csv(root / "recorded_trackfiles" / "DR_TEST_Loc" / "vehicle_tracks_000.csv", header, rows)
    config = load_config({"data": {"format": "interaction", "window_stride": 20}})
    strided = split_reader(config, "interaction", reader.map_dir)
    starts = [int(s.scene_id.rsplit("_", 1)[1]) for s in strided.read(path).scenes]
    assert starts == [1, 21, 41, 61]  # windows of 40 frames every 20 frames over frames 1..100
    for bad in (0, 2.5, True):
        with pytest.raises(ConfigError, match="'data.window_stride' must be a positive integer"):
            load_config({"data": {"window_stride": bad}})
