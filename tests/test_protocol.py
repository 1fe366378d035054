"""The protocol end to end on generated scenes: outputs, resume after a kill, and bad input at the CLI."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fsn_plugin.cli import main

ROOT = Path(__file__).resolve().parents[1]


def tiny_config(data: Path, out: Path, name: str = "tiny", **extra) -> Path:
    config = {
        "name": name, "seed": 0, "seeds": [0, 1], "adapter": "example", "model": {"dim": 16, "heads": 2},
        "data": {"train": str(data / "train" / "data"), "val": str(data / "val" / "data"),
                 "map_dir": str(data / "map_files"), "workers": 1},
        "horizons": {"table": [10, 20, 30], "it": [10, 20, 30], "labels": [10, 20, 30], "bank": [10, 20, 30]},
        "train": {"epochs": 2, "batch_size": 16, "lr": 2e-3},
        "apm": {"epochs": 2}, "fsn": {"epochs": 2},
        "ablation": {"scores": ["frechet", "fde"], "kl": [True, False], "seeds": [0]},
        "output": {"root": str(out), "plots": True, "scene_figures": 1},
    }
    for key, value in extra.items():
        config.setdefault(key, {}).update(value)
    path = out / f"{name}.yaml"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config))
    return path


def wait_for_first_epoch(manifest: Path, stage: str, timeout_s: float) -> None:
    """Wait until the run's manifest says ``stage`` finished its first epoch (its checkpoint is written)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            entry = json.loads(manifest.read_text())["stages"].get(stage, {})
        except (OSError, ValueError):
            entry = {}
        if entry.get("epochs_done") == 1:
            return
        time.sleep(0.05)


def fsn(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "fsn_plugin.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, **kwargs)


@pytest.fixture(scope="module")
def finished(synthetic_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    done = fsn("run", tiny_config(synthetic_data, out), "--quiet")
    assert done.returncode == 0, done.stderr
    return out / "tiny", done.stdout


def test_a_quiet_run_into_a_log_prints_one_line_per_stage_and_no_bars(finished):
    _, stdout = finished  # --quiet, stdout a pipe
    lines = stdout.splitlines()
    assert {"== data", "== ir", "== it10", "== labels", "== eval"} <= set(lines) and "\r" not in stdout
    assert not any(line.startswith("[ir] epoch") for line in lines)  # epoch lines are not stage lines


def test_a_run_writes_tables_metrics_plots_and_manifest(finished):
    run, stdout = finished
    assert "| IT |" in stdout and "| IR |" in stdout and "| FSN |" in stdout
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv", "metrics.csv", "intervals.csv", "results.json",
                 "per_agent.npz", "manifest.json", "fde_vs_horizon.png", "apm_confusion.png", "scene_0.png",
                 "labels.pt", "gate.json", "dev_curve.png"):
        assert (run / name).is_file(), name
    manifest = json.loads((run / "manifest.json").read_text())
    # two epochs are too few: IR+ft (2 more) beats IR, and the pages say so first
    verdict = json.loads((run / "gate.json").read_text())
    assert verdict["converged"] is False and verdict["control_gain_30"]["high"] < 0
    assert verdict["curve"] == manifest["stages"]["ir"]["curve"] and verdict["stopped_epoch"] == 2
    assert verdict["dev_size"] == manifest["stages"]["data"]["dev_scenes"] > 0
    for page in ("table1.md", "table2.md"):
        assert (run / page).read_text().startswith("**Not converged: IR+ft still beats its base IR by "), page
    assert manifest["versions"]["torch"] and len(manifest["config_hash"]) == 16
    stages = manifest["stages"]
    assert all(entry["status"] == "done" for entry in stages.values())
    # IR+ft and Table 1's FSN under both seeds, the other Table 2 rows under seed 0 (ablation.seeds)
    assert {"data", "ir", "it10", "it20", "labels", "irft_s0", "irft_s1", "fsn_frechet_kl_s0", "fsn_frechet_kl_s1",
            "apm_frechet_kl_s1", "fsn_nokl_s0", "fsn_fde_kl_s0", "apm_fde_nokl_s0", "eval"} <= set(stages)
    assert not {"fsn_nokl_s1", "fsn_fde_kl_s1", "apm_frechet_nokl_s1", "apm_fde_kl_s1"} & set(stages)
    assert "it30" not in stages  # IT at F is the IR training
    assert stages["data"]["records"]["train"] == {"read": 120, "kept": 120, "skipped": {}}
    assert stages["ir"]["budget"] == 2 and stages["ir"]["best_epoch"] <= stages["ir"]["stopped_epoch"] <= 2
    table2 = (run / "table2.md").read_text()
    assert table2.count("| frechet |") == 2 and table2.count("| fde |") == 2
    table1 = (run / "table1.md").read_text()
    assert "| IR+ft | 2 |" in table1 and " ± " in table1 and "| FSN − IR+ft, minFDE, 95% interval | 2 |" in table1
    results = json.loads((run / "results.json").read_text())["summary"]
    # IT and IR at F are one model; FSN's fixed 30-step row is its own
    assert results["table1"]["IT"]["30"] == results["table1"]["IR"]["30"]
    assert results["table1"]["IR"]["10"]["count"] == 40  # one focal agent per val scene
    assert results["table1"]["FSN"]["10"]["seeds"] == 2 and results["table2"]["fde_kl"]["fixed"]["seeds"] == 1
    columns = np.load(run / "per_agent.npz")
    focal = columns["focal"]
    fde = columns["minFDE/IR+ft/s1"][focal, columns["horizons"].tolist().index(30)]
    assert columns["sample"][focal].tolist() == list(range(40))  # one focal agent per val scene, in order
    per_seed = [np.nanmean(columns[f"minFDE/IR+ft/s{s}"][focal, -1]) for s in (0, 1)]
    assert results["table1"]["IR+ft"]["30"]["minFDE"][0] == pytest.approx(np.mean(per_seed))
    assert np.isfinite(fde).all()


def test_rerun_of_a_finished_run_does_nothing_and_another_config_is_refused(finished, synthetic_data):
    run, _ = finished
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*.pt")}
    again = fsn("run", run.parent / "tiny.yaml", "--quiet")
    assert again.returncode == 0
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*.pt")} == before
    other = fsn("run", run.parent / "tiny.yaml", "-o", "seed=1", "--quiet")
    assert other.returncode == 2 and "holds a finished run of another config" in other.stderr


def test_a_killed_run_resumes_to_the_same_numbers(finished, synthetic_data, tmp_path):
    run, _ = finished
    config = tiny_config(synthetic_data, tmp_path)
    process = subprocess.Popen([sys.executable, "-m", "fsn_plugin.cli", "run", str(config), "--quiet"], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = tmp_path / "tiny" / "manifest.json"
    wait_for_first_epoch(manifest, "fsn_frechet_kl_s0", 240)  # kill in the middle of the FSN training
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert json.loads(manifest.read_text())["stages"]["fsn_frechet_kl_s0"]["status"] == "running"
    resumed = fsn("run", config, "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    original = json.loads((run / "results.json").read_text())
    again = json.loads((tmp_path / "tiny" / "results.json").read_text())
    assert again["summary"] == original["summary"]
    assert np.array_equal(np.load(run / "per_agent.npz")["minFDE/FSN/frechet_kl/s0"],
                          np.load(tmp_path / "tiny" / "per_agent.npz")["minFDE/FSN/frechet_kl/s0"], equal_nan=True)


def test_fsn_eval_on_the_val_split_reproduces_the_runs_own_evaluation(finished, synthetic_data):
    run, _ = finished
    done = fsn("eval", run, "--data", synthetic_data / "val" / "data", "--map-dir", synthetic_data / "map_files",
               "--name", "again", "--quiet")
    assert done.returncode == 0, done.stderr
    out = run / "eval-again"
    for name in ("table1.md", "table2.md", "per_agent.npz", "results.json", "fde_vs_horizon.png", "scene_0.png"):
        assert (out / name).is_file(), name
    own, again = np.load(run / "per_agent.npz"), np.load(out / "per_agent.npz")
    assert sorted(own.files) == sorted(again.files)
    for name in own.files:
        assert np.array_equal(own[name], again[name], equal_nan=True), name
    own_results, new_results = (json.loads((d / "results.json").read_text()) for d in (run, out))
    assert own_results["summary"] == new_results["summary"]
    assert new_results["meta"]["split"] == "again"


def test_fsn_eval_on_a_split_without_futures_writes_city_frame_predictions(finished, synthetic_data, tmp_path):
    import csv

    run, _ = finished
    test = tmp_path / "test" / "data"
    test.mkdir(parents=True)
    last_seen = {}
    for path in sorted((synthetic_data / "val" / "data").glob("*.csv"), key=lambda p: int(p.stem))[:6]:
        rows = list(csv.DictReader(path.open()))
        stamps = sorted({float(r["TIMESTAMP"]) for r in rows})[:20]  # the observed 2 s only
        kept = [r for r in rows if float(r["TIMESTAMP"]) in stamps]
        with (test / path.name).open("w", newline="") as out:
            writer = csv.DictWriter(out, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(kept)
        agent = [r for r in kept if r["OBJECT_TYPE"] == "AGENT" and float(r["TIMESTAMP"]) == stamps[-1]][0]
        last_seen[path.stem] = (float(agent["X"]), float(agent["Y"]))
    done = fsn("eval", run, "--data", test, "--map-dir", synthetic_data / "map_files", "--test", "--quiet")
    assert done.returncode == 0, done.stderr
    predictions = np.load(run / "eval-test" / "predictions.npz")
    own = np.load(run / "per_agent.npz")
    focal = predictions["focal"]
    assert focal.sum() == 6 and predictions["frame_known"][focal].all()
    for key in ("FSN/frechet_kl/s0", "FSN/frechet_kl/s1", "FSN/fde_nokl/s0"):
        traj, chosen = predictions[f"traj/{key}"], predictions[f"chosen/{key}"]
        assert traj.shape[0] == len(focal) and traj.shape[2:] == (30, 2)
        assert np.allclose(predictions[f"probs/{key}"].sum(1), 1, atol=1e-5)
        # the observed past alone decides the prediction: the same horizons as the run's own evaluation
        same = own["sample"] < 6
        assert (chosen == own[f"chosen/{key}"][same]).all()
        for row in np.flatnonzero(focal):
            first = traj[row, :, 0]  # one step ahead of the last observation, in the city frame
            x, y = last_seen[str(predictions["scene_id"][row])]
            assert np.linalg.norm(first - np.array([x, y]), axis=1).min() < 5.0
            assert np.isnan(traj[row, :, chosen[row]:]).all() and np.isfinite(traj[row, :, : chosen[row]]).all()


def test_fsn_eval_refuses_what_it_cannot_evaluate(finished, tmp_path, capsys):
    run, _ = finished
    assert main(["eval", str(tmp_path), "--data", str(tmp_path), "--map-dir", str(tmp_path)]) == 2
    assert "no run here" in capsys.readouterr().err
    assert main(["eval", str(run), "--data", str(tmp_path / "nothing"), "--map-dir", str(tmp_path)]) == 2
    assert "--data" in capsys.readouterr().err


def test_bad_input_is_one_line_and_exit_code_2(finished, synthetic_data, tmp_path, capsys):
    run, _ = finished
    config = tiny_config(synthetic_data, tmp_path, name="bad")
    hpnet = tmp_path / "hpnet.yaml"
    hpnet.write_text(yaml.safe_dump({**yaml.safe_load(config.read_text()), "adapter": "hpnet", "model": {"hidden_dim": 16}}))
    cases = [
        (["run", config, "-o", "train.epoch=1"], "unknown key 'train.epoch'"),
        (["run", config, "-o", "horizons.table=[5,40]"], "horizons.table: horizon 40 outside 1..30"),
        (["run", config, "-o", "data.train=/no/such/folder"], "data.train: /no/such/folder is not a directory"),
        (["run", config, "-o", "adapter=nonexistent"], "adapter 'nonexistent' is not installed"),
        (["run", config, "-o", "model.depth=3"], "unknown key 'model.depth' for adapter 'example'"),
        (["run", config, "-o", "backbone_stage=propose"],
         "backbone_stage: stage 'propose': adapter 'example' cannot read its rows there (a one-stage backbone"),
        (["run", hpnet, "-o", "backbone_stage=final"],
         "stage 'final': adapter 'hpnet' cannot read its rows there (its stages: propose, refine)"),
        (["run", tmp_path / "missing.yaml"], "cannot read"),
        (["run", config, "-o", "ablation.scores=[frechet,nope]"], "'ablation.scores' names the unknown score 'nope'"),
        (["run", config, "-o", "horizons.future=31"], "'horizons.future' is 31, but argoverse1 scenes hold 30"),
        (["run", config, "-o", "device=cuda:99"], "'device' is 'cuda:99', but this machine has"),
    ]
    for args, message in cases:
        assert main([str(a) for a in args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "bad").exists()  # nothing was started for a refused config


def test_a_corrupt_checkpoint_is_named_and_nothing_is_lost(finished, tmp_path, capsys):
    import shutil

    run, _ = finished
    copy = tmp_path / "tiny"
    shutil.copytree(run, copy)
    config = yaml.safe_load((run.parent / "tiny.yaml").read_text())
    config["output"]["root"] = str(tmp_path)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(config))
    # the copied manifest carries the other root's hash: give it this config's hash
    manifest = json.loads((copy / "manifest.json").read_text())
    from fsn_plugin.config import config_hash, load_config

    manifest["config_hash"] = config_hash(load_config(tmp_path / "tiny.yaml"))
    (copy / "manifest.json").write_text(json.dumps(manifest))
    (copy / "checkpoints" / "it10.pt").write_bytes(b"not a checkpoint")
    files = sorted(p.relative_to(copy) for p in copy.rglob("*"))
    assert main(["run", str(tmp_path / "tiny.yaml"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "it10.pt: corrupt or unreadable checkpoint" in err and len(err.splitlines()) == 1
    assert sorted(p.relative_to(copy) for p in copy.rglob("*")) == files


def test_samples_transformed_on_the_fly_equal_those_kept_in_memory(synthetic_data, tmp_path):
    import torch

    from fsn_plugin.data.cache import SceneCache, make_reader, prepare
    from fsn_plugin.plugins import AdapterManager
    from fsn_plugin.protocol.samples import SampleSet

    reader = make_reader("argoverse1", map_dir=synthetic_data / "map_files")
    prepare(reader, reader.files(synthetic_data / "val" / "data")[:6], tmp_path / "cache", progress=False,
            log=lambda m: None)
    manager = AdapterManager("example")
    options = manager.hook.fsn_model_options()
    transform = lambda scene: manager.hook.fsn_transform(scene=scene, options=options)  # noqa: E731
    scenes = SceneCache(tmp_path / "cache")
    kept, lazy = SampleSet(scenes, transform, True, False), SampleSet(scenes, transform, False, False)
    assert len(kept) == len(lazy) == 6 and lazy.samples is None
    for i in range(6):
        a, b = kept[i][1], lazy[i][1]
        assert all(torch.equal(a[key], b[key]) if torch.is_tensor(a[key]) else a[key] == b[key] for key in a.keys())


@pytest.mark.parametrize("source", ["it", "bank"])
def test_top1_labels_rank_each_models_modes_by_its_own_probabilities(synthetic_data, tmp_path, source):
    import torch

    from fsn_plugin.config import load_config
    from fsn_plugin.protocol.runner import Protocol
    from fsn_plugin.score.scores import horizon_labels, horizon_scores
    from fsn_plugin.strategies.baselines import train_backbone
    from fsn_plugin.strategies.fsn import label_predictions, train_label_bank, train_labels

    config = load_config(tiny_config(synthetic_data, tmp_path, train={"epochs": 1}, fsn={"epochs": 1},
                                     labels={"source": source, "reduction": "top1"}),
                         ["data.max_train=16", "data.max_val=8", "converge.dev_fraction=0.3"])
    protocol = Protocol(config, quiet=True)
    protocol.stage_data()
    ir = train_backbone(protocol, "ir", 30)
    it = {f: ir if f == 30 else train_backbone(protocol, f"it{f}", f) for f in (10, 20, 30)}
    bank = train_label_bank(protocol, ir) if source == "bank" else None
    labels = train_labels(protocol, label_predictions(protocol, it, ir, bank), ir.targets)
    assert (tmp_path / "tiny" / "checkpoints" / "label_bank.pt").exists() == (source == "bank")
    with torch.no_grad():
        batch, _ = next(iter(protocol.eval_batches(protocol.val)))
        target = ir.targets(batch)
        columns = []
        for f in (10, 20, 30):
            if source == "it":
                pred = it[f].backbone_prediction(batch)
            else:
                latent, call = bank.fsn.backbone.encode(batch)
                pred = bank.fsn.decode(batch, latent, call, f).prediction
            top = pred.traj[torch.arange(len(pred.traj)), pred.probs.argmax(1)][:, None]  # the model's own top mode
            columns.append(horizon_scores(top, target.future, [f], gt_mask=target.valid, score="fde")[:, 0])
        expected = horizon_labels(torch.stack(columns, 1), [10, 20, 30])
    got = torch.cat(labels["fde"]["val"])[: len(expected)]
    assert torch.equal(got, expected)
    full = torch.cat(labels["full_future"]["val"])[: len(expected)]
    assert torch.equal(full, target.valid.all(1).cpu())


def test_the_apm_learns_from_full_future_agents_only_unless_told_otherwise():
    import torch

    from fsn_plugin.strategies.fsn import apm_labels

    labels = [torch.tensor([5, 10, -1]), torch.tensor([30, 15])]
    full = [torch.tensor([True, False, False]), torch.tensor([True, False])]
    split = {"frechet": {"train": labels, "dev": labels[::-1]}, "full_future": {"train": full, "dev": full[::-1]}}
    only_full = {"labels": {"full_future_only": True}}
    every = {"labels": {"full_future_only": False}}
    kept = apm_labels(only_full, split, "frechet")
    assert [t.tolist() for t in kept["train"]] == [[5, -1, -1], [30, -1]]
    assert [t.tolist() for t in kept["dev"]] == [[30, -1], [5, -1, -1]]
    assert [t.tolist() for t in apm_labels(every, split, "frechet")["train"]] == [[5, 10, -1], [30, 15]]


def test_a_run_writes_a_self_contained_report_with_its_tables_curves_and_scenes(finished):
    import re

    run, _ = finished
    page = (run / "report.html").read_text()
    results = json.loads((run / "results.json").read_text())
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # nothing fetched at view time
    tables = re.findall(r"<table>.*?</table>", page, flags=re.S)
    assert len(tables) == 5  # stages, Table 1, the variants' intervals, the gate, Table 2
    table1_rows = re.findall(r"<tr>", tables[1])
    assert len(table1_rows) == 1 + len(results["meta"]["table1"]) + 1  # header, one per method, the interval
    marked = sum(cell.strip().endswith("*") for name in ("table1.md", "table2.md")
                 for line in (run / name).read_text().splitlines() if line.startswith("|")
                 for cell in line.strip().strip("|").split("|")[1:])
    assert page.count('class="excludes"') == marked  # every interval that excludes 0, and only those
    manifest = json.loads((run / "manifest.json").read_text())
    curves = [name for name, entry in manifest["stages"].items() if entry.get("curve")]
    assert all(f"{name}: dev metric per epoch" in page for name in curves) and len(curves) >= 4
    from fsn_plugin.protocol.html_report import MAX_POINTS, train_losses

    losses = train_losses(run)
    assert {"ir", "irft_s0"} <= set(losses) and all(f"{name}: training loss per step" in page for name in losses)
    assert all(0 < len(points) <= MAX_POINTS for points in losses.values())
    scenes = json.loads(re.search(r'<script type="application/json" id="scene-data">(.*?)</script>', page, re.S).group(1))
    assert len(scenes) == len(results["figures"]) > 0
    assert "the paper reports none for this backbone" in page  # the example backbone is no paper's
    assert "APM horizon (columns) vs label (rows)" in page and f"{manifest['machine']}" in page
    assert manifest["machine"].count("cores") == 1


def test_the_scene_figures_hold_the_modes_of_ir_ir_ft_and_fsn_and_the_labels(finished):
    """Each kept scene: FSN's modes ending at each agent's chosen horizon, IR's and IR+ft's over the whole
    future, equal to those models' own predictions, and each agent's label from the labels stage."""
    import numpy as np

    run, _ = finished
    results = json.loads((run / "results.json").read_text())
    columns = np.load(run / "per_agent.npz")  # one row per agent in split order: the first scene's come first
    for figure in results["figures"]:
        assert figure["model"] == "FSN" and set(figure["modes"]) == {"IR", "IR+ft"}
        n, future = len(figure["future"]), len(figure["future"][0])
        for modes in figure["modes"].values():
            traj = np.array(modes["traj"], dtype=float)
            assert traj.shape[:3] == (n, len(figure["probs"][0]), future) and np.isfinite(traj).all()
            assert np.allclose(np.array(modes["probs"]).sum(1), 1, atol=1e-5)
        assert not np.array_equal(figure["modes"]["IR"]["traj"], figure["modes"]["IR+ft"]["traj"])  # two models
        fsn = np.array(figure["traj"], dtype=float)  # JSON: NaN after the chosen horizon
        for agent, chosen in enumerate(figure["horizon"]):
            assert np.isfinite(fsn[agent, :, :chosen]).all() and not np.isfinite(fsn[agent, :, chosen:]).any()
        assert len(figure["label"]) == n and set(figure["label"]) <= set(results["meta"]["label_horizons"]) | {-1}
    first, n = results["figures"][0], len(results["figures"][0]["future"])
    whole = np.array(first["valid"])[:, -1]  # the first scene's agents with a last future step
    truth = np.array(first["future"], dtype=float)[:, -1]
    for label, key in (("IR", "IR"), ("IR+ft", "IR+ft/s0")):
        ends = np.array(first["modes"][label]["traj"], dtype=float)[:, :, -1]
        fde = np.linalg.norm(ends - truth[:, None], axis=-1).min(1)
        assert np.allclose(fde[whole], columns[f"minFDE/{key}"][:n, -1][whole], atol=1e-4), label
    assert first["label"] == columns["label/frechet"][:n].tolist()


def test_the_report_names_what_the_run_has_not_written(finished, tmp_path, capsys):
    import shutil

    from fsn_plugin.cli import main
    from fsn_plugin.protocol.html_report import render

    run, _ = finished
    copy = tmp_path / "run"
    copy.mkdir()
    shutil.copy(run / "manifest.json", copy / "manifest.json")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["stages"]["ir"]["status"] = "running"
    (copy / "manifest.json").write_text(json.dumps(manifest))
    page = render(copy)
    assert "stage not done yet: ir" in page and "no results: stage eval has not run" in page
    assert main(["report", str(copy)]) == 0 and (copy / "report.html").is_file()
    assert main(["report", str(copy), "--eval", "nowhere"]) == 2
    assert "eval-nowhere does not exist" in capsys.readouterr().err


def _rendered(path: Path) -> tuple[str, list[str]]:
    """The DOM of ``path`` after its scripts ran in headless Chromium, and the console messages it logged."""
    done = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0",
                           "--dump-dom", path.as_uri()], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout, [line for line in done.stderr.splitlines() if ":CONSOLE" in line]


def _lines_drawn(scene: dict) -> int:
    """How many polylines the viewer draws for ``scene`` with every model shown: each lane, each agent's seen
    history and future, and each mode of each model for the agents to predict, when it has 2 finite points."""
    import math

    def drawable(points):
        return sum(p is not None and all(isinstance(v, float | int) and math.isfinite(v) for v in p) for p in points) >= 2

    seen = lambda tracks, valid: [[p for p, v in zip(t, ok) if v] for t, ok in zip(tracks, valid)]  # noqa: E731
    count = sum(map(drawable, scene["lanes"] or []))
    count += sum(map(drawable, seen(scene["history"], scene["history_valid"]) + seen(scene["future"], scene["valid"])))
    for modes in [scene["traj"]] + [m["traj"] for m in scene["modes"].values()]:
        count += sum(drawable(mode) for agent, per_agent in enumerate(modes) if scene["focal"][agent] for mode in per_agent)
    return count


def test_the_report_renders_in_a_real_browser_and_a_broken_script_is_caught(finished, tmp_path):
    import re
    import shutil

    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it where apt can)")
    run, _ = finished
    results = json.loads((run / "results.json").read_text())
    dom, console = _rendered(run / "report.html")
    assert console == []  # no error, no message
    assert f"scene 1 of {len(results['figures'])}" in dom  # the viewer's script ran
    drawn = re.search(r'id="scene-canvas"[^>]*data-drawn="(\d+)"', dom) or re.search(r'data-drawn="(\d+)"', dom)
    assert drawn and int(drawn.group(1)) == _lines_drawn(results["figures"][0]) > 3  # lanes, tracks, 3 models' modes
    assert dom.count('type="checkbox"') == 3 and dom.count("<svg") >= 6 and dom.count("<table") == 5
    sparse = tmp_path / "sparse.html"  # a scene whose map frame was not recovered, without history
    sparse.write_text(re.sub(r'"lanes":\[.*?\]\]\]', '"lanes":null', (run / "report.html").read_text(), count=1)
                      .replace('"history":[', '"history":null,"unused":[', 1))
    dom, console = _rendered(sparse)
    assert '"lanes":null' in sparse.read_text() and f"scene 1 of {len(results['figures'])}" in dom and console == []
    broken = tmp_path / "broken.html"
    broken.write_text((run / "report.html").read_text().replace('id="scene-label"', 'id="scene-caption"'))
    dom, console = _rendered(broken)
    assert "scene 1 of" not in dom and any("Uncaught TypeError" in line for line in console)  # seen both ways


def test_report_tables_mark_the_intervals_that_exclude_zero():
    from fsn_plugin.protocol.html_report import markdown_html

    page = markdown_html("| Variant | 10 steps | 20 steps |\n|---|---|---|\n| **FSN** | +1.0 [+0.5, +1.5]* | +0.1 [-0.2, +0.3] |")
    assert page.count("<tr>") == 2 and "<strong>FSN</strong>" in page
    assert '<td class="excludes">+1.0 [+0.5, +1.5]*</td>' in page and "<td>+0.1 [-0.2, +0.3]</td>" in page
