"""FSN trains through forward, so DistributedDataParallel all-reduces its gradients: two CPU processes
(gloo, loopback) with batch b each end with the parameters of one process trained on both batches."""
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch_geometric.data import Batch

from fsn_plugin.plugins import AdapterManager
from fsn_plugin.retrofit import retrofit

HORIZONS = (10, 20, 30)
STEPS = 3


def build():
    torch.manual_seed(0)
    manager = AdapterManager("example")
    model = manager.hook.fsn_build_model(options={**manager.hook.fsn_model_options(), "dim": 32}, horizon=30)
    fsn = retrofit(model.double(), "example", HORIZONS).double()
    fsn.fsn.warm_start_bank()
    return fsn.prepare_training()


def train(fsn, forward, batches, labels):
    optimizer = torch.optim.AdamW([p for p in fsn.parameters() if p.requires_grad], lr=1e-3)
    for batch, label in zip(batches, labels):
        optimizer.zero_grad()
        forward(batch, labels=label, mode="loss", route="all", lambda_kl=0.5)["total"].backward()
        optimizer.step()
    return {k: v.detach().clone() for k, v in fsn.state_dict().items()}


def rank_main(rank, port, per_rank, labels, out):
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    torch.set_num_threads(1)
    fsn = build()
    ddp = torch.nn.parallel.DistributedDataParallel(fsn)
    out[rank] = train(fsn, ddp, per_rank[rank], labels[rank])
    dist.destroy_process_group()


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def equal_halves(samples):
    """Per step, two batches of the same agent count (so the mean over both = the mean of the means);
    futures fully valid and every agent labelled, so every agent weighs the same in every loss term."""
    for sample in samples:
        sample.fut_valid[:] = True
        sample.hist, sample.fut, sample.lanes = sample.hist.double(), sample.fut.double(), sample.lanes.double()
        sample.origin, sample.theta = sample.origin.double(), sample.theta.double()
    by_size = {}
    for sample in samples:
        by_size.setdefault(sample.num_nodes, []).append(sample)
    pairs = [group[i:i + 2] for group in by_size.values() for i in range(0, len(group) - 1, 2)]
    if len(pairs) < STEPS:
        pytest.skip("not enough scenes of equal agent counts")
    return pairs[:STEPS]


def test_two_ddp_processes_equal_one_process_on_the_joined_batch(example_samples):
    pairs = equal_halves([s.clone() for s in example_samples])
    g = torch.Generator().manual_seed(1)
    labels = [[torch.tensor(HORIZONS)[torch.randint(0, 3, (p.num_nodes,), generator=g)] for p in pair] for pair in pairs]
    per_rank = [[Batch.from_data_list([pair[r]]) for pair in pairs] for r in (0, 1)]
    per_label = [[lab[r] for lab in labels] for r in (0, 1)]
    out = mp.Manager().dict()
    mp.start_processes(rank_main, args=(free_port(), per_rank, per_label, out), nprocs=2, start_method="spawn")
    joined = build()
    single = train(joined, joined, [Batch.from_data_list(list(pair)) for pair in pairs],
                   [torch.cat(lab) for lab in labels])
    initial = build().state_dict()
    moved = 0
    for key, value in single.items():
        torch.testing.assert_close(out[0][key], out[1][key], rtol=0, atol=1e-12, msg=f"ranks differ at {key}")
        torch.testing.assert_close(out[0][key], value, rtol=0, atol=1e-6, msg=f"DDP differs from one process at {key}")
        moved += not torch.equal(value, initial[key])
    assert moved > 0.5 * len(single)  # the steps trained most tensors
