"""Test-split predictions in the INTERACTION challenge's submission format (one folder per model).

The challenge takes one ``<scenario>_sub.csv`` per scenario (the case file's name without its split suffix:
``DR_CHN_Merging_ZS0_val.csv`` -> ``DR_CHN_Merging_ZS0_sub.csv``), with one row per scored agent
(``track_to_predict``) and predicted future frame: ``case_id, track_id, frame_id, timestamp_ms, agent_type,
track_to_predict, interesting_agent`` (the case file's own ``case_id``) and then ``x<m>, y<m>`` for each mode
m = 1..K (city-frame metres). Frames follow the last observed one at 10 Hz (``timestamp_ms = 100 *
frame_id``, the dataset's clock). FSN predicts each agent up to the horizon its APM chose: the frames after
it get no row. Agents whose scene frame or track could not be recovered (``frame_known`` False, ``track``
-1 in ``predictions.npz``) are left out and counted.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from fsn_plugin.io import atomic_write_text

COLUMNS = ["case_id", "track_id", "frame_id", "timestamp_ms", "agent_type", "track_to_predict", "interesting_agent"]


def interaction_submission(columns: dict[str, np.ndarray], scenes, model: str) -> tuple[dict[str, str], int]:
    """({scenario: its CSV text}, agents left out) of ``model``'s predictions (``traj/<model>`` [agents, K, F,
    2], ``chosen/<model>`` [agents]) in ``columns`` (``predictions.npz``), ``scenes`` the split's scene cache."""
    traj, chosen = columns[f"traj/{model}"], columns[f"chosen/{model}"]
    modes = traj.shape[1]
    header = COLUMNS + [f"{axis}{m}" for m in range(1, modes + 1) for axis in "xy"]
    buffers: dict[str, io.StringIO] = {}
    left_out = 0
    for row in np.flatnonzero(columns["focal"]):
        track = int(columns["track"][row])
        if not columns["frame_known"][row] or track < 0:
            left_out += 1
            continue
        scene = scenes[int(columns["sample"][row])]
        if scene.city not in buffers:
            buffers[scene.city] = io.StringIO()
            csv.writer(buffers[scene.city], lineterminator="\n").writerow(header)
        writer = csv.writer(buffers[scene.city], lineterminator="\n")
        case = str(scene.extra.get("case_id", scene.scene_id))
        last_frame = int(round(scene.timestamps[scene.num_observed - 1] * 10))
        for step in range(int(chosen[row])):
            frame = last_frame + step + 1
            writer.writerow([case, scene.track_ids[track], frame, 100 * frame, scene.object_types[track],
                             int(scene.scored[track]), int(scene.focal[track])]
                            + [f"{v:.3f}" for v in traj[row, :, step].reshape(-1)])
    return {scenario: buffer.getvalue() for scenario, buffer in buffers.items()}, left_out


def write_submissions(columns: dict[str, np.ndarray], scenes, out_dir: Path) -> list[Path]:
    """``submission_<variant>_s<seed>/<scenario>_sub.csv`` in ``out_dir`` for every FSN model of ``columns``."""
    written = []
    for name in sorted(k[len("traj/"):] for k in columns if k.startswith("traj/")):
        by_scenario, _ = interaction_submission(columns, scenes, name)
        _, variant, seed = name.split("/")
        for scenario, text in sorted(by_scenario.items()):
            written.append(Path(out_dir) / f"submission_{variant}_{seed}" / f"{scenario}_sub.csv")
            written[-1].parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(written[-1], text)
    return written
