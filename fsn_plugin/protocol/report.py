"""Tables (Markdown and CSV), the metrics CSV and the figures of a finished protocol run.

``results.json`` (written by the eval stage) holds:
    table1[method][h]   metrics of IT, IR and each FSN variant (``FSN/<score>_<kl|nokl>``) at horizon h
    adaptive[key]       each variant's adaptive mode (``<variant>:<score>``): metrics at the chosen
                        horizons, mean horizon, APM accuracy against the val labels, the horizons chosen
    figures             a few val scenes (history, ground truth, modes, chosen horizons)
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Callable

from fsn_plugin.io import atomic_write_text


def load_results(path: Path) -> dict:
    """``results.json`` with its horizon keys turned back into ints."""
    results = json.loads(Path(path).read_text())
    results["table1"] = {m: {int(h): v for h, v in rows.items()} for m, rows in results["table1"].items()}
    return results


def _cell(metrics: dict | None) -> str:
    if not metrics or not metrics.get("count"):
        return "-"
    return f"{metrics['minFDE']:.4f}/{metrics['minADE']:.4f}/{metrics['MR']:.4f}"


def table1(results: dict, main: str) -> tuple[str, list[list]]:
    """Table 1: IT, IR and FSN at every table horizon, cells FDE/ADE/MR (Markdown, CSV rows)."""
    methods = [("IT", "IT"), ("IR", "IR"), ("FSN", f"FSN/{main}"), ("CV (reference)", "CV")]
    horizons = sorted(results["table1"]["IR"])
    lines = ["| Method | " + " | ".join(f"{h} steps" for h in horizons) + " |",
             "|---" * (len(horizons) + 1) + "|"]
    rows = [["method", "horizon", "count", "minFDE", "minADE", "MR"]]
    for label, key in methods:
        cells = results["table1"].get(key)
        if cells is None or not any(c["count"] for c in cells.values()):
            continue
        lines.append(f"| {label} | " + " | ".join(_cell(cells[h]) for h in horizons) + " |")
        rows.extend([label, h, cells[h]["count"], cells[h]["minFDE"], cells[h]["minADE"], cells[h]["MR"]]
                    for h in horizons)
    return "\n".join(lines), rows


def table2(results: dict, future: int) -> tuple[str, list[list]]:
    """Table 2: score x KL, FSN at F fixed steps and in adaptive mode (Markdown, CSV rows)."""
    lines = [f"| Score | KL | FDE@{future} | ADE@{future} | MR@{future} | adaptive FDE | adaptive ADE | "
             "mean horizon | APM accuracy |", "|---|---|---|---|---|---|---|---|---|"]
    rows = [["score", "kl", "minFDE", "minADE", "MR", "adaptive_minFDE", "adaptive_minADE", "mean_horizon",
             "apm_accuracy"]]
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    for key, adaptive in results["adaptive"].items():
        variant, score = key.split(":")
        fixed = results["table1"][f"FSN/{variant}"].get(future)
        kl = variant.endswith("_kl")
        lines.append(f"| {score} | {'on' if kl else 'off'} | " + " | ".join(
            fmt(fixed[k]) for k in ("minFDE", "minADE", "MR")) + " | " + " | ".join(
            fmt(adaptive[k]) for k in ("minFDE", "minADE", "mean_horizon", "apm_accuracy")) + " |")
        rows.append([score, kl, fixed["minFDE"], fixed["minADE"], fixed["MR"], adaptive["minFDE"],
                     adaptive["minADE"], adaptive["mean_horizon"], adaptive["apm_accuracy"]])
    return "\n".join(lines), rows


def _csv(rows: list[list]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    return buffer.getvalue()


def metrics_rows(results: dict) -> list[list]:
    """Every metric of every method and horizon, long format."""
    keys = ("count", "minADE", "minFDE", "MR", "brier_minFDE")
    rows = [["method", "horizon", *keys]]
    for method, by_h in results["table1"].items():
        rows.extend([method, h, *(metrics.get(k) for k in keys)] for h, metrics in sorted(by_h.items()))
    for key, adaptive in results["adaptive"].items():
        rows.append([f"FSN-adaptive/{key}", "chosen", *(adaptive.get(k) for k in keys)])
    return rows


def write_all(results: dict, config: dict, run_dir: Path, manifest, log: Callable[[str], None] = print) -> None:
    """Write tables, metrics and figures into ``run_dir``."""
    main = f"{config['labels']['score']}_kl"
    t1, t1_rows = table1(results, main)
    t2, t2_rows = table2(results, config["horizons"]["future"])
    source = f"labels from {results['labels_source'].upper()} predictions; cells minFDE/minADE/MR (m)"
    atomic_write_text(run_dir / "table1.md", f"# Table 1 ({config['name']})\n\n{source}\n\n{t1}\n")
    atomic_write_text(run_dir / "table2.md", f"# Table 2 ({config['name']})\n\n{source}\n\n{t2}\n")
    atomic_write_text(run_dir / "table1.csv", _csv(t1_rows))
    atomic_write_text(run_dir / "table2.csv", _csv(t2_rows))
    atomic_write_text(run_dir / "metrics.csv", _csv(metrics_rows(results)))
    if config["output"]["plots"]:
        try:
            from fsn_plugin.protocol import plots
        except ImportError:
            log("plots skipped: matplotlib is not installed (pip install 'fsn-plugin[plots]')")
        else:
            plots.write_plots(results, main, run_dir)
    manifest.data["outputs"] = sorted(p.name for p in run_dir.iterdir() if p.is_file())
    manifest.save()
