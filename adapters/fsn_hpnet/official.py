"""Import an official HPNet checkout (github.com/XiaolongTang23/HPNet) unchanged, in isolation, on current libraries.

    from fsn_hpnet.official import import_official
    hpnet = import_official("/path/to/HPNet", "argoverse")   # or "interaction"; a namespace:
    model = hpnet.HPNet(**official_hparams("argoverse"))      # the authors' LightningModule

``repo`` is the checkout root (holding ``HPNet-Argoverse/`` and ``HPNet-INTERACTION/``) or one of those
two folders. Each variant's top-level packages (``model``, ``modules``, ``layers``, ``utils``, ``losses``,
``metrics``, ``visualization``, ...) would collide with other packages of those names (HiVT's, each
other's), so they are imported with the variant's folder first on ``sys.path`` and then moved in
``sys.modules`` to private names under a registered parent package (``fsn_hpnet_official_argoverse.modules
.backbone``, their classes' and functions' ``__module__`` too), so the authors' objects pickle; whatever
held the public names before is put back. Fixes for current libraries are applied to the imported
objects, never to the files:

- ``argoverse`` (the Argoverse 1 API, not installable from PyPI) is served, for the import only, by a stub
  whose names raise when used; the model needs it only to write test-set submissions and plots;
- ``pandas`` (imported by the INTERACTION model for test-set output only) is stubbed the same way when it
  is not installed;
- ``pytorch_lightning`` is served by ``lightning.pytorch`` when only the new ``lightning`` package exists;
- PyG 2.8's ``dense_to_sparse`` calls ``view`` on the mask, which fails on the non-contiguous masks the
  backbone builds: the checkout's modules get a ``dense_to_sparse`` that makes the mask contiguous first.
"""
from __future__ import annotations

import importlib
import importlib.machinery
import inspect
import sys
import types
from pathlib import Path

from fsn_plugin.checkout import lightning_alias

VARIANTS = {"argoverse": "HPNet-Argoverse", "interaction": "HPNet-INTERACTION"}
TOP_LEVEL = ("datamodules", "datasets", "layers", "losses", "metrics", "model", "modules", "transforms",
             "utils", "visualization")
_STUBBED = ("argoverse", "pandas")
_IMPORTED: dict[tuple[Path, str], types.SimpleNamespace] = {}


class OfficialHPNetError(ImportError):
    """The path is no HPNet checkout, or it cannot be imported; the message says which."""


def _is_ours(name: str, stubs: dict) -> bool:
    root = name.split(".")[0]
    return root in TOP_LEVEL or name in stubs or root in stubs


def _stub_package(name: str) -> types.ModuleType:
    """A package whose every submodule imports and whose every attribute raises when it is called."""

    class Stub(types.ModuleType):
        def __getattr__(self, attr):
            if attr.startswith("__"):
                raise AttributeError(attr)

            def unavailable(*args, **kwargs):
                raise OfficialHPNetError(f"{self.__name__}.{attr} is not available: '{name}' is stubbed "
                                         f"for importing the official HPNet")
            return unavailable

    class Finder:
        @staticmethod
        def find_spec(fullname, path=None, target=None):
            if fullname == name or fullname.startswith(name + "."):
                return importlib.machinery.ModuleSpec(fullname, Loader(), is_package=True)
            return None

    class Loader:
        @staticmethod
        def create_module(spec):
            module = Stub(spec.name)
            module.__path__ = []
            return module

        @staticmethod
        def exec_module(module):
            return None

    module = Stub(name)
    module.__path__ = []
    module.__spec__ = importlib.machinery.ModuleSpec(name, Loader(), is_package=True)
    module._fsn_finder = Finder
    return module


def _stubs() -> dict[str, types.ModuleType]:
    """Stubs for the absent packages the checkout imports at module level."""
    stubs = {}
    for name in _STUBBED:
        try:
            importlib.import_module(name)
        except ImportError:
            stubs[name] = _stub_package(name)
    return stubs


def _contiguous_dense_to_sparse(module: types.ModuleType) -> None:
    original = module.dense_to_sparse
    if getattr(original, "_fsn_fixed", False):
        return

    def dense_to_sparse(adj, mask=None):
        return original(adj.contiguous(), mask)

    dense_to_sparse._fsn_fixed = True
    module.dense_to_sparse = dense_to_sparse


def _folder(repo: Path, variant: str) -> Path:
    if variant not in VARIANTS:
        raise OfficialHPNetError(f"unknown HPNet variant {variant!r}: expected one of {sorted(VARIANTS)}")
    for folder in (repo / VARIANTS[variant], repo):
        if (folder / "model" / "HPNet.py").is_file() and (folder / "modules" / "backbone.py").is_file():
            if folder == repo and repo.name != VARIANTS[variant]:
                raise OfficialHPNetError(f"{repo}: an HPNet variant folder, but not {VARIANTS[variant]}")
            return folder
    raise OfficialHPNetError(f"{repo}: not an HPNet checkout (no {VARIANTS[variant]}/model/HPNet.py)")


def import_official(repo: str | Path, variant: str = "argoverse") -> types.SimpleNamespace:
    """Import the ``variant`` of the checkout at ``repo``; return its ``HPNet``, ``Backbone``, ``MapEncoder``
    and modules (``namespace.modules``: the imported modules by their public names)."""
    folder = _folder(Path(repo).resolve(), variant)
    if (folder, variant) in _IMPORTED:
        return _IMPORTED[(folder, variant)]
    stubs = _stubs()
    saved = {name: module for name, module in sys.modules.items() if _is_ours(name, stubs)}
    for name in saved:
        del sys.modules[name]
    added = {**lightning_alias(OfficialHPNetError, "HPNet"), **stubs}
    sys.modules.update(added)
    finders = [stub._fsn_finder for stub in stubs.values()]
    sys.meta_path[:0] = finders
    sys.path.insert(0, str(folder))
    try:
        hpnet = importlib.import_module("model.HPNet")
        imported = {name: module for name, module in sys.modules.items()
                    if name.split(".")[0] in TOP_LEVEL and str(getattr(module, "__file__", "")).startswith(str(folder))}
    except Exception as error:
        raise OfficialHPNetError(f"{folder}: importing model.HPNet failed: {error!r}") from error
    finally:
        sys.path.remove(str(folder))
        for finder in finders:
            sys.meta_path.remove(finder)
        for name in [n for n in sys.modules if _is_ours(n, stubs)]:
            del sys.modules[name]
        sys.modules.update(saved)
        for name in added:
            if name not in saved:
                sys.modules.pop(name, None)
    parent = f"fsn_hpnet_official_{variant}"
    package = types.ModuleType(parent)
    package.__path__ = []
    sys.modules[parent] = package
    for name, module in imported.items():  # live on under private names, so the authors' objects pickle
        private = f"{parent}.{name}"
        for value in vars(module).values():
            if getattr(value, "__module__", None) == name and (inspect.isclass(value) or inspect.isfunction(value)):
                value.__module__ = private
        module.__name__ = private
        sys.modules[private] = module
        if "." not in name:
            setattr(package, name, module)
    for name in ("modules.backbone", "modules.map_encoder"):
        _contiguous_dense_to_sparse(imported[name])
    namespace = types.SimpleNamespace(HPNet=hpnet.HPNet, Backbone=imported["modules.backbone"].Backbone,
                                      MapEncoder=imported["modules.map_encoder"].MapEncoder,
                                      modules=imported, folder=folder, variant=variant)
    _IMPORTED[(folder, variant)] = namespace
    return namespace


def official_hparams(variant: str = "argoverse", **overrides) -> dict:
    """The authors' default HPNet arguments for ``variant`` (their ``add_model_specific_args``)."""
    common = {"hidden_dim": 128, "num_future_steps": 30, "num_modes": 6, "num_hops": 4, "num_heads": 8,
              "dropout": 0.1, "weight_decay": 1e-4, "warmup_epochs": 4, "T_max": 64}
    if variant == "argoverse":
        hparams = {**common, "num_historical_steps": 20, "pos_duration": 20, "pred_duration": 20, "a2a_radius": 50,
                   "l2a_radius": 50, "num_visible_steps": 2, "num_attn_layers": 2, "lr": 3e-4}
    elif variant == "interaction":
        hparams = {**common, "num_historical_steps": 10, "duration": 10, "a2a_radius": 80, "l2a_radius": 80,
                   "num_visible_steps": 3, "num_attn_layers": 3, "lr": 5e-4}
    else:
        raise OfficialHPNetError(f"unknown HPNet variant {variant!r}: expected one of {sorted(VARIANTS)}")
    hparams.update(overrides)
    return hparams
