"""Scene -> HiVT input (the fields of the authors' ``TemporalData``), batched with current PyG.

The scene frame is centred on the ego vehicle (else the focal agent) at the last observed step and
rotated so that its heading (last observed displacement) is the x axis. Agents are the tracks seen in
the history; an agent not seen at the last observed step, or seen there with fewer than two historical
steps, gets its future masked. Lanes are the scene's lanes (within ``local_radius`` of an agent at the
last observed step), one vector per centerline segment, with lane-actor edges shorter than the radius.
Lane attributes the source map lacks (code -1) become 0 (no intersection, no turn, no control).
"""
from __future__ import annotations

import numpy as np
import torch
from torch_geometric.data import Data

from fsn_plugin.data.scene import Scene


class HiVTData(Data):
    """A PyG ``Data`` whose ``lane_actor_index`` rows are offset by lane vectors and agents when batched."""

    def __inc__(self, key, value, *args, **kwargs):
        if key == "lane_actor_index":
            return torch.tensor([[self["lane_vectors"].size(0)], [self.num_nodes]])
        return super().__inc__(key, value, *args, **kwargs)


def _rotation(theta: float) -> np.ndarray:
    """R such that ``v @ R`` rotates row vectors by -theta."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def hivt_transform(scene: Scene, options: dict) -> HiVTData:
    """One scene -> one :class:`HiVTData` (fields documented on the hook ``fsn_transform``)."""
    history, future = options["historical_steps"], options["future_steps"]
    radius = options["local_radius"]
    now = history - 1
    steps = history + future
    seen = scene.valid[:, :history].any(1)
    rows = np.flatnonzero(seen)
    anchor = scene.av_index if scene.av_index >= 0 and seen[scene.av_index] else int(np.flatnonzero(scene.focal)[0])
    origin = scene.positions[anchor, now]
    before = scene.positions[anchor, now - 1] if scene.valid[anchor, now - 1] else origin
    theta = float(np.arctan2(*(origin - before)[::-1])) if np.any(origin != before) else 0.0
    rot = _rotation(theta)

    n = len(rows)
    valid = np.zeros((n, steps), dtype=bool)
    available = min(steps, scene.num_steps)
    valid[:, :available] = scene.valid[rows, :available]
    positions = np.zeros((n, steps, 2))
    positions[:, :available] = np.where(valid[:, :available, None],
                                        (np.nan_to_num(scene.positions[rows, :available]) - origin) @ rot, 0.0)
    padding = ~valid
    angles = np.zeros(n)
    for i in range(n):
        past = np.flatnonzero(valid[i, :history])
        if len(past) > 1:
            step = positions[i, past[-1]] - positions[i, past[-2]]
            angles[i] = np.arctan2(step[1], step[0])
        else:  # no heading: no prediction
            padding[i, history:] = True
    padding[padding[:, now], history:] = True  # unseen now: no prediction
    bos = np.zeros((n, history), dtype=bool)
    bos[:, 0] = ~padding[:, 0]
    bos[:, 1:] = padding[:, : history - 1] & ~padding[:, 1:history]

    x = np.zeros((n, history, 2))
    both = ~(padding[:, : history - 1] | padding[:, 1:history])
    x[:, 1:] = np.where(both[..., None], positions[:, 1:history] - positions[:, : history - 1], 0.0)
    fut = ~(padding[:, now: now + 1] | padding[:, history:])
    y = np.where(fut[..., None], positions[:, history:] - positions[:, now: now + 1], 0.0)

    lanes = scene.lanes
    lane_points = [(lanes.centerline(k) - origin) @ rot for k in range(len(lanes))]
    starts = np.concatenate([p[:-1] for p in lane_points]) if lane_points else np.zeros((0, 2))
    vectors = np.concatenate([np.diff(p, axis=0) for p in lane_points]) if lane_points else np.zeros((0, 2))
    per_lane = np.array([len(p) - 1 for p in lane_points], dtype=np.int64)
    attrs = {name: np.repeat(np.maximum(getattr(lanes, name), 0), per_lane).astype(np.uint8)
             for name in ("is_intersection", "turn_direction", "traffic_control")}
    actors = np.flatnonzero(~padding[:, now])
    offsets = starts[:, None, :] - positions[None, actors, now]  # [L, A, 2]
    close = np.linalg.norm(offsets, axis=-1) < radius
    lane_index, actor_pos = np.nonzero(close)

    source, target = np.nonzero(~np.eye(n, dtype=bool))  # all ordered pairs
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    agent = int(np.flatnonzero(scene.focal[rows])[0]) if scene.focal[rows].any() else 0
    return HiVTData(
        x=f32(x), positions=f32(positions), y=f32(y) if scene.has_future else None, num_nodes=n,
        edge_index=torch.as_tensor(np.stack([source, target]), dtype=torch.long),
        padding_mask=torch.as_tensor(padding), bos_mask=torch.as_tensor(bos), rotate_angles=f32(angles),
        lane_vectors=f32(vectors), is_intersections=torch.as_tensor(attrs["is_intersection"]),
        turn_directions=torch.as_tensor(attrs["turn_direction"]),
        traffic_controls=torch.as_tensor(attrs["traffic_control"]),
        lane_actor_index=torch.as_tensor(np.stack([lane_index, actors[actor_pos]]), dtype=torch.long),
        lane_actor_vectors=f32(offsets[lane_index, actor_pos]),
        seq_id=scene.scene_id, av_index=int(np.searchsorted(rows, anchor)),
        agent_index=agent, city=scene.city, origin=f32(origin[None]), theta=torch.tensor(theta),
        scored=torch.as_tensor(scene.scored[rows]))
