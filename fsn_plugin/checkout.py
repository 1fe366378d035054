"""Helpers for adapters that import an official research checkout in isolation (HiVT, HPNet)."""
from __future__ import annotations

import importlib
import types


def lightning_alias(error: type[Exception], backbone: str) -> dict[str, types.ModuleType]:
    """``pytorch_lightning`` for a checkout's import, from ``lightning.pytorch`` where only the new package
    is installed; returns the module names it adds (none if ``pytorch_lightning`` imports).

    Raises ``error`` (naming ``backbone``) when neither is installed.
    """
    try:
        importlib.import_module("pytorch_lightning")
        return {}
    except ImportError:
        pass
    try:
        pytorch = importlib.import_module("lightning.pytorch")
    except ImportError:
        raise error(f"the official {backbone} needs Lightning: pip install 'fsn-plugin[lightning]'") from None
    return {"pytorch_lightning": pytorch}
