"""The prepared GPU check: HiVT-64 and HPNet at the paper's sizes on the 2,727 shared Argoverse 1 sequences,
the convergence rule on, and one results page naming the device.

    python tools/gpu_check.py [--only hivt|hpnet] [--out docs/results/gpu_av1.md] [--runs runs]
    python tools/gpu_check.py --quick --out /tmp/gpu_quick.md     # the same path on the CPU, in a minute

Runs ``adapters/fsn_hivt/configs/hivt_av1_gpu.yaml`` and ``adapters/fsn_hpnet/configs/hpnet_av1_gpu.yaml``
one after the other (each resumable: a rerun continues where it stopped) and writes ``--out``: the device,
torch version and wall time of each run, its convergence gate and Table 1; beside it ``<out stem>/<model>.json``,
each run's gate (``results.json`` of the results pages). ``--quick`` runs both on the CPU with small models,
40 train and 16 val sequences and one epoch per stage: a check of this script, not a result.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from fsn_plugin.config import load_config
from fsn_plugin.io import atomic_write_json, atomic_write_text
from fsn_plugin.protocol.engine import Engine
from fsn_plugin.protocol.report import gate_headline, gate_markdown
from fsn_plugin.protocol.runner import run_protocol

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"hivt": ROOT / "adapters/fsn_hivt/configs/hivt_av1_gpu.yaml",
           "hpnet": ROOT / "adapters/fsn_hpnet/configs/hpnet_av1_gpu.yaml"}
QUICK = ["device=cpu", "data.max_train=40", "data.max_val=16", "data.workers=1", "train.epochs=1", "apm.epochs=1",
         "fsn.epochs=1", "seeds=[0]", "ablation.kl=[true]", "converge.dev_fraction=0.25", "output.plots=false"]
QUICK_MODEL = {"hivt": ["model.embed_dim=16", "model.num_heads=2", "model.num_temporal_layers=1",
                        "model.num_global_layers=1"],
               "hpnet": ["model.hidden_dim=16", "model.num_heads=2", "model.num_attn_layers=1", "model.max_agents=8"]}


def device_name(device: str) -> str:
    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def run_one(model: str, quick: bool, runs: Path) -> dict:
    """Run (or finish) one config; its run folder, wall time and device."""
    overrides = [f"output.root={runs}"] + (QUICK + QUICK_MODEL[model] + [f"name={model}_av1_quick"] if quick else [])
    config = load_config(CONFIGS[model], overrides)
    began = time.perf_counter()
    run_dir = run_protocol(Engine(), config, quiet=True)
    return {"model": model, "run": run_dir, "seconds": time.perf_counter() - began, "device": device_name(config["device"]),
            "config": CONFIGS[model].relative_to(ROOT), "overrides": overrides}


def page(done: list[dict], quick: bool) -> str:
    lines = ["# HiVT-64 and HPNet at the paper's sizes on 2,727 Argoverse 1 sequences (GPU)", "",
             f"Command: `python tools/gpu_check.py{' --quick' if quick else ''}`. torch {torch.__version__}, "
             f"Python {platform.python_version()}. Each run's seconds are its wall time in this command (a resumed "
             "run counts only what it did here).", ""]
    if quick:
        lines += ["**A quick check of the script (small models, 40 sequences, one epoch): not a result.**", ""]
    for entry in done:
        verdict = json.loads((entry["run"] / "gate.json").read_text())
        table = (entry["run"] / "table1.md").read_text().split("\n\n")
        lines += [f"## {entry['model']}", "",
                  f"Config `{entry['config']}`; device **{entry['device']}**; {entry['seconds']:.0f} s.", ""]
        first = gate_headline(verdict)
        lines += ([first, ""] if first else []) + [gate_markdown(verdict), ""]
        lines += [part for part in table if part.startswith("| Method")][:1] + [""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(CONFIGS), action="append", help="run only this model (repeatable)")
    parser.add_argument("--quick", action="store_true", help="the CPU check of this script (not a result)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/gpu_av1.md")
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    args = parser.parse_args()
    done = [run_one(model, args.quick, args.runs) for model in (args.only or sorted(CONFIGS))]
    atomic_write_text(args.out, page(done, args.quick))
    for entry in done:
        atomic_write_json(args.out.with_suffix("") / f"{entry['model']}.json",
                          json.loads((entry["run"] / "gate.json").read_text()))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
