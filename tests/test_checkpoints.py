"""Checkpoints load with weights_only=True: code in a pickle never runs; bad contents are named errors."""
import re
from pathlib import Path

import pytest
import torch

from fsn_plugin.io import CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


class RunsCode:
    """Unpickling this would create ``marker``: what a malicious checkpoint does."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "code-ran"
    torch.save({"state_dict": {}, "payload": RunsCode(marker)}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="evil.pt: corrupt or unreadable checkpoint"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()
    torch.load(tmp_path / "evil.pt", weights_only=False)  # the same file, trusted: the code runs
    assert marker.exists()


def test_every_torch_load_in_the_project_is_weights_only():
    calls = [(path, line) for folder in ("fsn_plugin", "adapters") for path in (ROOT / folder).rglob("*.py")
             for line in path.read_text().splitlines() if re.search(r"\btorch\.load\(", line)]
    assert calls and all("weights_only=True" in line for _, line in calls), calls


@pytest.mark.parametrize("hparams, message", [
    ({"embed_dim": "abc"}, "hyper_parameters['embed_dim'] = 'abc' is not a positive integer"),
    ({"embed_dim": 0}, "hyper_parameters['embed_dim'] = 0 is not a positive integer"),
    ({"num_heads": 2.5}, "hyper_parameters['num_heads'] = 2.5 is not a positive integer"),
    ({"dropout": float("nan")}, "hyper_parameters['dropout'] = nan is not a non-negative number"),
    ({"rotate": "yes"}, "hyper_parameters['rotate'] = 'yes' is not true or false"),
    ({"embed_dim": 30, "num_heads": 4}, "hyper_parameters embed_dim 30 is not a multiple of num_heads 4"),
    ("lr=5e-4", "hyper_parameters is a str, not a mapping"),
])
def test_bad_hivt_hyper_parameters_name_the_file_and_key(tmp_path, hparams, message):
    from fsn_hivt.model import HiVT, load_hivt_checkpoint

    torch.manual_seed(0)
    path = tmp_path / "epoch=1.ckpt"
    torch.save({"state_dict": HiVT(embed_dim=32, num_heads=4).state_dict(), "hyper_parameters": hparams}, path)
    with pytest.raises(CheckpointError) as caught:
        load_hivt_checkpoint(path)
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value), str(caught.value)
