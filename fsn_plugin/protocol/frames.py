"""The rigid map between a scene's world (city) frame and the frame of an adapter's targets and predictions.

An adapter predicts in a frame of its own per scene (HiVT: centred on and rotated to an agent). The
toolkit recovers it from the data: the least-squares rotation and translation (Kabsch) that carry the
scene's observed positions of a scored agent (and the last positions of the others) onto the target's
histories of the same agents (`fsn_plugin.protocol.figures.scene_frame` picks the agents). It serves
the scene figures (lanes drawn in the prediction frame) and the city-frame predictions of ``fsn eval``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_SPREAD_M = 0.5  # below this the points barely spread and cannot fix a rotation


@dataclass(frozen=True)
class RigidFrame:
    """``frame = world @ rotation.T + shift``; [2, 2] rotation (det +1), [2] shift (m)."""

    rotation: np.ndarray
    shift: np.ndarray

    def to_frame(self, world: np.ndarray) -> np.ndarray:
        """[..., 2] world points -> the same points in the frame."""
        return world @ self.rotation.T + self.shift

    def to_world(self, frame: np.ndarray) -> np.ndarray:
        """[..., 2] frame points -> world points."""
        return (frame - self.shift) @ self.rotation


def fit_frame(world: np.ndarray, frame: np.ndarray) -> RigidFrame | None:
    """The rigid map carrying ``world`` [n, 2] onto ``frame`` [n, 2] (paired points, NaN rows ignored).

    None when fewer than two finite pairs remain or the points span less than ``MIN_SPREAD_M``.
    """
    keep = np.isfinite(world).all(1) & np.isfinite(frame).all(1)
    world, frame = world[keep].astype(np.float64), frame[keep].astype(np.float64)
    if len(world) < 2 or np.linalg.norm(world - world.mean(0), axis=1).max() < MIN_SPREAD_M:
        return None
    a, b = world - world.mean(0), frame - frame.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    sign = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = (u @ np.diag([1.0, sign]) @ vt).T
    return RigidFrame(rotation, frame.mean(0) - world.mean(0) @ rotation.T)


def matched_by_distance(frame: np.ndarray, frame_anchor: np.ndarray, world: np.ndarray, world_anchor: np.ndarray,
                        tol_m: float = 0.01) -> list[tuple[int, int]]:
    """Pairs (i, j) of ``frame`` [n, 2] and ``world`` [m, 2] points whose distance to their anchor agrees
    within ``tol_m`` and singles out one point on each side (a rigid map keeps distances), NaN rows ignored."""
    d = np.linalg.norm(frame - frame_anchor, axis=1)
    e = np.linalg.norm(world - world_anchor, axis=1)
    close = np.abs(d[:, None] - e[None, :]) < tol_m  # NaN compares False
    return [(i, int(np.flatnonzero(close[i])[0])) for i in range(len(frame))
            if close[i].sum() == 1 and close[:, np.flatnonzero(close[i])[0]].sum() == 1]
