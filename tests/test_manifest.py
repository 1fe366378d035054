"""The run manifest: stages keyed on the config keys that determine them, reused across fixed configs."""
import json

import pytest

from fsn_plugin.config import ConfigError, load_config
from fsn_plugin.protocol.manifest import Manifest


def finish(manifest: Manifest, *stages: str) -> None:
    for stage in stages:
        manifest.start(stage)
        manifest.finish(stage)


@pytest.fixture
def run(tmp_path):
    """A run folder whose data, ir and it10 stages are done and whose fsn stage stopped after an epoch."""
    config = load_config({"name": "r"})
    manifest = Manifest(tmp_path, config)
    finish(manifest, "data", "ir", "it10")
    manifest.start("fsn_frechet_kl")
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "fsn_frechet_kl.partial").write_bytes(b"epoch 1")
    return tmp_path


def reopen(run, overrides):
    logged = []
    manifest = Manifest(run, load_config({"name": "r"}, overrides), log=logged.append)
    return manifest, logged


def test_a_fixed_config_reuses_the_stages_it_shares(run):
    manifest, logged = reopen(run, ["fsn.epochs=3"])
    assert all(manifest.done(s) for s in ("data", "ir", "it10")) and "fsn_frechet_kl" not in manifest.data["stages"]
    assert logged == ["[fsn_frechet_kl] runs again: fsn.epochs was 8, now 3"]
    assert not (run / "checkpoints" / "fsn_frechet_kl.partial").exists()  # no resuming across configs
    again, logged = reopen(run, ["fsn.epochs=3"])
    assert logged == [] and again.data["config"]["fsn"]["epochs"] == 3


def test_a_changed_backbone_key_reruns_the_backbones_but_not_the_data(run):
    manifest, logged = reopen(run, ["train.lr=0.01"])
    assert manifest.done("data") and not manifest.done("ir") and not manifest.done("it10")
    assert "[ir] runs again: train.lr was 0.0005, now 0.01" in logged
    manifest, logged = reopen(run, ["data.radius_m=20"])
    assert not manifest.done("data") and "[data] runs again: data.radius_m was 50.0, now 20" in logged


def test_a_finished_run_of_another_config_is_refused(run):
    manifest, _ = reopen(run, [])
    finish(manifest, "fsn_frechet_kl", "eval")
    with pytest.raises(ConfigError, match="holds a finished run of another config \\(its stage \\w+ ran with seed=0, "
                                          "this config has 1\\)"):
        reopen(run, ["seed=1"])
    assert reopen(run, ["output.plots=false"])[0].done("eval")  # presentation keys change nothing


def test_a_key_added_to_the_defaults_later_does_not_orphan_a_run(run):
    path = run / "manifest.json"
    data = json.loads(path.read_text())
    for entry in data["stages"].values():  # as written by a version without fsn.temperature
        entry["keys"].pop("fsn.temperature", None)
    del data["config"]["fsn"]["temperature"]
    path.write_text(json.dumps(data))
    manifest, logged = reopen(run, [])
    assert logged == [] and manifest.done("ir")
    _, logged = reopen(run, ["fsn.temperature=2.0"])
    assert logged == ["[fsn_frechet_kl] runs again: fsn.temperature was 1.0, now 2.0"]


def test_stages_recorded_without_keys_compare_with_the_folder_config(run):
    path = run / "manifest.json"
    data = json.loads(path.read_text())
    for entry in data["stages"].values():
        del entry["keys"]
    path.write_text(json.dumps(data))
    manifest, logged = reopen(run, ["apm.epochs=3"])
    assert manifest.done("ir") and logged == ["[fsn_frechet_kl] runs again: apm.epochs was 20, now 3"]


def test_code_fingerprint_follows_every_source_file_of_the_packages(tmp_path, monkeypatch):
    import sys

    from fsn_plugin.protocol.manifest import code_fingerprint, stage_packages

    package = tmp_path / "fsn_fingerprinted"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "model.py").write_text("WIDTH = 64\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = code_fingerprint(["fsn_plugin", "fsn_fingerprinted"])
    assert code_fingerprint(["fsn_plugin", "fsn_fingerprinted"]) == before and len(before) == 16
    (package / "sub" / "model.py").write_text("WIDTH = 32\n")
    assert code_fingerprint(["fsn_plugin", "fsn_fingerprinted"]) != before
    assert code_fingerprint(["fsn_plugin"]) != before
    sys.modules.pop("fsn_fingerprinted", None)
    assert stage_packages("hivt") == ["fsn_plugin", "fsn_hivt"] and stage_packages("example") == ["fsn_plugin", "fsn_example"]


def test_stages_run_by_other_code_stop_a_rerun_unless_reuse_stale(run, monkeypatch):
    from fsn_plugin.protocol import manifest as module

    recorded = json.loads((run / "manifest.json").read_text())["stages"]
    assert {entry["code"] for entry in recorded.values()} == {module.code_fingerprint(module.stage_packages("example"))}
    monkeypatch.setattr(module, "code_fingerprint", lambda packages: "0123456789abcdef")  # the code changed
    with pytest.raises(ConfigError, match=rf"{run}: stage data ran with other code \(fingerprint [0-9a-f]{{16}}, "
                                          r"now 0123456789abcdef\); -o output.reuse_stale=true keeps it"):
        reopen(run, [])
    manifest, logged = reopen(run, ["output.reuse_stale=true"])
    assert all(manifest.done(s) for s in ("data", "ir", "it10"))
    assert "[ir] kept although it ran with other code (output.reuse_stale)" in logged
    manifest.start("fsn_frechet_kl")  # a stage that runs again records the code it runs with
    assert manifest.data["stages"]["fsn_frechet_kl"]["code"] == "0123456789abcdef"
