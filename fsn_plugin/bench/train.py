"""``fsn bench train --adapter hivt``: HiVT's training step, 1 process against 2 (data-parallel scaling).

A training step is: forward, HiVT's loss (Laplace NLL of the best mode plus soft-target cross-entropy),
backward, AdamW step. Batches are real Argoverse 1 train sequences through the adapter's
``fsn_transform`` and ``fsn_collate``; every number below comes from this one run. (The same step against
the official HiVT is the HiVT adapter's own benchmark: ``python -m fsn_hivt.bench``.)

Data-parallel scaling: this project's step under DistributedDataParallel (gloo on loopback), one torch
thread per process, 1 process against 2, each process stepping through batches of the same size; the
batches are split so that 2 processes do exactly twice the work of 1 (1 process cycles through all
batches, process r of 2 through every second one from r). Warm-up steps are not timed; every process
times the same number of steps between two barriers.
"""
from __future__ import annotations

import os
import socket
import statistics
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from fsn_plugin.bench._common import HIVT_LR, HIVT_WEIGHT_DECAY, av1_train_batches
from fsn_plugin.plugins import AdapterManager, PluginError

SCALING_GOAL = 1.6  # 2-process / 1-process throughput, at least
def hivt_loss(manager: AdapterManager, model, batch, forward=None) -> torch.Tensor:
    """HiVT's loss of ``model`` on ``batch`` through the adapter (every agent, the full horizon); ``forward``
    (default ``model``) runs the forward pass, e.g. a DistributedDataParallel wrapper of ``model``."""
    output = (forward or model)(batch)
    agents = torch.arange(batch.num_nodes)
    terms = manager.hook.fsn_loss(model=model, batch=batch, output=output, index=agents, horizon=model.future_steps,
                                      stage=None)
    return terms["reg"] + terms["cls"]


def timed_step(loss_fn, optimizer) -> tuple[float, float]:
    """(wall, CPU) seconds of one step: ``loss_fn()`` (forward and loss), backward, optimizer step."""
    wall, cpu = time.perf_counter(), time.process_time()
    loss = loss_fn()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return time.perf_counter() - wall, time.process_time() - cpu


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world: int, port: int, adapter: str, options: dict, shares: list[list], warmup: int,
               steps: int, out) -> None:
    """One process of the data-parallel run: ``warmup`` untimed steps, then ``steps`` timed ones (between two
    barriers), cycling through its batches ``shares[rank]``; ``out[rank]`` = (wall seconds of the timed steps,
    CPU seconds)."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        manager = AdapterManager(adapter)
        torch.manual_seed(0)
        model = manager.hook.fsn_build_model(options=options, horizon=options["future_steps"]).train()
        forward = torch.nn.parallel.DistributedDataParallel(model)
        optimizer = torch.optim.AdamW(model.parameters(), lr=HIVT_LR, weight_decay=HIVT_WEIGHT_DECAY)

        def step(i: int) -> None:
            batch = shares[rank][i % len(shares[rank])]
            timed_step(lambda: hivt_loss(manager, model, batch, forward), optimizer)

        for i in range(warmup):
            step(i)
        dist.barrier()
        wall, cpu = time.perf_counter(), time.process_time()
        for i in range(warmup, warmup + steps):
            step(i)
        dist.barrier()
        out[rank] = (time.perf_counter() - wall, time.process_time() - cpu)
    finally:
        dist.destroy_process_group()


def _data_parallel(adapter: str, options: dict, batches: list, warmup: int, steps: int) -> dict[int, dict]:
    """Per world size (1, 2): wall seconds of the timed steps (the slowest process), CPU seconds per step
    (mean over processes) and samples (sequences) per second."""
    size = batches[0].num_graphs
    results = {}
    for world in (1, 2):
        out = mp.Manager().dict()
        shares = [batches[rank::world] for rank in range(world)]
        mp.start_processes(_rank_main, args=(world, _free_port(), adapter, options, shares, warmup, steps, out),
                           nprocs=world, start_method="spawn")
        wall = max(out[rank][0] for rank in range(world))
        results[world] = {"wall": wall, "cpu_per_step": statistics.mean(out[r][1] for r in range(world)) / steps,
                          "samples_per_s": world * steps * size / wall}
    return results


def bench_train(adapter: str = "hivt", quick: bool = False) -> str:
    """The 1- against 2-process data-parallel throughput of a HiVT training step, as markdown text.

    Raises:
        PluginError: ``adapter`` is not ``hivt``.
        DataError: the shared Argoverse 1 train sample is missing or too small.
    """
    if adapter != "hivt":
        raise PluginError(f"bench train: adapter {adapter!r} is not supported (only 'hivt': the step is HiVT's "
                          "loss over every agent)")
    load_before = os.getloadavg()[0]
    manager = AdapterManager(adapter)
    options = manager.hook.fsn_model_options()
    count, size = (2, 2) if quick else (4, 8)  # batches (an even number: half per process of 2) and sequences
    batches = av1_train_batches(manager, options, count, size)
    agents = statistics.mean(b.num_nodes for b in batches)
    lines = [f"adapter {adapter} (HiVT-{options['embed_dim']}) on CPU: {count} batches of {size} Argoverse 1 train "
             f"sequences ({agents:.0f} agents per batch on average); step = forward, HiVT's loss, backward, AdamW"]
    warmup, steps = (1, 2) if quick else (2, 2 * count)
    scaling = _data_parallel(adapter, options, batches, warmup, steps)
    ratio = scaling[2]["samples_per_s"] / scaling[1]["samples_per_s"]
    lines += ["", f"Data-parallel scaling: DistributedDataParallel, gloo on loopback, 1 torch thread per process, "
              f"each process its own batches of {size} sequences; {warmup} warm-up step(s), then {steps} timed steps "
              "per process", "",
              "| processes | timed steps per process | wall (s) | CPU per step (s) | samples/s | vs 1 process | goal |",
              "|---|---|---|---|---|---|---|"]
    for world, result in scaling.items():
        # judged on the ratio as printed (2 decimals), so that a printed 1.60x never reads "missed"
        goal = f">= {SCALING_GOAL}x: {'met' if round(ratio, 2) >= SCALING_GOAL else 'missed'}" if world == 2 else ""
        lines.append(f"| {world} | {steps} | {result['wall']:.3f} | {result['cpu_per_step']:.3f} | "
                     f"{result['samples_per_s']:.2f} | {result['samples_per_s'] / scaling[1]['samples_per_s']:.2f}x "
                     f"| {goal} |")
    lines += ["", f"threads: 1 per process; cores {os.cpu_count()}; 1-minute load average {load_before:.1f} before, "
              f"{os.getloadavg()[0]:.1f} after (above {os.cpu_count()}: other jobs shared the cores)"]
    return "\n".join(lines)
