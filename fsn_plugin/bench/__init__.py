"""Benchmarks that measure side by side in one run and print ratios (``fsn bench frechet|data|overhead|train|precision``).

``frechet``: the exact Fréchet kernel against reference libraries and the machine's own ceiling, and
the time to label Argoverse 1 (:mod:`.frechet`); ``data``: preprocessing and cached loading
(:mod:`.data`); ``overhead``: FSN's training-step, memory and inference cost over a backbone
(:mod:`.overhead`); ``train``: HiVT's training step against the official code, and its 1- against
2-process data-parallel throughput (:mod:`.train`); ``precision``: FSN-HiVT's training step at each
Fabric precision, the GPU check of the training engine (:mod:`.precision`).
"""
from __future__ import annotations


def run(what: str, args) -> None:
    """Run the benchmark ``what`` with the CLI's arguments and print its table."""
    if what == "frechet":
        from fsn_plugin.bench.frechet import bench_frechet

        print(bench_frechet(quick=args.quick))
    elif what == "data":
        from fsn_plugin.bench.data import bench_data

        print(bench_data(quick=args.quick))
    elif what == "overhead":
        from fsn_plugin.bench.overhead import bench_overhead

        print(bench_overhead(args.adapter, quick=args.quick, device=args.device, model=dict(args.model),
                             stage=args.stage))
    elif what == "train":
        from fsn_plugin.bench.train import bench_train

        print(bench_train(args.adapter, quick=args.quick))
    elif what == "precision":
        from fsn_plugin.bench.precision import bench_precision

        print(bench_precision(args.adapter, device=args.device, steps=args.steps, quick=args.quick))
    else:  # argparse restricts the choices
        raise ValueError(what)
