"""The training engine: this rank's batches, and the protocol on two CPU processes (Lightning Fabric, DDP
over gloo on loopback) against one process with the doubled batch, killed and resumed, with its loggers."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from fsn_plugin.bench._common import _descendants
from fsn_plugin.config import ConfigError, load_config
from fsn_plugin.protocol.engine import ShardedBatches
from test_protocol import ROOT, tiny_config, wait_for_first_epoch


def test_one_process_keeps_the_order_of_a_seeded_shuffling_dataloader():
    for size, batch in ((37, 8), (40, 8), (5, 16)):
        plain = list(DataLoader(range(size), batch_size=batch, shuffle=True, generator=torch.Generator().manual_seed(7)))
        sharded = list(DataLoader(range(size), batch_sampler=ShardedBatches(size, batch, 7),
                                  generator=torch.Generator().manual_seed(7)))
        assert [b.tolist() for b in sharded] == [b.tolist() for b in plain]


def test_ranks_take_slices_of_the_global_batches():
    one = list(ShardedBatches(37, 8, seed=3))  # the global batches of one process with batch 8 = 2 x 4
    ranks = [list(ShardedBatches(37, 4, seed=3, rank=r, world=2)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == len(one) == 5
    for global_batch, mine, theirs in zip(one, *ranks):
        assert mine + theirs == global_batch and abs(len(mine) - len(theirs)) <= 1  # the last (5) splits 2/3
    # a last global batch smaller than the world joins the one before: no rank is left without data
    three = [list(ShardedBatches(13, 4, seed=1, rank=r, world=3)) for r in range(3)]
    assert all(len(batches) == 1 for batches in three)
    assert sorted(i for batches in three for b in batches for i in b) == list(range(13))
    with pytest.raises(ValueError, match="2 samples cannot be shared by 3 processes"):
        ShardedBatches(2, 4, seed=0, rank=0, world=3)


def test_micro_batches_of_one_process_are_the_slices_the_ranks_take():
    for size in (37, 40, 9):
        ranks = [list(ShardedBatches(size, 4, seed=5, rank=r, world=2)) for r in (0, 1)]
        micro = list(ShardedBatches(size, 8, seed=5, accumulate=2))
        assert micro == [part for pair in zip(*ranks) for part in pair]
        four = [list(ShardedBatches(size, 4, seed=5, rank=r, world=2, accumulate=2)) for r in (0, 1)]
        assert sorted(i for parts in four for part in parts for i in part) == list(range(size))
        assert all(len(part) > 0 for parts in four for part in parts) and len(four[0]) == len(four[1])
    with pytest.raises(ValueError, match="3 samples cannot be shared by 2 processes x 2 micro-batches"):
        ShardedBatches(3, 4, seed=0, world=2, accumulate=2)


def test_micro_batches_sum_gradients_and_take_means_over_the_whole_step():
    from types import SimpleNamespace

    from fsn_plugin.protocol.engine import Engine
    from fsn_plugin.protocol.harness import Harness

    def mean_step(reduce):
        def step(item, forward):  # a mean over the step's items, as the protocol's losses take it
            values, counts = torch.tensor(item, dtype=torch.float64), torch.tensor([float(len(item)), 1.0], dtype=torch.float64)
            summed = counts if reduce is None else reduce(counts)  # one process, one batch: no reduce
            loss = forward * values.sum() * summed[1] / summed[0]
            return {"total": loss, "reg": loss, "items": summed[0]}
        return step

    engine, weight = Engine(accumulate=2), torch.nn.Parameter(torch.tensor(2.0, dtype=torch.float64))
    terms = engine.step(mean_step(engine.reduce()), [[1.0, 2.0, 3.0], [4.0]], weight)
    assert weight.grad.item() == pytest.approx(10 / 4) and terms["total"].item() == pytest.approx(2 * 10 / 4)
    assert terms["items"].item() == 4  # every micro-batch saw the step's total count

    # LaKD's masking strength: the step's global regression loss, from the combined terms after backward
    micro = [[1.0] * 10, [3.0] * 30]  # micro-batch means 1 and 3, the step's mean 2.5
    for engine_, items in ((engine, micro), (Engine(), [micro[0] + micro[1]])):
        reduce = engine_.reduce()
        terms = engine_.step(mean_step(reduce), items, torch.nn.Parameter(torch.tensor(1.0, dtype=torch.float64)))
        assert Harness.reduce_mean(SimpleNamespace(reduce=reduce), terms["reg"]).item() == pytest.approx(2.5)

    reduce = engine.reduce()

    def uneven(item, forward):
        for _ in item:
            reduce(torch.ones(1))
        return {"total": forward * 1.0}
    with pytest.raises(RuntimeError, match="micro-batches of one step reduced different values"):
        engine.step(uneven, [[1.0], [1.0, 2.0]], weight)


def test_fit_refuses_batches_that_are_not_whole_steps_of_micro_batches(tmp_path):
    from fsn_plugin.protocol.engine import Engine
    from fsn_plugin.protocol.training import fit

    model = torch.nn.Linear(2, 1)
    step = lambda item, forward: {"total": forward(item).sum()}  # noqa: E731
    with pytest.raises(ValueError, match=r"\[toy\] 3 batches are not whole steps of 2 micro-batches"):
        fit("toy", [model], step, lambda epoch: [torch.ones(1, 2)] * 3, epochs=1, lr=1e-3, weight_decay=0.0,
            grad_clip=None, checkpoint=tmp_path / "toy.pt", seed=0, engine=Engine(accumulate=2), progress=False,
            log=lambda message: None)
    fit("toy", [model], step, lambda epoch: [torch.ones(1, 2)] * 4, epochs=1, lr=1e-3, weight_decay=0.0,
        grad_clip=None, checkpoint=tmp_path / "toy.pt", seed=0, engine=Engine(accumulate=2), progress=False,
        log=lambda message: None)
    assert (tmp_path / "toy.pt").exists()


def test_blocks_partition_the_samples_in_rank_order():
    from types import SimpleNamespace

    from fsn_plugin.protocol.engine import Engine

    blocks = [Engine(SimpleNamespace(world_size=3, global_rank=r)).block(10) for r in range(3)]
    assert [list(b) for b in blocks] == [[0, 1, 2], [3, 4, 5], [6, 7, 8, 9]]
    assert list(Engine().block(4)) == [0, 1, 2, 3] and Engine().gather_blocks([7, 8]) == [7, 8]


@pytest.mark.parametrize("size, align, world", [(10, 4, 2), (10, 4, 3), (120, 16, 2), (5, 8, 2), (33, 32, 2), (0, 4, 2)])
def test_aligned_blocks_cut_only_where_one_process_cuts_its_batches(size, align, world):
    from types import SimpleNamespace

    from fsn_plugin.protocol.engine import Engine

    blocks = [Engine(SimpleNamespace(world_size=world, global_rank=r)).block(size, align) for r in range(world)]
    assert [i for b in blocks for i in b] == list(range(size))  # a partition, in rank order
    batches = [list(range(start, min(size, start + align))) for start in range(0, size, align)]
    ranks = [[list(b[i: i + align]) for i in range(0, len(b), align)] for b in blocks]
    assert [batch for rank in ranks for batch in rank] == batches  # each rank's batches are one process's
    sizes = [len(b) for b in blocks]
    assert max(sizes) - min(sizes) <= align  # as even as whole batches allow


@pytest.mark.parametrize("override, message", [
    ("train.strategy=fsdp", "'train.strategy' must be one of"),
    ("train.precision=8", "'train.precision' must be one of"),
    ("train.devices=0", "train.devices"),
    ("train.accumulate=0", "'train.accumulate' must be a positive integer"),
    ("train.accumulate=17", "'train.accumulate' \\(17\\) must not exceed 'train.batch_size' \\(16\\)"),
    ("train.loggers=[wandb]", "train.loggers"),
])
def test_bad_engine_keys_name_the_key(synthetic_data, tmp_path, override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(tiny_config(synthetic_data, tmp_path), [override])


def micro_config(data: Path, out: Path, name: str) -> Path:
    """The protocol's stage graph at its smallest: IR (no IT models), IR labels, APM, IR+ft and FSN under
    one seed, evaluation."""
    return tiny_config(data, out, name, horizons={"it": [30]}, labels={"source": "ir"},
                       train={"epochs": 1, "batch_size": 16, "loggers": ["csv", "tensorboard"]},
                       fsn={"epochs": 2}, ablation={"scores": ["frechet"], "kl": [True], "seeds": [0]})


def launch(config: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "fsn_plugin.cli", "run", str(config), "--quiet", *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def finish(process: subprocess.Popen, timeout: float = 300) -> str:
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        raise
    assert process.returncode == 0, err[-3000:]
    return out


TWO = ("-o", "train.batch_size=8", "--devices", "2", "--strategy", "ddp")


@pytest.fixture(scope="module")
def runs(synthetic_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("engine")
    two, one = launch(micro_config(synthetic_data, out, "two"), *TWO), None
    finish(two)
    one = launch(micro_config(synthetic_data, out, "one"))
    finish(one)
    return out


def _cells(table: dict, path: str = ""):
    """Every number of a results table as (path, value)."""
    for key, value in table.items() if isinstance(table, dict) else enumerate(table):
        if isinstance(value, (dict, list)):
            yield from _cells(value, f"{path}/{key}")
        elif isinstance(value, float):
            yield f"{path}/{key}", value


def test_two_processes_give_the_table_of_one_with_the_doubled_batch(runs):
    # float32 through different reduction orders: per agent equal to a few ulps of the metres, Table 1 to 1e-5
    one, two = (np.load(runs / name / "per_agent.npz") for name in ("one", "two"))
    compared = [key for key in one.files if one[key].dtype.kind == "f" and ("FSN" in key or "IR" in key)]
    assert len(compared) > 10
    for key in compared:
        np.testing.assert_allclose(two[key], one[key], rtol=5e-5, atol=1e-5, err_msg=key)
    tables = [dict(_cells(json.loads((runs / name / "results.json").read_text())["summary"]["table1"]))
              for name in ("one", "two")]
    assert tables[0].keys() == tables[1].keys() and len(tables[0]) > 20
    assert max(abs(tables[0][k] - tables[1][k]) for k in tables[0]) < 1e-5
    manifest = json.loads((runs / "two" / "manifest.json").read_text())
    assert manifest["config"]["train"]["devices"] == 2
    assert {"ir", "labels", "irft_s0", "fsn_frechet_kl_s0", "eval"} <= set(manifest["stages"])


def test_one_process_with_two_micro_batches_is_the_two_processes_bit_for_bit(runs, synthetic_data, tmp_path):
    # train.accumulate=2 cuts each batch of 16 into the slices the two ranks of batch 8 take, sums the two
    # gradients and takes every mean over the 16: the arithmetic of the two processes, without them
    finish(launch(micro_config(synthetic_data, tmp_path, "acc"), "-o", "train.accumulate=2"))
    two, acc = (np.load(path / "per_agent.npz") for path in (runs / "two", tmp_path / "acc"))
    assert two.files == acc.files and len(two.files) > 10
    for key in two.files:
        assert np.array_equal(acc[key], two[key], equal_nan=True), key
    assert not all(np.array_equal(np.load(runs / "one" / "per_agent.npz")[key], two[key], equal_nan=True)
                   for key in two.files)  # unlike one process with the plain batch of 16


def test_at_precision_64_the_two_agree_to_float64_rounding(synthetic_data, tmp_path):
    # the same reduction-order differences as above, now of float64 numbers: per agent 1e-9, where
    # float32 runs differ by about 1e-6; models, latents and batches are all float64
    finish(launch(micro_config(synthetic_data, tmp_path, "two"), *TWO, "--precision", "64"))
    finish(launch(micro_config(synthetic_data, tmp_path, "one"), "--precision", "64"))
    one, two = (np.load(tmp_path / name / "per_agent.npz") for name in ("one", "two"))
    compared = [key for key in one.files if one[key].dtype.kind == "f" and ("FSN" in key or "IR" in key)]
    assert len(compared) > 10
    for key in compared:
        np.testing.assert_allclose(two[key], one[key], rtol=1e-9, atol=1e-9, err_msg=key)
    for name in ("ir", "irft_s0", "fsn_frechet_kl_s0", "apm_frechet"):
        weights = torch.load(tmp_path / "two" / "checkpoints" / f"{name}.pt", weights_only=True)["modules"]
        assert {value.dtype for module in weights for value in module.values() if value.is_floating_point()} == \
            {torch.float64}, name


def test_the_default_dtype_is_the_runs_only_inside_it():
    from fsn_plugin.protocol.engine import default_dtype, precision_dtype

    assert precision_dtype("64") == torch.float64 and precision_dtype("bf16-mixed") is None
    with pytest.raises(RuntimeError, match="inside"):
        with default_dtype(torch.float64):
            assert torch.ones(1).dtype == torch.float64
            raise RuntimeError("inside")
    assert torch.get_default_dtype() == torch.float32


def test_loggers_write_one_scalar_per_loss_term_per_step(runs):
    import csv

    rows = list(csv.DictReader((runs / "one" / "logs" / "csv" / "version_0" / "metrics.csv").open()))
    steps = [int(r["step"]) for r in rows if r.get("ir/total")]
    assert steps == list(range(len(steps))) and len(steps) == -(-120 // 16)  # one epoch of 120 scenes
    assert sum(1 for r in rows if r.get("fsn_frechet_kl_s0/kl")) == 2 * len(steps)
    two = [r for r in csv.DictReader((runs / "two" / "logs" / "csv" / "version_0" / "metrics.csv").open())
           if r.get("ir/total")]
    assert len(two) == len(steps)  # the global batches, logged once (rank 0): the mean over both ranks
    assert float(two[0]["ir/total"]) == pytest.approx(float(next(r for r in rows if r.get("ir/total"))["ir/total"]),
                                                      rel=1e-5)
    assert list((runs / "one" / "logs" / "tensorboard" / "version_0").glob("events.out.tfevents.*"))


def test_a_run_killed_on_one_rank_resumes_to_the_uninterrupted_numbers(runs, synthetic_data, tmp_path):
    config = micro_config(synthetic_data, tmp_path, "two")
    process = launch(config, *TWO)
    manifest = tmp_path / "two" / "manifest.json"
    wait_for_first_epoch(manifest, "fsn_frechet_kl_s0", 300)  # kill rank 1 in the middle of the FSN training
    children = _descendants(process.pid)[1:]
    assert children, "rank 1 was not started"
    for child in children:
        os.kill(child, signal.SIGKILL)
    os.killpg(process.pid, signal.SIGKILL)  # the job goes down with it, as a scheduler would take it down
    process.wait()
    assert json.loads(manifest.read_text())["stages"]["fsn_frechet_kl_s0"]["status"] == "running"
    logs = tmp_path / "two" / "logs" / "csv"
    before = (logs / "version_0" / "metrics.csv").read_text()
    assert "ir/total" in before
    finish(launch(config, *TWO))
    for key, value in np.load(runs / "two" / "per_agent.npz").items():
        assert np.array_equal(np.load(tmp_path / "two" / "per_agent.npz")[key], value, equal_nan=True), key
    # the resumed process logs beside what the killed one wrote, which stays as it was
    assert (logs / "version_0" / "metrics.csv").read_text() == before
    assert "fsn_frechet_kl_s0/total" in (logs / "version_1" / "metrics.csv").read_text()


def test_spawned_ranks_give_the_numbers_of_relaunched_ones(runs, synthetic_data, tmp_path):
    finish(launch(micro_config(synthetic_data, tmp_path, "two"), *TWO[:-1], "ddp_spawn"))
    for key, value in np.load(runs / "two" / "per_agent.npz").items():
        assert np.array_equal(np.load(tmp_path / "two" / "per_agent.npz")[key], value, equal_nan=True), key
    assert list((tmp_path / "two" / "logs" / "tensorboard" / "version_0").glob("events.out.tfevents.*"))
