"""Figures of a run (matplotlib, the ``plots`` extra): FDE against horizon, APM horizons against labels,
and scene figures."""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fsn_plugin.io import atomic_write_bytes  # noqa: E402


def _save(figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def write_plots(results: dict, main: str, run_dir: Path) -> None:
    figure, axis = plt.subplots(figsize=(5, 3.5))
    for label, key, style in (("IT", "IT", "o-"), ("IR", "IR", "s-"), ("FSN", f"FSN/{main}", "^-")):
        horizons = sorted(results["table1"][key])
        values = [results["table1"][key][h]["minFDE"] for h in horizons]
        axis.plot(horizons, values, style, label=label)
    axis.set(xlabel="horizon (steps)", ylabel="minFDE (m)", title="FDE against horizon")
    axis.legend()
    axis.grid(alpha=0.3)
    _save(figure, run_dir / "fde_vs_horizon.png")

    adaptive = results["adaptive"].get(f"{main}:{main.rsplit('_', 1)[0]}")
    if adaptive and adaptive["apm_horizons"]:
        chosen, truth = np.array(adaptive["apm_horizons"]), np.array(adaptive["label_horizons"])
        values = sorted(set(chosen) | set(truth))
        figure, axis = plt.subplots(figsize=(5, 3.5))
        x = np.arange(len(values))
        axis.bar(x - 0.2, [(truth == v).sum() for v in values], 0.4, label="labels")
        axis.bar(x + 0.2, [(chosen == v).sum() for v in values], 0.4, label="APM")
        axis.set_xticks(x, [str(v) for v in values])
        axis.set(xlabel="horizon (steps)", ylabel="agents",
                 title=f"APM horizons vs labels (accuracy {adaptive['apm_accuracy']:.2f})")
        axis.legend()
        _save(figure, run_dir / "apm_histogram.png")

    for n, scene in enumerate(results["figures"]):
        figure, axis = plt.subplots(figsize=(5, 5))
        for i in range(len(scene["future"])):
            focal = scene["focal"][i]
            hist = np.array(scene["history"][i])[np.array(scene["history_valid"][i])] if scene["history"] else None
            fut = np.array(scene["future"][i])[np.array(scene["valid"][i])]
            if hist is not None and len(hist):
                axis.plot(hist[:, 0], hist[:, 1], color="green", lw=2 if focal else 1)
            if len(fut):
                axis.plot(fut[:, 0], fut[:, 1], color="red", lw=2 if focal else 1)
            for mode in np.array(scene["traj"][i]):
                axis.plot(mode[:, 0], mode[:, 1], color="blue", lw=0.8 if focal else 0.4, alpha=0.8)
            if focal and len(fut):
                axis.annotate(f"f={scene['horizon'][i]}", fut[0], fontsize=8)
        axis.set_aspect("equal")
        axis.set(title=f"val scene {n}: history (green), truth (red), modes (blue)")
        _save(figure, run_dir / f"scene_{n}.png")
