"""``fsn bench precision``: FSN-HiVT's training step at each Fabric precision, side by side in one run.

HiVT (the adapter's default size, HiVT-64) with FSN retrofitted (26 sub-decoders, f = 5..30, every
sub-decoder run, KL weight 0.5), trained through its forward (``mode="loss"``) under Lightning Fabric on
one device: ``32-true`` and ``bf16-mixed``, and ``16-mixed`` on CUDA. Batches are real Argoverse 1 train
sequences; each agent's label horizon is computed once, from the untrained model's own prediction
(Eq. 8), before anything is timed, so every precision trains on the same batches and targets from the
same initial weights. Per precision: the median wall-clock time of a step (forward, FSN's losses,
backward, AdamW) after warm-up steps, the device's peak allocated memory (CUDA; on the CPU torch keeps
no such count) and whether every loss stayed finite.

The GPU check of the training engine is ``fsn bench precision --device cuda --steps 300``.
"""
from __future__ import annotations

import math
import statistics
import time

import torch

import fsn_plugin
from fsn_plugin.bench._common import HIVT_LR, HIVT_WEIGHT_DECAY, av1_train_batches
from fsn_plugin.plugins import AdapterManager, PluginError
from fsn_plugin.types import move_batch

HORIZONS = tuple(range(5, 31))
LAMBDA_KL = 0.5


def _train_steps(manager: AdapterManager, options: dict, batches: list, labels: list, precision: str,
                 accelerator: str, warmup: int, steps: int) -> dict:
    """``warmup`` + ``steps`` FSN training steps at ``precision``, cycling through ``batches``."""
    from lightning.fabric import Fabric

    fabric = Fabric(accelerator=accelerator, devices=1, precision=precision)
    torch.manual_seed(0)
    fsn = fsn_plugin.retrofit(manager.hook.fsn_build_model(options=options, horizon=options["future_steps"]),
                              adapter=manager.name, horizons=HORIZONS)
    fsn.fsn.warm_start_bank()
    forward, optimizer = fabric.setup(fsn, torch.optim.AdamW(fsn.parameters(), lr=HIVT_LR, weight_decay=HIVT_WEIGHT_DECAY))
    on_device = [(move_batch(b, fabric.device), y.to(fabric.device)) for b, y in zip(batches, labels)]
    cuda = fabric.device.type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats(fabric.device)
    times, finite = [], True
    for i in range(warmup + steps):
        batch, target = on_device[i % len(on_device)]
        if cuda:
            torch.cuda.synchronize(fabric.device)
        began = time.perf_counter()
        terms = forward(batch, labels=target, mode="loss", lambda_kl=LAMBDA_KL)
        optimizer.zero_grad(set_to_none=True)
        fabric.backward(terms["total"])
        optimizer.step()
        if cuda:
            torch.cuda.synchronize(fabric.device)
        if i >= warmup:
            times.append(time.perf_counter() - began)
        finite = finite and math.isfinite(terms["total"].item())
    return {"step_s": statistics.median(times), "finite": finite, "last_loss": terms["total"].item(),
            "peak_gib": torch.cuda.max_memory_allocated(fabric.device) / 2 ** 30 if cuda else None}


def bench_precision(adapter: str = "hivt", device: str = "cpu", steps: int | None = None, quick: bool = False) -> str:
    """The per-precision table as markdown text.

    Raises:
        PluginError: ``adapter`` is not ``hivt`` or ``device`` is neither ``cpu`` nor ``cuda`` (or CUDA is absent).
        DataError: the shared Argoverse 1 train sample is missing or too small.
    """
    if adapter != "hivt":
        raise PluginError(f"bench precision: adapter {adapter!r} is not supported (only 'hivt': FSN-HiVT-64)")
    if device not in ("cpu", "cuda") or (device == "cuda" and not torch.cuda.is_available()):
        raise PluginError(f"bench precision: device {device!r} is not available here (cpu, or cuda on a GPU machine)")
    manager = AdapterManager(adapter)
    options = manager.hook.fsn_model_options()
    count, size = (1, 4) if quick else (8, 32)
    batches = av1_train_batches(manager, options, count, size)
    torch.manual_seed(0)
    labeller = fsn_plugin.retrofit(manager.hook.fsn_build_model(options=options, horizon=options["future_steps"]),
                                   adapter=adapter, horizons=HORIZONS).eval()
    with torch.no_grad():
        labels = [fsn_plugin.batch_labels(labeller.fsn.backbone, b, HORIZONS) for b in batches]
    steps = steps or (1 if quick else 40)
    warmup = 1 if quick else 5
    precisions = ("32-true", "bf16-mixed") + (("16-mixed",) if device == "cuda" else ())
    results = {p: _train_steps(manager, options, batches, labels, p, device, warmup, steps) for p in precisions}
    name = torch.cuda.get_device_name() if device == "cuda" else f"CPU, {torch.get_num_threads()} torch threads"
    agents = statistics.mean(b.num_nodes for b in batches)
    lines = [f"FSN-HiVT-{options['embed_dim']} ({len(HORIZONS)} sub-decoders, every one run, KL {LAMBDA_KL}) on "
             f"{name}: {count} batches of {size} Argoverse 1 train sequences ({agents:.0f} agents per batch on "
             f"average), {warmup} warm-up and {steps} timed steps per precision", "",
             "| precision | median step (ms) | vs 32-true | peak memory (GiB) | losses finite | last loss |",
             "|---|---|---|---|---|---|"]
    for precision, r in results.items():
        peak = "not counted on the CPU" if r["peak_gib"] is None else f"{r['peak_gib']:.2f}"
        lines.append(f"| {precision} | {1e3 * r['step_s']:.1f} | {r['step_s'] / results['32-true']['step_s']:.2f}x "
                     f"| {peak} | {'yes' if r['finite'] else 'NO'} | {r['last_loss']:.4f} |")
    return "\n".join(lines)
