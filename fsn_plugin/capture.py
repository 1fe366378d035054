"""Per-call capture of what a backbone's submodules output and how they are called.

FSN reads a backbone through forward hooks on two of its submodules (the latent module and the
decoder) and, inside each sub-decoder, one more (the KL feature). The hooks themselves are stateless
module-level functions; what they record goes to the innermost active :class:`Recording` of the
current context (a :mod:`contextvars` stack) that watches the module they fire on. Hence:

- a plain ``model(x)`` (in any thread, or outside a recording) runs exactly as without FSN;
- recordings nest: an inner one shadows an outer one on the same modules for its duration only;
- a deep copy of a hooked model carries the same functions, which fire for recordings that name the
  copy's modules (never the original's); installing on a module that already has them adds none.
"""
from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterator, Mapping
from contextvars import ContextVar
from typing import Any

from torch import nn

from fsn_plugin.types import DecoderCall

REPEATS = ("error", "first", "last")

_ACTIVE: ContextVar[tuple["Recording", ...]] = ContextVar("fsn_plugin_recordings", default=())
_USERS: "weakref.WeakKeyDictionary[nn.Module, int]" = weakref.WeakKeyDictionary()


class CaptureError(RuntimeError):
    """A capture that cannot be trusted (a module ran more often than the adapter declared)."""


class StopForward(BaseException):
    """Ends a backbone's forward once the awaited call is recorded.

    A ``BaseException``, so a backbone's own ``except Exception:`` does not swallow it.
    """


class Recording:
    """What one capture saw: outputs of some modules, the call of others.

    Args:
        outputs: slot name -> module whose forward output is kept in that slot.
        calls: slot name -> module whose call (args, kwargs) is kept as a :class:`DecoderCall`.
        stop_at: a slot of ``calls``: once recorded, the forward is ended (:class:`StopForward`).
        repeat: what a module that runs more than once during the recording means: ``error`` (raise
            :class:`CaptureError`), ``first`` or ``last`` (keep that one).
        owner: a name for error messages (the adapter's hook or path at fault).
    """

    def __init__(self, outputs: Mapping[str, nn.Module] = (), calls: Mapping[str, nn.Module] = (),
                 stop_at: str | None = None, repeat: str = "error", owner: str = "fsn_spec") -> None:
        if repeat not in REPEATS:
            raise ValueError(f"repeat: expected one of {REPEATS}, got {repeat!r}")
        self._outputs, self._calls = dict(outputs), dict(calls)
        self.stop_at, self.repeat, self.owner = stop_at, repeat, owner
        self.values: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.stopped = False

    def watches(self, module: nn.Module, kind: str) -> str | None:
        """The slot of ``module`` for hook ``kind`` ("output" or "call"), or None."""
        table = self._outputs if kind == "output" else self._calls
        return next((slot for slot, watched in table.items() if watched is module), None)

    def take(self, slot: str, value: Any) -> None:
        if self.stopped:
            return  # the forward was ended here but went on (a backbone that caught StopForward)
        count = self.counts.get(slot, 0) + 1
        self.counts[slot] = count
        if count > 1 and self.repeat == "error":
            hint = "it must run once per call" if self.owner != "fsn_spec" else \
                "declare AdapterSpec(repeated_calls='first' or 'last') if that is intended"
            raise CaptureError(f"{self.owner}: the module of '{slot}' ran a second time in one forward; {hint}")
        if count == 1 or self.repeat == "last":
            self.values[slot] = value
        if slot == self.stop_at:
            self.stopped = True
            raise StopForward

    def __getitem__(self, slot: str) -> Any:
        if slot not in self.values:
            raise CaptureError(f"{self.owner}: the forward did not run the module of '{slot}'")
        return self.values[slot]

    @contextlib.contextmanager
    def active(self) -> Iterator[Recording]:
        """Make this the innermost recording of the current context for the block."""
        token = _ACTIVE.set(_ACTIVE.get() + (self,))
        try:
            yield self
        finally:
            _ACTIVE.reset(token)


def _innermost(module: nn.Module, kind: str) -> tuple[Recording, str] | None:
    for recording in reversed(_ACTIVE.get()):
        slot = recording.watches(module, kind)
        if slot is not None:
            return recording, slot
    return None


def _output_hook(module: nn.Module, args: tuple, output: Any) -> None:
    found = _innermost(module, "output")
    if found:
        found[0].take(found[1], output)


def _call_hook(module: nn.Module, args: tuple, kwargs: dict) -> None:
    found = _innermost(module, "call")
    if found:
        found[0].take(found[1], DecoderCall(tuple(args), dict(kwargs)))


def _drop_hooks(module: nn.Module) -> None:
    """Remove this module's capture hooks (its own or those a deep copy brought along)."""
    for table in (module._forward_hooks, module._forward_pre_hooks):
        for key in [key for key, fn in table.items() if fn in (_output_hook, _call_hook)]:
            del table[key]
            module._forward_hooks_with_kwargs.pop(key, None)
            module._forward_pre_hooks_with_kwargs.pop(key, None)


def install(module: nn.Module) -> None:
    """Give ``module`` the capture hooks (once, whatever number of users); count one more user."""
    _drop_hooks(module)
    module.register_forward_hook(_output_hook)
    module.register_forward_pre_hook(_call_hook, with_kwargs=True)
    _USERS[module] = _USERS.get(module, 0) + 1


def uninstall(module: nn.Module) -> None:
    """Count one user less; the last one removes the hooks."""
    left = _USERS.get(module, 1) - 1
    if left > 0:
        _USERS[module] = left
        return
    _USERS.pop(module, None)
    _drop_hooks(module)


def hook_count(module: nn.Module) -> int:
    """How many capture hooks ``module`` carries (0 or 2)."""
    return sum(fn in (_output_hook, _call_hook)
               for table in (module._forward_hooks, module._forward_pre_hooks) for fn in table.values())
