"""Print every training stage's dev curve of a run as a Markdown table (from its ``manifest.json``).

    python tools/stage_curves.py runs/<name>

One row per stage that trained under the convergence rule: its epoch budget, the epoch it stopped after, the
epoch it kept (the lowest selection metric; 0 is its starting weights) and the metric after every epoch
(dev minFDE in m at the stage's horizon; the bank's mean over the label horizons; the APM's dev loss).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def curve_rows(manifest: dict) -> list[str]:
    """Markdown rows of the stages with a dev curve, in the manifest's order."""
    stages = [(name, entry) for name, entry in manifest["stages"].items() if entry.get("curve")]
    width = max(len(entry["curve"]) for _, entry in stages)
    rows = ["| stage | budget | stopped | kept | " + " | ".join(f"epoch {e}" for e in range(width)) + " |",
            "|---" * (4 + width) + "|"]
    for name, entry in stages:
        values = {int(epoch): value for epoch, value in entry["curve"]}
        cells = [f"**{values[e]:.3f}**" if e == entry["best_epoch"] else f"{values[e]:.3f}" if e in values else ""
                 for e in range(width)]
        rows.append(f"| {name} | {entry['budget']} | {entry['stopped_epoch']} | {entry['best_epoch']} | "
                    + " | ".join(cells) + " |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (holding manifest.json)")
    manifest = json.loads((parser.parse_args().run / "manifest.json").read_text())
    print("\n".join(curve_rows(manifest)))


if __name__ == "__main__":
    main()
