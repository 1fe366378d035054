"""The public contract: every hook specification is documented in docs/hooks.md (that each is called by
some test is checked after a whole-suite run, in conftest.py)."""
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
