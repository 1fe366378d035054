"""A resumable training loop: AdamW, cosine schedule, a checkpoint after every epoch.

Every epoch re-seeds torch's RNG from (run seed, stage, epoch) and shuffles with its own generator, so a
run resumed from its last epoch checkpoint computes exactly what an uninterrupted run computes.
"""
from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from fsn_plugin.io import atomic_torch_save, load_checkpoint
from fsn_plugin.progress import progress_bar
from fsn_plugin.protocol.engine import Engine

_NO_DECAY = (nn.LayerNorm, nn.Embedding, nn.BatchNorm1d, nn.BatchNorm2d)


def stage_seed(seed: int, stage: str, epoch: int = -1) -> int:
    """A seed for one stage (and epoch) of a run."""
    return zlib.crc32(f"{seed}/{stage}/{epoch}".encode())


def param_groups(modules: Iterable[nn.Module], weight_decay: float) -> list[dict]:
    """AdamW groups: decay on weights of linear-type layers, none on biases, norms, embeddings, tokens."""
    decay, no_decay, seen = [], [], set()
    for module in modules:
        for sub in module.modules():
            for name, param in sub.named_parameters(recurse=False):
                if id(param) in seen or not param.requires_grad:
                    continue
                seen.add(id(param))
                (decay if name == "weight" and not isinstance(sub, _NO_DECAY) and param.dim() > 1
                 else no_decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def fit(stage: str, modules: list[nn.Module], step: Callable[[object, nn.Module], dict[str, Tensor]],
        batches: Callable[[int], Iterable], *, epochs: int, lr: float, weight_decay: float, grad_clip: float | None,
        checkpoint: Path, seed: int, module: nn.Module | None = None, engine: Engine | None = None,
        loggers: Sequence = (), progress: bool = True, log: Callable[[str], None] = print,
        on_epoch: Callable[[int, dict], None] | None = None,
        after_backward: Callable[[dict[str, Tensor]], None] | None = None) -> list[dict]:
    """Train ``modules`` for ``epochs``; resume from ``<checkpoint>.partial`` if a previous run stopped.

    Args:
        stage: name used in seeds, logs and progress bars.
        modules: what is trained (and checkpointed, in this order).
        step: ``step(batch, forward) -> {"total": loss, ...}``, where ``forward`` is ``module`` as the
            engine wraps it (its DDP wrapper under N processes): the step must call it, not the module.
            Every entry is averaged into the epoch log.
        batches: ``batches(epoch)`` yields this rank's batches of the epoch (shuffled with its own
            generator), ``engine.accumulate`` micro-batches per optimizer step (:meth:`Engine.step`).
        checkpoint: where the final weights go; ``<checkpoint>.partial`` holds the epoch state.
        module: the module ``step`` runs, holding every trained parameter (default: ``modules[0]``).
        engine: the processes (default: this one alone); only its rank 0 writes, every rank reads.
        loggers: Lightning loggers (``log_metrics(metrics, step)``): one scalar per loss term per step,
            the mean over the global batch.
        after_backward: ``after_backward(terms)`` runs between the backward pass (gradients all-reduced)
            and gradient clipping, with the step's terms (entries it adds are logged too): a strategy that
            edits gradients (LaKD's soft-masking) does it there.

    Returns:
        The per-epoch mean of every loss term.
    """
    engine = engine or Engine()
    partial = checkpoint.with_suffix(".partial")
    forward, optimizer = engine.setup(module or modules[0], torch.optim.AdamW(param_groups(modules, weight_decay), lr=lr))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs)
    history: list[dict] = []
    start = 0
    if partial.exists():
        state = load_checkpoint(partial)
        for trained, weights in zip(modules, state["modules"]):
            trained.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        history, start = state["history"], state["epoch"] + 1
        log(f"[{stage}] resuming after epoch {start}/{epochs}")
    for epoch in range(start, epochs):
        torch.manual_seed(stage_seed(seed, stage, epoch))
        for trained in modules:
            trained.train()
        began, sums, count = time.perf_counter(), {}, 0
        epoch_batches = batches(epoch)
        steps = len(epoch_batches) // engine.accumulate
        if steps * engine.accumulate != len(epoch_batches):
            raise ValueError(f"[{stage}] {len(epoch_batches)} batches are not whole steps of {engine.accumulate} "
                             "micro-batches (a distributed stage's loader must come from Engine.batches)")
        loader = iter(epoch_batches)
        for _ in progress_bar(range(steps), desc=f"{stage} {epoch + 1}/{epochs}", enabled=progress, leave=False):
            optimizer.zero_grad(set_to_none=True)
            terms = engine.step(step, [next(loader) for _ in range(engine.accumulate)], forward)
            if after_backward is not None:
                after_backward(terms)
            if grad_clip:
                engine.clip_gradients(forward, optimizer, grad_clip)
            optimizer.step()
            # each rank's terms are its share of the global batch's means, scaled by the world size
            values = engine.all_sum(torch.stack([v.detach().double() for v in terms.values()])) / engine.world
            scalars = dict(zip(terms, values.tolist()))
            for logger in loggers:
                logger.log_metrics({f"{stage}/{key}": value for key, value in scalars.items()},
                                   step=epoch * steps + count)
            for key, value in scalars.items():
                sums[key] = sums.get(key, 0.0) + value
            count += 1
        schedule.step()
        record = {key: value / max(count, 1) for key, value in sums.items()}
        record.update(epoch=epoch + 1, seconds=round(time.perf_counter() - began, 2))
        history.append(record)
        if engine.is_main:
            atomic_torch_save({"modules": [m.state_dict() for m in modules], "optimizer": optimizer.state_dict(),
                               "schedule": schedule.state_dict(), "history": history, "epoch": epoch}, partial)
            log(f"[{stage}] epoch {epoch + 1}/{epochs} " + " ".join(f"{k} {v:.4f}" for k, v in record.items()
                                                                if k not in ("epoch", "seconds")) + f" ({record['seconds']} s)")
            if on_epoch:
                on_epoch(epoch, record)
            for logger in loggers:
                logger.save()
        engine.barrier()
    if engine.is_main:
        atomic_torch_save({"modules": [m.state_dict() for m in modules], "history": history}, checkpoint)
        partial.unlink(missing_ok=True)
    engine.barrier()
    return history


def load_trained(modules: list[nn.Module], checkpoint: Path) -> list[dict]:
    """Load the final weights written by :func:`fit`; return its history."""
    state = load_checkpoint(checkpoint)
    for module, weights in zip(modules, state["modules"]):
        module.load_state_dict(weights)
    return state["history"]
