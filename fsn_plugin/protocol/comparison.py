"""The observation-length x horizon comparison of training strategies ("evaluation matrix"): its summary,
tables (Markdown, CSV, JSON) and figures.

Input: the per-agent columns of one evaluation (:func:`fsn_plugin.protocol.evaluate.evaluate`; one row per
agent of the split) in which every strategy S, seed s and observation length L (history steps the model
was given) has the model key ``"<S>/s<s>@L<L>"``, i.e. the columns ``minFDE/<S>/s<s>@L<L>``,
``minADE/...`` and ``p_best/...`` [agents, H] (m; NaN where the agent does not count), beside ``focal``
[agents] (bool) and ``horizons`` [H] (steps). A strategy name may contain '+' (``orig+ft``, ``fsn+lakd``)
and spaces (``orig+ft x3``).

What is measured, per strategy, observation length L and horizon h (the cells of Table 1, computed with the
same functions: :func:`fsn_plugin.protocol.summary.focal_mean`, ``mean_std``):

- minADE, minFDE (m): the mean over the focal agents that count of the best mode's error, per seed; the cell
  is [mean, std] over seeds (std None for one seed);
- MR: the share of those agents with minFDE > ``miss_threshold_m``, same seed treatment;
- the **average over observation lengths** per horizon (LaKD's protocol): per seed, the mean over the
  evaluated lengths of the per-length metric, then [mean, std] over seeds;
- differences against the strategy's equal-compute ``control`` and against ``reference``: at every cell and
  for the averaged column, the mean paired difference of minFDE and minADE with its paired bootstrap 95%
  interval over scenes (a recording's windows together) and seeds (:func:`fsn_plugin.protocol.summary.paired_bootstrap` through
  ``summary._interval``). Seed s of the strategy is paired with seed s of the other model where it has it,
  else with its first seed (the ``pairing`` entry records which); only focal agents finite under both models
  (and, for the averaged column, at every length) enter. The averaged difference is the mean over agents of
  each agent's mean-over-lengths difference: equal to the difference of the averaged metrics when the same
  agents count at every length (the agents counted at a horizon do not depend on the model).

Every key of the summary is a string (lengths and horizons included: ``cells["20"]["30"]``) and every
number finite or None, so ``json.loads(json.dumps(summary))`` gives it back unchanged.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Callable

import numpy as np

from fsn_plugin.io import atomic_write_json, atomic_write_text
from fsn_plugin.protocol.formatting import cell as _cell, interval as _interval_text, pm as _pm
from fsn_plugin.protocol.report import gate_headline, gate_markdown
from fsn_plugin.protocol.summary import _interval, focal_mean, groups_of, mean_std

CELL_KEYS = ("minADE", "minFDE", "MR")  # the order LaKD's tables give (K = 6: the best of the modes)
TOP_CELL_KEYS = ("minADE@1", "minFDE@1", "MR@1")  # K = 1: the most probable mode
DIFF_KEYS = ("minFDE", "minADE")
PAPER_LABEL = "reported by LaKD (full Argoverse 1)"


def model_key(strategy: str, seed: int, length: int) -> str:
    """The model key of ``strategy`` under ``seed`` at observation length ``length``: ``"<S>/s<seed>@L<L>"``."""
    return f"{strategy}/s{seed}@L{length}"


def _column(columns: dict[str, np.ndarray], key: str, strategy: str, seed: int, length: int) -> np.ndarray:
    model = model_key(strategy, seed, length)
    name = f"{key}/{model}"
    if name not in columns:
        raise ValueError(f"comparison: column {name!r} is missing for strategy {strategy!r} (seed {seed}, "
                         f"observation length {length}): the evaluation has no model {model!r}")
    return np.asarray(columns[name], dtype=np.float64)


def _stack(columns: dict[str, np.ndarray], key: str, strategy: str, seeds: list[int], length: int) -> np.ndarray:
    """[S, agents, H] of ``key`` for ``strategy`` at ``length`` over ``seeds``."""
    return np.stack([_column(columns, key, strategy, s, length) for s in seeds])


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _json_interval(interval: dict) -> dict:
    """``summary._interval``'s dict with NaN (no agent left) as None."""
    return {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in interval.items()}


def _check_meta(columns: dict[str, np.ndarray], meta: dict) -> tuple[list[str], list[int], list[int]]:
    """Validate ``meta`` against itself and the columns; returns (strategy order, lengths, horizons)."""
    strategies = meta["strategies"]
    order = list(meta.get("order") or strategies)
    for name in order:
        if name not in strategies:
            raise ValueError(f"comparison: meta order names {name!r}, which is not among the strategies "
                             f"{sorted(strategies)}")
    order += [name for name in strategies if name not in order]
    for name, info in strategies.items():
        if not info.get("seeds"):
            raise ValueError(f"comparison: strategy {name!r} declares no seeds")
        control = info.get("control")
        if control is not None and control not in strategies:
            raise ValueError(f"comparison: the control {control!r} of strategy {name!r} is not among the "
                             f"strategies {sorted(strategies)}")
        if control == name:
            raise ValueError(f"comparison: strategy {name!r} is its own control")
    reference = meta.get("reference")
    if reference is not None and reference not in strategies:
        raise ValueError(f"comparison: the reference {reference!r} is not among the strategies {sorted(strategies)}")
    lengths = [int(L) for L in meta["lengths"]]
    if int(meta["full_length"]) not in lengths:
        raise ValueError(f"comparison: full_length {meta['full_length']} is not among the evaluated lengths {lengths}")
    horizons = [int(h) for h in np.asarray(columns["horizons"]).tolist()]
    for h in [int(meta["future"]), *map(int, meta.get("table_horizons") or [])]:
        if h not in horizons:
            raise ValueError(f"comparison: horizon {h} (future / table_horizons) is not among the evaluated "
                             f"horizons {horizons}")
    for name in order:
        for length in lengths:
            for seed in strategies[name]["seeds"]:
                for key in ("minFDE", "minADE"):
                    _column(columns, key, name, seed, length)
    return order, lengths, horizons


def _per_seed(columns: dict[str, np.ndarray], strategy: str, seeds: list[int], length: int,
              threshold: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-seed focal means ({key: [S, H]}) and the count of focal agents that count per horizon [H] (seed 0)."""
    focal = np.asarray(columns["focal"], dtype=bool)
    values = {}
    sources = [("", "minFDE", "minADE"), ("@1", "topFDE", "topADE")]
    if f"topFDE/{model_key(strategy, seeds[0], length)}" not in columns:  # a matrix written before K = 1
        sources = sources[:1]
    for suffix, fde_key, ade_key in sources:
        fde, ade = _stack(columns, fde_key, strategy, seeds, length), _stack(columns, ade_key, strategy, seeds, length)
        missed = np.where(np.isfinite(fde), (fde > threshold).astype(np.float64), np.nan)
        values |= {f"minADE{suffix}": focal_mean(ade, focal), f"minFDE{suffix}": focal_mean(fde, focal),
                   f"MR{suffix}": focal_mean(missed, focal)}
    count = np.isfinite(_stack(columns, "minFDE", strategy, seeds[:1], length)[0][focal]).sum(0)
    return values, count


def _cell_of(per_seed: dict[str, np.ndarray], i: int, count: int, seeds: int) -> dict:
    cell: dict = {"count": int(count), "seeds": seeds}
    for key in CELL_KEYS + TOP_CELL_KEYS:
        values = per_seed[key][:, i] if key in per_seed else None
        cell[key] = list(mean_std(values)) if values is not None and count and np.isfinite(values).all() else None
    return cell


def _pairing(seeds: list[int], other: str, other_seeds: list[int]) -> tuple[list[int], dict]:
    """The seed of ``other`` each seed is paired with, and the record of it for the summary."""
    paired = [s if s in other_seeds else other_seeds[0] for s in seeds]
    if paired == seeds:
        note = f"seed s paired with {other} seed s"
    else:
        note = (", ".join(f"seed {s} with {other} seed {p}" for s, p in zip(seeds, paired))
                + f" ({other} has seed{'s' if len(other_seeds) > 1 else ''} {', '.join(map(str, other_seeds))})")
    return paired, {"seeds": {str(s): p for s, p in zip(seeds, paired)}, "note": note}


def _difference(columns: dict[str, np.ndarray], strategy: str, seeds: list[int], other: str,
                other_seeds: list[int], lengths: list[int], horizons: list[int]) -> dict:
    """``strategy`` minus ``other`` at every (length, horizon) and averaged over lengths, minFDE and minADE."""
    focal = np.asarray(columns["focal"], dtype=bool)
    paired, record = _pairing(seeds, other, other_seeds)
    out: dict = {"against": other, "pairing": record, "cells": {}, "averaged": {}}
    by_length = {}
    for key in DIFF_KEYS:
        by_length[key] = np.stack([
            np.stack([_column(columns, key, strategy, s, L)[focal] - _column(columns, key, other, p, L)[focal]
                      for s, p in zip(seeds, paired)]) for L in lengths])  # [lengths, S, focal agents, H]
    groups = groups_of(columns, focal)
    for j, L in enumerate(lengths):
        out["cells"][str(L)] = {str(h): {key: _json_interval(_interval(by_length[key][j][..., i], seeds, groups=groups))
                                         for key in DIFF_KEYS} for i, h in enumerate(horizons)}
    for i, h in enumerate(horizons):
        # an agent's mean difference over the lengths; NaN (left out) where it does not count at one of them
        out["averaged"][str(h)] = {key: _json_interval(_interval(by_length[key][..., i].mean(0), seeds, groups=groups))
                                   for key in DIFF_KEYS}
    return out


def summarize_matrix(columns: dict[str, np.ndarray], meta: dict) -> dict:
    """The numbers of the observation-length x horizon comparison (JSON-serialisable; all keys strings).

    Args:
        columns: per-agent columns (module docstring): ``focal`` [agents], ``horizons`` [H] and
            ``minFDE/<S>/s<seed>@L<L>``, ``minADE/...`` [agents, H] (m) for every declared strategy, seed and
            length.
        meta: ``strategies`` {name: {"seeds", "control" (a strategy name or None), "cost" (training
            sample-passes / train size, i.e. epochs), "description"}}, ``order`` (table order), ``reference``
            (a strategy name), ``lengths`` (observation lengths, steps), ``full_length`` (one of them),
            ``future``, ``table_horizons`` (steps), ``miss_threshold_m`` (m), optional ``paper`` {"source",
            "rows": {name: [value per column]}, optional "columns" (default minADE, minFDE, MR; the K = 1
            keys minADE@1, minFDE@1, MR@1 too), optional "labels" {name: the row's label}}.

    Returns:
        ``{"meta": {...}, "strategies": {name: {"seeds", "control", "cost", "description",
        "cells": {L: {h: {"count", "seeds", "minADE", "minFDE", "MR"}}}, "averaged": {h: {"count" (the fewest
        over lengths), "seeds", "lengths", "minADE", "minFDE", "MR"}}, "vs_control", "vs_reference"}}}``; a
        metric is [mean, std or None] over seeds, or None where no agent counts; ``vs_*`` is None (no control;
        the reference itself) or ``{"against", "pairing": {"seeds": {seed: paired seed}, "note"}, "cells": {L:
        {h: {"minFDE": interval, "minADE": interval}}}, "averaged": {h: {...}}}``, an interval being
        ``{"mean", "low", "high", "agents", "seeds", "excludes_zero"}`` (m; None where no agent is left).

    Raises:
        ValueError: a declared model's column is missing, a control or the reference is not a strategy, the
            full length is not evaluated, or ``future`` / a table horizon is not an evaluated horizon.
    """
    order, lengths, horizons = _check_meta(columns, meta)
    strategies, reference = meta["strategies"], meta.get("reference")
    threshold = float(meta["miss_threshold_m"])
    paper = meta.get("paper")
    out: dict = {"meta": {
        "order": order, "reference": reference, "lengths": lengths, "full_length": int(meta["full_length"]),
        "future": int(meta["future"]), "horizons": horizons,
        "table_horizons": [int(h) for h in meta.get("table_horizons") or horizons],
        "miss_threshold_m": threshold, "focal_agents": int(np.asarray(columns["focal"], dtype=bool).sum()),
        "paper": None if not paper else {
            "source": paper.get("source", ""), "columns": list(paper.get("columns") or CELL_KEYS),
            "labels": dict(paper.get("labels") or {}),
            "rows": {name: [float(v) for v in row] for name, row in paper.get("rows", {}).items()}}},
        "strategies": {}}
    for name in order:
        info = strategies[name]
        seeds = [int(s) for s in info["seeds"]]
        entry: dict = {"seeds": seeds, "control": info.get("control"),
                       "cost": None if info.get("cost") is None else float(info["cost"]),
                       "description": info.get("description", ""), "cells": {}, "averaged": {}}
        per_length = {L: _per_seed(columns, name, seeds, L, threshold) for L in lengths}
        for L, (per_seed, counts) in per_length.items():
            entry["cells"][str(L)] = {str(h): _cell_of(per_seed, i, counts[i], len(seeds))
                                      for i, h in enumerate(horizons)}
        averaged = {key: np.mean([per_length[L][0][key] for L in lengths], axis=0)  # [S, H]
                    for key in per_length[lengths[0]][0]}
        for i, h in enumerate(horizons):
            count = min(int(per_length[L][1][i]) for L in lengths)
            entry["averaged"][str(h)] = _cell_of(averaged, i, count, len(seeds)) | {"lengths": lengths}
        control = info.get("control")
        entry["vs_control"] = None if control is None else _difference(
            columns, name, seeds, control, [int(s) for s in strategies[control]["seeds"]], lengths, horizons)
        entry["vs_reference"] = None if reference is None or reference == name else _difference(
            columns, name, seeds, reference, [int(s) for s in strategies[reference]["seeds"]], lengths, horizons)
        out["strategies"][name] = entry
    return out


# ---------------------------------------------------------------------------------------------- tables


def _cost(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"


def _diff_text(interval: dict | None) -> str:
    """'+0.123 [+0.050, +0.200]*' (report's format, * where the 95% interval excludes 0), '-' for none."""
    if interval is None or interval["agents"] == 0:
        return "-"
    return _interval_text(interval)


def _lengths_text(meta: dict) -> str:
    """The evaluated observation lengths, and whether they are LaKD's protocol (every length 2..H)."""
    lengths, full = meta["lengths"], meta["full_length"]
    if lengths == list(range(2, full + 1)):
        return f"2..{full} (every length: LaKD's protocol)"
    return ", ".join(map(str, lengths)) + f" (a subset of LaKD's 2..{full})"


def _main_table(summary: dict) -> str:
    meta = summary["meta"]
    full, future, horizons = str(meta["full_length"]), str(meta["future"]), meta["table_horizons"]
    lines = ["| Strategy | seeds | cost (epochs) | "
             + " | ".join(f"{h} steps, full history" for h in horizons)
             + f" | {future} steps, mean over lengths {_lengths_text(meta)} |",
             "|---" * (len(horizons) + 4) + "|"]
    for name, entry in summary["strategies"].items():
        cells = entry["cells"][full]
        lines.append(f"| {name} | {len(entry['seeds'])} | {_cost(entry['cost'])} | "
                     + " | ".join(_cell(cells[str(h)], CELL_KEYS) for h in horizons)
                     + f" | {_cell(entry['averaged'][future], CELL_KEYS)} |")
    return "\n".join(lines)


def _differences_table(summary: dict, which: str) -> str:
    """Differences of every strategy to its control (``which`` = "vs_control") or to the reference."""
    meta = summary["meta"]
    full, future = str(meta["full_length"]), str(meta["future"])
    against = "control" if which == "vs_control" else f"reference ({meta['reference']})"
    lines = [f"| Strategy − {against} | against | minFDE, {future} steps, full history | minADE, {future} steps, "
             f"full history | minFDE, {future} steps, mean over lengths | minADE, {future} steps, mean over "
             "lengths | seed pairing |", "|---" * 7 + "|"]
    for name, entry in summary["strategies"].items():
        diff = entry[which]
        if diff is None:
            continue
        at_full, averaged = diff["cells"][full][future], diff["averaged"][future]
        lines.append(f"| {name} | {diff['against']} | {_diff_text(at_full['minFDE'])} | "
                     f"{_diff_text(at_full['minADE'])} | {_diff_text(averaged['minFDE'])} | "
                     f"{_diff_text(averaged['minADE'])} | {diff['pairing']['note']} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def _per_length_table(summary: dict) -> str:
    meta = summary["meta"]
    future = str(meta["future"])
    lines = ["| Strategy | " + " | ".join(f"L = {L}" for L in meta["lengths"]) + " | mean over lengths |",
             "|---" * (len(meta["lengths"]) + 2) + "|"]
    for name, entry in summary["strategies"].items():
        lines.append(f"| {name} | " + " | ".join(_pm(entry["cells"][str(L)][future]["minFDE"]) for L in meta["lengths"])
                     + f" | {_pm(entry['averaged'][future]['minFDE'])} |")
    return "\n".join(lines)


def _top_table(summary: dict) -> str:
    """K = 1 (each agent's most probable mode) at ``future``: full history and the mean over lengths."""
    meta = summary["meta"]
    full, future = str(meta["full_length"]), str(meta["future"])
    lines = [f"| Strategy | seeds | {future} steps, full history | {future} steps, mean over lengths |", "|---" * 4 + "|"]
    for name, entry in summary["strategies"].items():
        if entry["cells"][full][future].get("minFDE@1") is None:
            continue
        lines.append(f"| {name} | {len(entry['seeds'])} | {_cell(entry['cells'][full][future], TOP_CELL_KEYS)} | "
                     f"{_cell(entry['averaged'][future], TOP_CELL_KEYS)} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def _paper_table(summary: dict) -> str:
    """Our averaged-over-lengths cells at ``future`` beside the rows LaKD reports, in the paper's columns."""
    meta, paper = summary["meta"], summary["meta"]["paper"]
    if not paper or not paper["rows"]:
        return ""
    future, names = str(meta["future"]), paper["columns"]
    ours = summary["strategies"]
    lines = [f"| Strategy | measured here: {' / '.join(names)}, {future} steps, mean over lengths "
             f"{_lengths_text(meta)} | {PAPER_LABEL}: {' / '.join(names)} |", "|---|---|---|"]
    for name in [n for n in ours if n in paper["rows"]] + [n for n in paper["rows"] if n not in ours]:
        cell = ours[name]["averaged"][future] if name in ours else None
        measured = " / ".join(_pm(cell.get(key)) for key in names) if cell and cell["count"] else "-"
        label = paper.get("labels", {}).get(name, name)
        lines.append(f"| {label} | {measured} | " + " / ".join(f"{v:.4f}" for v in paper["rows"][name]) + " |")
    return "\n".join(lines)


def comparison_markdown(summary: dict) -> str:
    """The comparison as Markdown: the main table (full history at every table horizon, and the mean over
    observation lengths at ``future``, with each strategy's cost), the differences to each strategy's control
    and to the reference with their intervals, minFDE at ``future`` per observation length, and the rows
    reported by LaKD beside ours (quoted, never measured here)."""
    meta = summary["meta"]
    lengths = _lengths_text(meta)
    parts = [
        "# Observation length x horizon comparison", "",
        f"Cells minADE / minFDE (m) / MR (minFDE > {meta['miss_threshold_m']:g} m) of the {meta['focal_agents']} "
        f"focal agents (K = 6: the best of the modes), mean ± std over seeds where a strategy has several; full "
        f"history = {meta['full_length']} observed steps; \"mean over lengths\" = the mean of the per-length "
        f"metric over the observation lengths {lengths}; cost = training sample-passes / train size "
        "(epochs).", "", _main_table(summary), ""]
    notes = {name: e["description"] for name, e in summary["strategies"].items() if e["description"]}
    if notes:
        parts += [*(f"- **{name}**: {text}" for name, text in notes.items()), ""]
    parts += ["## Differences", "",
              "Mean paired difference (m; negative: the strategy is better) with its paired bootstrap 95% "
              "interval over scenes (a recording's windows together) and seeds, * where it excludes 0. A strategy's "
              "seed s is paired with the "
              "other's seed s where it has it, else with its first seed (last column).", ""]
    for which in ("vs_control", "vs_reference"):
        table = _differences_table(summary, which)
        if table:
            parts += [table, ""]
    top = _top_table(summary)
    if top:
        parts += ["## K = 1: each agent's most probable mode", "",
                  "minADE@1 / minFDE@1 (m) / MR@1 of the mode each model ranks first.", "", top, ""]
    parts += [f"## minFDE (m) at {meta['future']} steps per observation length (steps)", "",
              _per_length_table(summary), ""]
    paper = _paper_table(summary)
    if paper:
        parts += [f"## Measured here and {PAPER_LABEL}", "",
                  f"The right column is quoted from {meta['paper']['source']}: reported numbers on another "
                  "dataset size and setup, not measured here and not comparable cell for cell.", "", paper, ""]
    gate = summary.get("gate")
    if gate is not None:
        first = gate_headline(gate)
        parts = ([first, ""] if first else []) + parts + [gate_markdown(gate, "dev_curve.png"), ""]
    return "\n".join(parts)


CSV_HEADER = ["kind", "strategy", "against", "length", "horizon", "metric", "mean", "std", "low", "high",
              "excludes_zero", "count", "seeds", "cost", "source"]


def comparison_csv(summary: dict) -> str:
    """Every number of the summary in long format, header :data:`CSV_HEADER`. ``kind``: ``measured`` (a
    cell: mean, std over seeds, count), ``difference`` (mean, low, high, excludes_zero, count = agents, against
    the control or the reference) or ``reported`` (a row quoted from the paper, ``source`` naming it);
    ``length`` is an observation length or ``mean`` (the average over lengths)."""
    meta = summary["meta"]
    rows: list[list] = [CSV_HEADER]
    for name, entry in summary["strategies"].items():
        seeds, cost = len(entry["seeds"]), entry["cost"]
        blocks = [*((L, entry["cells"][str(L)]) for L in meta["lengths"]), ("mean", entry["averaged"])]
        for length, by_h in blocks:
            for h in meta["horizons"]:
                cell = by_h[str(h)]
                for key in CELL_KEYS:
                    mean, std = cell[key] or (None, None)
                    rows.append(["measured", name, "", length, h, key, mean, std, "", "", "", cell["count"], seeds,
                                 cost, ""])
        for which in ("vs_control", "vs_reference"):
            diff = entry[which]
            if diff is None:
                continue
            blocks = [*((L, diff["cells"][str(L)]) for L in meta["lengths"]), ("mean", diff["averaged"])]
            for length, by_h in blocks:
                for h in meta["horizons"]:
                    for key in DIFF_KEYS:
                        i = by_h[str(h)][key]
                        rows.append(["difference", name, diff["against"], length, h, key, i["mean"], "", i["low"],
                                     i["high"], i["excludes_zero"], i["agents"], i["seeds"], cost,
                                     diff["pairing"]["note"]])
    paper = meta["paper"]
    for name, values in (paper["rows"] if paper else {}).items():
        for key, value in zip(paper["columns"], values):
            rows.append(["reported", name, "", "mean", meta["future"], key, value, "", "", "", "", "", "", "",
                         f"{PAPER_LABEL}: {paper['source']}"])
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(["" if v is None else v for v in row] for row in rows)
    return buffer.getvalue()


def write_comparison(summary: dict, out_dir: Path, plots: bool = True,
                     log: Callable[[str], None] = print) -> list[Path]:
    """Write ``comparison.md``, ``comparison.csv`` and ``comparison.json`` into ``out_dir`` (atomically) and,
    with ``plots``, each strategy's minFDE heat map and its difference map to the reference
    (:func:`fsn_plugin.protocol.plots.comparison_plots`; skipped with a line to ``log`` without matplotlib).
    Returns the paths written."""
    out_dir = Path(out_dir)
    written = [out_dir / "comparison.md", out_dir / "comparison.csv", out_dir / "comparison.json"]
    atomic_write_text(written[0], comparison_markdown(summary))
    atomic_write_text(written[1], comparison_csv(summary))
    atomic_write_json(written[2], summary)
    if summary.get("gate") is not None:
        written.append(out_dir / "gate.json")
        atomic_write_json(written[-1], summary["gate"])
    if plots:
        try:
            from fsn_plugin.protocol import plots as figures
        except ImportError:
            log("comparison plots skipped: matplotlib is not installed (pip install 'fsn-plugin[plots]')")
        else:
            written += figures.comparison_plots(summary, out_dir)
            if summary.get("gate") is not None:
                written.append(out_dir / "dev_curve.png")
                figures.dev_curve(summary["gate"], written[-1])
    return written
