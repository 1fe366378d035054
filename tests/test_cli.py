"""The fsn command's small subcommands."""
import json

from fsn_plugin.cli import main


def test_plugins_lists_adapters_scores_and_sources(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "example        from entry point example = fsn_example.plugin" in out
    assert "hivt           from entry point hivt = fsn_hivt.plugin" in out
    assert "frechet        from built-in scores" in out


def test_generate_then_prepare(tmp_path, capsys):
    assert main(["generate", str(tmp_path / "syn"), "--train", "30", "--val", "5", "--seed", "4", "--workers", "1"]) == 0
    assert "wrote 35 scenes (30 train, 5 val)" in capsys.readouterr().out
    assert len(list((tmp_path / "syn" / "train" / "data").glob("*.csv"))) == 30
    args = ["data", "prepare", "--format", "argoverse1", "--input", str(tmp_path / "syn" / "train" / "data"),
            "--map-dir", str(tmp_path / "syn" / "map_files"), "--out", str(tmp_path / "cache"), "--quiet"]
    assert main(args) == 0
    assert "30 records read, 30 kept, 0 skipped (none)" in capsys.readouterr().out
    assert json.loads((tmp_path / "cache" / "index.json").read_text())["summary"]["kept"] == 30
    assert main(args[:-3] + ["--out", str(tmp_path / "cache2"), "--map-dir", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: missing map directory" in capsys.readouterr().err


def test_generated_scenes_are_seeded(tmp_path):
    from fsn_plugin.data.synthetic import generate_dataset

    for name in ("a", "b"):
        generate_dataset(tmp_path / name, num_train=3, num_val=1, seed=9, workers=1)
    generate_dataset(tmp_path / "c", num_train=3, num_val=1, seed=10, workers=1)
    same = (tmp_path / "a" / "train" / "data" / "2.csv").read_text() == (tmp_path / "b" / "train" / "data" / "2.csv").read_text()
    other = (tmp_path / "a" / "train" / "data" / "2.csv").read_text() != (tmp_path / "c" / "train" / "data" / "2.csv").read_text()
    assert same and other
