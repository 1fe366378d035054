"""The paper's protocol as resumable stages (method.md, "The paper's protocol").

    data              scene caches of the train and val splits
    ir                the backbone trained once at F (IR; also IT at F, which is the same procedure)
    it<f>             the backbone trained at each other fixed horizon f of ``horizons.it`` (IT)
    labels            horizon labels of every train and val agent, per score, from IT (or IR) predictions
    apm_<score>       the pre-trained APM: trained on the frozen IR encoder's latents
    fsn_<variant>     FSN (the IR model + bank + APM) trained, one per Table 2 variant (score x KL)
    apm_<variant>_<s> the variant's APM, refit on its final frozen encoder, plugged in for inference
    eval              Table 1, Table 2 and the adaptive-mode metrics on the val split

Each stage records its status in ``manifest.json``; a rerun of the same command skips finished stages
and resumes an interrupted training from its last epoch checkpoint, so it ends with the same numbers.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from fsn_plugin.baselines import constant_velocity
from fsn_plugin.config import ConfigError
from fsn_plugin.data.cache import SceneCache, make_reader, prepare
from fsn_plugin.horizons import round_up
from fsn_plugin.io import atomic_torch_save, atomic_write_json, load_checkpoint
from fsn_plugin.metrics import AdaptiveMetrics, DisplacementMetrics
from fsn_plugin.nn import APMHead
from fsn_plugin.plugins import PROTOCOL_HOOKS, RETROFIT_HOOKS, AdapterManager
from fsn_plugin.protocol.manifest import Manifest
from fsn_plugin.protocol.training import fit, load_trained, stage_seed
from fsn_plugin.backbone import BackboneView
from fsn_plugin.retrofit import FlexiSteps, FSNModel
from fsn_plugin.score.scores import horizon_labels, horizon_scores
from fsn_plugin.types import move_batch

Labels = list[torch.Tensor]  # one [n_i] long tensor per sample: label horizon per agent, -1 for none


class SampleSet(Dataset):
    """The backbone samples of one split: ``set[i] = (i, sample)``.

    ``in_memory`` transforms every scene once up front (small splits); otherwise each sample is
    transformed from the scene cache when it is asked for (in the DataLoader's workers).
    """

    def __init__(self, scenes: SceneCache, transform: Callable, in_memory: bool, progress: bool) -> None:
        self.scenes, self.transform = scenes, transform
        self.samples = [transform(scenes[i]) for i in tqdm(range(len(scenes)), desc=f"transform {scenes.cache_dir.name}",
                                                           disable=not progress, leave=False)] if in_memory else None

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int):
        return index, self.samples[index] if self.samples is not None else self.transform(self.scenes[index])


def variant_name(score: str, kl: bool) -> str:
    return f"{score}_{'kl' if kl else 'nokl'}"


class Protocol:
    """One run of the protocol for a resolved config (see :func:`fsn_plugin.config.load_config`)."""

    def __init__(self, config: dict, quiet: bool = False) -> None:
        self.cfg, self.quiet = config, quiet
        self.manager = AdapterManager(config["adapter"], required=RETROFIT_HOOKS + PROTOCOL_HOOKS)
        defaults = self.manager.hook.fsn_model_options()
        unknown = sorted(set(config["model"]) - set(defaults))
        if unknown:
            raise ConfigError(f"config: unknown key 'model.{unknown[0]}' for adapter {config['adapter']!r} "
                              f"(its options: {', '.join(sorted(defaults))})")
        self.options = {**defaults, **config["model"], "future_steps": config["horizons"]["future"]}
        self.device = torch.device(config["device"])
        self.F = config["horizons"]["future"]
        self.seed = config["seed"]
        self.run_dir = Path(config["output"]["root"]) / config["name"]
        self.ckpt = self.run_dir / "checkpoints"
        self._check_data_paths()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.manifest = Manifest(self.run_dir, config)
        self._latents: dict[int, torch.Tensor] = {}

    # ------------------------------------------------------------------ helpers

    def log(self, message: str) -> None:
        if not self.quiet:
            print(message, flush=True)

    def _check_data_paths(self) -> None:
        data = self.cfg["data"]
        for key in ("train", "val", "map_dir"):
            if not data[key]:
                raise ConfigError(f"config: 'data.{key}' is not set")
            if not Path(data[key]).is_dir():
                raise ConfigError(f"config: data.{key}: {data[key]} is not a directory")

    def _stage(self, name: str, work: Callable[[], dict | None]) -> None:
        """Run ``work`` unless the manifest says ``name`` is done; record its time and status."""
        if self.manifest.done(name):
            return
        self.log(f"== {name}")
        began = time.perf_counter()
        self.manifest.start(name)
        info = work() or {}
        self.manifest.finish(name, seconds=round(time.perf_counter() - began, 1), **info)

    def _loader(self, samples: SampleSet, batch_size: int, shuffle_seed: int | None = None,
                labels: Labels | None = None) -> DataLoader:
        """Batches ``(backbone batch, labels [N] or None, sample indices)``, shuffled if a seed is given."""
        collate_samples = self.manager.hook.fsn_collate

        def collate(items):
            index = [i for i, _ in items]
            batch = collate_samples(samples=[s for _, s in items])
            return batch, torch.cat([labels[i] for i in index]) if labels is not None else None, index

        generator = torch.Generator().manual_seed(shuffle_seed) if shuffle_seed is not None else None
        return DataLoader(samples, batch_size=batch_size, shuffle=shuffle_seed is not None, generator=generator,
                          collate_fn=collate, num_workers=self.cfg["train"]["num_workers"])

    def _fit(self, name: str, modules: list[torch.nn.Module], step: Callable, batches: Callable, epochs: int,
             lr: float, grad_clip: float | None) -> None:
        path = self.ckpt / f"{name}.pt"

        def work():
            history = fit(name, modules, step, batches, epochs=epochs, lr=lr,
                          weight_decay=self.cfg["train"]["weight_decay"], grad_clip=grad_clip, checkpoint=path,
                          seed=self.seed, progress=not self.quiet, log=self.log,
                          on_epoch=lambda e, record: self.manifest.progress(name, epochs_done=e + 1))
            return {"checkpoint": str(path.relative_to(self.run_dir)), "final": history[-1]}

        self._stage(name, work)
        load_trained(modules, path)
        for module in modules:
            module.eval()

    # ------------------------------------------------------------------ stages

    def stage_data(self) -> None:
        data = self.cfg["data"]
        cache = Path(data["cache"]) if data["cache"] else self.run_dir / "cache"

        def work():
            reader = make_reader(data["format"], map_dir=data["map_dir"], radius_m=data["radius_m"])
            records = {}
            for split in ("train", "val"):
                files = reader.files(data[split])
                files = files[: data[f"max_{split}"]] if data[f"max_{split}"] else files
                summary = prepare(reader, files, cache / split, workers=data["workers"], lenient=data["lenient"],
                                  progress=not self.quiet, log=self.log)
                records[split] = {"read": summary.read, "kept": summary.kept, "skipped": dict(summary.skipped)}
            return {"records": records}

        self._stage("data", work)
        transform = lambda scene: self.manager.hook.fsn_transform(scene=scene, options=self.options)  # noqa: E731
        self.train = SampleSet(SceneCache(cache / "train"), transform, data["in_memory"], not self.quiet)
        self.val = SampleSet(SceneCache(cache / "val"), transform, data["in_memory"], not self.quiet)

    def stage_backbone(self, name: str, horizon: int) -> BackboneView:
        """The backbone trained at ``horizon`` with its own loss: the IR model or one IT model."""
        torch.manual_seed(stage_seed(self.seed, name))
        view = BackboneView(self.manager.hook.fsn_build_model(options=self.options, horizon=horizon).to(self.device),
                            self.manager)
        train = self.cfg["train"]

        def step(item):
            return view.training_loss(move_batch(item[0], self.device), horizon)

        self._fit(name, [view.model], step,
                  lambda e: self._loader(self.train, train["batch_size"], stage_seed(self.seed, name, e)),
                  train["epochs"], train["lr"], train["grad_clip"])
        return view

    def _batches(self, samples: SampleSet):
        """Evaluation batches of ``samples`` in order, on the device: ``(batch, sample indices)``."""
        for batch, _, index in self._loader(samples, self.cfg["eval"]["batch_size"]):
            yield move_batch(batch, self.device), index

    def _label_sources(self, it: dict[int, BackboneView], ir: BackboneView) -> dict[int, BackboneView]:
        """The backbone whose prediction, cut to f, is scored at each label horizon f."""
        if self.cfg["labels"]["source"] == "ir":
            return {f: ir for f in self.cfg["horizons"]["labels"]}
        return {f: it[int(round_up(torch.tensor([f]), sorted(it))[0])] for f in self.cfg["horizons"]["labels"]}

    def stage_labels(self, it: dict[int, BackboneView], ir: BackboneView) -> dict[str, dict[str, Labels]]:
        """``labels[score][split]``: every agent's best horizon (Eq. 8) for each score of the ablation.

        With ``labels.source: it`` the prediction at horizon f comes from the IT model of the smallest IT
        horizon >= f (cut to f); with ``ir`` from the IR model cut to f (one Fréchet DP for all f).
        Predictions are scored batch by batch and never kept.
        """
        path = self.run_dir / "labels.pt"
        horizons, cfg = self.cfg["horizons"]["labels"], self.cfg["labels"]
        scores = sorted(set(self.cfg["ablation"]["scores"]) | {cfg["score"]})
        sources = self._label_sources(it, ir)

        @torch.no_grad()
        def work():
            saved, histogram = {}, {}
            for split, samples in (("train", self.train), ("val", self.val)):
                per_score = {score: [None] * len(samples) for score in scores}
                for batch, index in self._batches(samples):
                    target = ir.targets(batch)
                    runs = {id(a): a.backbone_prediction(batch) for a in sources.values()}
                    pred = {f: runs[id(a)] for f, a in sources.items()}
                    traj = pred[horizons[0]].traj if cfg["source"] == "ir" else {f: p.traj for f, p in pred.items()}
                    sizes = torch.bincount(target.scene.cpu(), minlength=len(index)).tolist()
                    for score in scores:
                        q = horizon_scores(traj, target.future, horizons, gt_mask=target.valid, score=score,
                                           reduction=cfg["reduction"], probs=pred[horizons[-1]].probs)
                        for i, part in zip(index, horizon_labels(q, horizons).cpu().split(sizes)):
                            per_score[score][i] = part
                for score in scores:
                    flat = torch.cat(per_score[score])
                    saved[f"{score}/{split}"] = flat
                    saved[f"sizes/{split}"] = torch.tensor([len(t) for t in per_score[score]])
                    histogram[f"{score}/{split}"] = {str(f): int((flat == f).sum()) for f in horizons} | \
                        {"none": int((flat < 0).sum())}
            atomic_torch_save(saved, path)
            return {"source": cfg["source"], "histogram": histogram}

        self._stage("labels", work)
        saved = load_checkpoint(path)
        return {score: {split: list(saved[f"{score}/{split}"].split(saved[f"sizes/{split}"].tolist()))
                        for split in ("train", "val")} for score in scores}

    def _flexisteps(self, ir: BackboneView) -> FSNModel:
        """A fresh FSN model: a copy of the IR backbone with an APM and a warm-started bank attached.

        The copy's own decoder is frozen: the bank replaces it, so it would get no gradient.
        """
        model = copy.deepcopy(ir.model)
        fsn = FlexiSteps(model, self.manager.adapter, self.cfg["horizons"]["labels"], self.cfg["horizons"]["bank"],
                         apm_hidden=self.cfg["apm"]["hidden"]).to(self.device)
        fsn.warm_start_bank()
        fsn.backbone.decoder.requires_grad_(False)
        return FSNModel(model, fsn)

    def stage_apm(self, name: str, view: BackboneView, apm: APMHead, labels: Labels) -> None:
        """Train ``apm`` on the frozen latents of ``view``'s encoder over the train split (Eqs. 11-14)."""
        cfg = self.cfg["apm"]
        dataset = None

        def batches(epoch):
            nonlocal dataset
            if dataset is None:  # encoded only when this stage trains, once per encoder
                dataset = torch.utils.data.TensorDataset(self._train_latents(view), torch.cat(labels).to(self.device))
            generator = torch.Generator().manual_seed(stage_seed(self.seed, name, epoch))
            return DataLoader(dataset, batch_size=cfg["batch_size"], shuffle=True, generator=generator)

        self._fit(name, [apm], lambda b: apm.loss(apm(b[0]), b[1]), batches, cfg["epochs"], cfg["lr"], None)

    @torch.no_grad()
    def _train_latents(self, view: BackboneView) -> torch.Tensor:
        """[N_train, D] latents of every train agent under ``view``'s (frozen, eval-mode) encoder."""
        key = id(view.model)
        if key not in self._latents:
            view.model.eval()
            self._latents[key] = torch.cat([view.encode(batch)[0] for batch, _ in self._batches(self.train)])
        return self._latents[key]

    def stage_fsn(self, name: str, ir: BackboneView, pretrained_apm: APMHead, labels: Labels,
                  lambda_kl: float) -> FlexiSteps:
        """FSN trained from the IR model: encoder and bank with the backbone's loss and ``lambda_kl`` KL."""
        cfg, train = self.cfg["fsn"], self.cfg["train"]
        torch.manual_seed(stage_seed(self.seed, name))
        fsn_model = self._flexisteps(ir)
        model, fsn = fsn_model.backbone, fsn_model.fsn
        fsn.apm.load_state_dict(pretrained_apm.state_dict())
        fsn.apm.requires_grad_(False)  # pre-trained; it only routes agents when fsn.route is "apm"

        def step(item):
            batch, batch_labels, _ = item
            return fsn_model(move_batch(batch, self.device), labels=batch_labels.to(self.device), mode="loss",
                             route=cfg["route"], lambda_kl=lambda_kl, temperature=cfg["temperature"])

        self._fit(name, [model, fsn], step,
                  lambda e: self._loader(self.train, train["batch_size"], stage_seed(self.seed, name, e), labels),
                  cfg["epochs"], cfg["lr"] or train["lr"], train["grad_clip"])
        fsn.apm.requires_grad_(True)
        return fsn

    # ------------------------------------------------------------------ evaluation

    @torch.no_grad()
    def evaluate(self, it: dict[int, BackboneView], ir: BackboneView, variants: dict[str, dict],
                 labels: dict[str, dict[str, Labels]]) -> dict:
        """Val metrics of every method; see :mod:`fsn_plugin.protocol.report` for the layout."""
        table, threshold = self.cfg["horizons"]["table"], self.cfg["eval"]["miss_threshold_m"]
        it_of = {h: int(round_up(torch.tensor([h]), sorted(it))[0]) for h in table}
        rows = {method: {h: DisplacementMetrics([h], threshold) for h in table} for method in ("IR", "IT", "CV")}
        for name in variants:
            rows[f"FSN/{name}"] = {h: DisplacementMetrics([h], threshold) for h in table}
        adaptive = {key: AdaptiveMetrics(threshold) for name, v in variants.items() for key in v["apms"]}
        apm_hits = {key: [0, 0] for key in adaptive}
        chosen = {key: [] for key in adaptive}
        figures = []
        for batch, index in self._batches(self.val):
            target = ir.targets(batch)
            own = {f: it[f].backbone_prediction(batch) for f in sorted(set(it_of.values()) | {self.F})}  # it[F] is IR
            cv = constant_velocity(target.history, target.history_valid, self.F) if target.history is not None else None
            for h in table:
                for method, pred in (("IR", own[self.F]), ("IT", own[it_of[h]])):
                    rows[method][h].update(pred.traj, target.future, target.valid, pred.probs, target.eval_mask)
                if cv is not None:
                    rows["CV"][h].update(cv, target.future, target.valid, None, target.eval_mask)
            for name, variant in variants.items():
                fsn = variant["fsn"]
                latent, call = fsn.backbone.encode(batch)
                for h in table:
                    out = fsn.decode(batch, latent, call, h)
                    pred = out.prediction
                    rows[f"FSN/{name}"][h].update(pred.traj, target.future, target.valid, pred.probs, target.eval_mask)
                for key, apm in variant["apms"].items():
                    horizon = apm.predict(latent)
                    out = fsn.decode(batch, latent, call, horizon)
                    pred = out.prediction
                    adaptive[key].update(pred.traj, target.future, target.valid, pred.probs, target.eval_mask, horizon)
                    if name == self.main_variant and len(figures) < self.cfg["output"]["scene_figures"]:
                        figures.append(self._figure_data(batch, out, target))
                    truth = torch.cat([labels[key.split(":")[1]]["val"][i] for i in index]).to(horizon.device)
                    known = truth > 0
                    apm_hits[key][0] += int((horizon[known] == truth[known]).sum())
                    apm_hits[key][1] += int(known.sum())
                    chosen[key].append(torch.stack([horizon[known].cpu(), truth[known].cpu()], 1))
        results = {"table1": {method: {h: m.compute()[h] for h, m in by_h.items()} for method, by_h in rows.items()},
                   "adaptive": {}, "it_model_of": it_of, "labels_source": self.cfg["labels"]["source"]}
        for key, metric in adaptive.items():
            hits, total = apm_hits[key]
            pairs = torch.cat(chosen[key]) if chosen[key] else torch.zeros(0, 2, dtype=torch.long)
            results["adaptive"][key] = metric.compute() | {
                "apm_accuracy": hits / total if total else None, "labelled_agents": total,
                "apm_horizons": pairs[:, 0].tolist(), "label_horizons": pairs[:, 1].tolist()}
        results["figures"] = figures
        return results

    def _figure_data(self, batch, out, target) -> dict:
        """The first scene of a batch: history, ground truth, the K modes and the chosen horizon per agent."""
        rows = torch.nonzero(target.scene == target.scene[0]).squeeze(1)
        pick = lambda t: None if t is None else t[rows].cpu().tolist()  # noqa: E731
        return {"history": pick(target.history), "history_valid": pick(target.history_valid),
                "future": pick(target.future), "valid": pick(target.valid), "traj": pick(out.prediction.traj),
                "probs": pick(out.prediction.probs), "horizon": pick(out.horizon), "focal": pick(target.eval_mask)}

    # ------------------------------------------------------------------ the whole protocol

    def run(self) -> dict:
        """Run (or finish) every stage; return the results also written to ``results.json``."""
        from fsn_plugin.protocol import report

        self.stage_data()
        ir = self.stage_backbone("ir", self.F)
        it = {f: ir if f == self.F else self.stage_backbone(f"it{f}", f)
              for f in sorted(set(self.cfg["horizons"]["it"]) | {self.F})}  # IT at F is the IR training
        labels = self.stage_labels(it, ir)
        main_score = self.cfg["labels"]["score"]
        scores = sorted(set(self.cfg["ablation"]["scores"]) | {main_score})
        pretrained = {}
        for score in scores:
            torch.manual_seed(stage_seed(self.seed, f"apm_{score}"))
            apm = APMHead(ir.spec.latent_dim, self.cfg["horizons"]["labels"], hidden=self.cfg["apm"]["hidden"])
            self.stage_apm(f"apm_{score}", ir, apm.to(self.device), labels[score]["train"])
            pretrained[score] = apm
        plan = [(main_score, True)] + [(s, kl) for s in self.cfg["ablation"]["scores"]
                                       for kl in self.cfg["ablation"]["kl"] if (s, kl) != (main_score, True)]
        self.main_variant = variant_name(main_score, True)
        variants: dict[str, dict] = {}
        for score, kl in plan:
            # with every agent through every sub-decoder and no KL, labels do not enter FSN training: one model
            # serves the KL-off row of every score
            shares = not kl and self.cfg["fsn"]["route"] == "all"
            train_name = "fsn_nokl" if shares else f"fsn_{variant_name(score, kl)}"
            trained = next((v["fsn"] for v in variants.values() if v["train_name"] == train_name), None)
            if trained is None:
                trained = self.stage_fsn(train_name, ir, pretrained[score], labels[score]["train"],
                                         self.cfg["fsn"]["lambda_kl"] if kl else 0.0)
            apm = copy.deepcopy(pretrained[score])
            self.stage_apm(f"apm_{variant_name(score, kl)}", trained.backbone, apm, labels[score]["train"])
            variants[variant_name(score, kl)] = {"fsn": trained, "train_name": train_name, "score": score, "kl": kl,
                                                 "apms": {f"{variant_name(score, kl)}:{score}": apm}}
        path = self.run_dir / "results.json"
        self._stage("eval", lambda: atomic_write_json(path, self.evaluate(it, ir, variants, labels)))
        results = report.load_results(path)
        report.write_all(results, self.cfg, self.run_dir, self.manifest, log=self.log)
        return results
