"""Figures of an evaluated run (matplotlib, the ``plots`` extra): FDE against horizon with the seeds' spread,
the APM's confusion matrix against the labels, and scene figures with lanes, modes and chosen horizons."""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fsn_plugin.io import atomic_write_bytes  # noqa: E402
from fsn_plugin.protocol.formatting import apm_confusion, file_stem  # noqa: E402

STYLES = {"IT": "o-", "IR": "s-", "IR+ft": "d--", "FSN": "^-"}


def _save(figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def fde_vs_horizon(results: dict, path: Path) -> None:
    """minFDE of IT, IR, IR+ft and FSN at each table horizon; bars: the std over seeds."""
    table1, horizons = results["summary"]["table1"], results["meta"]["table_horizons"]
    figure, axis = plt.subplots(figsize=(5.5, 3.8))
    for label, style in STYLES.items():
        if label not in table1:
            continue
        cells = [table1[label][h]["minFDE"] for h in horizons]
        mean = [c[0] if c else np.nan for c in cells]
        std = [c[1] if c and c[1] is not None else 0.0 for c in cells]
        axis.errorbar(horizons, mean, yerr=std, fmt=style, capsize=3,
                      label=f"{label} ({table1[label][horizons[0]]['seeds']} seeds)")
    axis.set(xlabel="horizon (steps)", ylabel="minFDE (m)", title="FDE against horizon (bars: std over seeds)")
    axis.legend(fontsize=8)
    axis.grid(alpha=0.3)
    _save(figure, path)


def confusion(results: dict, path: Path) -> None:
    """The main variant's APM horizons against the labels of the focal agents (all seeds)."""
    found = apm_confusion(results)
    if found is None:
        return
    horizons, counts, accuracy, chance = found
    counts = np.array(counts)
    figure, axis = plt.subplots(figsize=(4.8, 4.2))
    axis.imshow(counts, cmap="Blues")
    for (i, j), n in np.ndenumerate(counts):
        axis.text(j, i, str(n), ha="center", va="center", fontsize=7,
                  color="white" if n > counts.max() / 2 else "black")
    ticks = range(len(horizons))
    axis.set_xticks(ticks, [str(h) for h in horizons])
    axis.set_yticks(ticks, [str(h) for h in horizons])
    axis.set(xlabel="APM horizon (steps)", ylabel="label horizon (steps)",
             title=f"APM vs labels, focal agents\naccuracy {accuracy:.2f}, chance (majority) {chance:.2f}")
    _save(figure, path)


def scene(figure_data: dict, title: str, path: Path) -> None:
    """One scene: lanes (grey), every agent's history (green), truth (red), its K modes (blue, alpha by
    probability), its chosen horizon as a label at the end of its most probable mode."""
    figure, axis = plt.subplots(figsize=(6, 6))
    for lane in figure_data.get("lanes") or []:
        lane = np.array(lane)
        axis.plot(lane[:, 0], lane[:, 1], color="0.8", lw=0.8, zorder=0)
    colours = plt.get_cmap("viridis")
    horizons = figure_data["horizon"]
    top = max(horizons) if horizons else 1
    for i in range(len(figure_data["future"])):
        focal = figure_data["focal"][i]
        if figure_data["history"]:
            hist = np.array(figure_data["history"][i])[np.array(figure_data["history_valid"][i])]
            if len(hist):
                axis.plot(hist[:, 0], hist[:, 1], color="green", lw=2 if focal else 1)
        fut = np.array(figure_data["future"][i])[np.array(figure_data["valid"][i])]
        if len(fut):
            axis.plot(fut[:, 0], fut[:, 1], color="red", lw=2 if focal else 1)
        probs = np.array(figure_data["probs"][i])
        modes = np.array(figure_data["traj"][i])[:, : horizons[i]]
        for mode, p in zip(modes, probs):
            axis.plot(mode[:, 0], mode[:, 1], color="blue", lw=0.6 + 2.4 * p, alpha=0.25 + 0.75 * p / probs.max())
        end = modes[probs.argmax(), -1]
        if np.isfinite(end).all():
            axis.annotate(f"{horizons[i]}", end, fontsize=7 if not focal else 9, weight="bold" if focal else None,
                          color=colours(horizons[i] / top))
    axis.set_aspect("equal")
    axis.set(title=title)
    _save(figure, path)


def dev_curve(gate: dict, path: Path) -> None:
    """The base stage's dev curve (:mod:`fsn_plugin.protocol.gate`): dev minFDE (m) per epoch, the kept epoch
    marked, constant velocity's minFDE on the reported split as a reference line."""
    epochs, values = zip(*gate["curve"])
    figure, axis = plt.subplots(figsize=(5, 3))
    axis.plot(epochs, values, marker="o", ms=3, label=f"{gate['base']}, dev split ({gate['dev_size']} scenes)")
    axis.axvline(gate["best_epoch"], color="grey", ls=":", label=f"kept: epoch {gate['best_epoch']}")
    cv = gate[f"cv_minfde_{gate['future']}"]
    if cv is not None:
        axis.axhline(cv, color="tab:red", ls="--", lw=1, label="constant velocity (reported split)")
    axis.set(xlabel="epoch (0: before training)", ylabel="dev minFDE (m)")
    axis.set_title(f"{gate['base']}: stopped after {gate['stopped_epoch']} of {gate['budget']} epochs", fontsize=9)
    axis.legend(fontsize=7)
    _save(figure, path)


def write_plots(results: dict, out_dir: Path) -> None:
    dev_curve(results["gate"], out_dir / "dev_curve.png")
    fde_vs_horizon(results, out_dir / "fde_vs_horizon.png")
    confusion(results, out_dir / "apm_confusion.png")
    for n, data in enumerate(results["figures"]):
        lanes = "lanes (grey), " if data.get("lanes") else ""
        scene(data, f"scene {n}: {lanes}history (green), truth (red), modes (blue, by probability),\n"
              "number: the agent's chosen horizon (steps)", out_dir / f"scene_{n}.png")


def _matrix_axes(axis, summary: dict, rows: list[str]) -> None:
    """Ticks of a lengths x horizons map: rows (observation lengths, then 'mean'), columns the horizons."""
    horizons = summary["meta"]["horizons"]
    axis.set_xticks(range(len(horizons)), [str(h) for h in horizons])
    axis.set_yticks(range(len(rows)), rows)
    axis.set(xlabel="horizon (steps)", ylabel="observation length (steps)")
    axis.axhline(len(rows) - 1.5, color="white", lw=2)  # separates the mean over lengths from the lengths


def matrix_heatmap(summary: dict, strategy: str, path: Path) -> None:
    """minFDE (m, mean over seeds) of ``strategy`` for every observation length x horizon of
    :func:`fsn_plugin.protocol.comparison.summarize_matrix`'s summary, the mean over lengths as the last row;
    every cell annotated."""
    meta, entry = summary["meta"], summary["strategies"][strategy]
    blocks = [entry["cells"][str(L)] for L in meta["lengths"]] + [entry["averaged"]]
    values = np.array([[(b[str(h)]["minFDE"] or [np.nan])[0] for h in meta["horizons"]] for b in blocks])
    rows = [str(L) for L in meta["lengths"]] + ["mean"]
    figure, axis = plt.subplots(figsize=(1.0 + 0.8 * len(meta["horizons"]), 1.2 + 0.5 * len(rows)))
    image = axis.imshow(values, cmap="viridis", aspect="auto")
    middle = np.nanmean(values) if np.isfinite(values).any() else 0.0
    for (i, j), v in np.ndenumerate(values):
        axis.text(j, i, "-" if not np.isfinite(v) else f"{v:.2f}", ha="center", va="center", fontsize=7,
                  color="black" if np.isfinite(v) and v > middle else "white")
    _matrix_axes(axis, summary, rows)
    figure.colorbar(image, ax=axis, label="minFDE (m)")
    axis.set_title(f"{strategy}: minFDE (m), focal agents, {len(entry['seeds'])} seed(s)", fontsize=9)
    _save(figure, path)


def matrix_difference(summary: dict, strategy: str, path: Path, metric: str = "minFDE") -> None:
    """``strategy`` minus the reference (``metric``, m) at every observation length x horizon and the mean over
    lengths, on a diverging map centred at 0 (blue: better than the reference); cells whose paired 95%
    interval excludes 0 are in bold with a '*'."""
    meta, diff = summary["meta"], summary["strategies"][strategy]["vs_reference"]
    blocks = [diff["cells"][str(L)] for L in meta["lengths"]] + [diff["averaged"]]
    intervals = [[b[str(h)][metric] for h in meta["horizons"]] for b in blocks]
    values = np.array([[np.nan if i["mean"] is None else i["mean"] for i in row] for row in intervals])
    rows = [str(L) for L in meta["lengths"]] + ["mean"]
    limit = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 0.0
    limit = limit or 1e-3
    figure, axis = plt.subplots(figsize=(1.0 + 0.8 * len(meta["horizons"]), 1.2 + 0.5 * len(rows)))
    image = axis.imshow(values, cmap="RdBu_r", vmin=-limit, vmax=limit, aspect="auto")
    for (i, j), v in np.ndenumerate(values):
        marked = intervals[i][j]["excludes_zero"]
        axis.text(j, i, "-" if not np.isfinite(v) else f"{v:+.2f}{'*' if marked else ''}", ha="center",
                  va="center", fontsize=7, weight="bold" if marked else "normal",
                  color="white" if np.isfinite(v) and abs(v) > 0.6 * limit else "black")
    _matrix_axes(axis, summary, rows)
    figure.colorbar(image, ax=axis, label=f"{metric} difference (m)")
    axis.set_title(f"{strategy} − {diff['against']}: {metric} (m)\nbold *: paired 95% interval excludes 0",
                   fontsize=9)
    _save(figure, path)


def comparison_plots(summary: dict, out_dir: Path) -> list[Path]:
    """Per strategy ``comparison_minFDE_<S>.png`` (:func:`matrix_heatmap`) and, but for the reference,
    ``comparison_minFDE_<S>_minus_<reference>.png`` (:func:`matrix_difference`); returns the paths."""

    written = []
    reference = summary["meta"]["reference"]
    for strategy, entry in summary["strategies"].items():
        path = Path(out_dir) / f"comparison_minFDE_{file_stem(strategy)}.png"
        matrix_heatmap(summary, strategy, path)
        written.append(path)
        if entry["vs_reference"] is not None:
            path = Path(out_dir) / f"comparison_minFDE_{file_stem(strategy)}_minus_{file_stem(reference)}.png"
            matrix_difference(summary, strategy, path)
            written.append(path)
    return written
