"""The convergence rule (fsn_plugin/protocol/training.py), the dev split and the convergence gate."""
import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from fsn_plugin.config import ConfigError, load_config
from fsn_plugin.protocol.gate import control_beats, control_minus_base, gate
from fsn_plugin.protocol.training import Convergence, fit, outcome
from tests.test_protocol import fsn, tiny_config

ROOT = Path(__file__).resolve().parents[1]


def scripted(tmp_path, metrics, rule, epochs=10, crash_at=None, name="toy"):
    """A linear model trained by a fixed step, whose selection metric is read from ``metrics``; returns
    (history, final weights, the weights when each metric was taken, the learning rate of every step)."""
    torch.manual_seed(0)
    model = torch.nn.Linear(2, 1)
    seen, rates = [], []

    def select():
        seen.append(model.weight.detach().clone())
        return metrics[len(seen) - 1]

    def step(batch, forward):
        if crash_at is not None and len(seen) == crash_at + 1:
            raise KeyboardInterrupt  # killed during the epoch after metric `crash_at`
        rates.append(optimizer_of[0].param_groups[0]["lr"])
        return {"total": (forward(batch) - 1).pow(2).mean()}

    optimizer_of = []
    real_adamw = torch.optim.AdamW

    def recording(*args, **kwargs):
        optimizer_of.append(real_adamw(*args, **kwargs))
        return optimizer_of[-1]

    torch.optim.AdamW = recording
    try:
        history = fit(name, [model], step, lambda epoch: [torch.randn(4, 2) for _ in range(3)], epochs=epochs,
                      lr=0.1, weight_decay=0.0, grad_clip=None, checkpoint=tmp_path / f"{name}.pt", seed=0,
                      select=select, rule=rule, progress=False, log=lambda m: None)
    finally:
        torch.optim.AdamW = real_adamw
    return history, model.weight.detach().clone(), seen, rates


RULE = Convergence(patience=3, min_delta=0.1, lr_patience=2, lr_factor=0.5, warmup_epochs=1)


def test_the_rule_stops_after_patience_epochs_without_a_relative_improvement_and_keeps_the_best(tmp_path):
    # epoch 0 (before training) 10, then 8 (improves), 7.5 (best, but not 10 % below 8), 7.3, 7.6: stop
    history, weights, seen, rates = scripted(tmp_path, [10, 8, 7.5, 7.3, 7.6, 1, 1], RULE)
    assert outcome(history) == {"stopped_epoch": 4, "best_epoch": 3,
                                "curve": [[0, 10], [1, 8], [2, 7.5], [3, 7.3], [4, 7.6]]}
    assert len(seen) == 5 and torch.equal(weights, seen[3])  # the weights the lowest metric was taken on
    # warm-up over the first epoch's 3 steps, then 0.1, halved after 2 epochs without an improvement
    assert rates == pytest.approx([0.1 / 3, 0.2 / 3, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05])


def test_without_improvement_the_starting_weights_are_kept_and_the_budget_bounds_the_stage(tmp_path):
    history, weights, seen, _ = scripted(tmp_path, [1.0, 2, 3, 4, 5], RULE, name="flat")
    assert outcome(history)["stopped_epoch"] == 3 and torch.equal(weights, seen[0])
    history, _, _, _ = scripted(tmp_path, [10 - i for i in range(10)], RULE, epochs=4, name="budget")
    assert outcome(history) == {"stopped_epoch": 4, "best_epoch": 4,
                                "curve": [[0, 10], [1, 9], [2, 8], [3, 7], [4, 6]]}


def test_a_stage_killed_mid_way_resumes_to_the_same_epoch_and_weights(tmp_path):
    metrics = [10, 8, 7.5, 7.3, 7.6, 1, 1]
    whole, weights, _, _ = scripted(tmp_path / "a", metrics, RULE)
    with pytest.raises(KeyboardInterrupt):
        scripted(tmp_path / "b", metrics, RULE, crash_at=2)
    # the rerun reads metrics 3.. from where the killed run stopped: its own select starts again at 3
    resumed, again, _, _ = scripted(tmp_path / "b", metrics[3:], RULE)
    drop = lambda h: [{k: v for k, v in r.items() if k != "seconds"} for r in h]  # noqa: E731
    assert drop(resumed) == drop(whole) and torch.equal(again, weights)


def test_a_metric_that_is_not_finite_stops_the_stage_with_its_epoch(tmp_path):
    with pytest.raises(FloatingPointError, match="after epoch 1"):
        scripted(tmp_path, [3.0, math.nan], RULE)


def test_the_dev_split_is_a_fixed_share_of_the_train_scenes_disjoint_from_the_rest(synthetic_data, tmp_path):
    from fsn_plugin.protocol.runner import Protocol
    from fsn_plugin.protocol.samples import dev_scenes

    ids = [str(i) for i in range(1, 3001)]
    held = dev_scenes(ids, 0.1)
    assert 0.08 < held.mean() < 0.12
    assert held.tolist() == [int(hashlib.sha256(f"dev/{i}".encode()).hexdigest()[:16], 16) < 0.1 * 2 ** 64
                             for i in ids]  # no seed, no state
    splits = {}
    for seed in (0, 1):
        protocol = Protocol(load_config(tiny_config(synthetic_data, tmp_path, name=f"s{seed}"), [f"seed={seed}"]),
                            quiet=True)
        protocol.stage_data()
        splits[seed] = {name: [s.source for s in getattr(protocol, name).scenes] for name in ("train", "dev", "val")}
    assert splits[0] == splits[1]  # the same dev split under every seed (documented)
    train, dev, val = (set(splits[0][k]) for k in ("train", "dev", "val"))
    assert dev and not dev & train and not (dev | train) & val
    assert train | dev == {str(p) for p in (synthetic_data / "train" / "data").glob("*.csv")}
    assert len(dev) == int(dev_scenes([Path(p).stem for p in train | dev], 0.1).sum())


def train_override(folders):
    return f"data.train={json.dumps(folders)}"


def test_configs_that_would_select_on_the_reported_split_are_refused(synthetic_data, tmp_path, capsys):
    from fsn_plugin.cli import main

    val = str(synthetic_data / "val" / "data")
    path = tiny_config(synthetic_data, tmp_path)
    assert main(["run", str(path), "--quiet", "-o", train_override([str(synthetic_data / "train" / "data"), val])]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"fsn: error: config: data.train holds {val}, the reported split data.val: the dev split carved " \
                  "from it would select on the reported split"
    for bad, message in ((0.0, "must be a share of the train scenes in (0, 0.5)"), (0.5, "in (0, 0.5)")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config(tiny_config(synthetic_data, tmp_path, converge={"dev_fraction": bad}))
    with pytest.raises(ConfigError, match="'converge.lr_factor' must be a number in"):
        load_config(tiny_config(synthetic_data, tmp_path, converge={"lr_factor": 0}))


def test_data_train_takes_a_list_of_folders_and_names_one_that_is_missing(synthetic_data, tmp_path, capsys):
    import shutil

    from fsn_plugin.cli import main
    from fsn_plugin.protocol.runner import Protocol

    extra = tmp_path / "extra"
    extra.mkdir()
    for csv in sorted((synthetic_data / "train" / "data").glob("*.csv"))[:30]:
        shutil.copy(csv, extra / f"9{csv.name}")  # other file names: other scenes to the reader
    folders = [str(synthetic_data / "train" / "data"), str(extra)]
    protocol = Protocol(load_config(tiny_config(synthetic_data, tmp_path), [train_override(folders)]), quiet=True)
    protocol.stage_data()
    assert protocol.manifest.data["stages"]["data"]["records"]["train"]["kept"] == 150
    assert len(protocol.train) + len(protocol.dev) == 150
    missing = str(tmp_path / "nowhere")
    path = tiny_config(synthetic_data, tmp_path, name="missing")
    assert main(["run", str(path), "--quiet", "-o", train_override([folders[0], missing])]) == 2
    assert capsys.readouterr().err.strip() == f"fsn: error: config: data.train: {missing} is not a directory"
    with pytest.raises(ConfigError, match="'data.train' must be a folder or a non-empty list of folders"):
        load_config(tiny_config(synthetic_data, tmp_path), [train_override([])])


def columns_of(base, control):
    """Per-agent columns of an unseeded base and a two-seed control, [agents, 2 horizons] each."""
    return {"focal": np.ones(len(base), bool), "horizons": np.array([10, 30]), "minFDE/IR": base,
            "minFDE/IR+ft/s0": control[0], "minFDE/IR+ft/s1": control[1]}


def test_the_gate_fails_a_base_its_control_beats_and_passes_one_it_cannot():
    rng = np.random.default_rng(0)
    base = 5.0 + rng.normal(0, 1, (300, 2))
    beaten = columns_of(base, [base - 0.4 + rng.normal(0, 0.1, (300, 2)) for _ in range(2)])
    level = columns_of(base, [base + rng.normal(0, 0.1, (300, 2)) for _ in range(2)])
    stage = {"stopped_epoch": 7, "best_epoch": 5, "budget": 20, "curve": [[0, 9.0], [5, 5.0], [7, 5.1]]}
    results = {}
    for name, columns in (("beaten", beaten), ("level", level)):
        differences = control_minus_base(columns, "IR+ft", "IR")
        results[name] = gate("IR", "IR+ft", float(base[:, 1].mean()), 7.0, differences, 30, stage, 31)
    assert results["beaten"]["converged"] is False and results["level"]["converged"] is True
    gain = results["beaten"]["control_gain_30"]
    assert gain["mean"] == pytest.approx(-0.4, abs=0.02) and gain["high"] < 0
    for key in ("base_minfde_30", "cv_minfde_30", "control_gain_30", "converged", "stopped_epoch", "dev_size"):
        assert key in results["level"], key
    assert json.loads(json.dumps(results["level"])) == results["level"]
    # a gain inside the interval's noise, or below 2 % of the base, does not fail the gate
    assert not control_beats(10.0, {"mean": -0.15, "low": -0.2, "high": -0.1})
    assert control_beats(10.0, {"mean": -0.25, "low": -0.3, "high": -0.2})
    assert not control_beats(10.0, {"mean": -0.5, "low": -1.0, "high": 0.01})
    # a base that kept its initialisation fails the gate whatever its control does
    untrained = gate("IR", "IR+ft", 5.0, 7.0, control_minus_base(level, "IR+ft", "IR"), 30, stage | {"best_epoch": 0}, 31)
    assert untrained["converged"] is False


def test_a_run_whose_control_cannot_move_passes_the_gate(synthetic_data, tmp_path):
    # fine-tuning at a learning rate of 1e-12 changes nothing: IR+ft keeps IR's weights, the gain is 0
    path = tiny_config(synthetic_data, tmp_path, name="still", fsn={"epochs": 1, "lr": 1e-12},
                       horizons={"it": [30]}, ablation={"scores": ["frechet"], "kl": [True], "seeds": [0]},
                       output={"plots": False})
    done = fsn("run", path, "--quiet", "-o", "seeds=[0]")
    assert done.returncode == 0, done.stderr
    run = tmp_path / "still"
    verdict = json.loads((run / "gate.json").read_text())
    assert verdict["converged"] is True and verdict["control_gain_30"]["mean"] == pytest.approx(0, abs=1e-6)
    assert "Not converged" not in (run / "table1.md").read_text()



def test_with_base_seeds_each_seed_fine_tunes_its_own_base(synthetic_data, tmp_path):
    path = tiny_config(synthetic_data, tmp_path, name="based", horizons={"it": [30]}, fsn={"epochs": 1},
                       ablation={"scores": ["frechet"], "kl": [True], "seeds": [0]}, output={"plots": False})
    done = fsn("run", path, "--quiet", "-o", "base_seeds=true")
    assert done.returncode == 0, done.stderr
    run = tmp_path / "based"
    stages = json.loads((run / "manifest.json").read_text())["stages"]
    kept = {name: dict(stages[name]["curve"])[stages[name]["best_epoch"]] for name in ("ir", "ir_s1")}
    assert kept["ir"] != kept["ir_s1"]  # two trainings
    for seed, base in ((0, "ir"), (1, "ir_s1")):  # IR+ft of seed s starts where seed s's base stopped
        assert dict(stages[f"irft_s{seed}"]["curve"])[0] == pytest.approx(kept[base], rel=1e-9)
    columns = np.load(run / "per_agent.npz")
    assert {"minFDE/IR/s0", "minFDE/IR/s1"} <= set(columns.files) and "minFDE/IR" not in columns.files
    summary = json.loads((run / "results.json").read_text())["summary"]
    assert summary["table1"]["IR"]["30"]["seeds"] == 2 and summary["table1"]["IR"]["30"]["minFDE"][1] is not None
    verdict = json.loads((run / "gate.json").read_text())
    focal, at = columns["focal"], columns["horizons"].tolist().index(30)
    expected = np.mean([np.nanmean(columns[f"minFDE/IR+ft/s{s}"][focal, at] - columns[f"minFDE/IR/s{s}"][focal, at])
                        for s in (0, 1)])
    assert verdict["control_gain_30"]["mean"] == pytest.approx(expected)
