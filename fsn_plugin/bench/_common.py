"""What the benchmarks share: where the real data samples are, Argoverse 1's size, one way to time."""
from __future__ import annotations

import os
import time
from pathlib import Path

AV1_TRAIN_SEQUENCES = 205_942


CHECKOUT = Path(__file__).resolve().parents[2]  # the folder holding fsn_plugin/


def shared_data_root() -> Path:
    """``$FSN_SHARED_DATA``, else ``shared/data`` beside the checkout (whatever the working directory)."""
    return Path(os.environ.get("FSN_SHARED_DATA", CHECKOUT.parent / "shared" / "data"))


def best_of(fn, repeats: int = 3) -> float:
    """The fastest of ``repeats`` timed calls of ``fn()`` (wall-clock seconds), after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        fn()
        times.append(time.perf_counter() - began)
    return min(times)
