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


def shared_design() -> Path:
    """The design notes beside the data samples (``shared/design``, found as :func:`shared_data` is)."""
    return shared_data().parent / "design"


@pytest.fixture(scope="session")
def real_data() -> Path:
    root = shared_data()
    if not (root / "argoverse1").is_dir():
        pytest.skip(f"real data samples not found at {root} (set FSN_SHARED_DATA)")
    return root


def read_av1(root: Path, split: str, count: int) -> list:
    """The first ``count`` real Argoverse 1 scenes of ``split`` (``train`` or ``val``) under ``root``."""
    from fsn_plugin.data.argoverse1 import Argoverse1Reader

    reader = Argoverse1Reader(root / "argoverse1" / "map_centerlines")
    return [reader.read_scene(f) for f in reader.files(root / "argoverse1" / "forecasting" / split / "data")[:count]]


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


# ---------------------------------------------------------------- every hook is called by some test
# Adapter hooks are recorded by a monitor on every plugin manager the toolkit creates; registration hooks
# when the registry collects them. After a whole-suite run (or any run with FSN_HOOK_COVERAGE=1) with the real
# data present, a hookspec no test called fails the session.

HOOKS_CALLED: set[str] = set()
_DESELECTED: list = []


def _monitor_managers() -> None:
    from fsn_plugin import plugins

    make = plugins._new_manager

    def monitored():
        manager = make()
        # a call counts only where an implementation ran (a hook called with none tests nothing)
        manager.add_hookcall_monitoring(lambda name, impls, kwargs: HOOKS_CALLED.add(name) if impls else None,
                                        lambda outcome, name, impls, kwargs: None)
        return manager

    plugins._new_manager = monitored
    collect = plugins.Registry.collect

    def collect_recorded(self):
        HOOKS_CALLED.update(name for name in ("fsn_register_adapters", "fsn_register_scores", "fsn_register_strategies")
                            if getattr(self.manager.hook, name).get_hookimpls())
        collect(self)

    plugins.Registry.collect = collect_recorded


def pytest_configure(config):
    _monitor_managers()


def pytest_deselected(items):
    _DESELECTED.extend(items)


def pytest_sessionfinish(session, exitstatus):
    from fsn_plugin import hookspecs

    whole = os.environ.get("FSN_HOOK_COVERAGE") == "1" or (
             exitstatus == 0 and not _DESELECTED and not session.config.option.keyword
             and not session.config.option.markexpr and all(Path(a).resolve() in (REPO, REPO / "tests")
                                                            for a in session.config.args))
    if not whole:
        return
    hooks = {name for name in dir(hookspecs) if name.startswith("fsn_")}
    missing = sorted(hooks - HOOKS_CALLED)
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if not (shared_data() / "argoverse1").is_dir():  # the HiVT and HPNet adapters' tests need the real data
        if reporter:
            reporter.write_line(f"hook coverage not checked: no real data at {shared_data()} "
                                f"({len(hooks) - len(missing)}/{len(hooks)} hookspecs called without it)")
        return
    if reporter:
        reporter.write_line(f"hook coverage: {len(hooks) - len(missing)}/{len(hooks)} hookspecs called by the tests")
    if missing:
        if reporter:
            reporter.write_line(f"FAILED hook coverage: no test calls {', '.join(missing)}")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
