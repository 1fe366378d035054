"""The public contract: every hook specification is documented in docs/hooks.md and exercised by a test."""
import ast
import re
from pathlib import Path

from fsn_plugin import hookspecs

REPO = Path(__file__).resolve().parents[1]
HOOKS = sorted(name for name in dir(hookspecs) if name.startswith("fsn_"))


def test_every_hook_is_documented():
    docs = (REPO / "docs" / "hooks.md").read_text()
    documented = set(re.findall(r"^## `(fsn_\w+)`", docs, flags=re.M))
    assert documented == set(HOOKS), f"undocumented: {set(HOOKS) - documented}, stale: {documented - set(HOOKS)}"
    for name in HOOKS:
        assert getattr(hookspecs, name).__doc__.strip(), f"{name} has no docstring"


def test_every_hook_is_tested():
    sources = [p.read_text() for p in (REPO / "tests").glob("test_*.py") if p.name != Path(__file__).name]
    calls = set()
    for source in sources:
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.Attribute) and node.attr.startswith("fsn_"):
                calls.add(node.attr)
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                calls.update(re.findall(r"\bfsn_\w+", node.value))
    assert set(HOOKS) <= calls, f"hooks no test names: {set(HOOKS) - calls}"
