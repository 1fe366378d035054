"""Whole-city lane maps: loading (Argoverse 1 vector-map XML and centerline ``.npz``) and radius queries."""
from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from fsn_plugin.data._files import file_stamp
from fsn_plugin.data.scene import TURN_CODES, DataError, LaneMap


class LaneIndex:
    """A city's lanes with a uniform grid over their points, for "lanes within r of these positions".

    Args:
        lanes: every lane of the city.
        cell_m: grid cell size (m).
    """

    def __init__(self, lanes: LaneMap, cell_m: float = 25.0) -> None:
        self.lanes, self.cell_m = lanes, cell_m
        cells = np.floor(lanes.points / cell_m).astype(np.int64)
        keys = self._key(cells[:, 0], cells[:, 1])
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]
        self.point_lane = lanes.point_lane

    @staticmethod
    def _key(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
        return (cx + (1 << 31)) * (1 << 32) + (cy + (1 << 31))

    def near(self, positions: np.ndarray, radius_m: float) -> np.ndarray:
        """Sorted local indices of lanes with a centerline point within ``radius_m`` of any position [M, 2]."""
        positions = positions[np.isfinite(positions).all(1)]
        if not len(positions) or not len(self.sorted_keys):
            return np.zeros(0, dtype=np.int64)
        reach = int(np.ceil(radius_m / self.cell_m))
        base = np.floor(positions / self.cell_m).astype(np.int64)
        offsets = np.arange(-reach, reach + 1)
        cx = (base[:, :1, None] + offsets[None, :, None]).repeat(len(offsets), 2).ravel()
        cy = (base[:, 1:, None] + offsets[None, None, :]).repeat(len(offsets), 1).ravel()
        keys = np.unique(self._key(cx, cy))
        start = np.searchsorted(self.sorted_keys, keys, "left")
        stop = np.searchsorted(self.sorted_keys, keys, "right")
        sizes = stop - start
        if not sizes.sum():
            return np.zeros(0, dtype=np.int64)
        ranks = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes) + np.repeat(start, sizes)
        candidates = self.order[ranks]
        points = self.lanes.points[candidates]
        close = np.zeros(len(candidates), dtype=bool)
        for chunk in range(0, len(positions), 64):  # bounded memory: [C, 64] distances at a time
            gap = points[:, None, :] - positions[None, chunk:chunk + 64, :]
            close |= ((gap ** 2).sum(-1) < radius_m ** 2).any(1)
        return np.unique(self.point_lane[candidates[close]])


def _parse_bool(path: Path, lane_id: str, key: str, value: str) -> int:
    if value not in ("True", "False"):
        raise DataError(path, "bad lane attribute", f"lane {lane_id}: {key}={value!r} is not True/False")
    return int(value == "True")


def load_vector_map_xml(path: str | Path) -> LaneMap:
    """Read an Argoverse 1 vector map (``pruned_argoverse_<CITY>_<ID>_vector_map.xml``).

    Nodes carry ``x``/``y`` (m); each ``way`` with a ``lane_id`` is one lane segment whose ``nd`` refs
    give its centerline and whose tags give ``has_traffic_control``, ``turn_direction``,
    ``is_intersection``, ``l_neighbor_id``, ``r_neighbor_id`` and any number of ``predecessor`` /
    ``successor`` ids. Topology to lanes missing from the file is dropped.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as error:
        raise DataError(path, "unreadable map", str(error)) from None
    nodes = {}
    for node in root.iter("node"):
        try:
            nodes[node.attrib["id"]] = (float(node.attrib["x"]), float(node.attrib["y"]))
        except (KeyError, ValueError):
            raise DataError(path, "bad map node", f"node {node.attrib}") from None
    ids, polylines, attrs, links = [], [], [], []
    for way in root.iter("way"):
        lane_id = way.attrib.get("lane_id")
        if lane_id is None:
            continue
        tags = {}
        for tag in way.iter("tag"):
            key, value = tag.attrib.get("k"), tag.attrib.get("v")
            if key in ("predecessor", "successor"):
                links.append((key, lane_id, value))
            else:
                tags[key] = value
        try:
            points = [nodes[nd.attrib["ref"]] for nd in way.iter("nd")]
        except KeyError as error:
            raise DataError(path, "bad map way", f"lane {lane_id}: unknown node {error}") from None
        if len(points) < 2:
            raise DataError(path, "bad map way", f"lane {lane_id}: {len(points)} centerline point(s)")
        turn = tags.get("turn_direction", "NONE")
        if turn not in TURN_CODES:
            raise DataError(path, "bad lane attribute", f"lane {lane_id}: turn_direction={turn!r}")
        attrs.append((_parse_bool(path, lane_id, "is_intersection", tags.get("is_intersection", "False")),
                      TURN_CODES[turn],
                      _parse_bool(path, lane_id, "has_traffic_control", tags.get("has_traffic_control", "False")),
                      tags.get("l_neighbor_id", "None"), tags.get("r_neighbor_id", "None")))
        ids.append(int(lane_id))
        polylines.append(np.array(points))
    local = {lane_id: k for k, lane_id in enumerate(ids)}

    def neighbour(value: str) -> int:
        return -1 if value in (None, "None") else local.get(int(value), -1)

    edges = set()
    for kind, lane_id, other in links:
        a, b = local[int(lane_id)], local.get(int(other), -1)
        if b >= 0:
            edges.add((a, b) if kind == "successor" else (b, a))
    attr = np.array([a[:3] for a in attrs], dtype=np.int8).reshape(-1, 3)
    return LaneMap.from_polylines(
        ids, polylines, is_intersection=attr[:, 0], turn_direction=attr[:, 1], traffic_control=attr[:, 2],
        successors=np.array(sorted(edges), dtype=np.int64).reshape(-1, 2),
        left_neighbor=np.array([neighbour(a[3]) for a in attrs], dtype=np.int64),
        right_neighbor=np.array([neighbour(a[4]) for a in attrs], dtype=np.int64))


def load_centerlines_npz(path: str | Path) -> LaneMap:
    """Read a ``<CITY>_centerlines.npz`` (``lane_ids`` [L], ``offsets`` [L+1], ``points`` [P, 2]): geometry only."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            lane_ids, offsets, points = data["lane_ids"], data["offsets"], data["points"]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise DataError(path, "unreadable map", f"{type(error).__name__}: {error}") from None
    if lane_ids.ndim != 1 or offsets.shape != (len(lane_ids) + 1,) or points.ndim != 2 or points.shape[1] != 2 \
            or offsets[0] != 0 or offsets[-1] != len(points):
        raise DataError(path, "unreadable map", "lane_ids [L], offsets [L+1] from 0 to P and points [P, 2] do not "
                        "fit together")
    step = np.diff(offsets)
    if (step <= 0).any():
        lane = int(np.flatnonzero(step <= 0)[0])
        raise DataError(path, "unreadable map", f"lane {int(lane_ids[lane])} (index {lane}): offsets must increase, "
                        f"got {int(offsets[lane])} then {int(offsets[lane + 1])}")
    bad = ~np.isfinite(points).all(1)
    if bad.any():
        point = int(np.flatnonzero(bad)[0])
        lane = int(np.searchsorted(offsets, point, side="right") - 1)
        raise DataError(path, "unreadable map", f"lane {int(lane_ids[lane])} (index {lane}): point {point} is "
                        f"{points[point].tolist()}, not finite")
    return LaneMap.from_polylines(lane_ids, np.split(points.astype(np.float64), offsets[1:-1]))


def find_city_map(map_dir: str | Path, city: str, source: str | Path) -> Path:
    """The map file of ``city`` in ``map_dir``: an official vector-map XML if present, else a centerline npz.

    Errors name ``source``, the file that asked for the city.
    """
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        raise DataError(map_dir, "missing map directory", "not a directory")
    xml = sorted(map_dir.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    if xml:
        return xml[0]
    npz = map_dir / f"{city}_centerlines.npz"
    if npz.exists():
        return npz
    known = sorted({p.name.split("_")[2] for p in map_dir.glob("pruned_argoverse_*_vector_map.xml")}
                   | {p.name.split("_")[0] for p in map_dir.glob("*_centerlines.npz")})
    raise DataError(source, "unknown city", f"no map for city {city!r} in {map_dir} (maps there: "
                                            f"{', '.join(known) or 'none'})")


def city_index(map_file: str) -> LaneIndex:
    """The lane index of one city map file, cached while the file's size and mtime stay the same."""
    return _city_index(map_file, file_stamp(Path(map_file)))


@functools.lru_cache(maxsize=16)
def _city_index(map_file: str, stamp: tuple[int, int] | None) -> LaneIndex:
    path = Path(map_file)
    lanes = load_vector_map_xml(path) if path.suffix == ".xml" else load_centerlines_npz(path)
    return LaneIndex(lanes)
