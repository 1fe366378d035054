"""Tables (Markdown and CSV), the metrics CSV and the figures of an evaluated run.

``results.json`` (written by an evaluation) holds:
    meta        what was evaluated: ``table1`` [[row label, model], ...] in table order, ``control`` (IR+ft), ``variants``
                {variant: {"score", "kl", "model"}}, ``main``, seeds, labels source, CV window, split, ...
    summary     :func:`fsn_plugin.protocol.summary.summarize` of the per-agent columns (``per_agent.npz``):
                cells are [mean, std over seeds]; intervals are paired bootstrap 95% intervals; under joint
                metrics (meta ``metrics``) ``summary["joint"]`` holds Table 1 and its intervals over scenes
    figures     a few scenes (lanes, history, truth, modes with probabilities, every agent's chosen horizon)
    gate        the convergence gate of the base model (:mod:`fsn_plugin.protocol.gate`; also ``gate.json``)
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Callable

from fsn_plugin.io import atomic_write_text
from fsn_plugin.metrics import JOINT_KEYS
from fsn_plugin.protocol import paper
from fsn_plugin.protocol.formatting import MARGINAL_CELL, cell as _cell, interval as _interval, pm as _pm

JOINT_CELL = ("minJointADE", "minJointFDE", "CCR")  # Table 1's cells under joint metrics, per scene


def load_results(path: Path) -> dict:
    """``results.json`` with its horizon keys turned back into ints."""
    results = json.loads(Path(path).read_text())
    summary = results["summary"]
    summary["table1"] = {row: {int(h): c for h, c in cells.items()} for row, cells in summary["table1"].items()}
    summary["fsn_minus_control"] = {v: {int(h): c for h, c in cells.items()}
                                    for v, cells in summary["fsn_minus_control"].items()}
    for part in ("table1", "fsn_minus_control") if "joint" in summary else ():
        summary["joint"][part] = {key: {int(h): c for h, c in cells.items()}
                                  for key, cells in summary["joint"][part].items()}
    return results


def _table1_source(results: dict) -> tuple[dict, tuple[str, ...], str, str]:
    """What Table 1 shows: (the summary part with ``table1`` and ``fsn_minus_control``, the cell keys, the
    interval's metric, the interval's unit): per agent, or per scene under joint metrics."""
    if results["meta"].get("metrics") == "joint":
        return results["summary"]["joint"], JOINT_CELL, "minJointFDE", "scenes"
    return results["summary"], MARGINAL_CELL, "minFDE", "agents"


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def table1(results: dict) -> tuple[str, list[list]]:
    """Table 1 with the FSN − IR+ft intervals per horizon (Markdown, CSV rows)."""
    meta = results["meta"]
    summary, keys, metric, unit = _table1_source(results)
    horizons = [h for h in sorted(summary["table1"][meta["control_label"]]) if h in meta["table_horizons"]]
    header = "| Method | seeds | " + " | ".join(f"{h} steps" for h in horizons) + " |"
    lines = [header, "|---" * (len(horizons) + 2) + "|"]
    rows = [["method", "seeds", "horizon", "count", *(f"{k}{s}" for k in keys for s in ("", "_std"))]]
    for label, _ in meta["table1"]:
        cells = summary["table1"][label]
        seeds = cells[horizons[0]]["seeds"]
        lines.append(f"| {label} | {seeds} | " + " | ".join(_cell(cells[h], keys) for h in horizons) + " |")
        for h in horizons:
            c = cells[h]
            rows.append([label, seeds, h, c["count"]] + [x for key in keys for x in (c[key] or [None, None])])
    main = summary["fsn_minus_control"][meta["main"]]
    lines.append(f"| FSN − IR+ft, {metric}, 95% interval | {main[horizons[0]]['seeds']} | "
                 + " | ".join(_interval(main[h], unit) for h in horizons) + " |")
    return "\n".join(lines), rows


def base_model_check(results: dict) -> str | None:
    """A warning line where the base model (IR) is not better than constant velocity at some Table 1 horizon
    (minFDE; minJointFDE under joint metrics), else None: such a model is undertrained or broken, and methods
    trained from it differ by training length more than by what they do."""
    meta = results["meta"]
    summary, _, metric, _ = _table1_source(results)
    label = {model: name for name, model in meta["table1"]}
    if "IR" not in label or "CV" not in label:
        return None
    ir, cv = summary["table1"][label["IR"]], summary["table1"][label["CV"]]
    worse = [h for h in meta["table_horizons"]
             if ir[h]["count"] and cv[h]["count"] and ir[h][metric][0] >= cv[h][metric][0]]
    if not worse:
        return None
    pairs = ", ".join(f"{h} steps {ir[h][metric][0]:.3f} against {cv[h][metric][0]:.3f} m" for h in worse)
    return (f"**Warning: the IR model is not better than constant velocity ({metric}: {pairs}).** It is "
            "undertrained or broken (tools/ir_probe.py scores it on its own training scenes too); differences "
            "between methods trained from it measure training length more than the methods.")


def gate_headline(gate: dict) -> str | None:
    """The first line of a page whose base has not converged (None where it has)."""
    if gate["converged"]:
        return None
    F = gate["future"]
    gain = gate[f"control_gain_{F}"]
    if gate["best_epoch"] == 0:
        return (f"**Not converged: the base {gate['base']} never improved on its initialisation (its stage kept "
                "epoch 0 by the dev minFDE). It learned nothing; this page makes no claim about methods.**")
    return (f"**Not converged: {gate['control']} still beats its base {gate['base']} by {-gain['mean']:.3f} m "
            f"minFDE at {F} steps (95% interval [{gain['low']:+.3f}, {gain['high']:+.3f}] m of control − base, "
            f"more than {gate['gain_share']:.0%} of the base's {gate[f'base_minfde_{F}']:.3f} m). Differences "
            "between methods on this page measure training length; it makes no claim about methods.**")


def gate_markdown(gate: dict, curve_figure: str | None = None) -> str:
    """The gate as a Markdown section: the base's stopping, the verdict, ``control − base`` per horizon."""
    F = gate["future"]
    cv = gate[f"cv_minfde_{F}"]
    lines = ["## Convergence gate", "",
             f"Base **{gate['base']}**: trained {gate['stopped_epoch']} of its {gate['budget']} budgeted epochs "
             f"and kept epoch {gate['best_epoch']} (the lowest dev minFDE; dev split of {gate['dev_size']} scenes "
             f"held out of the train data); minFDE at {F} steps {gate[f'base_minfde_{F}']:.3f} m"
             + (f", constant velocity {cv:.3f} m" if cv is not None else "") + ". "
             + ("Converged: its control does not beat it by more than "
                f"{gate['gain_share']:.0%} with an interval excluding 0." if gate["converged"] else
                "**Not converged**: it never improved on its initialisation." if gate["best_epoch"] == 0 else
                "**Not converged**: its control beats it (below)."), ""]
    if curve_figure:
        lines += [f"![dev curve of {gate['base']}]({curve_figure})", ""]
    horizons = sorted(int(h) for h in gate["control_minus_base"])
    lines += [f"| {gate['control']} − {gate['base']} (minFDE, m) | " + " | ".join(f"{h} steps" for h in horizons)
              + " |", "|---" * (len(horizons) + 1) + "|",
              "| 95% interval | " + " | ".join(_interval(gate["control_minus_base"][str(h)]) for h in horizons)
              + " |"]
    return "\n".join(lines)


def intervals(results: dict) -> tuple[str, list[list]]:
    """Every FSN variant's minFDE (joint metrics: minJointFDE) difference to IR+ft per horizon (Markdown, CSV rows)."""
    meta = results["meta"]
    summary, _, metric, unit = _table1_source(results)
    horizons = meta["table_horizons"]
    lines = [f"| Variant − IR+ft ({metric}, m) | seeds | " + " | ".join(f"{h} steps" for h in horizons) + " |",
             "|---" * (len(horizons) + 2) + "|"]
    rows = [["variant", "seeds", "horizon", unit, "mean", "low", "high", "excludes_zero"]]
    for variant, by_h in summary["fsn_minus_control"].items():
        lines.append(f"| {variant} | {by_h[horizons[0]]['seeds']} | "
                     + " | ".join(_interval(by_h[h], unit) for h in horizons) + " |")
        rows.extend([variant, by_h[h]["seeds"], h, by_h[h][unit], by_h[h]["mean"], by_h[h]["low"], by_h[h]["high"],
                     by_h[h]["excludes_zero"]] for h in horizons)
    return "\n".join(lines), rows


def table2(results: dict) -> tuple[str, list[list]]:
    """Table 2: score x KL at F fixed steps and in adaptive mode, against IR+ft (Markdown, CSV rows)."""
    summary, future = results["summary"], results["meta"]["future"]
    lines = [f"| Score | KL | seeds | FDE@{future} | ADE@{future} | MR@{future} | FDE@{future} − IR+ft | "
             "adaptive FDE | IR+ft at the same horizons | adaptive − IR+ft | mean horizon | "
             "APM accuracy (focal) | chance (focal) | APM accuracy (all) | chance (all) |",
             "|---" * 15 + "|"]
    rows = [["score", "kl", "seeds", "minFDE", "minADE", "MR", "minFDE_minus_control", "adaptive_minFDE",
             "control_minFDE_same_horizons", "adaptive_minus_control", "mean_horizon", "apm_accuracy_focal",
             "chance_focal", "apm_accuracy_all", "chance_all"]]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for variant, entry in summary["table2"].items():
        fixed, adaptive = entry["fixed"], entry["adaptive"]
        apm = adaptive.get("apm") or {"focal": {"accuracy": None, "chance": None}, "all": {"accuracy": None, "chance": None}}
        diff = summary["fsn_minus_control"][variant][future]
        lines.append(f"| {entry['score']} | {'on' if entry['kl'] else 'off'} | {fixed['seeds']} | "
                     + " | ".join(_pm(fixed[k]) for k in ("minFDE", "minADE", "MR")) + f" | {_interval(diff)} | "
                     f"{_pm(adaptive['minFDE'])} | {_pm(adaptive['control_minFDE'])} | "
                     f"{_interval(adaptive['vs_control_same_horizons'])} | {_pm(adaptive['mean_horizon'], 2)} | "
                     f"{_pm(apm['focal']['accuracy'])} | {fmt(apm['focal']['chance'])} | "
                     f"{_pm(apm['all']['accuracy'])} | {fmt(apm['all']['chance'])} |")
        first = lambda v: None if v is None else v[0]  # noqa: E731
        rows.append([entry["score"], entry["kl"], fixed["seeds"], first(fixed["minFDE"]), first(fixed["minADE"]),
                     first(fixed["MR"]), diff["mean"], first(adaptive["minFDE"]), first(adaptive["control_minFDE"]),
                     adaptive["vs_control_same_horizons"]["mean"], first(adaptive["mean_horizon"]),
                     first(apm["focal"]["accuracy"]), apm["focal"]["chance"], first(apm["all"]["accuracy"]),
                     apm["all"]["chance"]])
    return "\n".join(lines), rows


def label_histograms(results: dict) -> list[tuple[str, dict[str, int]]]:
    """(title, ``horizon -> count`` in horizon order, ``none`` last) of every label histogram: train (from the
    labels stage) and this split, per score, full-future and censored agents apart."""
    out = []
    for split, by_score in (("train", results.get("labels_train") or {}), (results["meta"]["split"],
                                                                          results["summary"]["labels"])):
        for score, parts in by_score.items():
            for part, histogram in parts.items():
                order = sorted(histogram, key=lambda k: (k == "none", int(k) if k.isdigit() else 0))
                out.append((f"{split}, {score}, {part.replace('_', ' ')}", {k: histogram[k] for k in order}))
    return out


def labels_markdown(results: dict) -> str:
    """Label histograms split into full-future and censored agents (train from the labels stage, this split)."""
    return "\n".join(f"- {title}: " + ", ".join(f"{k}: {v}" for k, v in histogram.items())
                     for title, histogram in label_histograms(results))


def _csv(rows: list[list]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    return buffer.getvalue()


def metrics_rows(results: dict) -> list[list]:
    """Every metric of every Table 1 row and horizon (mean and std over seeds), long format; under joint
    metrics the per-scene ones, with ``count`` the scenes and ``ccr_count`` those where CCR is defined."""
    if results["meta"].get("metrics") == "joint":
        rows = [["method", "horizon", "count", "ccr_count", "seeds",
                 *(f"{k}{s}" for k in JOINT_KEYS for s in ("", "_std"))]]
        for method, by_h in results["summary"]["joint"]["table1"].items():
            for h, cell in sorted(by_h.items()):
                rows.append([method, h, cell["count"], cell["ccr_count"], cell["seeds"],
                             *(x for k in JOINT_KEYS for x in (cell[k] or [None, None]))])
        return rows
    keys = ("minADE", "minFDE", "MR", "brier_minFDE")
    rows = [["method", "horizon", "count", "seeds", *(f"{k}{s}" for k in keys for s in ("", "_std"))]]
    for method, by_h in results["summary"]["table1"].items():
        for h, cell in sorted(by_h.items()):
            rows.append([method, h, cell["count"], cell["seeds"], *(x for k in keys for x in (cell[k] or [None, None]))])
    return rows


def _header(results: dict, joint: bool = False) -> str:
    """The line above a table; ``joint``: Table 1's under joint metrics (cells and intervals per scene)."""
    meta = results["meta"]
    cells, units = ("cells minFDE / minADE / MR in m", "scenes (a recording's windows together)") if not joint else (
        "cells minJointADE / minJointFDE (m) / CCR of each scene's scored agents under one mode for all (CCR: the "
        "share of modes in which two of them collide; scenes with two or more)", "scenes")
    return (f"split `{meta['split']}`; labels from {meta['labels_source'].upper()} predictions; "
            f"{cells}, mean ± std over seeds where a row has several; IR+ft is the IR "
            f"model fine-tuned with FSN's schedule and the backbone's own loss; intervals are paired bootstrap "
            f"95% intervals over {units} and seeds, * where they exclude 0; CV continues the mean velocity of the "
            f"last {meta['cv_window']} observations")


def write_all(results: dict, name: str, out_dir: Path, plots_on: bool, manifest=None,
              log: Callable[[str], None] = print) -> None:
    """Write tables, metrics and figures into ``out_dir``; list them in ``manifest`` if given."""
    t1, t1_rows = table1(results)
    t2, t2_rows = table2(results)
    ci, ci_rows = intervals(results)
    header = _header(results)
    joint = results["meta"].get("metrics") == "joint"
    quoted = paper.markdown(results["meta"]["adapter"], paper.dataset_of(results["meta"]))
    warning = base_model_check(results)
    if warning:
        log(warning.replace("**", ""))
    first = gate_headline(results["gate"])
    if first:
        log(first.replace("**", ""))
    first = f"{first}\n\n" if first else ""
    section = gate_markdown(results["gate"], "dev_curve.png" if plots_on else None)
    atomic_write_text(out_dir / "table1.md", f"{first}# Table 1 ({name})\n\n{_header(results, joint)}\n\n{t1}\n\n{ci}\n"
                      + (f"\n{warning}\n" if warning else "") + (f"\n{quoted}\n" if quoted else "")
                      + f"\n{section}\n")
    atomic_write_text(out_dir / "table2.md", f"{first}# Table 2 ({name})\n\n{header}\n\n{t2}\n\nLabels:\n\n"
                      f"{labels_markdown(results)}\n")
    atomic_write_text(out_dir / "table1.csv", _csv(t1_rows))
    atomic_write_text(out_dir / "table2.csv", _csv(t2_rows))
    atomic_write_text(out_dir / "intervals.csv", _csv(ci_rows))
    atomic_write_text(out_dir / "metrics.csv", _csv(metrics_rows(results)))
    if plots_on:
        try:
            from fsn_plugin.protocol import plots
        except ImportError:
            log("plots skipped: matplotlib is not installed (pip install 'fsn-plugin[plots]')")
        else:
            plots.write_plots(results, out_dir)
    if manifest is not None:
        manifest.data["outputs"] = sorted(p.name for p in out_dir.iterdir() if p.is_file())
        manifest.save()
