"""Import an official HiVT checkout (github.com/ZikangZhou/HiVT) unchanged, in isolation, on current libraries.

    from fsn_hivt.official import import_official
    hivt = import_official("/path/to/HiVT")        # a namespace: hivt.HiVT, hivt.TemporalData, hivt.models, ...
    model = hivt.HiVT(**hparams)                   # the authors' LightningModule

The checkout's top-level packages (``models``, ``utils``, ``losses``, ``metrics``) would collide with any
other packages of those names, so they are imported with the checkout first on ``sys.path`` and then moved
in ``sys.modules`` to private names (``fsn_hivt_official.models...``, their classes' ``__module__`` too);
whatever held the public names before is put back. Fixes for
current libraries are applied to the imported objects, never to the files:

- ``pytorch_lightning`` (Lightning 1.5 in the checkout) is served by ``lightning.pytorch`` when only the
  new ``lightning`` package is installed;
- torchmetrics no longer accepts ``compute_on_step``: the checkout's metrics get a base that drops it;
- ``TemporalData.__inc__(key, value)`` is called with more arguments by PyG 2: it accepts and ignores them;
- ``nn.TransformerEncoder`` now passes ``is_causal`` to its layers: ``TemporalEncoderLayer`` accepts it.
"""
from __future__ import annotations

import importlib
import inspect
import sys
import types
from pathlib import Path

TOP_LEVEL = ("models", "utils", "losses", "metrics")
_PRIVATE = "fsn_hivt_official"
_IMPORTED: dict[Path, types.SimpleNamespace] = {}


class OfficialHiVTError(ImportError):
    """The path is no HiVT checkout, or it cannot be imported; the message says which."""


def _lightning_alias() -> dict[str, types.ModuleType]:
    """``pytorch_lightning`` for the import, from ``lightning.pytorch`` if needed; returns what it added."""
    try:
        importlib.import_module("pytorch_lightning")
        return {}
    except ImportError:
        pass
    try:
        pytorch = importlib.import_module("lightning.pytorch")
    except ImportError:
        raise OfficialHiVTError("the official HiVT needs Lightning: pip install 'fsn-plugin[lightning]'") from None
    return {"pytorch_lightning": pytorch}


def _fix_metrics(metrics: types.ModuleType) -> None:
    from torchmetrics import Metric

    class LegacyMetric(Metric):
        """Accepts torchmetrics' removed ``compute_on_step`` argument."""

        def __init__(self, compute_on_step: bool = True, dist_sync_fn=None, **kwargs) -> None:
            super().__init__(dist_sync_fn=dist_sync_fn, **kwargs)

    for _, cls in inspect.getmembers(metrics, inspect.isclass):
        if issubclass(cls, Metric) and cls.__bases__ == (Metric,):
            cls.__bases__ = (LegacyMetric,)


def _fix_temporal_data(utils: types.ModuleType) -> None:
    original = utils.TemporalData.__inc__
    if getattr(original, "_fsn_fixed", False):
        return

    def __inc__(self, key, value, *args, **kwargs):
        return original(self, key, value)

    __inc__._fsn_fixed = True
    utils.TemporalData.__inc__ = __inc__


def _fix_temporal_layer(local_encoder: types.ModuleType) -> None:
    layer = local_encoder.TemporalEncoderLayer
    original = layer.forward
    if getattr(original, "_fsn_fixed", False):
        return

    def forward(self, src, src_mask=None, src_key_padding_mask=None, is_causal=False):
        return original(self, src, src_mask, src_key_padding_mask)

    forward._fsn_fixed = True
    layer.forward = forward


def import_official(repo: str | Path) -> types.SimpleNamespace:
    """Import the checkout at ``repo``; return its ``HiVT``, ``TemporalData`` and modules."""
    repo = Path(repo).resolve()
    if not (repo / "models" / "hivt.py").is_file() or not (repo / "utils.py").is_file():
        raise OfficialHiVTError(f"{repo}: not a HiVT checkout (no models/hivt.py and utils.py)")
    if repo in _IMPORTED:
        return _IMPORTED[repo]
    saved = {name: module for name, module in sys.modules.items()
             if name in TOP_LEVEL or name.split(".")[0] in TOP_LEVEL}
    for name in saved:
        del sys.modules[name]
    added = _lightning_alias()
    sys.modules.update(added)
    sys.path.insert(0, str(repo))
    try:
        hivt = importlib.import_module("models.hivt")
        imported = {name: module for name, module in sys.modules.items()
                    if name.split(".")[0] in TOP_LEVEL and str(getattr(module, "__file__", "")).startswith(str(repo))}
    except Exception as error:
        raise OfficialHiVTError(f"{repo}: importing models.hivt failed: {error!r}") from error
    finally:
        sys.path.remove(str(repo))
        for name in [n for n in sys.modules if n in TOP_LEVEL or n.split(".")[0] in TOP_LEVEL]:
            del sys.modules[name]
        sys.modules.update(saved)
        for name in added:
            sys.modules.pop(name, None)
    for name, module in imported.items():  # live on under private names (PyG resolves hints by __module__)
        private = f"{_PRIVATE}.{name}"
        for value in vars(module).values():
            if getattr(value, "__module__", None) == name and (inspect.isclass(value) or inspect.isfunction(value)):
                value.__module__ = private
        module.__name__ = private
        sys.modules[private] = module
    _fix_metrics(imported["metrics"])
    _fix_temporal_data(imported["utils"])
    _fix_temporal_layer(imported["models.local_encoder"])
    namespace = types.SimpleNamespace(HiVT=hivt.HiVT, TemporalData=imported["utils"].TemporalData,
                                      models=imported["models"], utils=imported["utils"], repo=repo)
    _IMPORTED[repo] = namespace
    return namespace


def official_hparams(embed_dim: int = 64, **overrides) -> dict:
    """The authors' HiVT arguments (their ``hparams.yaml``), HiVT-64 by default."""
    hparams = {"historical_steps": 20, "future_steps": 30, "num_modes": 6, "rotate": True, "node_dim": 2,
               "edge_dim": 2, "embed_dim": embed_dim, "num_heads": 8, "dropout": 0.1, "num_temporal_layers": 4,
               "num_global_layers": 3, "local_radius": 50, "parallel": False, "lr": 5e-4, "weight_decay": 1e-4,
               "T_max": 64}
    hparams.update(overrides)
    return hparams
