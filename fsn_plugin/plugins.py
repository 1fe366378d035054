"""Plugin discovery and the per-model adapter manager.

The global registry loads every entry point of the ``fsn_plugin`` group (the bundled adapters
included), isolates broken ones, and collects what their registration hooks register. Each wrapped
model then gets an :class:`AdapterManager`, a pluggy manager holding that model's adapter.

Environment:
    FSN_PLUGIN_AUTOLOAD=0  load no entry points (only built-ins and explicitly registered plugins).
    FSN_STRICT_PLUGINS=1   a broken entry point raises instead of being reported and skipped.
"""
from __future__ import annotations

import importlib.metadata
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import pluggy

from fsn_plugin import hookspecs
from fsn_plugin.defaults import DefaultHooks
from fsn_plugin.hookspecs import PROJECT
from fsn_plugin.score.scores import BUILTIN_SCORES

RETROFIT_HOOKS = ("fsn_spec", "fsn_build_decoder", "fsn_prediction", "fsn_targets", "fsn_loss")  # and, for an
# agent-separable decoder (the default), fsn_select_agents; else fsn_select_output (checked with the spec)
PROTOCOL_HOOKS = ("fsn_model_options", "fsn_build_model", "fsn_transform", "fsn_collate")


class PluginError(Exception):
    """An adapter or plugin that cannot be used; the message names it and what is wrong."""


@dataclass
class Registered:
    """One registered adapter, score or strategy and the plugin it came from."""

    name: str
    value: Any
    source: str


@dataclass
class Registry:
    """What the registration hooks of all loaded plugins registered."""

    manager: pluggy.PluginManager
    adapters: dict[str, Registered] = field(default_factory=dict)
    scores: dict[str, Registered] = field(default_factory=dict)
    strategies: dict[str, Registered] = field(default_factory=dict)
    broken: list[tuple[str, str]] = field(default_factory=list)  # (entry point, error)

    def collect(self) -> None:
        """(Re)run the registration hooks of every registered plugin, after the built-in scores."""
        self.adapters.clear()
        self.scores.clear()
        self.strategies.clear()
        builtin = self._registrar(self.scores, "built-in scores (fsn_plugin.score.scores)", "fsn_register_scores")
        for name, score in BUILTIN_SCORES.items():
            builtin(name, score)
        hook = self.manager.hook
        for caller, table in ((hook.fsn_register_adapters, self.adapters), (hook.fsn_register_scores, self.scores),
                              (hook.fsn_register_strategies, self.strategies)):
            for impl in caller.get_hookimpls():  # one by one: each registration names its plugin
                impl.function(register=self._registrar(table, impl.plugin_name, caller.name))

    @staticmethod
    def _registrar(table: dict[str, Registered], source: str, hook: str) -> Callable[[str, Any], None]:
        def register(name: str, value: Any) -> None:
            if name in table:
                warnings.warn(f"{hook}: {name!r} from {source} ignored, already registered by "
                              f"{table[name].source}", stacklevel=2)
                return
            table[name] = Registered(name, value, source)
        return register


def _new_manager() -> pluggy.PluginManager:
    manager = pluggy.PluginManager(PROJECT)
    manager.add_hookspecs(hookspecs)
    return manager


def _load_entry_points(registry: Registry) -> None:
    strict = os.environ.get("FSN_STRICT_PLUGINS", "0") == "1"
    for entry in importlib.metadata.entry_points(group=PROJECT):
        label = f"{entry.name} = {entry.value}" + (f" ({entry.dist.name})" if entry.dist else "")
        try:
            registry.manager.register(entry.load(), name=f"entry point {label}")
        except Exception as error:  # a third-party plugin may fail in any way
            if strict:
                raise PluginError(f"entry point {label} failed to load: {error!r}") from error
            registry.broken.append((label, repr(error)))
            warnings.warn(f"fsn_plugin: skipped broken entry point {label}: {error!r} "
                          "(set FSN_STRICT_PLUGINS=1 to make this fatal)", stacklevel=2)


def build_registry(autoload: bool | None = None) -> Registry:
    """A fresh registry: the built-in scores, plus the entry points unless autoload is off."""
    registry = Registry(_new_manager())
    if autoload is None:
        autoload = os.environ.get("FSN_PLUGIN_AUTOLOAD", "1") != "0"
    if autoload:
        _load_entry_points(registry)
    registry.collect()
    return registry


_registry: Registry | None = None


def get_registry() -> Registry:
    """The process-wide registry, built on first use."""
    global _registry
    if _registry is None:
        _registry = build_registry()
    return _registry


def register_plugin(plugin: Any, name: str | None = None) -> None:
    """Register a plugin object by hand (for code that ships no entry point, and for tests)."""
    registry = get_registry()
    registry.manager.register(plugin, name=name)
    registry.collect()


def get_score(name: str) -> Callable:
    """The score function registered under ``name``."""
    scores = get_registry().scores
    if name not in scores:
        raise PluginError(f"score {name!r} is not registered; registered: {', '.join(sorted(scores))}")
    return scores[name].value


def get_strategy(name: str) -> Any:
    """A fresh instance of the strategy registered under ``name``."""
    strategies = get_registry().strategies
    if name not in strategies:
        known = ", ".join(sorted(strategies)) or "none"
        raise PluginError(f"strategy {name!r} is not registered; registered: {known}")
    return strategies[name].value()


def get_adapter(adapter: str | Any) -> Any:
    """An adapter instance: ``adapter`` is a registered name or already an adapter object."""
    if isinstance(adapter, type):
        raise PluginError(f"adapter: got the class {adapter.__name__}, not an instance; pass {adapter.__name__}() "
                          "or a registered adapter name")
    if not isinstance(adapter, str):
        return adapter
    adapters = get_registry().adapters
    if adapter not in adapters:
        known = ", ".join(sorted(adapters)) or "none"
        raise PluginError(f"adapter {adapter!r} is not installed; installed adapters: {known}")
    return adapters[adapter].value()


class AdapterManager:
    """The plugin manager of one wrapped model: its adapter, validated, behind ``.hook``, and the backbone
    stage its rows are read from (``stage``: one of ``AdapterSpec.stages``; None: the first, if any)."""

    def __init__(self, adapter: str | Any, required: tuple[str, ...] = RETROFIT_HOOKS,
                 stage: str | None = None) -> None:
        self.stage, self.required, self.source = stage, tuple(required), adapter
        self.adapter = get_adapter(adapter)
        self.name = adapter if isinstance(adapter, str) else type(adapter).__name__
        self.manager = _new_manager()
        try:
            self.manager.register(self.adapter, name=f"adapter {self.name}")
        except pluggy.PluginValidationError as error:
            raise PluginError(f"adapter {self.name!r}: {error}") from None
        self.manager.register(DefaultHooks(self), name="defaults")
        self.hook = self.manager.hook
        self.require(required)

    def implements(self, hook: str) -> bool:
        """Whether the adapter itself implements ``hook`` (not only :mod:`fsn_plugin.defaults`)."""
        return any(impl.plugin is self.adapter for impl in getattr(self.hook, hook).get_hookimpls())

    def require(self, hooks: tuple[str, ...]) -> None:
        """Refuse the adapter unless it implements ``hooks`` (the protocol's need more than retrofit)."""
        missing = [hook for hook in hooks if not self.implements(hook)]
        if missing:
            raise PluginError(f"adapter {self.name!r} is missing required hooks: {', '.join(missing)}")
        self.required = tuple(dict.fromkeys(self.required + tuple(hooks)))

    def __reduce__(self):
        # pluggy's manager holds module objects: a copy (deepcopy, pickle) is a new manager of the same adapter
        return AdapterManager, (self.source, self.required, self.stage)
