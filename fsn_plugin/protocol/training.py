"""A resumable training loop: AdamW, cosine schedule, a checkpoint after every epoch.

Every epoch re-seeds torch's RNG from (run seed, stage, epoch) and shuffles with its own generator, so a
run resumed from its last epoch checkpoint computes exactly what an uninterrupted run computes.
"""
from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path

import torch
from torch import Tensor, nn

from fsn_plugin.io import atomic_torch_save, load_checkpoint
from fsn_plugin.progress import progress_bar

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


def fit(stage: str, modules: list[nn.Module], step: Callable[[object], dict[str, Tensor]],
        batches: Callable[[int], Iterable], *, epochs: int, lr: float, weight_decay: float, grad_clip: float | None,
        checkpoint: Path, seed: int, progress: bool = True, log: Callable[[str], None] = print,
        on_epoch: Callable[[int, dict], None] | None = None) -> list[dict]:
    """Train ``modules`` for ``epochs``; resume from ``<checkpoint>.partial`` if a previous run stopped.

    Args:
        stage: name used in seeds, logs and progress bars.
        modules: what is trained (and checkpointed, in this order).
        step: ``step(batch) -> {"total": loss, ...}``; every entry is averaged into the epoch log.
        batches: ``batches(epoch)`` yields the epoch's batches (shuffled with its own generator).
        checkpoint: where the final weights go; ``<checkpoint>.partial`` holds the epoch state.

    Returns:
        The per-epoch mean of every loss term.
    """
    partial = checkpoint.with_suffix(".partial")
    optimizer = torch.optim.AdamW(param_groups(modules, weight_decay), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs)
    history: list[dict] = []
    start = 0
    if partial.exists():
        state = load_checkpoint(partial)
        for module, weights in zip(modules, state["modules"]):
            module.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        history, start = state["history"], state["epoch"] + 1
        log(f"[{stage}] resuming after epoch {start}/{epochs}")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for epoch in range(start, epochs):
        torch.manual_seed(stage_seed(seed, stage, epoch))
        for module in modules:
            module.train()
        began, sums, count = time.perf_counter(), {}, 0
        for batch in progress_bar(batches(epoch), desc=f"{stage} {epoch + 1}/{epochs}", enabled=progress, leave=False):
            terms = step(batch)
            optimizer.zero_grad(set_to_none=True)
            terms["total"].backward()
            if grad_clip:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            count += 1
        schedule.step()
        record = {key: value / max(count, 1) for key, value in sums.items()}
        record.update(epoch=epoch + 1, seconds=round(time.perf_counter() - began, 2))
        history.append(record)
        atomic_torch_save({"modules": [m.state_dict() for m in modules], "optimizer": optimizer.state_dict(),
                           "schedule": schedule.state_dict(), "history": history, "epoch": epoch}, partial)
        log(f"[{stage}] epoch {epoch + 1}/{epochs} " + " ".join(f"{k} {v:.4f}" for k, v in record.items()
                                                            if k not in ("epoch", "seconds")) + f" ({record['seconds']} s)")
        if on_epoch:
            on_epoch(epoch, record)
    atomic_torch_save({"modules": [m.state_dict() for m in modules], "history": history}, checkpoint)
    partial.unlink(missing_ok=True)
    return history


def load_trained(modules: list[nn.Module], checkpoint: Path) -> list[dict]:
    """Load the final weights written by :func:`fit`; return its history."""
    state = load_checkpoint(checkpoint)
    for module, weights in zip(modules, state["modules"]):
        module.load_state_dict(weights)
    return state["history"]
