"""Where the protocol's trainings run: Lightning Fabric, one process or N data-parallel ones (DDP).

Fabric keeps the training loop ours (:func:`fsn_plugin.protocol.training.fit`: its resume, atomic
checkpoints and manifest) while it owns devices, process groups, DDP wrappers and mixed precision; the
Trainer would own the loop and its checkpoints. One code path serves one CPU process and N GPUs.

Under N processes (``train.devices``):
- every rank runs every stage in the same order; trainings run on all ranks through DDP, each rank on
  its slice of each global batch (:class:`ShardedBatches`); labels and evaluation are sharded by sample
  (:meth:`Engine.block`) and gathered in order (:meth:`Engine.gather`); the other stages (data, the APM's
  training, reports) run on rank 0 while the others wait at a barrier;
- only rank 0 writes (manifest, checkpoints, labels, reports; atomically, as in one process); every rank
  then reads what rank 0 wrote, so all ranks continue from the same weights;
- every rank seeds torch from the run seed, the stage and the epoch, as one process does: ranks differ
  only in their data (dropout draws of one rank are not those of a single process on the joined batch);
- loss logs are sums over ranks of per-rank sums, divided once (never a mean of means).

With ``train.accumulate`` = m, each rank computes its share of a global batch as m micro-batches
(:meth:`Engine.step`): their gradients are summed before the optimizer step and every loss mean is still
taken over the global batch, so one process with batch m·b and m micro-batches does the arithmetic of m
processes with batch b (bit for bit, for m = 2), holding one micro-batch's activations at a time.
"""
from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn

_FABRIC_PRECISION = {"32": "32-true", "64": "64-true", "bf16-mixed": "bf16-mixed", "16-mixed": "16-mixed"}


def precision_dtype(precision: str) -> torch.dtype | None:
    """The dtype ``train.precision`` casts a run's parameters and batches to: float64 under ``64``
    (Fabric's ``64-true``); None otherwise (models and batches as built; mixed precisions autocast)."""
    return torch.float64 if str(precision) == "64" else None


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype | None) -> Iterator[None]:
    """torch's default dtype set to ``dtype`` inside the block (models built there take it), restored
    after; None leaves it alone."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype or before)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


class Engine:
    """The processes a training runs on: ``Engine()`` is this process alone; :meth:`launch` starts
    Fabric's (one or N ranks) and runs a function in each."""

    def __init__(self, fabric: Any = None, accumulate: int = 1) -> None:
        self.fabric = fabric
        self.accumulate = accumulate  # micro-batches per optimizer step on each rank
        self._counted: list[Tensor] | None = None  # the counting pass of an accumulated step records here
        self._totals: list[Tensor] | None = None  # ... and its training pass reads the step's totals here

    @staticmethod
    def fabric_options(config: dict) -> dict:
        """Fabric's arguments for a run config: ``train.devices`` (per node), ``train.num_nodes``,
        ``train.strategy``, ``train.precision`` and ``train.accelerator`` (``auto``: the ``device`` key's type)."""
        train = config["train"]
        accelerator = train["accelerator"]
        if accelerator == "auto":
            accelerator = torch.device(config["device"]).type
        return {"accelerator": accelerator, "devices": train["devices"], "num_nodes": train["num_nodes"],
                "strategy": train["strategy"],
                "precision": _FABRIC_PRECISION[str(train["precision"])]}

    @classmethod
    def launch(cls, config: dict, main: Callable[..., Any], *args: Any) -> Any:
        """Run ``main(engine, *args)`` on every rank of the config's processes; rank 0's result.

        ``strategy: ddp`` starts the other ranks by running this program's command line again (so a
        script or ``fsn run`` works as it is); ``ddp_spawn`` pickles ``main`` and its arguments into
        spawned processes.
        """
        from lightning.fabric import Fabric

        fabric = Fabric(**cls.fabric_options(config))
        return fabric.launch(_run_on_rank, main, *args)

    # ------------------------------------------------------------------ ranks

    @property
    def world(self) -> int:
        return 1 if self.fabric is None else self.fabric.world_size

    @property
    def rank(self) -> int:
        return 0 if self.fabric is None else self.fabric.global_rank

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def device(self) -> torch.device | None:
        """The device of this rank (None: this process alone, the config's ``device``)."""
        return None if self.fabric is None else self.fabric.device

    def barrier(self) -> None:
        if self.world > 1:
            self.fabric.barrier()

    def all_sum(self, values: Tensor) -> Tensor:
        """``values`` summed over ranks (a new tensor; ``values`` itself under one process)."""
        if self.world == 1:
            return values
        return self.fabric.all_reduce(values.clone(), reduce_op="sum")

    def reduce(self) -> Callable[[Tensor], Tensor] | None:
        """The ``reduce`` argument of the losses: their item counts summed over the ranks and the
        micro-batches of the step (None under one process without micro-batches: the means are global)."""
        return self._reduce if self.world > 1 or self.accumulate > 1 else None

    def _reduce(self, values: Tensor) -> Tensor:
        if self._counted is not None:
            self._counted.append(values.detach().clone())
            return values
        if self._totals is not None:
            return self._totals.pop(0)
        return self.all_sum(values)

    def step(self, step: Callable[[Any, nn.Module], dict[str, Tensor]], micro: list, forward: nn.Module,
             ) -> dict[str, Tensor]:
        """Forward and backward one optimizer step's ``micro``-batches (``accumulate`` of them): the loss
        terms of the step, each this rank's share of the global batch's mean scaled by the world size (as
        one batch gives them).

        With several micro-batches, a pass without gradients first records each one's item counts (the
        values its losses reduce; torch's RNG is restored after it, so dropout draws what it would
        without the pass, while batch-norm running statistics would see each micro-batch twice); then
        each micro-batch's losses take the step's totals, summed over micro-batches and ranks, and its
        backward adds its gradient (all-reduced at the last one only).
        """
        if len(micro) == 1:
            terms = step(micro[0], forward)
            self.backward(terms["total"])
            return terms
        counted = []
        cuda = [self.device] if self.device is not None and self.device.type == "cuda" else []
        try:
            with torch.no_grad(), torch.random.fork_rng(devices=cuda):
                for item in micro:
                    self._counted = []
                    step(item, forward)
                    counted.append(self._counted)
        finally:
            self._counted = None
        if len({tuple(tuple(t.shape) for t in calls) for calls in counted}) > 1:
            raise RuntimeError("micro-batches of one step reduced different values (a loss's reduce calls "
                               "must not depend on the batch)")
        local = [sum(calls[i] for calls in counted) for i in range(len(counted[0]))]
        sizes = [len(t) for t in local]
        summed = self.all_sum(torch.cat(local)).split(sizes) if local else []
        combined: dict[str, Tensor] = {}
        try:
            for k, item in enumerate(micro):
                self._totals = list(summed)
                with self._without_sync(forward, k < len(micro) - 1):
                    terms = step(item, forward)
                    self.backward(terms["total"] / len(micro))
                for key, value in terms.items():
                    combined[key] = combined.get(key, 0.0) + value.detach() / len(micro)
        finally:
            self._totals = None
        return combined

    def _without_sync(self, forward: nn.Module, skip: bool):
        """Fabric's ``no_backward_sync`` (gradients not all-reduced) while ``skip``; a plain block otherwise."""
        if self.fabric is None or self.world == 1 or not skip:
            return contextlib.nullcontext()
        return self.fabric.no_backward_sync(forward)

    # ------------------------------------------------------------------ training

    def setup(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[nn.Module, torch.optim.Optimizer]:
        """``module`` (its DDP wrapper under N processes) and ``optimizer`` as the loop must call them."""
        if self.fabric is None:
            return module, optimizer
        return self.fabric.setup_module(module), self.fabric.setup_optimizers(optimizer)

    def backward(self, loss: Tensor) -> None:
        if self.fabric is None:
            loss.backward()
        else:
            self.fabric.backward(loss)

    def clip_gradients(self, module: nn.Module, optimizer: torch.optim.Optimizer, max_norm: float) -> None:
        """Clip the gradient norm of ``optimizer``'s parameters (unscaled first under ``16-mixed``)."""
        if self.fabric is None:
            params = [p for group in optimizer.param_groups for p in group["params"]]
            torch.nn.utils.clip_grad_norm_(params, max_norm)
        else:
            self.fabric.clip_gradients(module, optimizer, max_norm=max_norm, error_if_nonfinite=False)

    def block(self, size: int, align: int = 1) -> range:
        """This rank's contiguous block of ``size`` items in order (rank 0 the first): for sharding work
        whose results are gathered in rank order (:meth:`gather`) back into the order of one process.

        Blocks start at multiples of ``align`` (the batch size of the sharded work): each rank's batches are
        then batches one process makes, item for item, so a batch-dependent rounding (a softmax over a
        batch's rows, say) is the same in every process count.
        """
        chunks = -(-size // align)
        return range(min(size, self.rank * chunks // self.world * align),
                     min(size, (self.rank + 1) * chunks // self.world * align))

    def gather(self, value: Any) -> list[Any]:
        """Every rank's ``value`` (any picklable object), in rank order, on every rank."""
        if self.world == 1:
            return [value]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, value)
        return out

    def gather_blocks(self, mine: list) -> list:
        """The results of every rank's :meth:`block`, joined: on every rank, the list one process makes."""
        return [item for part in self.gather(mine) for item in part]

    def batches(self, size: int, batch_size: int, seed: int) -> ShardedBatches:
        return ShardedBatches(size, batch_size, seed, self.rank, self.world, self.accumulate)

    @contextlib.contextmanager
    def main_first(self) -> Iterator[bool]:
        """Run the block on rank 0 (yields whether this rank does); the others wait until it is done."""
        try:
            yield self.is_main
        finally:
            self.barrier()


def _run_on_rank(fabric: Any, main: Callable[..., Any], *args: Any) -> Any:
    return main(Engine(fabric), *args)


class ShardedBatches(torch.utils.data.Sampler):
    """This rank's micro-batches of one shuffled epoch: each global batch of ``batch_size`` x world
    samples is cut into world x ``accumulate`` even slices, and rank r takes slices r·accumulate ..
    (r + 1)·accumulate - 1, in order. So N ranks with batch b see together what one process sees with
    batch N·b, and one process with ``accumulate`` = N cuts its batch into the slices the N ranks take.

    The order is the one ``DataLoader(shuffle=True, generator=torch.Generator().manual_seed(seed))``
    gives (the loader draws one int64 for its workers' seed from the generator, then the sampler
    permutes), so one process keeps the order it had before this class. A last global batch smaller
    than the number of slices joins the batch before it (no slice is empty).

    Yields lists of sample indices (a ``batch_sampler``); pass the same seeded generator to the
    DataLoader so that its own draw leaves the global RNG alone.
    """

    def __init__(self, size: int, batch_size: int, seed: int, rank: int = 0, world: int = 1,
                 accumulate: int = 1) -> None:
        if size < world * accumulate:
            raise ValueError(f"{size} samples cannot be shared by {world} processes x {accumulate} micro-batches "
                             "(each needs one)")
        self.size, self.batch_size, self.seed, self.rank, self.world = size, batch_size, seed, rank, world
        self.accumulate = accumulate

    def _global_batches(self) -> list[list[int]]:
        generator = torch.Generator().manual_seed(self.seed)
        torch.empty((), dtype=torch.int64).random_(generator=generator)  # the DataLoader's base-seed draw
        order = torch.randperm(self.size, generator=generator).tolist()
        step = self.batch_size * self.world
        batches = [order[i: i + step] for i in range(0, self.size, step)]
        if len(batches) > 1 and len(batches[-1]) < self.world * self.accumulate:
            batches[-2:] = [batches[-2] + batches[-1]]
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        slices = self.world * self.accumulate
        for batch in self._global_batches():
            share = len(batch) / slices  # an even split: every slice of a full batch has batch_size / accumulate
            for part in range(self.rank * self.accumulate, (self.rank + 1) * self.accumulate):
                yield batch[round(part * share): round((part + 1) * share)]

    def __len__(self) -> int:
        return len(self._global_batches()) * self.accumulate
