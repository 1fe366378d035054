"""The runner: a run's resumable stages, its loaders, its selection metrics and its evaluation. What it trains
is one composition of stages (the paper's protocol, :class:`fsn_plugin.strategies.paper.PaperProtocol`, or
with ``strategies:`` the comparison, :mod:`fsn_plugin.protocol.harness`).

Every training stage stops by the convergence rule (:mod:`fsn_plugin.protocol.training`) on its selection
metric over the dev split (``converge.dev_fraction`` of the train scenes, never trained on): minFDE at
the stage's horizon for a backbone, the mean over ``horizons.table`` of its sub-decoders' minFDE for FSN
and the label bank, the APM's own loss for the APM.

Each stage records its status in ``manifest.json``; a rerun of the same command skips finished stages
and resumes an interrupted training from its last epoch checkpoint, so it ends with the same numbers.
"""
from __future__ import annotations

import copy
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from fsn_plugin.backbone import BackboneView, adapter_spec
from fsn_plugin.config import DEFAULTS, ConfigError, eval_metrics
from fsn_plugin.data.cache import SceneCache, needs_map_dir, prepare
from fsn_plugin.io import atomic_write_json
from fsn_plugin.metrics import agent_errors
from fsn_plugin.plugins import PROTOCOL_HOOKS, RETROFIT_HOOKS, AdapterManager, PluginError
from fsn_plugin.protocol.engine import Engine, default_dtype, precision_dtype
from fsn_plugin.protocol.evaluate import evaluate, read_columns, sample_groups, write_columns
from fsn_plugin.protocol.export import write_predictions
from fsn_plugin.protocol.figures import figure_collector
from fsn_plugin.protocol.harness import run_comparison
from fsn_plugin.protocol.manifest import Manifest
from fsn_plugin.protocol.samples import SampleSet, dev_scenes, split_reader, train_folders
from fsn_plugin.protocol.training import Convergence, fit, load_trained, outcome, stage_seed
from fsn_plugin.strategies.fsn import Labels, label_scores
from fsn_plugin.strategies.paper import PaperProtocol
from fsn_plugin.types import Prediction, move_batch


def run_protocol(engine: Engine, config: dict, quiet: bool) -> Path | None:
    """Run (or finish) the protocol of ``config`` on this rank of ``engine``; the run folder on rank 0."""
    protocol = Protocol(config, quiet=quiet, engine=engine)
    try:
        protocol.run()
    finally:
        for logger in protocol.loggers:  # flushes and closes their writers (TensorBoard's runs a thread)
            logger.finalize("success")
    return protocol.run_dir if engine.is_main else None


class Protocol:
    """One run of the protocol for a resolved config (see :func:`fsn_plugin.config.load_config`)."""

    def __init__(self, config: dict, quiet: bool = False, engine: Engine | None = None) -> None:
        self._setup(config, quiet, Path(config["output"]["root"]) / config["name"], engine or Engine())
        self.read_only = False  # a finished run reopened for evaluation trains nothing
        self._check_data_paths()
        self.loggers = self._loggers() if self.engine.is_main else []
        with self.engine.main_first() as main:
            if main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                self.manifest = Manifest(self.run_dir, config)
        if not self.engine.is_main:  # reads the manifest rank 0 wrote; never writes
            self.manifest = Manifest(self.run_dir, config, writer=False)

    @classmethod
    def finished(cls, run_dir: Path, quiet: bool = False, device: str | None = None) -> Protocol:
        """A finished run reopened from its manifest (its own config; the train split need not exist)."""
        manifest = Manifest.existing(Path(run_dir))
        config = copy.deepcopy(manifest.data["config"])
        config["device"] = device or config["device"]
        protocol = cls.__new__(cls)
        protocol._setup(config, quiet, Path(run_dir), Engine())
        protocol.manifest, protocol.read_only = manifest, True
        return protocol

    def _setup(self, config: dict, quiet: bool, run_dir: Path, engine: Engine) -> None:
        self.cfg, self.quiet = config, quiet
        train = {**DEFAULTS["train"], **config["train"]}  # a finished run's config may predate a key
        self.engine = Engine(engine.fabric, accumulate=train["accumulate"])
        self.manager = AdapterManager(config["adapter"], required=RETROFIT_HOOKS + PROTOCOL_HOOKS,
                                      stage=config.get("backbone_stage"))
        defaults = self.manager.hook.fsn_model_options()
        unknown = sorted(set(config["model"]) - set(defaults))
        if unknown:
            raise ConfigError(f"config: unknown key 'model.{unknown[0]}' for adapter {config['adapter']!r} "
                              f"(its options: {', '.join(sorted(defaults))})")
        self.options = {**defaults, **config["model"], "future_steps": config["horizons"]["future"]}
        try:  # the stage is checked against the adapter's spec of a model built here, before any data is read
            adapter_spec(self.manager, self.manager.hook.fsn_build_model(options=self.options,
                                                                      horizon=config["horizons"]["future"]))
        except PluginError as error:
            raise ConfigError(f"config: backbone_stage: {error}") from None
        self.device = engine.device or torch.device(config["device"])
        self.dtype = precision_dtype(train["precision"])
        self.F = config["horizons"]["future"]
        self.seed = config["seed"]
        self.seeds = config["seeds"] or [config["seed"]]
        self.run_dir = run_dir
        self.ckpt = self.run_dir / "checkpoints"
        self.memo: dict[tuple, Any] = {}  # what a stage derives once per run (an encoder's latents of a split)
        self.paper = PaperProtocol(self)

    # ------------------------------------------------------------------ helpers

    def to_device(self, batch):
        """A backbone batch on this run's device (its floating-point tensors cast under ``train.precision: 64``)."""
        return move_batch(batch, self.device, self.dtype)

    def log(self, message: str) -> None:
        if not self.quiet and self.engine.is_main:
            print(message, flush=True)

    def _loggers(self) -> list:
        """Lightning's loggers of ``train.loggers``, writing under ``<run>/logs/<logger>/version_<i>``: each
        process start its own version (0 first, 1 for the first resume, ...), so a resumed run keeps what the
        interrupted one logged."""
        from lightning.fabric.loggers import CSVLogger, TensorBoardLogger

        made = []
        for name in self.cfg["train"]["loggers"]:
            if name == "tensorboard":
                try:
                    made.append(TensorBoardLogger(self.run_dir / "logs", name="tensorboard"))
                except ModuleNotFoundError as error:
                    raise ConfigError(f"config: train.loggers: tensorboard needs the tensorboard or tensorboardX "
                                      f"package ({error}); pip install tensorboardX") from None
            else:
                made.append(CSVLogger(self.run_dir / "logs", name="csv"))
        return made

    def _check_data_paths(self) -> None:
        data = self.cfg["data"]
        maps = ("map_dir",) if needs_map_dir(data["format"]) else ()
        for key in ("train", "val") + maps:
            if not data[key]:
                raise ConfigError(f"config: 'data.{key}' is not set")
        for key, folder in [("train", f) for f in train_folders(self.cfg)] + [("val", data["val"])] + \
                [(key, data[key]) for key in maps]:
            if not Path(folder).is_dir():
                raise ConfigError(f"config: data.{key}: {folder} is not a directory")
        val = Path(data["val"]).resolve()
        for folder in train_folders(self.cfg):
            if Path(folder).resolve() == val:
                raise ConfigError(f"config: data.train holds {folder}, the reported split data.val: the dev split "
                                  "carved from it would select on the reported split")
        if len(set(map(str, train_folders(self.cfg)))) != len(train_folders(self.cfg)):
            raise ConfigError(f"config: data.train names a folder twice: {train_folders(self.cfg)}")

    def run_stage(self, name: str, work: Callable[[], dict | None], everyone: bool = False) -> None:
        """Run ``work`` unless the manifest says ``name`` is done; record its time and status.

        Under N processes ``work`` runs on rank 0 (``everyone``: on every rank, a data-parallel
        training) while the others wait; every rank records the stage, rank 0 alone writes it.
        """
        if self.manifest.done(name):
            return
        if self.read_only:
            raise ConfigError(f"{self.run_dir}: stage {name!r} has not run here (a run of an older version or "
                              "an unfinished one); finish it with fsn run first")
        if self.engine.is_main:
            print(f"== {name}", flush=True)  # one line per stage, under --quiet too
        began = time.perf_counter()
        self.manifest.start(name)
        with self.engine.main_first() as main:
            info = (work() if everyone or main else None) or {}
        self.manifest.finish(name, seconds=round(time.perf_counter() - began, 1), **info)

    def loader(self, samples: SampleSet, batch_size: int, shuffle_seed: int | None = None,
                labels: Labels | None = None) -> DataLoader:
        """Batches ``(backbone batch, labels [N] or None, sample indices)``, in order; with a seed, this
        rank's slices of the epoch's shuffled global batches (:class:`~fsn_plugin.protocol.engine.ShardedBatches`)."""
        collate_samples = self.manager.hook.fsn_collate

        def collate(items):
            index = [i for i, _ in items]
            batch = collate_samples(samples=[s for _, s in items])
            return batch, torch.cat([labels[i] for i in index]) if labels is not None else None, index

        workers = self.cfg["train"]["num_workers"]
        if shuffle_seed is None:
            return DataLoader(samples, batch_size=batch_size, collate_fn=collate, num_workers=workers)
        return DataLoader(samples, batch_sampler=self.engine.batches(len(samples), batch_size, shuffle_seed),
                          generator=torch.Generator().manual_seed(shuffle_seed), collate_fn=collate,
                          num_workers=workers)

    def fit_stage(self, name: str, modules: list[torch.nn.Module], step: Callable, batches: Callable, epochs: int,
                  lr: float, grad_clip: float | None, select: Callable[[], float], seed: int | None = None,
                  module: torch.nn.Module | None = None, distributed: bool = True,
                  prepare: Callable[[], None] | None = None, after_backward: Callable[[dict], None] | None = None) -> None:
        """Train (or resume, or load) stage ``name`` (see :func:`~fsn_plugin.protocol.training.fit`) up to
        ``epochs`` under the convergence rule on ``select`` (:meth:`dev_minfde`); data parallel over the
        engine's ranks unless ``distributed`` is False (rank 0 alone: the APM's); ``prepare()`` runs first
        when the stage trains. The manifest records the stage's dev curve, stopping and kept epochs."""
        path = self.ckpt / f"{name}.pt"

        def work():
            if prepare is not None:
                prepare()
            history = fit(name, modules, step, batches, epochs=epochs, lr=lr,
                          weight_decay=self.cfg["train"]["weight_decay"], grad_clip=grad_clip, checkpoint=path,
                          seed=self.seed if seed is None else seed, select=select, rule=Convergence.of(self.cfg),
                          module=module, engine=self.engine if distributed else Engine(), loggers=self.loggers,
                          progress=not self.quiet and self.engine.is_main, log=self.log,
                          on_epoch=lambda e, record: self.manifest.progress(name, epochs_done=e + 1),
                          after_backward=after_backward)
            return {"checkpoint": str(path.relative_to(self.run_dir)), "final": history[-1], "budget": epochs,
                    **outcome(history)}

        self.run_stage(name, work, everyone=distributed)
        load_trained(modules, path)
        for module in modules:
            module.eval()

    # ------------------------------------------------------------------ stages

    def stage_data(self) -> None:
        data = self.cfg["data"]
        cache = Path(data["cache"]) if data["cache"] else self.run_dir / "cache"

        def work():
            reader = split_reader(self.cfg, data["format"], data["map_dir"])
            listed = {"train": [f for folder in train_folders(self.cfg) for f in reader.files(folder)],
                      "val": reader.files(data["val"])}
            listed = {split: files[: data[f"max_{split}"]] if data[f"max_{split}"] else files
                      for split, files in listed.items()}
            shared = sorted({f.resolve() for f in listed["val"]} & {f.resolve() for f in listed["train"]})
            if shared:
                raise ConfigError(f"config: data.val and data.train both hold {shared[0]} ({len(shared)} shared "
                                  "files): the reported split must not be trained or selected on")
            records = {}
            for split, files in listed.items():
                summary = prepare(reader, files, cache / split, workers=data["workers"], lenient=data["lenient"],
                                  progress=not self.quiet, log=self.log)
                records[split] = {"read": summary.read, "kept": summary.kept, "skipped": dict(summary.skipped)}
            return {"records": records, "dev_scenes": int(self._carve(SceneCache(cache / "train")).sum())}

        self.run_stage("data", work)
        scenes = SceneCache(cache / "train")
        held = self._carve(scenes)
        self.train = self._samples(scenes.subset(np.flatnonzero(~held).tolist()))
        self.dev = self._samples(scenes.subset(np.flatnonzero(held).tolist()))
        self.val = self._samples(SceneCache(cache / "val"))
        self.log(f"train {len(self.train)} scenes, dev {len(self.dev)} (held out for stopping), val {len(self.val)}")

    def _carve(self, scenes: SceneCache) -> np.ndarray:
        """[scenes] bool: the train cache's scenes of the dev split (:func:`dev_scenes`)."""
        fraction = self.cfg["converge"]["dev_fraction"]
        keys = []
        for i in range(len(scenes)):
            scene = scenes[i]
            keys.append(str(scene.extra.get("group", scene.scene_id)))
        held = dev_scenes(keys, fraction)
        if not held.any() or held.all():
            raise ConfigError(f"config: converge.dev_fraction {fraction} carves {int(held.sum())} of the "
                              f"{len(scenes)} train scenes into the dev split: both parts need scenes (more train "
                              "data, or another fraction)")
        return held

    def _samples(self, scenes: SceneCache) -> SampleSet:
        transform = lambda scene: self.manager.hook.fsn_transform(scene=scene, options=self.options)  # noqa: E731
        return SampleSet(scenes, transform, self.cfg["data"]["in_memory"], not self.quiet)

    def eval_batches(self, samples: SampleSet, shard: bool = False):
        """Evaluation batches of ``samples`` in order, on the device: ``(batch, sample indices)``; with
        ``shard``, those of this rank's block of the samples only."""
        size = self.cfg["eval"]["batch_size"]
        loader = self.loader(samples, size) if not shard else \
            self.loader(torch.utils.data.Subset(samples, self.engine.block(len(samples), size)), size)
        for batch, _, index in loader:
            yield self.to_device(batch), index

    def dev_minfde(self, view: BackboneView, predict: Callable[[Any], dict[int, Prediction]], horizons: list[int],
                   distributed: bool = True) -> Callable[[], float]:
        """A stage's selection metric: the mean over ``horizons`` h of the dev split's focal minFDE at h (m)
        of ``predict(batch) -> {h: prediction}``, ``view`` giving the targets. Under N processes each rank
        scores its block of the dev split and the sums are added over ranks (unless ``distributed`` is
        False: a stage of rank 0 alone), so every rank gets the same value."""
        def metric() -> float:
            sums = torch.zeros(len(horizons), 2, dtype=torch.float64, device=self.device)
            for batch, _ in self.eval_batches(self.dev, shard=distributed):
                target, by_horizon = view.targets(batch), predict(batch)
                for row, h in enumerate(horizons):
                    fde = agent_errors(by_horizon[h].traj, target.future, [h], target.valid)["minFDE"][target.eval_mask, 0]
                    fde = fde[torch.isfinite(fde)]
                    sums[row] += torch.stack([fde.sum(), fde.new_tensor(float(len(fde)))])
            if distributed:
                sums = self.engine.all_sum(sums)
            if (sums[:, 1] == 0).any():
                raise ConfigError(f"the dev split ({len(self.dev)} scenes) has no scored agent at some horizon of "
                                  f"{horizons}: set a larger converge.dev_fraction or give more train data")
            return float((sums[:, 0] / sums[:, 1]).mean())
        return metric

    def finetune_batches(self, seed: int, labels: Labels | None = None) -> Callable:
        """The fine-tuning schedule's batches per epoch: the same data order for IR+ft and every FSN model
        of one seed."""
        return lambda e: self.loader(self.train, self.cfg["train"]["batch_size"], stage_seed(seed, "finetune", e),
                                      labels)

    # ------------------------------------------------------------------ evaluation

    def _evaluate_into(self, models: dict, samples: SampleSet, labels: dict[str, Labels], out_dir: Path) -> None:
        """Evaluate every model on ``samples``: ``per_agent.npz`` and the scene figures (``figures.json``)."""
        figures: list = []
        collect = figure_collector(samples, self.paper.figure_models(models), figures, self.cfg["output"]["scene_figures"],
                                   self.paper.figure_labels(labels))
        columns = evaluate(self.paper.rows(models), self.eval_batches(samples, shard=True), self.paper.targets(models),
                           self.paper.horizons, {s: labels[s] for s in label_scores(self.cfg)}, collect,
                           joint=eval_metrics(self.cfg) == "joint", groups=sample_groups(samples.scenes))
        columns = self.gathered(columns)
        if self.engine.world > 1:
            figures = [figure for part in self.engine.gather(figures) for figure in part][: self.cfg["output"]["scene_figures"]]
        if self.engine.is_main:
            write_columns(out_dir / "per_agent.npz", columns)
            atomic_write_json(out_dir / "figures.json", figures)

    def gathered(self, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Evaluation columns of every rank's block of the samples, joined in order (on every rank)."""
        if self.engine.world == 1:
            return columns
        parts = self.engine.gather(columns)
        keys = max((part.keys() for part in parts), key=len)  # a rank with an empty block has no batch columns
        return {key: columns["horizons"] if key == "horizons" else
                np.concatenate([part[key] for part in parts if key in part]) for key in keys}

    def _report(self, models: dict, out_dir: Path, split: str, name: str, manifest: Manifest | None) -> dict:
        """``results.json`` and the tables and figures from ``per_agent.npz`` (recomputed on every call, so
        the tables always follow the per-agent file)."""
        from fsn_plugin.protocol import report
        from fsn_plugin.protocol.html_report import write_report

        figures = out_dir / "figures.json"
        if not figures.exists():  # an earlier version kept them in results.json
            figures = out_dir / "results.json"
        figures = json.loads(figures.read_text())
        results = self.paper.results(models, read_columns(out_dir / "per_agent.npz"), split)
        results["figures"] = figures["figures"] if isinstance(figures, dict) else figures
        atomic_write_json(out_dir / "results.json", results)
        atomic_write_json(out_dir / "gate.json", results["gate"])
        results = report.load_results(out_dir / "results.json")
        report.write_all(results, name, out_dir, self.cfg["output"]["plots"], manifest, log=self.log)
        write_report(self.run_dir, out_dir)
        return results

    def run(self) -> dict | None:
        """Run (or finish) every stage; return the results also written to ``results.json`` (rank 0;
        None on the other ranks of a data-parallel run)."""
        with default_dtype(self.dtype):  # models are built in the run's dtype
            return self._run_stages()

    def _run_stages(self) -> dict | None:
        if self.cfg["strategies"]:
            return run_comparison(self)
        self.stage_data()
        models = self.paper.build()
        labels = self.paper.val_labels(models)
        self.run_stage("eval", lambda: self._evaluate_into(models, self.val, labels, self.run_dir), everyone=True)
        if not self.engine.is_main:
            return None
        return self._report(models, self.run_dir, "val", self.cfg["name"], self.manifest)

    def evaluate_split(self, data: Path, map_dir: Path | None, data_format: str, name: str, test: bool = False,
                       lenient: bool | None = None) -> Path:
        """``fsn eval``: every model of this finished run on another split, into ``<run>/eval-<name>/``.

        With ``test`` (a split without futures) no metric can be computed: it writes every FSN model's
        adaptive predictions in the city frame instead (:func:`~fsn_plugin.protocol.export.write_predictions`). ``lenient`` skips and
        counts the split's bad records (False: stops at the first; None: as the run's ``data.lenient``); a
        split that cannot be read leaves no ``eval-<name>`` folder behind where there was none.
        """
        lenient = self.cfg["data"]["lenient"] if lenient is None else lenient
        with default_dtype(self.dtype):
            return self._evaluate_split(data, map_dir, data_format, name, test, lenient)

    def _evaluate_split(self, data: Path, map_dir: Path | None, data_format: str, name: str, test: bool,
                        lenient: bool) -> Path:
        unfinished = [stage for stage, entry in self.manifest.data["stages"].items() if entry.get("status") != "done"]
        if unfinished or not self.manifest.done("eval"):
            raise ConfigError(f"{self.run_dir}: the run is not finished (stage {(unfinished or ['eval'])[0]}); "
                              "finish it with fsn run first")
        if needs_map_dir(data_format) and map_dir is None:
            raise ConfigError(f"fsn eval: {data_format} needs --map-dir")
        for label, path in (("--data", data), ("--map-dir", map_dir)):
            if path is not None and not Path(path).is_dir():
                raise ConfigError(f"fsn eval: {label} {path} is not a directory")
        out_dir = self.run_dir / f"eval-{name}"
        options = {"with_future": False} if test and data_format == "argoverse1" else {}
        reader = split_reader(self.cfg, data_format, map_dir, **options)
        existed = out_dir.exists()
        try:
            summary = prepare(reader, reader.files(str(data)), out_dir / "cache", workers=self.cfg["data"]["workers"],
                              lenient=lenient, progress=not self.quiet, log=self.log)
        except BaseException:
            if not existed:  # this call made it: nothing in it was there before
                shutil.rmtree(out_dir, ignore_errors=True)
            raise
        self.log(f"{name}: read {summary.read}, kept {summary.kept}, skipped {dict(summary.skipped)}")
        samples = self._samples(SceneCache(out_dir / "cache"))
        models = self.paper.build()
        if test:
            write_predictions(self.paper.adaptive(models), self.eval_batches(samples), self.paper.targets(models),
                              samples, self.F, out_dir / "predictions.npz", self.log)
            return out_dir
        self._evaluate_into(models, samples, self.paper.labels_of(samples, models), out_dir)
        self._report(models, out_dir, name, f"{self.cfg['name']}, {name}", None)
        return out_dir
