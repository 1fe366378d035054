"""The backbone-agnostic scene every reader produces and every backbone transform consumes."""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

UNKNOWN = -1  # lane attribute not given by the map source
TURN_CODES = {"NONE": 0, "LEFT": 1, "RIGHT": 2}


class DataError(ValueError):
    """Bad input data; the message names the file, the record (row, track, lane) and what is wrong.

    Attributes:
        path: the file.
        reason: a short, stable reason key (counted by lenient readers), e.g. ``"missing column"``.
    """

    def __init__(self, path: str, reason: str, detail: str) -> None:
        super().__init__(f"{path}: {reason}: {detail}")
        self.path, self.reason, self.detail = str(path), reason, detail

    def __reduce__(self):  # survive pickling across worker processes
        return DataError, (self.path, self.reason, self.detail)


@dataclass
class ReadResult:
    """What a reader made of one file.

    Attributes:
        scenes: the scenes read.
        skipped: records not turned into scenes, each with its reason (a window without an agent to
            predict; with ``lenient``, a bad record).
        notes: counts of repairs made, e.g. ``{"duplicate rows removed": 12}``.
    """

    scenes: list
    skipped: list = field(default_factory=list)
    notes: dict = field(default_factory=dict)


@dataclass
class LaneMap:
    """Lane centerlines with their attributes and topology (indices are local to this map).

    Attributes:
        lane_ids: [L] int64 ids of the source map.
        offsets: [L+1] int64; lane k's centerline is ``points[offsets[k]:offsets[k+1]]``.
        points: [P, 2] float64 centerline points (m, the scene's world frame).
        is_intersection, turn_direction, traffic_control: [L] int8 codes, ``UNKNOWN`` (-1) where the
            source has no attributes; turn_direction uses ``TURN_CODES``.
        successors: [E, 2] int64 (from lane, to lane) local indices; predecessors are the reverse.
        left_neighbor, right_neighbor: [L] int64 local indices, -1 for none or unknown.
    """

    lane_ids: np.ndarray
    offsets: np.ndarray
    points: np.ndarray
    is_intersection: np.ndarray
    turn_direction: np.ndarray
    traffic_control: np.ndarray
    successors: np.ndarray
    left_neighbor: np.ndarray
    right_neighbor: np.ndarray

    @classmethod
    def from_polylines(cls, lane_ids, polylines, **attributes) -> LaneMap:
        """A map from a list of [P_k, 2] centerlines; attributes default to unknown, topology to none."""
        count = len(polylines)
        sizes = np.array([len(p) for p in polylines], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        points = np.concatenate(polylines).astype(np.float64) if count else np.zeros((0, 2))
        unknown = np.full(count, UNKNOWN, dtype=np.int8)
        none = np.full(count, -1, dtype=np.int64)
        values = dict(is_intersection=unknown, turn_direction=unknown.copy(), traffic_control=unknown.copy(),
                      successors=np.zeros((0, 2), dtype=np.int64), left_neighbor=none,
                      right_neighbor=none.copy())
        values.update(attributes)
        return cls(np.asarray(lane_ids, dtype=np.int64), offsets, points, **values)

    def __len__(self) -> int:
        return len(self.lane_ids)

    def centerline(self, k: int) -> np.ndarray:
        """[P_k, 2] points of lane k."""
        return self.points[self.offsets[k]: self.offsets[k + 1]]

    @property
    def point_lane(self) -> np.ndarray:
        """[P] the lane of each point."""
        return np.repeat(np.arange(len(self)), np.diff(self.offsets))

    def subset(self, keep: np.ndarray) -> LaneMap:
        """The lanes ``keep`` (sorted local indices), topology re-indexed and cut to them."""
        keep = np.asarray(keep, dtype=np.int64)
        remap = np.full(len(self) + 1, -1, dtype=np.int64)  # slot -1 maps a missing neighbour to -1
        remap[keep] = np.arange(len(keep))
        polylines = [self.centerline(k) for k in keep]
        edges = remap[self.successors] if len(self.successors) else self.successors
        edges = edges[(edges >= 0).all(1)] if len(edges) else edges
        return LaneMap.from_polylines(
            self.lane_ids[keep], polylines, is_intersection=self.is_intersection[keep],
            turn_direction=self.turn_direction[keep], traffic_control=self.traffic_control[keep],
            successors=edges.reshape(-1, 2), left_neighbor=remap[self.left_neighbor[keep]],
            right_neighbor=remap[self.right_neighbor[keep]])


@dataclass
class Scene:
    """One sequence, case or scenario: tracks over T steps and the nearby lanes.

    Attributes:
        dataset: reader name, e.g. ``"argoverse1"``.
        source: the file the scene was read from.
        scene_id: sequence id / case id / scenario id.
        city: city or location name (selects the map).
        timestamps: [T] float64 seconds.
        num_observed: steps 0..num_observed-1 are history; the rest (if any) the future.
        track_ids: [N] str. object_types: [N] str (``AGENT``, ``AV``, ``OTHERS``, ``vehicle``, ...).
        positions: [N, T, 2] float64 (m), NaN where not valid.
        valid: [N, T] bool.
        focal: [N] bool, the focal agent(s) (Argoverse's AGENT / focal track).
        scored: [N] bool, the agents to predict and score (focal, scored or track_to_predict).
        av_index: the ego vehicle's row, -1 if none.
        heading: [N, T] float64 rad, or None where the source has none.
        velocity: [N, T, 2] float64 m/s, or None.
        size: [N, 2] float64 length and width (m), or None.
        lanes: the map lanes near the tracks.
    """

    dataset: str
    source: str
    scene_id: str
    city: str
    timestamps: np.ndarray
    num_observed: int
    track_ids: np.ndarray
    object_types: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    focal: np.ndarray
    scored: np.ndarray
    av_index: int
    lanes: LaneMap
    heading: np.ndarray | None = None
    velocity: np.ndarray | None = None
    size: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return self.positions.shape[1]

    @property
    def has_future(self) -> bool:
        return self.num_steps > self.num_observed

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat ``{name: array}`` for the cache (see :meth:`from_arrays`); lane fields are ``lanes.<name>``."""
        arrays = {f"lanes.{name}": getattr(self.lanes, name) for name in _LANE_FIELDS}
        arrays.update({f"extra.{key}": np.asarray(item) for key, item in self.extra.items()})
        for name in _SCENE_FIELDS:
            value = getattr(self, name)
            if value is not None:
                arrays[name] = np.asarray(value)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Scene:
        """Inverse of :meth:`to_arrays`."""
        lanes = LaneMap(**{name: arrays[f"lanes.{name}"] for name in _LANE_FIELDS})
        values = {name: arrays[name] for name in _SCENE_FIELDS if name in arrays}
        for name in ("dataset", "source", "scene_id", "city"):
            values[name] = str(values[name])
        values["num_observed"], values["av_index"] = int(values["num_observed"]), int(values["av_index"])
        extra = {key[6:]: value for key, value in arrays.items() if key.startswith("extra.")}
        return cls(lanes=lanes, extra=extra, **values)


_LANE_FIELDS = tuple(f.name for f in fields(LaneMap))
_SCENE_FIELDS = tuple(f.name for f in fields(Scene) if f.name not in ("lanes", "extra"))
