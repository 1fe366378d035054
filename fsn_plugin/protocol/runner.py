"""The paper's protocol as resumable stages (method.md, "The paper's protocol").

    data              scene caches of the train and val splits; the dev split is carved from the train scenes
    ir                the backbone trained once at F (IR; also IT at F, which is the same procedure)
    it<f>             the backbone trained at each other fixed horizon f of ``horizons.it`` (IT)
    label_bank        (``labels.source: bank``) one sub-decoder per horizon trained on the frozen IR encoder
    labels            horizon labels of every train and val agent, per score, from IT, IR or bank predictions
    apm_<score>       the pre-trained APM: trained on the frozen IR encoder's latents
    irft_s<seed>      IR+ft, the control: the IR model fine-tuned with FSN's schedule and its own loss only
    fsn_<train>_s<seed> FSN (the IR model + bank + APM) trained, one per Table 2 variant (score x KL)
    apm_<variant>_s<seed> the variant's APM, refit on its final frozen encoder (``apm.refit``)
    eval              per-agent errors of every model on the val split (per_agent.npz), Table 1, Table 2

Seeds: IR, IT, the labels and the pre-trained APMs train once (``seed``; with ``base_seeds`` IR also
under every other seed s of ``seeds``, stage ``ir_s<s>``, and seed s's models start from it). IR+ft and Table 1's FSN (the
main score with KL) repeat under each of ``seeds``; the other Table 2 rows under ``ablation.seeds``.
Under one seed IR+ft and every FSN model see the train split in the same order.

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

from fsn_plugin.baselines import constant_velocity
from fsn_plugin.config import DEFAULTS, ConfigError, eval_metrics
from fsn_plugin.data.cache import SceneCache, prepare
from fsn_plugin.horizons import round_up
from fsn_plugin.io import atomic_torch_save, atomic_write_json, load_checkpoint
from fsn_plugin.metrics import agent_errors
from fsn_plugin.nn import APMHead
from fsn_plugin.plugins import PROTOCOL_HOOKS, RETROFIT_HOOKS, AdapterManager, PluginError, get_score
from fsn_plugin.protocol.engine import Engine, default_dtype, precision_dtype
from fsn_plugin.protocol.evaluate import Evaluated, evaluate, read_columns, sample_groups, write_columns
from fsn_plugin.protocol.figures import figure_collector, scene_frame
from fsn_plugin.protocol.gate import control_minus_base, focal_minfde, gate
from fsn_plugin.protocol.harness import run_comparison
from fsn_plugin.protocol.manifest import Manifest
from fsn_plugin.protocol.samples import SampleSet, dev_scenes, split_reader, train_folders
from fsn_plugin.protocol.submission import write_submissions
from fsn_plugin.protocol.training import Convergence, fit, load_trained, outcome, stage_seed
from fsn_plugin.backbone import BackboneView, adapter_spec
from fsn_plugin.retrofit import FlexiSteps, FSNModel
from fsn_plugin.score.scores import horizon_labels, horizon_scores
from fsn_plugin.types import Prediction, move_batch

Labels = list[torch.Tensor]  # one [n_i] long tensor per sample: label horizon per agent, -1 for none


def variant_name(score: str, kl: bool) -> str:
    return f"{score}_{'kl' if kl else 'nokl'}"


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
        self.ablation_seeds = config["ablation"]["seeds"] or self.seeds
        self.run_dir = run_dir
        self.ckpt = self.run_dir / "checkpoints"
        self._latents_of: dict[tuple[int, str], torch.Tensor] = {}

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
        for key in ("train", "val", "map_dir"):
            if not data[key]:
                raise ConfigError(f"config: 'data.{key}' is not set")
        for key, folder in [("train", f) for f in train_folders(self.cfg)] + [("val", data["val"]),
                                                                              ("map_dir", data["map_dir"])]:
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

    def _loader(self, samples: SampleSet, batch_size: int, shuffle_seed: int | None = None,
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

    def stage_backbone(self, name: str, horizon: int, seed: int | None = None) -> BackboneView:
        """The backbone trained at ``horizon`` with its own loss under ``seed`` (default ``seed``): the IR
        model, one IT model, or (``base_seeds``) the IR model of another seed."""
        seed = self.seed if seed is None else seed
        torch.manual_seed(stage_seed(seed, name))
        view = BackboneView(self.manager.hook.fsn_build_model(options=self.options, horizon=horizon).to(self.device),
                            self.manager)
        train = self.cfg["train"]

        def step(item, forward):
            return view.training_loss(self.to_device(item[0]), horizon, forward=forward,
                                      reduce=self.engine.reduce())

        self.fit_stage(name, [view.model], step,
                       lambda e: self._loader(self.train, train["batch_size"], stage_seed(seed, name, e)),
                       train["epochs"], train["lr"], train["grad_clip"], self.backbone_minfde(view, horizon), seed=seed,
                       module=view.train_module, prepare=self.backbone_training(view, horizon))
        return view

    def backbone_training(self, view: BackboneView, horizon: int,
                          prepare: Callable[[], None] | None = None) -> Callable[[], None]:
        """``prepare`` of a stage that trains ``view``'s backbone at ``horizon``: at a multi-stage backbone's
        decoder stage what follows the decoder is frozen first (found on a train batch, on every rank),
        then ``prepare()``."""
        def run() -> None:
            if view.at_decoder:
                batch = next(iter(self._loader(self.train, self.cfg["train"]["batch_size"])))[0]
                view.freeze_unreached(self.to_device(batch), horizon)
            if prepare is not None:
                prepare()
        return run

    def stage_base(self, seed: int, ir: BackboneView) -> BackboneView:
        """The base model ``seed``'s control and models start from: ``ir`` (the IR model), or with
        ``base_seeds`` the IR model trained under ``seed`` (stage ``ir_s<seed>``; ``ir`` itself for ``seed``)."""
        if not self.cfg.get("base_seeds") or seed == self.seed:
            return ir
        return self.stage_backbone(f"ir_s{seed}", self.F, seed=seed)

    def backbone_minfde(self, view: BackboneView, horizon: int) -> Callable[[], float]:
        """The selection metric of a backbone trained at ``horizon``: its dev minFDE at ``horizon``."""
        return self.dev_minfde(view, lambda batch: {horizon: view.backbone_prediction(batch)}, [horizon])

    def bank_minfde(self, fsn: FlexiSteps) -> Callable[[], float]:
        """The selection metric of FSN and the label bank: the mean over ``horizons.labels`` (the horizons the
        APM chooses from) of each sub-decoder's dev minFDE at its horizon."""
        horizons = self.cfg["horizons"]["labels"]

        def predict(batch):
            latent, call = fsn.backbone.encode(batch)
            return {h: fsn.decode(batch, latent, call, h).prediction for h in horizons}
        return self.dev_minfde(fsn.backbone, predict, horizons)

    def eval_batches(self, samples: SampleSet, shard: bool = False):
        """Evaluation batches of ``samples`` in order, on the device: ``(batch, sample indices)``; with
        ``shard``, those of this rank's block of the samples only."""
        size = self.cfg["eval"]["batch_size"]
        loader = self._loader(samples, size) if not shard else \
            self._loader(torch.utils.data.Subset(samples, self.engine.block(len(samples), size)), size)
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

    def label_predictions(self, it: dict[int, BackboneView], ir: BackboneView,
                           bank: FSNModel | None) -> Callable[[object], dict[int, Prediction]]:
        """``predict(batch) -> {f: prediction scored at label horizon f}`` for ``labels.source``.

        ``it``: the IT model of the smallest IT horizon >= f (cut to f); ``ir``: the IR model cut to f;
        ``bank``: the label bank's sub-decoder for f on the frozen IR encoder.
        """
        horizons, source = self.cfg["horizons"]["labels"], self.cfg["labels"]["source"]
        if source == "bank":
            def from_bank(batch):
                latent, call = bank.fsn.backbone.encode(batch)
                return {f: bank.fsn.decode(batch, latent, call, f).prediction for f in horizons}
            return from_bank
        models = {f: ir if source == "ir" else it[int(round_up(torch.tensor([f]), sorted(it))[0])] for f in horizons}

        def from_backbones(batch):
            runs = {id(m): m.backbone_prediction(batch) for m in models.values()}
            return {f: runs[id(m)] for f, m in models.items()}
        return from_backbones

    def _label_split(self, samples: SampleSet, predict: Callable, targets: Callable) -> tuple[dict[str, Labels], Labels]:
        """Every agent's label per score (Eq. 8) and whether its ground truth covers all F steps, per sample.

        Each prediction is scored with its own mode probabilities (``labels.reduction: top1``); all
        horizons of a batch are scored in one call (one Fréchet kernel launch). Under N processes each rank
        labels its block of the samples and every rank gets all of them.
        """
        horizons, cfg = self.cfg["horizons"]["labels"], self.cfg["labels"]
        scores = self._scores()
        per_score = {score: [None] * len(samples) for score in scores}
        full: Labels = [None] * len(samples)
        for batch, index in self.eval_batches(samples, shard=True):
            target = targets(batch)
            pred = predict(batch)
            trajs, probs = {f: pred[f].traj for f in horizons}, {f: pred[f].probs for f in horizons}
            sizes = torch.bincount(target.scene.cpu(), minlength=len(index)).tolist()
            for i, part in zip(index, target.valid.all(1).cpu().split(sizes)):
                full[i] = part
            for score in scores:
                q = horizon_scores(trajs, target.future, horizons, gt_mask=target.valid, score=get_score(score),
                                   reduction=cfg["reduction"], probs=probs, scene=target.scene)
                for i, part in zip(index, horizon_labels(q, horizons).cpu().split(sizes)):
                    per_score[score][i] = part
        if self.engine.world > 1:
            mine = self.engine.block(len(samples), self.cfg["eval"]["batch_size"])
            full = self.engine.gather_blocks(full[mine.start: mine.stop])
            per_score = {score: self.engine.gather_blocks(part[mine.start: mine.stop]) for score, part in per_score.items()}
        return per_score, full

    def _scores(self) -> list[str]:
        return sorted(set(self.cfg["ablation"]["scores"]) | {self.cfg["labels"]["score"]})

    def stage_label_bank(self, ir: BackboneView) -> FSNModel:
        """``labels.source: bank``: one sub-decoder per horizon trained on the frozen IR encoder (own loss)."""
        cfg, train = self.cfg["fsn"], self.cfg["train"]
        torch.manual_seed(stage_seed(self.seed, "label_bank"))
        bank = self._flexisteps(ir)
        bank.backbone.requires_grad_(False)

        def step(item, forward):
            return forward(self.to_device(item[0]), labels=None, mode="loss", route="all", lambda_kl=0.0,
                           temperature=cfg["temperature"], reduce=self.engine.reduce())

        self.fit_stage("label_bank", [bank.backbone, bank.fsn], step,
                       lambda e: self._loader(self.train, train["batch_size"], stage_seed(self.seed, "label_bank", e)),
                       cfg["epochs"], cfg["lr"] or train["lr"], train["grad_clip"], self.bank_minfde(bank.fsn), module=bank)
        return bank

    def stage_labels(self, predict: Callable, targets: Callable, name: str = "labels") -> dict[str, dict[str, Labels]]:
        """``labels[score][split]`` (split: train, dev, val): every agent's best horizon (Eq. 8) for each score of the ablation, from
        the predictions of ``predict`` (:meth:`label_predictions`);
        ``labels["full_future"][split]``: whether each agent's ground truth covers all F steps.

        Predictions are scored batch by batch and never kept; the manifest records the label histograms
        split into full-future and censored agents (a track that ends early bounds its label from above).
        """
        from fsn_plugin.protocol.summary import label_split

        path = self.run_dir / f"{name}.pt"
        horizons, scores = self.cfg["horizons"]["labels"], self._scores()

        @torch.no_grad()
        def work():
            saved, histogram = {}, {}
            for split, samples in (("train", self.train), ("dev", self.dev), ("val", self.val)):
                per_score, full = self._label_split(samples, predict, targets)
                saved[f"sizes/{split}"] = torch.tensor([len(t) for t in full])
                saved[f"full_future/{split}"] = torch.cat(full)
                for score in scores:
                    saved[f"{score}/{split}"] = torch.cat(per_score[score])
                    histogram[f"{score}/{split}"] = label_split(saved[f"{score}/{split}"].numpy(),
                                                                saved[f"full_future/{split}"].numpy(), horizons)
            if self.engine.is_main:
                atomic_torch_save(saved, path)
            return {"source": self.cfg["labels"]["source"], "histogram": histogram}

        self.run_stage(name, work, everyone=True)  # sharded by sample over the ranks
        saved = load_checkpoint(path)
        return {key: {split: list(saved[f"{key}/{split}"].split(saved[f"sizes/{split}"].tolist()))
                      for split in ("train", "dev", "val")} for key in [*scores, "full_future"]}

    def _flexisteps(self, ir: BackboneView) -> FSNModel:
        """A fresh FSN model: a copy of the IR backbone with an APM and a bank attached; the bank is a copy
        of the trained decoder per horizon when ``fsn.warm_start`` (else freshly initialised).

        The copy's own decoder is frozen: the bank replaces it, so it would get no gradient.
        """
        model = copy.deepcopy(ir.model)
        fsn = FlexiSteps(model, self.manager, self.cfg["horizons"]["labels"], self.cfg["horizons"]["bank"],
                         apm_hidden=self.cfg["apm"]["hidden"]).to(self.device)
        if self.cfg["fsn"]["warm_start"]:
            fsn.warm_start_bank()
        return FSNModel(model, fsn)

    def stage_apm(self, name: str, view: BackboneView, apm: APMHead, labels: dict[str, Labels],
                  seed: int | None = None) -> None:
        """Train ``apm`` on the frozen latents of ``view``'s encoder over the train split (Eqs. 11-14);
        ``labels[split]`` for ``train`` and ``dev``, where its own loss is the selection metric."""
        cfg = self.cfg["apm"]
        data = {}

        def latents(split):  # encoded only when this stage trains, once per encoder and split
            if split not in data:
                data[split] = (self._latents(view, split), torch.cat(labels[split]).to(self.device))
            return data[split]

        def batches(epoch):
            generator = torch.Generator().manual_seed(stage_seed(self.seed if seed is None else seed, name, epoch))
            return DataLoader(torch.utils.data.TensorDataset(*latents("train")), batch_size=cfg["batch_size"],
                              shuffle=True, generator=generator)

        def dev_loss() -> float:
            latent, label = latents("dev")
            return float(apm.loss(apm(latent), label)["total"])

        self.fit_stage(name, [apm], lambda b, forward: apm.loss(forward(b[0]), b[1]), batches, cfg["epochs"], cfg["lr"],
                       None, dev_loss, seed=seed, distributed=False)

    @torch.no_grad()
    def _latents(self, view: BackboneView, split: str) -> torch.Tensor:
        """[N, D] latents of every agent of ``split`` (``train`` or ``dev``) under ``view``'s (frozen,
        eval-mode) encoder."""
        key = (id(view.model), split)
        if key not in self._latents_of:
            view.model.eval()
            samples = self.train if split == "train" else self.dev
            self._latents_of[key] = torch.cat([view.encode(batch)[0] for batch, _ in self.eval_batches(samples)])
        return self._latents_of[key]

    def finetune_batches(self, seed: int, labels: Labels | None = None) -> Callable:
        """The fine-tuning schedule's batches per epoch: the same data order for IR+ft and every FSN model
        of one seed."""
        return lambda e: self._loader(self.train, self.cfg["train"]["batch_size"], stage_seed(seed, "finetune", e),
                                      labels)

    def finetune_lr(self) -> float:
        return self.cfg["fsn"]["lr"] or self.cfg["train"]["lr"]

    def stage_irft(self, ir: BackboneView, seed: int) -> BackboneView:
        """IR+ft, the equal-compute control: the IR model trained further with exactly FSN's schedule
        (epochs, lr, data order of ``seed``) and the backbone's own loss at F only."""
        name = f"irft_s{seed}"
        torch.manual_seed(stage_seed(seed, name))
        view = BackboneView(copy.deepcopy(ir.model), self.manager)

        def step(item, forward):
            return view.training_loss(self.to_device(item[0]), self.F, forward=forward,
                                      reduce=self.engine.reduce())

        self.fit_stage(name, [view.model], step, self.finetune_batches(seed), self.cfg["fsn"]["epochs"],
                       self.finetune_lr(), self.cfg["train"]["grad_clip"], self.backbone_minfde(view, self.F), seed=seed,
                       module=view.train_module, prepare=self.backbone_training(view, self.F))
        return view

    def apm_labels(self, labels: dict[str, dict[str, Labels]], score: str) -> dict[str, Labels]:
        """The APM's labels of ``score`` on the train and dev splits (of :meth:`stage_labels`' ``labels``):
        censored agents' labels dropped (-1) when ``labels.full_future_only``."""
        kept = {}
        for split in ("train", "dev"):
            by_sample, full = labels[score][split], labels["full_future"][split]
            kept[split] = [torch.where(f, label, -1) for label, f in zip(by_sample, full)] \
                if self.cfg["labels"]["full_future_only"] else by_sample
        return kept

    def stage_fsn(self, name: str, seed: int, ir: BackboneView, pretrained_apm: APMHead, labels: Labels,
                  lambda_kl: float, epochs: int | None = None) -> FlexiSteps:
        """FSN trained from the IR model: encoder and bank with the backbone's loss and ``lambda_kl`` KL, for
        ``epochs`` (default ``fsn.epochs``)."""
        cfg = self.cfg["fsn"]
        torch.manual_seed(stage_seed(seed, name))
        fsn_model = self._flexisteps(ir)
        model, fsn = fsn_model.backbone, fsn_model.fsn
        fsn.apm.load_state_dict(pretrained_apm.state_dict())
        options = {"route": cfg["route"], "lambda_kl": lambda_kl, "temperature": cfg["temperature"]}

        def prepare():  # the APM is pre-trained (it only routes agents when fsn.route is "apm"); the first
            # step's batches tell which of the backbone's parameters FSN's objective reaches (not those after the decoder)
            first = iter(self.finetune_batches(seed, labels)(0))
            probes = [(self.to_device(b), y.to(self.device)) for b, y, _ in (next(first) for _ in range(self.engine.accumulate))]
            fsn_model.prepare_training(probes=probes, **options)

        def step(item, forward):
            batch, batch_labels, _ = item
            return forward(self.to_device(batch), labels=batch_labels.to(self.device), mode="loss",
                           reduce=self.engine.reduce(), **options)

        self.fit_stage(name, [model, fsn], step, self.finetune_batches(seed, labels), epochs or cfg["epochs"], self.finetune_lr(),
                       self.cfg["train"]["grad_clip"], self.bank_minfde(fsn), seed=seed, module=fsn_model, prepare=prepare)
        fsn.apm.requires_grad_(True)
        return fsn

    # ------------------------------------------------------------------ the models of the protocol

    def variant_seeds(self, score: str, kl: bool) -> list[int]:
        """The seeds a Table 2 row repeats under: ``seeds`` for Table 1's FSN (the main score with KL),
        ``ablation.seeds`` for the other rows."""
        return self.seeds if (score, kl) == (self.cfg["labels"]["score"], True) else self.ablation_seeds

    def build(self) -> dict:
        """Train (or load) every model: ``ir``, ``bases`` {seed: the IR model its control and models start
        from}, ``it`` {f: view}, ``irft`` {seed: view}, ``variants`` {variant:
        {"score", "kl", "fsn" {seed: FlexiSteps}, "apm" {seed: APMHead}}}, ``labels``, ``label_predictions``."""
        ir = self.stage_backbone("ir", self.F)
        it = {f: ir if f == self.F else self.stage_backbone(f"it{f}", f)
              for f in sorted(set(self.cfg["horizons"]["it"]) | {self.F})}  # IT at F is the IR training
        bank = self.stage_label_bank(ir) if self.cfg["labels"]["source"] == "bank" else None
        label_predictions = self.label_predictions(it, ir, bank)
        labels = self.stage_labels(label_predictions, ir.targets)
        main_score = self.cfg["labels"]["score"]
        apm_labels = {s: self.apm_labels(labels, s) for s in self._scores()}
        pretrained = {}
        for score in self._scores():
            torch.manual_seed(stage_seed(self.seed, f"apm_{score}"))
            apm = APMHead(ir.spec.latent_dim, self.cfg["horizons"]["labels"], hidden=self.cfg["apm"]["hidden"])
            self.stage_apm(f"apm_{score}", ir, apm.to(self.device), apm_labels[score])
            pretrained[score] = apm
        bases = {seed: self.stage_base(seed, ir) for seed in self.seeds}
        irft = {seed: self.stage_irft(bases[seed], seed) for seed in self.seeds}
        plan = [(main_score, True)] + [(s, kl) for s in self.cfg["ablation"]["scores"]
                                       for kl in self.cfg["ablation"]["kl"] if (s, kl) != (main_score, True)]
        trained: dict[tuple[str, int], FlexiSteps] = {}
        variants: dict[str, dict] = {}
        for score, kl in plan:
            variant = variant_name(score, kl)
            # with every agent through every sub-decoder and no KL, labels do not enter FSN training: one model
            # (per seed) serves the KL-off row of every score
            shares = not kl and self.cfg["fsn"]["route"] == "all"
            base = "fsn_nokl" if shares else f"fsn_{variant}"
            entry = variants[variant] = {"score": score, "kl": kl, "fsn": {}, "apm": {}}
            for seed in self.variant_seeds(score, kl):
                if (base, seed) not in trained:
                    trained[base, seed] = self.stage_fsn(f"{base}_s{seed}", seed, bases[seed], pretrained[score],
                                                         labels[score]["train"],
                                                         self.cfg["fsn"]["lambda_kl"] if kl else 0.0)
                fsn = entry["fsn"][seed] = trained[base, seed]
                apm = pretrained[score]
                if self.cfg["apm"]["refit"]:
                    apm = copy.deepcopy(pretrained[score])
                    self.stage_apm(f"apm_{variant}_s{seed}", fsn.backbone, apm, apm_labels[score], seed=seed)
                entry["apm"][seed] = apm
        return {"ir": ir, "bases": bases, "it": it, "irft": irft, "variants": variants, "labels": labels,
                "label_predictions": label_predictions}

    # ------------------------------------------------------------------ evaluation

    def _evaluated(self, models: dict) -> list[Evaluated]:
        """Every Table 1 and Table 2 model as :class:`Evaluated` (CV, IT, IR, IR+ft and FSN per seed)."""
        horizons = self.eval_horizons
        it = models["it"]
        it_of = {h: int(round_up(torch.tensor([h]), sorted(it))[0]) for h in horizons}

        def backbone(view):
            return lambda batch: ([(view.backbone_prediction(batch), horizons)], None)

        def it_rows(batch):
            return [(it[f].backbone_prediction(batch), [h for h in horizons if it_of[h] == f])
                    for f in sorted(set(it_of.values()))], None

        def fsn_rows(fsn: FlexiSteps, apm: APMHead):
            def predict(batch):
                latent, call = fsn.backbone.encode(batch)
                fixed = [(fsn.decode(batch, latent, call, h).prediction, [h]) for h in horizons]
                chosen = apm.predict(latent)
                return fixed, (fsn.decode(batch, latent, call, chosen).prediction, chosen)
            return predict

        rows = [Evaluated("IT", it_rows)]
        rows += [Evaluated(f"IR/s{seed}", backbone(view)) for seed, view in models["bases"].items()] \
            if self.cfg.get("base_seeds") else [Evaluated("IR", backbone(models["ir"]))]
        rows.append(self.cv_row(models["ir"], horizons))
        rows += [Evaluated(f"IR+ft/s{seed}", backbone(view)) for seed, view in models["irft"].items()]
        for variant, entry in models["variants"].items():
            rows += [Evaluated(f"FSN/{variant}/s{seed}", fsn_rows(fsn, entry["apm"][seed]))
                     for seed, fsn in entry["fsn"].items()]
        return rows

    def cv_row(self, view: BackboneView, horizons: list[int]) -> Evaluated:
        """The constant-velocity reference (``eval.cv_window``) scored at ``horizons``, ``view`` giving the
        targets (an adapter without histories in its targets gets no CV predictions)."""
        def cv(batch):
            target = view.targets(batch)
            if target.history is None:
                return [], None
            traj = constant_velocity(target.history, target.history_valid, self.F, self.cfg["eval"]["cv_window"])
            one = torch.zeros(len(traj), 1, device=traj.device)
            return [(Prediction(traj, one, torch.full((len(traj),), self.F, device=traj.device)), horizons)], None
        return Evaluated("CV", cv)

    @property
    def eval_horizons(self) -> list[int]:
        return sorted(set(self.cfg["horizons"]["table"]) | set(self.cfg["horizons"]["labels"]))

    def _meta(self, models: dict, split: str) -> dict:
        main = variant_name(self.cfg["labels"]["score"], True)
        window = self.cfg["eval"]["cv_window"]
        it = sorted(models["it"])
        table1 = [["IT", "IT"]] if it != [self.F] else []  # IT at F alone is the IR model: no row of its own
        table1 += [["IR", "IR"], ["IR+ft", "IR+ft"], ["FSN", f"FSN/{main}"],
                   [f"CV (mean velocity, last {window} observations)", "CV"]]
        return {"adapter": self.cfg["adapter"], "split": split, "table1": table1, "control": "IR+ft",
                "control_label": "IR+ft", "main": main,
                "variants": {v: {"score": e["score"], "kl": e["kl"], "model": f"FSN/{v}", "seeds": sorted(e["fsn"])}
                             for v, e in models["variants"].items()},
                "miss_threshold_m": self.cfg["eval"]["miss_threshold_m"], "future": self.F,
                "table_horizons": self.cfg["horizons"]["table"], "label_horizons": self.cfg["horizons"]["labels"],
                "labels_source": self.cfg["labels"]["source"], "cv_window": window,
                "it_model_of": {h: int(round_up(torch.tensor([h]), it)[0]) for h in self.cfg["horizons"]["table"]},
                "seeds": self.seeds, "ablation_seeds": self.ablation_seeds, "metrics": eval_metrics(self.cfg)}

    def _evaluate_into(self, models: dict, samples: SampleSet, labels: dict[str, Labels], out_dir: Path) -> None:
        """Evaluate every model on ``samples``: ``per_agent.npz`` and the scene figures (``figures.json``)."""
        main = variant_name(self.cfg["labels"]["score"], True)
        figures: list = []
        collect = figure_collector(samples, f"FSN/{main}/s{min(models['variants'][main]['fsn'])}", figures,
                                   self.cfg["output"]["scene_figures"])
        columns = evaluate(self._evaluated(models), self.eval_batches(samples, shard=True), models["ir"].targets,
                           self.eval_horizons, {s: labels[s] for s in self._scores()}, collect,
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
        from fsn_plugin.protocol.summary import summarize

        meta = self._meta(models, split)
        stages = self.manifest.data["stages"]
        histogram = stages["labels"]["histogram"]
        figures = out_dir / "figures.json"
        if not figures.exists():  # an earlier version kept them in results.json
            figures = out_dir / "results.json"
        figures = json.loads(figures.read_text())
        columns = read_columns(out_dir / "per_agent.npz")
        convergence = gate("IR", "IR+ft", focal_minfde(columns, "IR", self.F),
                           focal_minfde(columns, "CV", self.F) if "minFDE/CV" in columns else None,
                           control_minus_base(columns, "IR+ft", "IR"), self.F, stages["ir"],
                           stages["data"].get("dev_scenes"))
        results = {"meta": meta, "summary": summarize(columns, meta), "gate": convergence,
                   "figures": figures["figures"] if isinstance(figures, dict) else figures,
                   "labels_train": {s: histogram[f"{s}/train"] for s in self._scores()}}
        atomic_write_json(out_dir / "results.json", results)
        atomic_write_json(out_dir / "gate.json", convergence)
        results = report.load_results(out_dir / "results.json")
        report.write_all(results, name, out_dir, self.cfg["output"]["plots"], manifest, log=self.log)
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
        models = self.build()
        val_labels = {key: value["val"] for key, value in models["labels"].items()}
        self.run_stage("eval", lambda: self._evaluate_into(models, self.val, val_labels, self.run_dir), everyone=True)
        if not self.engine.is_main:
            return None
        return self._report(models, self.run_dir, "val", self.cfg["name"], self.manifest)

    def evaluate_split(self, data: Path, map_dir: Path, data_format: str, name: str, test: bool = False,
                       lenient: bool | None = None) -> Path:
        """``fsn eval``: every model of this finished run on another split, into ``<run>/eval-<name>/``.

        With ``test`` (a split without futures) no metric can be computed: it writes every FSN model's
        adaptive predictions in the city frame instead (:meth:`_write_predictions`). ``lenient`` skips and
        counts the split's bad records (False: stops at the first; None: as the run's ``data.lenient``); a
        split that cannot be read leaves no ``eval-<name>`` folder behind where there was none.
        """
        lenient = self.cfg["data"]["lenient"] if lenient is None else lenient
        with default_dtype(self.dtype):
            return self._evaluate_split(data, map_dir, data_format, name, test, lenient)

    def _evaluate_split(self, data: Path, map_dir: Path, data_format: str, name: str, test: bool,
                        lenient: bool) -> Path:
        unfinished = [stage for stage, entry in self.manifest.data["stages"].items() if entry.get("status") != "done"]
        if unfinished or not self.manifest.done("eval"):
            raise ConfigError(f"{self.run_dir}: the run is not finished (stage {(unfinished or ['eval'])[0]}); "
                              "finish it with fsn run first")
        for label, path in (("--data", data), ("--map-dir", map_dir)):
            if not Path(path).is_dir():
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
        models = self.build()
        if test:
            self._write_predictions(models, samples, out_dir / "predictions.npz")
            return out_dir
        per_score, full = self._label_split(samples, models["label_predictions"], models["ir"].targets)
        self._evaluate_into(models, samples, per_score | {"full_future": full}, out_dir)
        self._report(models, out_dir, name, f"{self.cfg['name']}, {name}", None)
        return out_dir

    @torch.no_grad()
    def _write_predictions(self, models: dict, samples: SampleSet, path: Path) -> None:
        """``predictions.npz``: each FSN model's adaptive prediction of every agent, in the city frame.

        Columns (one row per agent, in split order): ``sample``, ``agent``, ``focal``, ``scene_id`` (str),
        ``frame_known`` (False where the scene's frame could not be recovered: its trajectories are NaN),
        ``track`` (the agent's track in the scene, by its last observed position; -1 where not found),
        and per model ``FSN/<variant>/s<seed>``: ``traj/<model>`` [agents, K, F, 2] city-frame positions (m;
        NaN after the chosen horizon), ``probs/<model>`` [agents, K], ``chosen/<model>`` [agents] (steps).
        """
        parts: dict[str, list] = {}
        keep = lambda name, value: parts.setdefault(name, []).append(value)  # noqa: E731
        unknown = 0
        for batch, index in self.eval_batches(samples):
            target = models["ir"].targets(batch)
            sizes = torch.bincount(target.scene.cpu(), minlength=len(index)).tolist()
            frames = []
            for n, i in enumerate(index):
                scene, rows = samples.scenes[i], torch.nonzero(target.scene == n).squeeze(1)
                frame = scene_frame(scene, target, rows)
                unknown += frame is None
                frames += [frame] * sizes[n]
                keep("scene_id", np.array([scene.scene_id] * sizes[n]))
                keep("track", self._tracks(scene, target, rows, frame))
            keep("sample", np.repeat(np.asarray(index), sizes))
            keep("agent", np.concatenate([np.arange(k) for k in sizes]))
            keep("focal", target.eval_mask.cpu().numpy())
            keep("frame_known", np.array([f is not None for f in frames]))
            for variant, entry in models["variants"].items():
                for seed, fsn in entry["fsn"].items():
                    latent, call = fsn.backbone.encode(batch)
                    chosen = entry["apm"][seed].predict(latent)
                    pred = fsn.decode(batch, latent, call, chosen).prediction
                    traj = pred.traj[:, :, : self.F].cpu().double().numpy()
                    world = np.stack([f.to_world(t) if f is not None else np.full_like(t, np.nan)
                                      for f, t in zip(frames, traj)])
                    key = f"FSN/{variant}/s{seed}"
                    keep(f"traj/{key}", world.astype(np.float32))
                    keep(f"probs/{key}", pred.probs.cpu().numpy())
                    keep(f"chosen/{key}", chosen.cpu().numpy())
        columns = {name: np.concatenate(values) for name, values in parts.items()}
        write_columns(path, columns)
        self.log(f"predictions of {len(samples)} scenes written to {path}"
                 + (f"; {unknown} scenes without a recoverable frame (NaN trajectories)" if unknown else ""))
        if samples.scenes[0].dataset == "interaction":
            for written in write_submissions(columns, samples.scenes, path.parent):
                self.log(f"submission (INTERACTION challenge format): {written}")

    @staticmethod
    def _tracks(scene, target, rows: torch.Tensor, frame: RigidFrame | None, tol_m: float = 0.05) -> np.ndarray:
        """[rows] each batch row's track in ``scene``: the one last observed within ``tol_m`` of the row's last
        observed position carried to the city frame (-1: no frame, no such track, or more than one)."""
        out = np.full(len(rows), -1, dtype=np.int64)
        if frame is None:
            return out
        history = target.history[rows].cpu().double().numpy()
        history[~target.history_valid[rows].cpu().numpy()] = float("nan")
        now = scene.positions[:, scene.num_observed - 1]  # [m, 2]
        for n, last in enumerate(frame.to_world(history[:, -1])):
            close = np.flatnonzero(np.linalg.norm(now - last, axis=1) < tol_m)
            if len(close) == 1:
                out[n] = close[0]
        return out
