"""This HiVT against the official code: the training step on the same batches, the same weights.

    FSN_HIVT_REPO=/path/to/HiVT python -m fsn_hivt.bench [--quick]

The authors' LightningModule (HiVT-64, its ``training_step``, ``self.log`` made a no-op since no Trainer
runs it) and this project's HiVT with the same weights (``load_state_dict(strict=True)``) and its loss
through the adapter's ``fsn_loss`` over every agent (:func:`fsn_plugin.bench.train.hivt_loss`), on real
Argoverse 1 train sequences. Steps alternate between the two on the same batches, a warm-up round first;
medians of wall-clock and of CPU time (this process, all threads). Without ``$FSN_HIVT_REPO`` the official
row says "not measured" and why.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys

import torch

from fsn_hivt.official import OfficialHiVTError, import_official, official_hparams
from fsn_plugin.bench._common import HIVT_LR, HIVT_WEIGHT_DECAY, av1_train_batches
from fsn_plugin.bench.train import hivt_loss, timed_step
from fsn_plugin.data.scene import DataError
from fsn_plugin.plugins import AdapterManager, PluginError

OFFICIAL_GOAL = 0.8  # ours / official training-step time, at most


def _official(repo: str):
    """The official checkout at ``repo`` imported in isolation (:func:`fsn_hivt.official.import_official`).

    Raises:
        PluginError: ``repo`` is no HiVT checkout or cannot be imported (Lightning missing); names the variable.
    """
    try:
        return import_official(repo)
    except OfficialHiVTError as error:
        raise PluginError(f"FSN_HIVT_REPO={repo}: {error}") from None


def _against_official(manager: AdapterManager, options: dict, batches: list, rounds: int, official) -> list[str]:
    """The markdown rows comparing our training step with that of ``official`` (an imported checkout, see
    :func:`_official`), or ours alone and why where ``official`` is None."""
    torch.manual_seed(0)
    ours = manager.hook.fsn_build_model(options=options, horizon=options["future_steps"])
    steps = {"ours": (ours, lambda batch: hivt_loss(manager, ours, batch.clone()))}
    if official is not None:
        theirs = official.HiVT(**official_hparams(embed_dim=ours.embed_dim))
        theirs.log = lambda *args, **kwargs: None  # Lightning's logging needs a Trainer
        ours.load_state_dict(theirs.state_dict(), strict=True)
        # the official forward rotates batch.y in place: every step gets its own copy (ours too, alike)
        steps = {"official": (theirs, lambda batch: theirs.training_step(batch.clone(), 0)), **steps}
        theirs.eval()
        ours.eval()
        with torch.no_grad():  # dropout off: the two losses on the first batch agree
            losses = {name: float(step(batches[0])) for name, (_, step) in steps.items()}
    times = {name: {"wall": [], "cpu": []} for name in steps}
    optimizers = {}
    for name, (model, _) in steps.items():
        model.train()
        optimizers[name] = torch.optim.AdamW(model.parameters(), lr=HIVT_LR, weight_decay=HIVT_WEIGHT_DECAY)
    for round_ in range(rounds + 1):  # round 0 warms up
        for batch in batches:
            for name, (_, step) in steps.items():
                wall, cpu = timed_step(lambda: step(batch), optimizers[name])
                if round_:
                    times[name]["wall"].append(wall)
                    times[name]["cpu"].append(cpu)
    median = {name: {clock: statistics.median(values) for clock, values in clocks.items()}
              for name, clocks in times.items()}
    lines = [f"Training step against the official HiVT: same batches, alternating, median of "
             f"{len(times['ours']['wall'])} steps each after a warm-up round; torch threads {torch.get_num_threads()}",
             "", "| implementation | wall per step (s) | CPU per step (s) | ours / official, wall | "
             "ours / official, CPU | goal |", "|---|---|---|---|---|---|"]
    ours_cells = f"{median['ours']['wall']:.3f} | {median['ours']['cpu']:.3f}"
    if official is None:
        lines += ["| official HiVT | not measured: FSN_HIVT_REPO is not set (the path of a checkout of "
                  "github.com/ZikangZhou/HiVT) | | | | |",
                  f"| fsn_hivt (this project) | {ours_cells} | not measured | not measured | "
                  f"<= {OFFICIAL_GOAL}x (wall): not measured |"]
        return lines
    wall, cpu = (median["ours"][clock] / median["official"][clock] for clock in ("wall", "cpu"))
    lines += [f"| official HiVT ({official.repo}) | {median['official']['wall']:.3f} | {median['official']['cpu']:.3f} "
              "| | | |",
              f"| fsn_hivt (this project) | {ours_cells} | {wall:.2f}x | {cpu:.2f}x | <= {OFFICIAL_GOAL}x (wall): "
              f"{'met' if round(wall, 2) <= OFFICIAL_GOAL else 'missed'} |", "",
              f"loss on the first batch, dropout off, same weights: ours {losses['ours']:.6f}, official "
              f"{losses['official']:.6f} (|difference| {abs(losses['ours'] - losses['official']):.1e})"]
    return lines


def bench_official(quick: bool = False) -> str:
    """The comparison as markdown text: ``$FSN_HIVT_REPO``'s official HiVT against this project's.

    Raises:
        PluginError: ``$FSN_HIVT_REPO`` is no importable HiVT checkout.
        DataError: the shared Argoverse 1 train sample is missing or too small.
    """
    load_before = os.getloadavg()[0]
    repo = os.environ.get("FSN_HIVT_REPO")
    official = _official(repo) if repo else None
    manager = AdapterManager("hivt")
    options = manager.hook.fsn_model_options()
    count, size = (2, 2) if quick else (4, 8)
    batches = av1_train_batches(manager, options, count, size)
    agents = statistics.mean(b.num_nodes for b in batches)
    lines = [f"HiVT-{options['embed_dim']} on CPU: {count} batches of {size} Argoverse 1 train sequences "
             f"({agents:.0f} agents per batch on average); step = forward, HiVT's loss, backward, AdamW", ""]
    lines += _against_official(manager, options, batches, 1 if quick else 3, official)
    lines += ["", f"threads: torch {torch.get_num_threads()}; cores {os.cpu_count()}; 1-minute load average "
              f"{load_before:.1f} before, {os.getloadavg()[0]:.1f} after (above {os.cpu_count()}: other jobs shared "
              "the cores)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fsn_hivt.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 batches of 2 sequences, 1 timed round (a smoke run)")
    args = parser.parse_args(argv)
    try:
        print(bench_official(quick=args.quick))
    except (PluginError, DataError) as error:
        print(f"python -m fsn_hivt.bench: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
