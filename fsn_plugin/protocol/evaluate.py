"""Per-agent evaluation of a run's models on one split: the columns every table, interval and plot comes from.

The evaluation keeps, for every evaluated model and every agent of the split, the best-mode errors at each
evaluated horizon and (for FSN's adaptive mode) the horizon chosen; with ``joint``, also every scene's joint
metrics (:func:`fsn_plugin.metrics.scene_errors`). It writes them as one columnar file, ``per_agent.npz``
(layout in :func:`write_columns`); :mod:`fsn_plugin.protocol.summary` turns it into the tables, so any
interval or figure can be recomputed without retraining.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fsn_plugin.data.scene import Scene
from fsn_plugin.io import atomic_write_bytes
from fsn_plugin.metrics import JOINT_KEYS, agent_errors, scene_errors
from fsn_plugin.types import Prediction, Target

ERROR_KEYS = ("minFDE", "minADE", "p_best")
TOP_KEYS = ("topFDE", "topADE")  # the errors of each agent's most probable mode (K = 1)


@dataclass
class Evaluated:
    """One model of a run as the evaluation sees it.

    Attributes:
        key: its name in the columns, e.g. ``IR``, ``IR+ft/s0``, ``FSN/frechet_kl/s1``.
        predict: ``predict(batch) -> (fixed, adaptive)``: ``fixed`` lists ``(prediction, the horizons it is
            scored at)`` (the IR model: one prediction for every horizon; FSN: one decode per horizon);
            ``adaptive`` is ``(prediction, chosen horizon [N])`` for a model with an APM, else None.
    """

    key: str
    predict: Callable[[Any], tuple[list[tuple[Prediction, list[int]]], tuple[Prediction, Tensor] | None]]


def sample_groups(scenes: Sequence[Scene]) -> np.ndarray:
    """[scenes] int: each scene's bootstrap unit. Scenes that share data carry one ``extra["group"]`` (the
    windows of one INTERACTION recording: its file) and share a unit; any other scene is its own."""
    keys = [str(scenes[i].extra.get("group", f"scene {i}")) for i in range(len(scenes))]
    return np.unique(np.asarray(keys), return_inverse=True)[1].astype(np.int64)


def _padded(traj: Tensor, steps: int) -> Tensor:
    """[N, K, T, 2] -> [N, K, steps, 2], NaN after T (a prediction does not reach those steps)."""
    if traj.shape[2] >= steps:
        return traj[:, :, :steps]
    pad = traj.new_full((*traj.shape[:2], steps - traj.shape[2], 2), float("nan"))
    return torch.cat([traj, pad], 2)


@torch.no_grad()
def evaluate(models: list[Evaluated], batches: Iterable[tuple[Any, list[int]]], targets: Callable[[Any], Target],
             horizons: list[int], labels: dict[str, list[Tensor]] | None = None,
             figure: Callable[[str, list[int], Target, Prediction, Tensor], None] | None = None,
             joint: bool = False, groups: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every model on every batch of a split with futures; returns the columns of :func:`write_columns`.

    Args:
        models: the models to evaluate.
        batches: ``(batch, sample indices)`` in split order, on the models' device.
        targets: the ground truth of a batch.
        horizons: the evaluated horizons (steps), sorted.
        labels: ``{score: [per-sample [n_i] label tensors]}`` of this split, or None (not recorded).
        figure: ``figure(key, sample indices, target, prediction, chosen)``, called with each adaptive
            prediction and with the prediction of each fixed model that predicts every horizon at once
            (``chosen`` None); the caller keeps the scene figures it wants.
        joint: also keep the ``scene/...`` columns: one row per sample (a scene), the joint metrics of each
            fixed prediction over the sample's scored agents (``Target.eval_mask``), one mode for all.
        groups: [samples] int, each sample's bootstrap unit (samples that share data share one), kept as the
            ``group`` (per agent) and ``scene/group`` columns; None: none kept.
    """
    steps = max(horizons)
    column = {h: i for i, h in enumerate(horizons)}
    parts: dict[str, list[np.ndarray]] = {}

    def keep(name: str, value: Tensor | np.ndarray) -> None:
        parts.setdefault(name, []).append(value.cpu().numpy() if isinstance(value, Tensor) else value)

    for batch, index in batches:
        target = targets(batch)
        gt, valid = target.future[:, :steps], target.valid[:, :steps]
        sizes = torch.bincount(target.scene.cpu(), minlength=len(index))
        keep("sample", np.repeat(np.asarray(index), sizes.numpy()))
        if groups is not None:
            keep("group", np.repeat(groups[np.asarray(index)], sizes.numpy()))
        keep("agent", torch.cat([torch.arange(int(n)) for n in sizes]))
        keep("focal", target.eval_mask)
        keep("full_future", target.valid.all(1))
        if joint:
            keep("scene/sample", np.asarray(index))
            if groups is not None:
                keep("scene/group", groups[np.asarray(index)])
        for score, per_sample in (labels or {}).items():
            keep(f"label/{score}", torch.cat([per_sample[i] for i in index]))
        for model in models:
            table = {key: torch.full((len(gt), len(horizons)), float("nan"), dtype=torch.float64)
                     for key in ERROR_KEYS + TOP_KEYS}
            scenes = {key: torch.full((len(index), len(horizons)), float("nan"), dtype=torch.float64)
                      for key in JOINT_KEYS} if joint else {}
            fixed, adaptive = model.predict(batch)
            for pred, served in fixed:
                errors = agent_errors(_padded(pred.traj, steps), gt, served, valid, pred.probs)
                top = pred.traj[torch.arange(len(pred.traj), device=pred.traj.device), pred.probs.argmax(1)][:, None]
                top = agent_errors(_padded(top, steps), gt, served, valid)
                errors |= {"topFDE": top["minFDE"], "topADE": top["minADE"]}
                for key in ERROR_KEYS + TOP_KEYS:
                    table[key][:, [column[h] for h in served]] = errors[key].cpu()
                if joint:
                    per_scene = scene_errors(_padded(pred.traj, steps), gt, target.scene, served, valid,
                                             target.eval_mask, target.heading, target.size, num_scenes=len(index))
                    for key in JOINT_KEYS:
                        scenes[key][:, [column[h] for h in served]] = per_scene[key].cpu()
            for key in ERROR_KEYS + TOP_KEYS:
                keep(f"{key}/{model.key}", table[key])
            for key, values in scenes.items():
                keep(f"scene/{key}/{model.key}", values)
            if adaptive is None:
                if figure is not None and len(fixed) == 1:
                    figure(model.key, index, target, fixed[0][0], None)
                continue
            pred, chosen = adaptive
            errors = agent_errors(_padded(pred.traj, steps), gt, horizons, valid, pred.probs)
            at = torch.as_tensor([column[int(h)] for h in chosen.tolist()], dtype=torch.long).to(gt.device)[:, None]
            keep(f"chosen/{model.key}", chosen)
            for key in ERROR_KEYS:
                keep(f"adaptive_{key}/{model.key}", errors[key].gather(1, at).squeeze(1))
            if figure is not None:
                figure(model.key, index, target, pred, chosen)
    columns = {name: np.concatenate(values) for name, values in parts.items()}
    columns["horizons"] = np.asarray(horizons)
    return columns


def write_columns(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write ``per_agent.npz`` atomically. Columns (one row per agent of the split, in split order):

    ``sample``, ``agent`` (its row within the sample), ``focal`` (scored by the metrics), ``full_future``
    (ground truth valid at every future step), ``label/<score>`` (its horizon label, -1 for none),
    ``<key>/<model>`` [agents, H] for key in minFDE, minADE (m), p_best (the best mode's probability) and
    topFDE, topADE (m: the most probable mode's errors, K = 1), NaN where the agent does not count; ``chosen/<model>``, ``adaptive_<key>/<model>`` for the adaptive mode;
    and ``horizons`` [H]. A joint evaluation adds per-scene columns (one row per sample of the split, in split
    order): ``scene/sample`` and ``scene/<key>/<model>`` [scenes, H] for key in minJointADE, minJointFDE (m),
    minJointMR, consistent_minJointMR and CCR (:func:`fsn_plugin.metrics.scene_errors`; NaN where undefined).
    """
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **columns)
    atomic_write_bytes(path, buffer.getvalue())


def read_columns(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}
