"""``fsn bench overhead``: what FSN costs on top of a backbone, measured side by side on the same batches.

Training step (forward, loss, backward, AdamW step): the plain backbone with its own loss against FSN
(encoder once, every bank sub-decoder with the backbone's loss, KL; the protocol's ``route: all``).
Memory: tensors autograd saves for backward plus weights, gradients and AdamW state (on CUDA, also
``max_memory_allocated``). Inference: the plain backbone at F steps against FSN's adaptive mode (APM,
then only the chosen sub-decoders). Steps alternate between the two so drift hits both alike.
"""
from __future__ import annotations

import copy
import statistics
import time

import torch

from fsn_plugin.bench._common import shared_data_root
from fsn_plugin.plugins import AdapterManager
from fsn_plugin.backbone import BackboneView
from fsn_plugin.retrofit import FlexiSteps
from fsn_plugin.types import move_batch

BANK = (5, 10, 15, 20, 25, 30)


class _SavedBytes:
    """Counts the bytes of distinct tensors autograd saves for backward."""

    def __init__(self) -> None:
        self.bytes, self.seen = 0, set()

    def __enter__(self):
        def pack(tensor):
            key = (tensor.untyped_storage().data_ptr(), tensor.dtype, tuple(tensor.shape))
            if key not in self.seen:
                self.seen.add(key)
                self.bytes += tensor.numel() * tensor.element_size()
            return tensor
        self.hooks = torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor)
        self.hooks.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.hooks.__exit__(*exc)


def _state_bytes(modules) -> int:
    """Weights, gradients and AdamW's two moments of the trained parameters."""
    return 4 * sum(p.numel() * p.element_size() for m in modules for p in m.parameters() if p.requires_grad)


def _batches(manager: AdapterManager, options: dict, count: int, size: int, device) -> list:
    from fsn_plugin.data.argoverse1 import Argoverse1Reader

    root = shared_data_root() / "argoverse1"
    reader = Argoverse1Reader(root / "map_centerlines")
    files = reader.files(root / "forecasting" / "train" / "data")[: count * size]
    samples = [manager.hook.fsn_transform(scene=reader.read_scene(f), options=options) for f in files]
    return [move_batch(manager.hook.fsn_collate(samples=samples[i: i + size]), device) for i in range(0, len(samples), size)]


def bench_overhead(adapter: str = "hivt", quick: bool = False, device: str = "cpu") -> str:
    device = torch.device(device)
    manager = AdapterManager(adapter)
    options = manager.hook.fsn_model_options()
    batches = _batches(manager, options, 2 if quick else 4, 8 if quick else 16, device)
    torch.manual_seed(0)
    plain = BackboneView(manager.hook.fsn_build_model(options=options, horizon=options["future_steps"]).to(device), manager)
    model = copy.deepcopy(plain.model)
    fsn = FlexiSteps(model, manager.adapter, BANK).to(device)
    fsn.warm_start_bank()
    plain_opt = torch.optim.AdamW(plain.model.parameters(), lr=1e-4)
    fsn_opt = torch.optim.AdamW(list(model.parameters()) + list(fsn.parameters()), lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    labels = [torch.tensor(BANK)[torch.randint(0, len(BANK), (fsn.backbone.targets(b).future.shape[0],),
                                               generator=generator)].to(device) for b in batches]

    def plain_step(batch, _):
        output, index = plain.decoder_output(batch)
        terms = plain.loss(batch, output, index, options["future_steps"])
        return terms["reg"] + terms["cls"], plain_opt

    def fsn_step(batch, batch_labels):
        return fsn.losses(batch, batch_labels, route="all", lambda_kl=0.5)["total"], fsn_opt

    def timed(step, batch, batch_labels):
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        began = time.perf_counter()
        with _SavedBytes() as saved:
            loss, optimizer = step(batch, batch_labels)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() if device.type == "cuda" else 0
        return time.perf_counter() - began, saved.bytes, peak

    rounds = 2 if quick else 3
    train = {"plain": [], "fsn": []}
    for r in range(rounds + 1):  # round 0 warms up
        for batch, batch_labels in zip(batches, labels):
            for name, step in (("plain", plain_step), ("fsn", fsn_step)):
                result = timed(step, batch, batch_labels)
                if r:
                    train[name].append(result)
    infer = {"plain": [], "fsn": []}
    plain.model.eval()
    model.eval()
    fsn.eval()
    with torch.no_grad():
        for r in range(rounds * 2 + 1):
            for batch in batches:
                for name, run in (("plain", lambda b: plain.model(b)), ("fsn", lambda b: fsn(b))):
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    began = time.perf_counter()
                    run(batch)
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    if r:
                        infer[name].append(time.perf_counter() - began)
    median = {name: statistics.median(t for t, _, _ in values) for name, values in train.items()}
    saved = {name: max(b for _, b, _ in values) for name, values in train.items()}
    state = {"plain": _state_bytes([plain.model]), "fsn": _state_bytes([model, fsn])}
    latency = {name: statistics.median(values) for name, values in infer.items()}
    mb = 1 / 2 ** 20
    agents = sum(fsn.backbone.targets(b).future.shape[0] for b in batches) / len(batches)
    lines = [f"adapter {adapter} on {device}, {len(batches)} batches of {batches[0].num_graphs if hasattr(batches[0], 'num_graphs') else '?'} "
             f"Argoverse 1 sequences ({agents:.0f} agents per batch), bank {BANK}, route all, lambda 0.5",
             "", "| | plain | FSN | FSN / plain | goal |", "|---|---|---|---|---|",
             f"| training step, median (s) | {median['plain']:.3f} | {median['fsn']:.3f} | "
             f"{median['fsn'] / median['plain']:.2f}x | <= 1.3x |",
             f"| saved activations, peak (MB) | {saved['plain'] * mb:.1f} | {saved['fsn'] * mb:.1f} | "
             f"{saved['fsn'] / saved['plain']:.2f}x | |",
             f"| + weights, grads, AdamW state (MB) | {(saved['plain'] + state['plain']) * mb:.1f} | "
             f"{(saved['fsn'] + state['fsn']) * mb:.1f} | "
             f"{(saved['fsn'] + state['fsn']) / (saved['plain'] + state['plain']):.2f}x | <= 1.3x |"]
    if device.type == "cuda":
        peak = {name: max(p for _, _, p in values) for name, values in train.items()}
        lines.append(f"| CUDA max_memory_allocated (MB) | {peak['plain'] * mb:.1f} | {peak['fsn'] * mb:.1f} | "
                     f"{peak['fsn'] / peak['plain']:.2f}x | <= 1.3x |")
    lines.append(f"| inference, adaptive vs plain at F (ms) | {latency['plain'] * 1e3:.1f} | {latency['fsn'] * 1e3:.1f} | "
                 f"{latency['fsn'] / latency['plain']:.2f}x | <= 1.1x |")
    return "\n".join(lines)
