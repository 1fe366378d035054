"""Shared fixtures: the real data samples beside the checkout, and small generated datasets."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("FSN_PLUGIN_AUTOLOAD", "1")
REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    """``$FSN_SHARED_DATA``, else ``../shared/data`` beside the checkout."""
    return Path(os.environ.get("FSN_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    root = shared_data()
    if not (root / "argoverse1").is_dir():
        pytest.skip(f"real data samples not found at {root} (set FSN_SHARED_DATA)")
    return root


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory) -> Path:
    """A small generated dataset (120 train, 40 val scenes) in the Argoverse 1 layout."""
    from fsn_plugin.data.synthetic import generate_dataset

    out = tmp_path_factory.mktemp("synthetic")
    generate_dataset(out, num_train=120, num_val=40, seed=3, workers=1)
    return out


@pytest.fixture(scope="session")
def example_samples(synthetic_data):
    """Example-backbone samples of the first 12 generated train scenes."""
    from fsn_plugin.data.argoverse1 import Argoverse1Reader
    from fsn_plugin.plugins import AdapterManager

    manager = AdapterManager("example")
    options = manager.hook.fsn_model_options()
    reader = Argoverse1Reader(synthetic_data / "map_files")
    files = reader.files(synthetic_data / "train" / "data")[:12]
    return [manager.hook.fsn_transform(scene=reader.read_scene(f), options=options) for f in files]


@pytest.fixture
def example_batch(example_samples):
    from torch_geometric.data import Batch

    return Batch.from_data_list(example_samples[:6])


@pytest.fixture
def example_model():
    import torch

    from fsn_plugin.plugins import AdapterManager

    torch.manual_seed(0)
    manager = AdapterManager("example")
    return manager.hook.fsn_build_model(options=manager.hook.fsn_model_options(), horizon=30)
