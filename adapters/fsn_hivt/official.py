"""Import an official HiVT checkout (github.com/ZikangZhou/HiVT) unchanged, in isolation, on current libraries.

    from fsn_hivt.official import import_official
    hivt = import_official("/path/to/HiVT")        # a namespace: hivt.HiVT, hivt.TemporalData, hivt.models, ...
    model = hivt.HiVT(**hparams)                   # the authors' LightningModule

The checkout's top-level packages (``models``, ``utils``, ``losses``, ``metrics``, ``datasets``) would
collide with any other packages of those names, so they are imported with the checkout first on
``sys.path`` and then moved in ``sys.modules`` to private names, one package per checkout path
(``fsn_hivt_official.c<hash of the path>.models...``, their classes' ``__module__`` too); whatever held
the public names before is put back. Two checkouts live side by side, and their objects pickle
(``torch.save(model)``; loading needs the same checkout imported in the loading process). Fixes for
current libraries are applied to the imported objects, never to the files:

- ``pytorch_lightning`` (Lightning 1.5 in the checkout) is served by ``lightning.pytorch`` when only the
  new ``lightning`` package is installed;
- ``argoverse`` (argoverse-api, needed by the preprocessing module only for its ``ArgoverseMap`` type)
  is served, when missing, by a placeholder whose construction says so: ``process_argoverse`` takes any
  object with ``ArgoverseMap``'s lane methods;
- torchmetrics no longer accepts ``compute_on_step``: the checkout's metrics get a base that drops it;
- ``TemporalData.__inc__(key, value)`` is called with more arguments by PyG 2: it accepts and ignores them;
- ``nn.TransformerEncoder`` now passes ``is_causal`` to its layers: ``TemporalEncoderLayer`` accepts it;
- ``rotate=False``: PyG 2 stores no attribute set to None, so the ``data['rotate_mat'] = None`` of
  ``HiVT.forward`` is lost and reading it raises KeyError; the forward sees a view of the batch that
  reads the missing ``rotate_mat`` as None;
- ``parallel=True``: ``AAEncoder`` calls ``.view`` on a ``torch.where`` whose layout follows the
  transposed ``bos_mask``; it gets a ``bos_mask`` whose transpose is contiguous.
"""
from __future__ import annotations

import hashlib
import importlib
import inspect
import sys
import threading
import types
from pathlib import Path

from fsn_plugin.checkout import lightning_alias

TOP_LEVEL = ("models", "utils", "losses", "metrics", "datasets")
_PRIVATE = "fsn_hivt_official"
_MAP_API = "argoverse.map_representation.map_api"
_IMPORTED: dict[Path, types.SimpleNamespace] = {}
_LOCK = threading.Lock()  # one checkout at a time moves the public module names


class OfficialHiVTError(ImportError):
    """The path is no HiVT checkout, or it cannot be imported; the message says which."""


def _argoverse_placeholder() -> dict[str, types.ModuleType]:
    """``argoverse.map_representation.map_api`` for the import if argoverse-api is missing; returns what it added."""
    try:
        importlib.import_module(_MAP_API)
        return {}
    except ImportError:
        pass

    class ArgoverseMap:
        """Stands for argoverse-api's map in the official preprocessing's signatures; cannot be built."""

        def __init__(self, *args, **kwargs) -> None:
            raise OfficialHiVTError("argoverse-api is not installed: pass process_argoverse an object with "
                                    "ArgoverseMap's get_lane_ids_in_xy_bbox, get_lane_segment_centerline, "
                                    "lane_is_in_intersection, get_lane_turn_direction and "
                                    "lane_has_traffic_control_measure")

    names = ("argoverse", "argoverse.map_representation", _MAP_API)
    modules = {name: types.ModuleType(name) for name in names}
    for parent, child in zip(names, names[1:]):
        setattr(modules[parent], child.rpartition(".")[2], modules[child])
    modules[_MAP_API].ArgoverseMap = ArgoverseMap
    return modules


def _package(name: str, doc: str) -> types.ModuleType:
    """The (empty) package ``name`` in ``sys.modules``, made if missing, linked to its parent."""
    if name not in sys.modules:
        package = types.ModuleType(name, doc)
        package.__path__ = []
        sys.modules[name] = package
        parent, _, child = name.rpartition(".")
        if parent:
            setattr(sys.modules[parent], child, package)
    return sys.modules[name]


def _private_names(repo: Path, modules: dict[str, types.ModuleType]) -> str:
    """Move the checkout's ``modules`` to a private package of their own; returns its name."""
    _package(_PRIVATE, "Official HiVT checkouts imported by fsn_hivt.official, one package per checkout path.")
    package = _package(f"{_PRIVATE}.c{hashlib.sha1(str(repo).encode()).hexdigest()[:12]}",
                       f"The official HiVT checkout at {repo}.").__name__
    for name in sorted(modules, key=lambda n: n.count(".")):  # parents first
        module, private = modules[name], f"{package}.{name}"
        for value in vars(module).values():  # PyG resolves type hints by __module__; pickle finds classes by it
            if getattr(value, "__module__", None) == name and (inspect.isclass(value) or inspect.isfunction(value)):
                value.__module__ = private
        module.__name__ = private
        sys.modules[private] = module
        parent, _, child = private.rpartition(".")
        setattr(sys.modules[parent], child, module)
    return package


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

    def __inc__(self, key, value, *args, **kwargs):
        return original(self, key, value)

    utils.TemporalData.__inc__ = __inc__


def _fix_temporal_layer(local_encoder: types.ModuleType) -> None:
    original = local_encoder.TemporalEncoderLayer.forward

    def forward(self, src, src_mask=None, src_key_padding_mask=None, is_causal=False):
        return original(self, src, src_mask, src_key_padding_mask)

    local_encoder.TemporalEncoderLayer.forward = forward


class _RotateMatOrNone:
    """A view of a PyG batch on which a missing ``rotate_mat`` reads as None (PyG 2 stores no None)."""

    __slots__ = ("_data",)

    def __init__(self, data) -> None:
        object.__setattr__(self, "_data", data)

    def __getitem__(self, key):
        try:
            return self._data[key]
        except KeyError:
            if key == "rotate_mat":
                return None
            raise

    def __setitem__(self, key, value) -> None:
        self._data[key] = value

    def __getattr__(self, name):
        return getattr(self._data, name)

    def __setattr__(self, name, value) -> None:
        setattr(self._data, name, value)


def _fix_no_rotation(hivt: types.ModuleType) -> None:
    original = hivt.HiVT.forward

    def forward(self, data):
        return original(self, data if self.rotate else _RotateMatOrNone(data))

    hivt.HiVT.forward = forward


def _fix_parallel(local_encoder: types.ModuleType) -> None:
    original = local_encoder.AAEncoder.forward

    def forward(self, x, t, edge_index, edge_attr, bos_mask, rotate_mat=None, size=None):
        if self.parallel:  # the parallel branch views a torch.where laid out like bos_mask.t()
            bos_mask = bos_mask.t().contiguous().t()
        return original(self, x, t, edge_index, edge_attr, bos_mask, rotate_mat, size)

    local_encoder.AAEncoder.forward = forward


def import_official(repo: str | Path) -> types.SimpleNamespace:
    """Import the checkout at ``repo``; return its ``HiVT``, ``TemporalData``, ``process_argoverse`` (the
    preprocessing of one Argoverse 1 CSV) and modules (``models``, ``utils``, ``datasets``), and the
    name of its private ``package``."""
    repo = Path(repo).resolve()
    if not (repo / "models" / "hivt.py").is_file() or not (repo / "utils.py").is_file():
        raise OfficialHiVTError(f"{repo}: not a HiVT checkout (no models/hivt.py and utils.py)")
    with _LOCK:
        if repo not in _IMPORTED:
            _IMPORTED[repo] = _import(repo)
        return _IMPORTED[repo]


def _import(repo: Path) -> types.SimpleNamespace:
    """The work of :func:`import_official` (under its lock)."""
    saved = {name: module for name, module in list(sys.modules.items()) if name.split(".")[0] in TOP_LEVEL}
    for name in saved:
        del sys.modules[name]
    added = {**lightning_alias(OfficialHiVTError, "HiVT"), **_argoverse_placeholder()}
    sys.modules.update(added)
    sys.path.insert(0, str(repo))
    try:
        entry = "models.hivt"
        hivt = importlib.import_module(entry)
        entry = "datasets.argoverse_v1_dataset"
        dataset = importlib.import_module(entry)
        imported = {name: module for name, module in list(sys.modules.items())
                    if name.split(".")[0] in TOP_LEVEL and repo in Path(getattr(module, "__file__", "") or "/").parents}
    except Exception as error:
        raise OfficialHiVTError(f"{repo}: importing {entry} failed: {error!r}") from error
    finally:
        sys.path.remove(str(repo))
        for name in [n for n in list(sys.modules) if n.split(".")[0] in TOP_LEVEL]:
            del sys.modules[name]
        sys.modules.update(saved)
        for name in added:
            sys.modules.pop(name, None)
    package = _private_names(repo, imported)
    _fix_metrics(imported["metrics"])
    _fix_temporal_data(imported["utils"])
    _fix_temporal_layer(imported["models.local_encoder"])
    _fix_no_rotation(hivt)
    _fix_parallel(imported["models.local_encoder"])
    return types.SimpleNamespace(HiVT=hivt.HiVT, TemporalData=imported["utils"].TemporalData,
                                 process_argoverse=dataset.process_argoverse, models=imported["models"],
                                 utils=imported["utils"], datasets=imported["datasets"], package=package, repo=repo)


def official_hparams(embed_dim: int = 64, **overrides) -> dict:
    """The authors' HiVT arguments (their ``hparams.yaml``), HiVT-64 by default."""
    hparams = {"historical_steps": 20, "future_steps": 30, "num_modes": 6, "rotate": True, "node_dim": 2,
               "edge_dim": 2, "embed_dim": embed_dim, "num_heads": 8, "dropout": 0.1, "num_temporal_layers": 4,
               "num_global_layers": 3, "local_radius": 50, "parallel": False, "lr": 5e-4, "weight_decay": 1e-4,
               "T_max": 64}
    hparams.update(overrides)
    return hparams
