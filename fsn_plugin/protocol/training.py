"""A resumable training loop: AdamW, the convergence rule, a checkpoint after every epoch.

The convergence rule (:class:`Convergence`; docs/protocol.md, "When a stage stops"): before the first epoch
and after every epoch the stage's selection metric (lower is better, measured on the dev split) is
taken; an epoch *improves* when the metric falls below ``(1 - min_delta)`` times the best value of the
last improving epoch. The learning rate warms up linearly over the first ``warmup_epochs`` epochs' steps,
is multiplied by ``lr_factor`` after every ``lr_patience`` epochs without an improvement (reduce on
plateau), and the stage stops after ``patience`` epochs without one, or at its epoch budget. Its result
is the weights of the epoch with the lowest metric (epoch 0: the weights it started from).

Every epoch re-seeds torch's RNG from (run seed, stage, epoch) and shuffles with its own generator, so a
run resumed from its last epoch checkpoint computes exactly what an uninterrupted run computes.
"""
from __future__ import annotations

import copy
import math
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from fsn_plugin.io import atomic_torch_save, load_checkpoint
from fsn_plugin.progress import progress_bar
from fsn_plugin.protocol.engine import Engine

_NO_DECAY = (nn.LayerNorm, nn.Embedding, nn.BatchNorm1d, nn.BatchNorm2d)


@dataclass(frozen=True)
class Convergence:
    """When a stage's learning rate falls and when it stops (the module docstring has the rule).

    Attributes:
        patience: epochs without an improvement before the stage stops.
        min_delta: the relative fall of the metric that counts as an improvement (0.01: 1 %).
        lr_patience: epochs without an improvement after which the learning rate is multiplied by ``lr_factor``.
        lr_factor: that factor, in (0, 1].
        warmup_epochs: the linear warm-up's length in epochs (0: none).
    """

    patience: int = 4
    min_delta: float = 0.005
    lr_patience: int = 2
    lr_factor: float = 0.5
    warmup_epochs: int = 1

    @classmethod
    def of(cls, config: dict) -> Convergence:
        """The rule of a run config's ``converge`` section."""
        return cls(**{key: config["converge"][key] for key in
                      ("patience", "min_delta", "lr_patience", "lr_factor", "warmup_epochs")})


class _Watch:
    """The rule's state: the best metric and its weights, epochs waited, the learning-rate scale."""

    def __init__(self, rule: Convergence) -> None:
        self.rule = rule
        self.best, self.best_epoch, self.best_weights = math.inf, 0, None
        self.mark, self.waited, self.scale = math.inf, 0, 1.0

    def see(self, epoch: int, value: float, modules: list[nn.Module]) -> None:
        if not math.isfinite(value):
            raise FloatingPointError(f"the selection metric is {value} after epoch {epoch}")
        if value < self.best:
            self.best, self.best_epoch = value, epoch
            self.best_weights = [copy.deepcopy(m.state_dict()) for m in modules]
        if value < self.mark * (1 - self.rule.min_delta):
            self.mark, self.waited = value, 0
        else:
            self.waited += 1
            if self.waited % self.rule.lr_patience == 0:
                self.scale *= self.rule.lr_factor

    @property
    def done(self) -> bool:
        return self.waited >= self.rule.patience

    def state_dict(self) -> dict:
        return {"best": self.best, "best_epoch": self.best_epoch, "best_weights": self.best_weights,
                "mark": self.mark, "waited": self.waited, "scale": self.scale}

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, value)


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
        checkpoint: Path, seed: int, select: Callable[[], float] | None = None,
        rule: Convergence = Convergence(), module: nn.Module | None = None, engine: Engine | None = None,
        loggers: Sequence = (), progress: bool = True, log: Callable[[str], None] = print,
        on_epoch: Callable[[int, dict], None] | None = None,
        after_backward: Callable[[dict[str, Tensor]], None] | None = None) -> list[dict]:
    """Train ``modules`` for up to ``epochs`` under ``rule``; resume from ``<checkpoint>.partial`` if a
    previous run stopped.

    Args:
        stage: name used in seeds, logs and progress bars.
        modules: what is trained (and checkpointed, in this order).
        step: ``step(batch, forward) -> {"total": loss, ...}``, where ``forward`` is ``module`` as the
            engine wraps it (its DDP wrapper under N processes): the step must call it, not the module.
            Every entry is averaged into the epoch log.
        batches: ``batches(epoch)`` yields this rank's batches of the epoch (shuffled with its own
            generator), ``engine.accumulate`` micro-batches per optimizer step (:meth:`Engine.step`).
        checkpoint: where the final weights go; ``<checkpoint>.partial`` holds the epoch state.
        select: the selection metric (lower is better; called on every rank, in eval mode, without
            gradients, so under N processes it must return the same value on each). None: no rule; the
            stage trains ``epochs`` epochs (after the warm-up, at ``lr``) and keeps the last weights.
        module: the module ``step`` runs, holding every trained parameter (default: ``modules[0]``).
        engine: the processes (default: this one alone); only its rank 0 writes, every rank reads.
        loggers: Lightning loggers (``log_metrics(metrics, step)``): one scalar per loss term per step,
            the mean over the global batch.
        after_backward: ``after_backward(terms)`` runs between the backward pass (gradients all-reduced)
            and gradient clipping, with the step's terms (entries it adds are logged too): a strategy that
            edits gradients (LaKD's soft-masking) does it there.

    Returns:
        One record per epoch: the mean of every loss term, ``dev`` (the metric; epoch 0 has only it),
        ``lr`` (the epoch's last), ``epoch`` and ``seconds`` (:func:`outcome` reads it).
    """
    engine = engine or Engine()
    partial = checkpoint.with_suffix(".partial")
    forward, optimizer = engine.setup(module or modules[0], torch.optim.AdamW(param_groups(modules, weight_decay), lr=lr))
    watch = _Watch(rule)
    history: list[dict] = []
    start = 0

    def measure(epoch: int) -> float | None:
        if select is None:
            return None
        for trained in modules:
            trained.eval()
        with torch.no_grad():
            value = float(select())
        watch.see(epoch, value, modules)
        return value

    if partial.exists():
        state = load_checkpoint(partial)
        for trained, weights in zip(modules, state["modules"]):
            trained.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        watch.load_state_dict(state["watch"])
        history, start = state["history"], state["epoch"] + 1
        log(f"[{stage}] resuming after epoch {start}/{epochs}")
    elif select is not None:
        history.append({"epoch": 0, "dev": measure(0)})
    for epoch in range(start, epochs):
        if watch.done:
            break
        torch.manual_seed(stage_seed(seed, stage, epoch))
        for trained in modules:
            trained.train()
        began, sums, count = time.perf_counter(), {}, 0
        epoch_batches = batches(epoch)
        steps = len(epoch_batches) // engine.accumulate
        if steps * engine.accumulate != len(epoch_batches):
            raise ValueError(f"[{stage}] {len(epoch_batches)} batches are not whole steps of {engine.accumulate} "
                             "micro-batches (a distributed stage's loader must come from Engine.batches)")
        warmup = rule.warmup_epochs * steps
        loader = iter(epoch_batches)
        for _ in progress_bar(range(steps), desc=f"{stage} {epoch + 1}/{epochs}", enabled=progress, leave=False):
            done = epoch * steps + count
            for group in optimizer.param_groups:
                group["lr"] = lr * watch.scale * (min(1.0, (done + 1) / warmup) if warmup else 1.0)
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
                logger.log_metrics({f"{stage}/{key}": value for key, value in scalars.items()}, step=done)
            for key, value in scalars.items():
                sums[key] = sums.get(key, 0.0) + value
            count += 1
        record = {key: value / max(count, 1) for key, value in sums.items()}
        record["lr"] = optimizer.param_groups[0]["lr"]
        dev = measure(epoch + 1)
        if dev is not None:
            record["dev"] = dev
        record.update(epoch=epoch + 1, seconds=round(time.perf_counter() - began, 2))
        history.append(record)
        if engine.is_main:
            atomic_torch_save({"modules": [m.state_dict() for m in modules], "optimizer": optimizer.state_dict(),
                               "watch": watch.state_dict(), "history": history, "epoch": epoch}, partial)
            log(f"[{stage}] epoch {epoch + 1}/{epochs} " + " ".join(f"{k} {v:.4g}" for k, v in record.items()
                                                                if k not in ("epoch", "seconds")) + f" ({record['seconds']} s)")
            if on_epoch:
                on_epoch(epoch, record)
            for logger in loggers:
                logger.save()
        engine.barrier()
    stopped = history[-1]["epoch"] if history else 0
    if select is not None:
        for trained, weights in zip(modules, watch.best_weights):
            trained.load_state_dict(weights)
        if engine.is_main:
            log(f"[{stage}] " + (f"stopped after epoch {stopped}: no improvement for {rule.patience} epochs"
                                 if watch.done else f"trained its budget of {epochs} epochs")
                + f"; keeping epoch {watch.best_epoch} (dev {watch.best:.4g})")
    if engine.is_main:
        atomic_torch_save({"modules": [m.state_dict() for m in modules], "history": history}, checkpoint)
        partial.unlink(missing_ok=True)
    engine.barrier()
    return history


def outcome(history: list[dict]) -> dict:
    """What a stage's history says: ``stopped_epoch`` (epochs trained), ``best_epoch`` (the weights kept:
    the lowest ``dev``; the last epoch without a metric) and ``curve`` (``[epoch, dev]`` per measured epoch)."""
    curve = [[r["epoch"], r["dev"]] for r in history if "dev" in r]
    stopped = history[-1]["epoch"] if history else 0
    return {"stopped_epoch": stopped, "best_epoch": min(curve, key=lambda c: c[1])[0] if curve else stopped,
            "curve": curve}


def load_trained(modules: list[nn.Module], checkpoint: Path) -> list[dict]:
    """Load the final weights written by :func:`fit`; return its history."""
    state = load_checkpoint(checkpoint)
    for module, weights in zip(modules, state["modules"]):
        module.load_state_dict(weights)
    return state["history"]
