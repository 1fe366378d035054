"""The example scripts run (CI runs them through this test)."""
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_retrofit_and_train():
    out = run("retrofit_and_train.py", "--steps", "6")
    assert "step   5" in out and "adaptive horizons" in out and "(16" not in out


def test_lightning_mixin():
    pytest.importorskip("lightning")
    out = run("lightning_mixin.py", "--steps", "2")
    assert out.count("= own + dd + 0.5 kl") == 2
