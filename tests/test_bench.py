"""Benchmark helpers: process-tree memory counts the workers, the bench package has no import circle."""
import ast
import sys
import textwrap
from pathlib import Path

import pytest

from fsn_plugin.bench._common import run_with_tree_memory

REPO = Path(__file__).resolve().parents[1]
CHILD = "import time; block = bytearray({mb} << 20); time.sleep(1.0)"
PARENT = textwrap.dedent("""
    import subprocess, sys
    children = [subprocess.Popen([sys.executable, "-c", {child!r}]) for _ in range(2)]
    print(sum(child.wait() for child in children))
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_tree_memory_counts_every_worker():
    # a parent that holds little and two workers of 150 MB each: the tree's peak is about 300 MB,
    # where the largest single process (RUSAGE_CHILDREN's answer) is about 150 MB
    out, pss, rss = run_with_tree_memory([sys.executable, "-c", PARENT.format(child=CHILD.format(mb=150))])
    assert out.strip() == "0"
    assert 300 <= pss <= 300 + 150 and pss <= rss


def test_tree_memory_reports_a_failing_command():
    with pytest.raises(RuntimeError, match="failed"):
        run_with_tree_memory([sys.executable, "-c", "raise SystemExit('no such input')"])


def _imports(path):
    """Every module a source file imports, at any depth (function-level imports included)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_no_import_circles_between_bench_modules_nor_scores_and_plugins():
    package = REPO / "fsn_plugin"
    for path in (package / "bench").glob("*.py"):
        if path.name != "__init__.py":  # the package entry (run) may import its modules; they import only _common
            siblings = {m for m in _imports(path) if m.startswith("fsn_plugin.bench")}
            assert siblings <= {"fsn_plugin.bench._common"}, (path.name, siblings)
    assert not {m for m in _imports(package / "score" / "scores.py") if m.startswith("fsn_plugin.plugins")}
    for path in (package / "score").glob("*.py"):
        assert "fsn_plugin.plugins" not in _imports(path), path.name


def test_the_ceiling_kernel_does_the_dp_cells_work():
    # the streaming min/max visits every cell of every pair: its answers are the extreme squared distances
    import numpy as np

    from fsn_plugin.bench.frechet import _stream_min_max

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(37, 7, 2)), rng.normal(size=(37, 5, 2))
    out = _stream_min_max(x, y, np.empty((37, 2)))
    squared = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).reshape(37, -1)
    assert np.allclose(out[:, 0], squared.min(1)) and np.allclose(out[:, 1], squared.max(1))
