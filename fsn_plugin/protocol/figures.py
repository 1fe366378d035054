"""A scene's city frame recovered in its batch's prediction frame (for exported predictions and figures),
and the scene figures of an evaluation: the first scene of each batch, its tracks, the predictions of a
few models and the lanes of its map in the prediction frame."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from fsn_plugin.protocol.frames import RigidFrame, fit_frame, matched_by_distance
from fsn_plugin.protocol.samples import SampleSet


def figure_collector(samples: SampleSet, models: dict[str, str], figures: list, wanted: int,
                     labels: list[torch.Tensor] | None = None) -> Callable:
    """An ``evaluate`` collector that keeps the first scene of each of the first ``wanted`` batches in
    ``figures``, with the modes of each of ``models`` (``{label: evaluated row key}``): the adaptive one's
    in ``traj``, ``probs`` and ``horizon`` (each agent's chosen horizon, steps; ``model`` its label), every
    fixed one's under ``modes[label]`` as ``{"traj": [n, K, F, 2], "probs": [n, K]}``; ``label`` each
    agent's label horizon (steps, -1: none) from ``labels`` (one [n_i] tensor per sample), if given."""
    label_of = {key: label for label, key in models.items()}
    by_batch: dict[int, dict] = {}

    def collect(model, index, target, pred, chosen):
        if model not in label_of or (index[0] not in by_batch and len(by_batch) >= wanted):
            return
        rows = torch.nonzero(target.scene == target.scene[0]).squeeze(1)
        pick = lambda t: None if t is None else t[rows].cpu().tolist()  # noqa: E731
        if index[0] not in by_batch:
            by_batch[index[0]] = {"history": pick(target.history), "history_valid": pick(target.history_valid),
                                  "future": pick(target.future), "valid": pick(target.valid),
                                  "focal": pick(target.eval_mask), "modes": {},
                                  "lanes": scene_lanes(samples.scenes[index[0]], target, rows)}
            if labels is not None:
                by_batch[index[0]]["label"] = labels[index[0]].tolist()
            figures.append(by_batch[index[0]])
        if chosen is None:
            by_batch[index[0]]["modes"][label_of[model]] = {"traj": pick(pred.traj), "probs": pick(pred.probs)}
        else:
            by_batch[index[0]].update(model=label_of[model], traj=pick(pred.traj), probs=pick(pred.probs),
                                      horizon=pick(chosen))
    return collect


def scene_frame(scene, target, rows: torch.Tensor, tol_m: float = 0.05) -> RigidFrame | None:
    """The map from ``scene``'s city frame to the prediction frame of its batch ``rows``.

    Anchored on the scored row (``Target.eval_mask``) whose history spans most, it is fitted, for each
    scored track of the scene (``Scene.scored``, else ``Scene.focal``) as the anchor's counterpart, on the
    anchor's history and on the other agents' last observed positions, each matched to a scene track by
    its distance to the anchor; the fit that carries these points within ``tol_m`` (m) of each other, and
    closest, wins. None: no history in the targets, no scored row, or no fit that close (points that span
    too little to fix a rotation)."""
    scored = torch.nonzero(target.eval_mask[rows]).squeeze(1).tolist()
    if target.history is None or not scored:
        return None
    history = target.history[rows].cpu().double().numpy()  # [n, H, 2]
    history[~target.history_valid[rows].cpu().numpy()] = float("nan")
    now = scene.num_observed - 1
    world = scene.positions[:, : scene.num_observed][:, -history.shape[1]:]  # [m, H, 2]
    spread = [np.nanmax(np.linalg.norm(history[i] - np.nanmean(history[i], 0), axis=1), initial=0.0)
              for i in scored]
    anchor = scored[int(np.nanargmax(spread))]
    mine = history[anchor]
    best, best_error = None, tol_m
    for j in np.flatnonzero(scene.scored if scene.scored.any() else scene.focal):
        pairs = matched_by_distance(history[:, -1], mine[-1], scene.positions[:, now], scene.positions[j, now])
        frame_points = np.concatenate([mine, history[[i for i, _ in pairs], -1]])
        world_points = np.concatenate([world[j], scene.positions[[k for _, k in pairs], now]])
        frame = fit_frame(world_points, frame_points)
        if frame is None:
            continue
        error = np.nanmax(np.linalg.norm(frame.to_frame(world_points) - frame_points, axis=1))
        if error < best_error:
            best, best_error = frame, error
    return best


def scene_lanes(scene, target, rows, reach_m: float = 80.0) -> list | None:
    """The scene's lanes within ``reach_m`` of its focal agent, in the prediction frame (None if the
    frame cannot be recovered)."""
    frame = scene_frame(scene, target, rows)
    if frame is None:
        return None
    world = scene.positions[int(scene.focal.argmax()), : scene.num_observed]
    centre = frame.to_frame(world[np.isfinite(world).all(1)][-1])
    lanes = [frame.to_frame(scene.lanes.centerline(k)) for k in range(len(scene.lanes))]
    return [lane.tolist() for lane in lanes if np.linalg.norm(lane - centre, axis=1).min() < reach_m]
