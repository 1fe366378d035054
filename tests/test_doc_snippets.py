"""Docs that cannot drift: every Python block of the README and of the adapter tutorial runs. A block that
starts indented continues the class of the block before it (the tutorial writes one adapter across several
blocks); each document's blocks run in order in one namespace, seeded with what its text says the reader
already has: a backbone ``model`` and a ``batch`` (README: HiVT on real Argoverse 1 scenes; tutorial: the
example backbone), and the tutorial's ``my_loss`` and the names its first block assumes.

Every shell block of every page runs too, in order in one scratch checkout per page, unless the line above
it says why not (``<!-- not run by the suite: REASON -->``: minutes or hours, a GPU, placeholders)."""
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch_geometric.data import Batch

from conftest import read_av1, shared_data

ROOT = Path(__file__).resolve().parents[1]


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """(first line, code) of each fenced ``python`` block of ``path``, continuations joined to the block before."""
    units: list[tuple[int, str]] = []
    for match in re.finditer(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M):
        line, code = path.read_text()[:match.start()].count("\n") + 2, match.group(1)
        if units and code[:1] in (" ", "\t"):
            units[-1] = (units[-1][0], units[-1][1] + "\n" + code)
        else:
            units.append((line, code))
    return units


SKIP = re.compile(r"<!-- not run by the suite: (.+?) -->")


def shell_blocks(path: Path) -> list[tuple[int, str, str | None]]:
    """(first line, commands, the reason it is not run or None) of each fenced shell block of ``path``."""
    text, blocks = path.read_text(), []
    for match in re.finditer(r"^[ \t]*```(?:bash|sh|shell|console)\b[^\n]*\n(.*?)^[ \t]*```", text, flags=re.S | re.M):
        before = text[:match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        skip = SKIP.fullmatch(before.strip())
        blocks.append((text[:match.start()].count("\n") + 2, textwrap.dedent(match.group(1)),
                       skip.group(1) if skip else None))
    return blocks


def untagged_commands(path: Path) -> list[int]:
    """The first lines of ``path``'s fences without a language whose first line is a command (these would
    escape :func:`shell_blocks`)."""
    text = path.read_text()
    return [text[:match.start()].count("\n") + 2
            for match in re.finditer(r"^[ \t]*```[ \t]*\n[ \t]*(\S+)", text, flags=re.M)
            if re.fullmatch(r"fsn|python3?|make|pip|bash|chromium|srun|\w+=\S*", match.group(1))]


def run_shell_blocks(path: Path, workspace: Path) -> int:
    """Run ``path``'s shell blocks that are not marked, in order, from ``workspace`` (a scratch checkout:
    the repository's ``adapters`` and ``tools`` linked in, the shared data beside it), with this
    interpreter's ``fsn`` first on PATH; returns how many ran."""
    workspace.mkdir(parents=True, exist_ok=True)
    for name in ("adapters", "tools"):
        if not (workspace / name).exists():
            (workspace / name).symlink_to(ROOT / name)
    shared = shared_data().parent  # ../shared or where $FSN_SHARED_DATA points
    if shared.is_dir() and not (workspace.parent / "shared").exists():
        (workspace.parent / "shared").symlink_to(shared.resolve())
    env = {key: value for key, value in os.environ.items() if not key.startswith("FSN_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    ran = 0
    for line, commands, skip in shell_blocks(path):
        if skip is not None:
            continue
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", commands], cwd=workspace, env=env,
                              capture_output=True, text=True, timeout=300)
        where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
        assert done.returncode == 0, f"{where}, the shell block at line {line}: {done.stderr.strip()[-1500:]}"
        ran += 1
    return ran


def run_blocks(path: Path, namespace: dict) -> int:
    units = python_blocks(path)
    for line, code in units:
        try:
            exec(compile(code, f"{path.name}:{line}", "exec"), namespace)
        except Exception as error:  # the block, by its line, and what it raised
            where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
            raise AssertionError(f"{where}, the block at line {line}: {error!r}") from error
    return len(units)


def test_every_block_of_the_adapter_tutorial_runs(example_model, example_batch, tmp_path, monkeypatch):
    from torch import nn

    from fsn_example.model import ExampleEncoder, MultiModalDecoder

    monkeypatch.chdir(tmp_path)  # save_pretrained writes beside the reader
    namespace = {"nn": nn, "ExampleEncoder": ExampleEncoder, "MultiModalDecoder": MultiModalDecoder,
                 "model": example_model, "batch": example_batch,
                 "my_loss": lambda output, batch: output[0].square().mean()}
    assert run_blocks(ROOT / "docs" / "adapter_tutorial.md", namespace) == 7  # 11 blocks, 4 of them continuations
    assert (tmp_path / "fsn-example").is_dir() and "TwoStageAdapter" in namespace


def test_the_readmes_block_runs(real_data, tmp_path, monkeypatch):
    from fsn_hivt.model import HiVT
    from fsn_hivt.plugin import OPTIONS
    from fsn_hivt.transform import hivt_transform

    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    batch = Batch.from_data_list([hivt_transform(s, OPTIONS) for s in read_av1(real_data, "val", 2)])
    namespace = {"model": HiVT(embed_dim=16, num_heads=2), "batch": batch}
    assert run_blocks(ROOT / "README.md", namespace) == 1
    assert namespace["out"].prediction.traj.shape[1:] == (6, 30, 2) and (tmp_path / "fsn-hivt").is_dir()


def test_a_block_that_no_longer_runs_is_named_by_its_line(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Text.\n\n```python\nx = 1\n```\n\nMore.\n\n```python\nimport fsn_plugin\nfsn_plugin.no_such_call()\n```\n")
    with pytest.raises(AssertionError, match=r"the block at line 10: AttributeError"):
        run_blocks(page, {})


def test_every_shell_block_of_every_page_runs_or_says_why_not(tmp_path):
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    assert {str(page.relative_to(ROOT)): untagged_commands(page) for page in pages} == {
        str(page.relative_to(ROOT)): [] for page in pages}  # every command block says it is one
    ran = {str(page.relative_to(ROOT)): run_shell_blocks(page, tmp_path / str(page.relative_to(ROOT)) / "checkout")
           for page in pages}
    assert ran["README.md"] == 1 and ran["docs/adapter_tutorial.md"] == 1  # the toy workflow; fsn plugins
    assert (tmp_path / "README.md" / "checkout" / "runs" / "try" / "eval-again" / "report.html").is_file()
    skipped = [(page, line, reason) for page in pages for line, _, reason in shell_blocks(page) if reason is not None]
    assert len(skipped) >= 10 and all(len(reason) > 10 for _, _, reason in skipped)


def test_a_shell_block_that_no_longer_runs_is_named_by_its_line_and_a_marked_one_is_not_run(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Text.\n\n<!-- not run by the suite: a GPU -->\n```bash\nexit 3\n```\n\n```bash\necho fine\n"
                    "ls no-such-file\necho never\n```\n")
    with pytest.raises(AssertionError, match=r"page.md, the shell block at line 9: .*no-such-file.*No such file"):
        run_shell_blocks(page, tmp_path / "checkout")
    assert [reason for _, _, reason in shell_blocks(page)] == ["a GPU", None]
    page.write_text("```\nfsn run x.yaml\n```\n\n```\nfsn_plugin/   the toolkit\n```\n")
    assert untagged_commands(page) == [2]  # a command in an untagged fence is found; a file tree is not


def test_the_site_builds_strictly_and_renders_in_a_browser(tmp_path):
    """``make docs``'s build (warnings are errors: a broken link or reference fails it), then the home page, the
    tutorial and the generated config reference in headless Chromium."""
    import shutil
    import subprocess
    import sys

    pytest.importorskip("mkdocs", reason="the docs extra is not installed (pip install -e '.[docs]')")
    from fsn_plugin.config import DEFAULTS
    from fsn_plugin.config_help import leaf_keys

    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    config_page = (site / "reference" / "config" / "index.html").read_text()
    assert config_page.count("<tr>") == len(leaf_keys(DEFAULTS)) + 1  # every key, one source
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it where apt can)")
    for page, expected in ((site / "index.html", "Retrofit your model"),
                           (site / "adapter_tutorial" / "index.html", "Third worked example"),
                           (site / "reference" / "config" / "index.html", "fsn.route")):
        done = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                               "--v=0", "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
        assert expected in done.stdout, page
        assert not [line for line in done.stderr.splitlines() if ":CONSOLE" in line], page  # no console message
    shot = tmp_path / "config.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1400,900", (site / "reference" / "config" / "index.html").as_uri()],
                   capture_output=True, timeout=120)
    assert shot.stat().st_size > 20_000  # a rendered page, not a blank one
