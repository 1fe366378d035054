"""The public contract: every hook specification is documented in docs/hooks.md, called by the toolkit's
code and implemented in the repository (a bundled adapter, an example or a test plugin); that an
implementation of each runs in some test is checked after a whole-suite run, in conftest.py."""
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


def _hook_name(node: ast.AST) -> str | None:
    """X where ``node`` is the expression ``<anything>.hook.X``."""
    owner = node.value if isinstance(node, ast.Attribute) else None
    if (isinstance(owner, ast.Attribute) and owner.attr == "hook") or (isinstance(owner, ast.Name) and owner.id == "hook"):
        return node.attr
    return None


def _called_hooks(tree: ast.AST) -> set[str]:
    """Names X of every call ``<anything>.hook.X(...)`` in a module, and of every hook whose implementations
    a loop calls one by one (``for impl in <...>.hook.X.get_hookimpls(): impl.function(...)``, directly or
    through a variable bound to ``<...>.hook.X`` in the loop's tuples)."""
    called = {_hook_name(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)} - {None}
    for loop in (node for node in ast.walk(tree) if isinstance(node, ast.For)):
        calls_impls = any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "function"
                          for n in ast.walk(loop))
        if calls_impls:
            called |= {_hook_name(n) for n in ast.walk(loop.iter)} - {None}
    return called


def _implemented_hooks(tree: ast.AST) -> set[str]:
    """Names of the functions decorated ``@hookimpl`` (or ``@hookimpl(...)``) in a module."""
    def is_hookimpl(decorator):
        target = decorator.func if isinstance(decorator, ast.Call) else decorator
        return (isinstance(target, ast.Name) and target.id == "hookimpl") or \
            (isinstance(target, ast.Attribute) and target.attr == "hookimpl")
    return {node.name for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and any(is_hookimpl(d) for d in node.decorator_list)}


def _trees(folder: str):
    return [ast.parse(path.read_text(), str(path)) for path in sorted((REPO / folder).rglob("*.py"))]


def test_every_hook_has_a_call_site_and_an_implementation():
    toolkit = _trees("fsn_plugin")
    called = set().union(*map(_called_hooks, toolkit))
    implemented = set().union(*map(_implemented_hooks, toolkit + _trees("adapters") + _trees("examples") + _trees("tests")))
    assert not set(HOOKS) - called, f"no call site in fsn_plugin: {sorted(set(HOOKS) - called)}"
    assert not set(HOOKS) - implemented, f"no implementation in the repository: {sorted(set(HOOKS) - implemented)}"


def test_the_call_site_finder_sees_calls_not_names():
    tree = ast.parse("x = 'manager.hook.fsn_a'\nmanager.hook.fsn_b(model=m)\nif manager.hook.fsn_c.get_hookimpls(): pass\n"
                     "for c in (m.hook.fsn_g,):\n    for impl in c.get_hookimpls(): impl.function(register=r)\n"
                     "for c in (m.hook.fsn_h,):\n    print(c)\n"
                     "@hookimpl\ndef fsn_d(): pass\n@hookimpl(trylast=True)\ndef fsn_e(): pass\ndef fsn_f(): pass\n")
    assert _called_hooks(tree) == {"fsn_b", "fsn_g"} and _implemented_hooks(tree) == {"fsn_d", "fsn_e"}
