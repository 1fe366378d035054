"""The protocol's data: the readers of a run's splits, the dev split carved from the train scenes, and the
backbone samples of a split."""
from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from fsn_plugin.data.cache import SceneCache, make_reader
from fsn_plugin.progress import progress_bar


class SampleSet(Dataset):
    """The backbone samples of one split: ``set[i] = (i, sample)``.

    ``in_memory`` transforms every scene once up front (small splits); otherwise each sample is
    transformed from the scene cache when it is asked for (in the DataLoader's workers).
    """

    def __init__(self, scenes: SceneCache, transform: Callable, in_memory: bool, progress: bool) -> None:
        self.scenes, self.transform = scenes, transform
        self.samples = [transform(scenes[i]) for i in progress_bar(range(len(scenes)), enabled=progress, leave=False,
                                                                   desc=f"transform {scenes.cache_dir.name}")] \
            if in_memory else None

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int):
        return index, self.samples[index] if self.samples is not None else self.transform(self.scenes[index])


def split_reader(config: dict, data_format: str, map_dir: str | Path, **options: Any):
    """The reader of ``data_format`` with the run's data options: the lanes radius and, for INTERACTION
    recordings, ``data.window_stride`` (a run written before the key: 10)."""
    if data_format == "interaction":
        options["window_stride"] = config["data"].get("window_stride", 10)
    return make_reader(data_format, map_dir=str(map_dir), radius_m=config["data"]["radius_m"], **options)


def train_folders(config: dict) -> list[str]:
    """``data.train`` as a list of folders (it may name one)."""
    folders = config["data"]["train"]
    return [folders] if isinstance(folders, str) else list(folders)


def dev_scenes(scene_ids: list[str], fraction: float) -> np.ndarray:
    """[scenes] bool: the scenes of the dev split, those whose id hashes (the first 8 bytes of SHA-256 of
    ``dev/<id>``) below ``fraction`` of the range: about that share of any set of scenes, the same for every
    seed, run and machine. Scenes that share data pass their group as the id (the windows of a recording:
    held out or trained on together)."""
    return np.array([int.from_bytes(hashlib.sha256(f"dev/{sid}".encode()).digest()[:8], "big") < fraction * 2 ** 64
                     for sid in scene_ids], dtype=bool)
