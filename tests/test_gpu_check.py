"""tools/gpu_check.py, the prepared GPU check, in its quick CPU mode on the real Argoverse 1 sample."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_quick_mode_runs_both_backbones_and_writes_the_page_with_gates(real_data, tmp_path):
    out = tmp_path / "gpu.md"
    done = subprocess.run([sys.executable, "tools/gpu_check.py", "--quick", "--out", str(out), "--runs",
                           str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "FSN_SHARED_DATA": str(real_data), "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    page = out.read_text()
    assert "**A quick check of the script" in page and page.count("device **CPU") == 2
    for model in ("hivt", "hpnet"):
        assert f"## {model}" in page
        verdict = json.loads((tmp_path / "gpu" / f"{model}.json").read_text())
        assert verdict == json.loads((tmp_path / "runs" / f"{model}_av1_quick" / "gate.json").read_text())
        assert verdict["budget"] == 1 and verdict["dev_size"] > 0 and "converged" in verdict
    assert page.count("## Convergence gate") == 2 and page.count("| Method |") == 2
