"""From the per-agent columns (:mod:`fsn_plugin.protocol.evaluate`) to the numbers of the tables.

A model evaluated under several seeds has one column per seed (``IR+ft/s0``, ``IR+ft/s1``, ...). Its cell is
the mean ± standard deviation over seeds of the per-seed metric on the focal agents. The difference of two
models is read with a paired bootstrap: the same agents (and seeds) are resampled for both, by their
``group`` (rows that share data, as overlapping windows of one recording do, are resampled together). Under joint
metrics (``meta["metrics"] == "joint"``) Table 1 and its intervals are also computed from the per-scene
columns (``scene/<key>/<model>``), the scenes taking the place of the agents.
"""
from __future__ import annotations

import re

import numpy as np

from fsn_plugin.metrics import JOINT_KEYS

RESAMPLES = 2000


def seeds_of(columns: dict[str, np.ndarray], model: str) -> list[int]:
    """The seeds ``model`` was evaluated under, from its ``minFDE/<model>/s<seed>`` columns."""
    pattern = re.compile(rf"minFDE/{re.escape(model)}/s(\d+)$")
    return sorted(int(m.group(1)) for name in columns if (m := pattern.match(name)))


def model_columns(columns: dict[str, np.ndarray], model: str, key: str = "minFDE") -> np.ndarray:
    """[S, agents, H] (or [S, agents] for adaptive keys) of ``model`` over its seeds; [1, ...] if unseeded."""
    seeds = seeds_of(columns, model)
    names = [f"{key}/{model}/s{s}" for s in seeds] if seeds else [f"{key}/{model}"]
    return np.stack([columns[n] for n in names])


def mean_std(per_seed: np.ndarray) -> tuple[float, float | None]:
    """Mean and sample standard deviation over seeds (None for one seed)."""
    per_seed = np.asarray(per_seed, dtype=np.float64)
    return float(per_seed.mean()), (float(per_seed.std(ddof=1)) if len(per_seed) > 1 else None)


def focal_mean(values: np.ndarray, focal: np.ndarray) -> np.ndarray:
    """Mean over the focal agents that count (finite), per seed: [S, agents, ...] -> [S, ...]."""
    picked = values[:, focal]
    return np.nanmean(picked, axis=1) if np.isfinite(picked).any() else np.full(picked.shape[:1] + picked.shape[2:],
                                                                                np.nan)


def paired_bootstrap(diff: np.ndarray, resamples: int = RESAMPLES, level: float = 0.95, seed: int = 0,
                     groups: np.ndarray | None = None) -> tuple[float, float, float, int]:
    """Mean of ``diff`` [S, rows] (paired differences) and its bootstrap interval over units and seeds.

    Each resample draws the units with replacement (the same draw for every seed: the pairing) and the
    seeds with replacement, and takes the mean difference over the rows of the drawn units. A unit is a
    row (an agent or a scene) or, given ``groups`` [rows] (ids), all rows of one id: rows that share data
    (overlapping windows of one recording) are resampled together, so they do not count as independent.
    Rows with a NaN under any seed are left out.
    Returns (mean, low, high, rows used); NaNs if no row is left.
    """
    diff = np.asarray(diff, dtype=np.float64)
    finite = np.isfinite(diff).all(0)
    diff = diff[:, finite]
    seeds, rows = diff.shape
    if rows == 0:
        return float("nan"), float("nan"), float("nan"), 0
    codes = np.arange(rows) if groups is None else np.unique(np.asarray(groups)[finite], return_inverse=True)[1]
    units = int(codes.max()) + 1
    sums = np.stack([np.bincount(codes, weights=row, minlength=units) for row in diff])  # [S, units]
    sizes = np.bincount(codes, minlength=units).astype(np.float64)  # [units]
    rng = np.random.default_rng(seed)
    stats = np.empty(resamples)
    for start in range(0, resamples, 250):
        n = min(250, resamples - start)
        unit_counts = rng.multinomial(units, np.full(units, 1 / units), size=n)  # [n, units]
        seed_counts = rng.multinomial(seeds, np.full(seeds, 1 / seeds), size=n)  # [n, S]
        per_seed = sums @ unit_counts.T / (unit_counts @ sizes)  # [S, n]
        stats[start:start + n] = (seed_counts * per_seed.T).sum(1) / seeds
    tail = (1 - level) / 2
    low, high = np.quantile(stats, [tail, 1 - tail])
    return float(diff.mean()), float(low), float(high), rows


def groups_of(columns: dict[str, np.ndarray], rows: np.ndarray | None = None, scenes: bool = False) -> np.ndarray | None:
    """The bootstrap unit of each agent row (``scenes``: each scene row) of the columns, ``rows`` of them:
    its ``group`` id (:func:`~fsn_plugin.protocol.evaluate.evaluate`); columns written without one: an
    agent row's scene (its ``sample``), else None (every row its own unit)."""
    name = "scene/group" if scenes else "group"
    if name not in columns:
        name = "sample" if not scenes and "sample" in columns else None
    if name is None:
        return None
    return columns[name] if rows is None else columns[name][rows]


def paired(columns: dict[str, np.ndarray], model: str, control: str, key: str = "minFDE") -> tuple[np.ndarray, list]:
    """``model`` minus ``control`` (both seeded) under each seed they share: ([S, agents, ...], the seeds)."""
    shared = [s for s in seeds_of(columns, model) if s in seeds_of(columns, control)]
    if not shared:
        raise ValueError(f"per-agent columns: {model!r} and {control!r} share no seed")
    return np.stack([columns[f"{key}/{model}/s{s}"] - columns[f"{key}/{control}/s{s}"] for s in shared]), shared


def at_chosen(columns: dict[str, np.ndarray], control: str, chosen: np.ndarray, key: str = "minFDE") -> np.ndarray:
    """The column ``<key>/<control>`` at each agent's chosen horizon (its prediction cut there): [agents]."""
    table = columns[f"{key}/{control}"]
    at = np.searchsorted(columns["horizons"], chosen)
    return np.take_along_axis(table, at[:, None], 1)[:, 0]


def majority_share(labels: np.ndarray) -> float | None:
    """Chance level of a classifier: the share of the most frequent label (None for no labels)."""
    if len(labels) == 0:
        return None
    return float(np.unique(labels, return_counts=True)[1].max() / len(labels))



def _fixed(columns: dict[str, np.ndarray], model: str, threshold: float) -> dict[int, dict]:
    """``{h: {"count", "seeds", "minFDE", "minADE", "MR", "brier_minFDE": [mean, std]}}`` of one model."""
    focal = columns["focal"]
    fde, ade = model_columns(columns, model, "minFDE"), model_columns(columns, model, "minADE")
    p_best = model_columns(columns, model, "p_best")
    missed = np.where(np.isfinite(fde), (fde > threshold).astype(np.float64), np.nan)
    values = {"minFDE": fde, "minADE": ade, "MR": missed, "brier_minFDE": fde + (1 - p_best) ** 2}
    out = {}
    for i, h in enumerate(columns["horizons"].tolist()):
        count = int(np.isfinite(fde[0, focal, i]).sum())
        cell = {"count": count, "seeds": len(fde)}
        for key, table in values.items():
            per_seed = focal_mean(table[..., i], focal)
            cell[key] = list(mean_std(per_seed)) if count and np.isfinite(per_seed).all() else None
        out[h] = cell
    return out


RESOLUTION_M = 1e-4  # an interval within this of 0 does not exclude it: float rounding, below the tables' mm


def _interval(diff: np.ndarray, seeds: list, unit: str = "agents", groups: np.ndarray | None = None) -> dict:
    """:func:`paired_bootstrap` of ``diff`` [S, rows] (resampled by ``groups``) as a dict; ``unit`` names the
    count of rows used. ``excludes_zero`` needs the interval to clear 0 by :data:`RESOLUTION_M` (two models
    equal but for float rounding, as a warm-started head and the head it copies, differ by about 1e-6 m)."""
    mean, low, high, used = paired_bootstrap(diff, groups=groups)
    return {"mean": mean, "low": low, "high": high, unit: used, "seeds": len(seeds),
            "excludes_zero": bool(low > RESOLUTION_M or high < -RESOLUTION_M)}


def _joint_fixed(columns: dict[str, np.ndarray], model: str) -> dict[int, dict]:
    """``{h: {"count", "ccr_count", "seeds", <JOINT_KEYS>: [mean, std]}}`` of one model's per-scene columns.

    Per seed, each key is its mean over the scenes where it is defined (finite); ``count`` is the scenes with
    a scored agent at h and ``ccr_count`` those with two or more (where CCR is defined), under the first seed.
    """
    values = {key: model_columns(columns, model, f"scene/{key}") for key in JOINT_KEYS}
    every = slice(None)
    out = {}
    for i, h in enumerate(columns["horizons"].tolist()):
        cell = {"count": int(np.isfinite(values["minJointFDE"][0, :, i]).sum()),
                "ccr_count": int(np.isfinite(values["CCR"][0, :, i]).sum()), "seeds": len(values["minJointFDE"])}
        for key, table in values.items():
            per_seed = focal_mean(table[..., i], every)
            cell[key] = list(mean_std(per_seed)) if np.isfinite(per_seed).all() else None
        out[h] = cell
    return out


def joint_summary(columns: dict[str, np.ndarray], meta: dict) -> dict:
    """Table 1 under joint metrics: ``{"table1": {label: _joint_fixed}, "fsn_minus_control": {variant: {h:
    interval}}}``, the interval that of the per-scene minJointFDE of the variant minus IR+ft, over scenes."""
    if "scene/sample" not in columns:
        from fsn_plugin.config import ConfigError

        raise ConfigError("per_agent.npz: no per-scene columns (scene/...) for eval.metrics joint: it was evaluated "
                          "with marginal metrics, or by a version without them; fsn eval the run on its val split "
                          "to write them")
    out: dict = {"table1": {label: _joint_fixed(columns, model) for label, model in meta["table1"]},
                 "fsn_minus_control": {}}
    for variant, info in meta["variants"].items():
        fde, seeds = paired(columns, info["model"], meta["control"], "scene/minJointFDE")
        out["fsn_minus_control"][variant] = {h: _interval(fde[..., i], seeds, "scenes", groups_of(columns, scenes=True))
                                             for i, h in enumerate(columns["horizons"].tolist())}
    return out


def _adaptive(columns: dict[str, np.ndarray], model: str, control: str, labels: np.ndarray | None) -> dict:
    """Adaptive-mode metrics of ``model`` over its seeds, beside ``control`` cut to the same horizons."""
    focal, seeds = columns["focal"], seeds_of(columns, model)
    out: dict = {"seeds": len(seeds)}
    per_seed = {key: [] for key in ("minFDE", "minADE", "mean_horizon", "control_minFDE", "control_minADE")}
    diffs = []
    for s in seeds:
        chosen = columns[f"chosen/{model}/s{s}"]
        fde, ade = columns[f"adaptive_minFDE/{model}/s{s}"], columns[f"adaptive_minADE/{model}/s{s}"]
        counts = focal & np.isfinite(fde)
        ctrl_fde = at_chosen(columns, f"{control}/s{s}", chosen, "minFDE")
        ctrl_ade = at_chosen(columns, f"{control}/s{s}", chosen, "minADE")
        per_seed["minFDE"].append(fde[counts].mean())
        per_seed["minADE"].append(ade[counts].mean())
        per_seed["mean_horizon"].append(chosen[counts].mean())
        per_seed["control_minFDE"].append(np.nanmean(ctrl_fde[counts]))
        per_seed["control_minADE"].append(np.nanmean(ctrl_ade[counts]))
        diffs.append(np.where(counts, fde - ctrl_fde, np.nan))
    out.update({key: list(mean_std(values)) for key, values in per_seed.items()})
    out["count"] = int((focal & np.isfinite(columns[f"adaptive_minFDE/{model}/s{seeds[0]}"])).sum())
    out["vs_control_same_horizons"] = _interval(np.stack(diffs)[:, focal], seeds, groups=groups_of(columns, focal))
    if labels is not None:
        out["apm"] = _apm(columns, model, seeds, labels)
    return out


def _apm(columns: dict[str, np.ndarray], model: str, seeds: list[int], labels: np.ndarray) -> dict:
    """APM accuracy against the labels on the focal agents and on all labelled agents, with chance levels."""
    labelled = labels > 0
    out = {}
    for name, agents in (("focal", labelled & columns["focal"]), ("all", labelled)):
        hits = [float((columns[f"chosen/{model}/s{s}"][agents] == labels[agents]).mean()) if agents.any() else None
                for s in seeds]
        out[name] = {"accuracy": list(mean_std(hits)) if agents.any() else None, "agents": int(agents.sum()),
                     "chance": majority_share(labels[agents])}
    agents = labelled & columns["focal"]
    horizons = sorted(set(labels[labelled].tolist()) | {int(h) for s in seeds for h in columns[f"chosen/{model}/s{s}"]})
    confusion = np.zeros((len(horizons), len(horizons)), dtype=np.int64)  # [label, chosen], summed over seeds
    index = {h: i for i, h in enumerate(horizons)}
    for s in seeds:
        for truth, chosen in zip(labels[agents], columns[f"chosen/{model}/s{s}"][agents]):
            confusion[index[int(truth)], index[int(chosen)]] += 1
    out["confusion"] = {"horizons": horizons, "counts": confusion.tolist()}
    return out


def label_split(labels: np.ndarray, full_future: np.ndarray, horizons: list[int]) -> dict:
    """Label histograms of full-future and censored agents (a track ending early bounds its label)."""
    out = {}
    for name, agents in (("full_future", full_future), ("censored", ~full_future)):
        values = labels[agents]
        out[name] = {str(h): int((values == h).sum()) for h in horizons} | {"none": int((values < 0).sum())}
    return out


def summarize(columns: dict[str, np.ndarray], meta: dict) -> dict:
    """The numbers of Table 1 and Table 2 from the per-agent columns.

    ``meta``: ``table1`` [[row label, model], ...], ``control`` (the IR+ft model), ``variants`` {variant: {"score",
    "kl", "model"}}, ``main`` (the Table 1 variant), ``miss_threshold_m``, ``future``, ``metrics`` (``joint``
    adds ``joint``: :func:`joint_summary`; the per-agent keys stay, Table 2 and the figures read them).
    """
    threshold, control = meta["miss_threshold_m"], meta["control"]
    out: dict = {"table1": {label: _fixed(columns, model, threshold) for label, model in meta["table1"]},
                 "fsn_minus_control": {}, "table2": {}}
    for variant, info in meta["variants"].items():
        model = info["model"]
        fde, seeds = paired(columns, model, control, "minFDE")
        focal = columns["focal"]
        out["fsn_minus_control"][variant] = {
            h: _interval(fde[:, focal, i], seeds, groups=groups_of(columns, focal))
            for i, h in enumerate(columns["horizons"].tolist())}
        labels = columns.get(f"label/{info['score']}")
        out["table2"][variant] = {"score": info["score"], "kl": info["kl"],
                                  "fixed": _fixed(columns, model, threshold)[meta["future"]],
                                  "adaptive": _adaptive(columns, model, control, labels)}
    out["labels"] = {name[len("label/"):]: label_split(columns[name], columns["full_future"],
                                                        meta["label_horizons"])
                     for name in columns if name.startswith("label/")}
    if meta.get("metrics") == "joint":
        out["joint"] = joint_summary(columns, meta)
    return out
