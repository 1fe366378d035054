"""Config loading: defaults, YAML, dotted overrides, strict keys."""
import pytest

from fsn_plugin.config import ConfigError, config_hash, load_config


def test_defaults_yaml_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: x\ntrain: {epochs: 3}\nhorizons: {bank: '5..30:5', labels: '5..30:5'}\n")
    config = load_config(path, ["train.lr=0.01", "labels.score=fde", "model.dim=32"])
    assert config["train"] == {**config["train"], "epochs": 3, "lr": 0.01}
    assert config["horizons"]["bank"] == [5, 10, 15, 20, 25, 30] and config["labels"]["score"] == "fde"
    assert config["model"] == {"dim": 32} and config["fsn"]["lambda_kl"] == 0.5


def test_hash_ignores_presentation_but_not_results():
    base = load_config({"name": "a"})
    assert config_hash(base) == config_hash(load_config({"name": "a", "output": {"plots": False}}))
    assert config_hash(base) != config_hash(load_config({"name": "a", "seed": 1}))


def test_environment_variables_in_paths(monkeypatch):
    monkeypatch.setenv("MY_DATA", "/data")
    config = load_config({"data": {"train": "${MY_DATA}/train", "val": "${NOT_SET:-/fallback}/val"}})
    assert config["data"]["train"] == "/data/train" and config["data"]["val"] == "/fallback/val"


@pytest.mark.parametrize("source, overrides, message", [
    ({"trian": {}}, [], "unknown key 'trian' \\(did you mean 'train'\\?\\)"),
    ({}, ["train.epoch=3"], "unknown key 'train.epoch' \\(did you mean 'train.epochs'\\?\\)"),
    ({"horizons": {"table": [5, 31]}}, [], "horizons.table: horizon 31 outside 1..30"),
    ({"horizons": {"bank": [0, 30]}}, [], "horizons.bank: horizon 0 outside 1..30"),
    ({"labels": {"source": "banks"}}, [], "'labels.source' must be one of"),
    ({"seeds": [0, 0]}, [], "'seeds' must be a non-empty list of distinct"),
    ({"seeds": []}, [], "'seeds' must be a non-empty list"),
    ({"seeds": [0, 1], "ablation": {"seeds": [2]}}, [], "'ablation.seeds' has \\[2\\], not in 'seeds'"),
    ({"eval": {"cv_window": 1}}, [], "'eval.cv_window' must be at least 2"),
    ({"train": {"epochs": 0}}, [], "'train.epochs' must be a positive integer"),
    ({"train": 5}, [], "'train' must be a mapping"),
    ({"name": "a/b"}, [], "'name' must be"),
    ({}, ["nonsense"], "expected key=value"),
])
def test_bad_configs_name_the_key(source, overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(source, overrides)


def test_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
