"""The paper's protocol as one composition of the baselines' and FSN's stages (method.md, "The paper's
protocol"): IR, IT, the labels, the pre-trained APMs, IR+ft and FSN per Table 2 variant and seed, and the
rows of Table 1 and Table 2 they are read as. The runner (:class:`~fsn_plugin.protocol.runner.Protocol`)
runs the stages and evaluates the rows; it knows no method by name. The stages:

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
"""
from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import numpy as np
import torch

from fsn_plugin.config import eval_metrics
from fsn_plugin.horizons import round_up
from fsn_plugin.nn import APMHead
from fsn_plugin.protocol.evaluate import Evaluated
from fsn_plugin.protocol.gate import control_minus_base, focal_minfde, gate
from fsn_plugin.protocol.summary import summarize
from fsn_plugin.protocol.training import stage_seed
from fsn_plugin.retrofit import FlexiSteps
from fsn_plugin.strategies.baselines import base_model, cv_row, train_backbone, train_control
from fsn_plugin.strategies.fsn import (
    Labels, apm_labels, label_predictions, label_scores, split_labels, train_apm, train_fsn, train_label_bank,
    train_labels, variant_name)

if TYPE_CHECKING:
    from fsn_plugin.protocol.samples import SampleSet
    from fsn_plugin.protocol.runner import Protocol


class PaperProtocol:
    """The paper's models and rows on one ``run``.

    ``build()`` trains (or loads) every model into a dict: ``ir``, ``bases`` {seed: the IR model its
    control and models start from}, ``it`` {f: view}, ``irft`` {seed: view}, ``variants`` {variant:
    {"score", "kl", "fsn" {seed: FlexiSteps}, "apm" {seed: APMHead}}}, ``labels``, ``label_predictions``.
    """

    def __init__(self, run: Protocol) -> None:
        self.run, self.cfg = run, run.cfg
        self.main = variant_name(self.cfg["labels"]["score"], True)  # Table 1's FSN
        self.ablation_seeds = self.cfg["ablation"]["seeds"] or run.seeds  # Table 2's other rows

    @property
    def horizons(self) -> list[int]:
        """Every horizon a row is scored at: Table 1's and the APM's."""
        return sorted(set(self.cfg["horizons"]["table"]) | set(self.cfg["horizons"]["labels"]))

    def variant_seeds(self, score: str, kl: bool) -> list[int]:
        """The seeds a Table 2 row repeats under: ``seeds`` for Table 1's FSN (the main score with KL),
        ``ablation.seeds`` for the other rows."""
        return self.run.seeds if (score, kl) == (self.cfg["labels"]["score"], True) else self.ablation_seeds

    def build(self) -> dict:
        run, cfg = self.run, self.cfg
        ir = train_backbone(run, "ir", run.F)
        it = {f: ir if f == run.F else train_backbone(run, f"it{f}", f)
              for f in sorted(set(cfg["horizons"]["it"]) | {run.F})}  # IT at F is the IR training
        bank = train_label_bank(run, ir) if cfg["labels"]["source"] == "bank" else None
        predictions = label_predictions(run, it, ir, bank)
        labels = train_labels(run, predictions, ir.targets)
        main_score = cfg["labels"]["score"]
        for_apm = {s: apm_labels(cfg, labels, s) for s in label_scores(cfg)}
        pretrained = {}
        for score in label_scores(cfg):
            torch.manual_seed(stage_seed(run.seed, f"apm_{score}"))
            apm = APMHead(ir.spec.latent_dim, cfg["horizons"]["labels"], hidden=cfg["apm"]["hidden"])
            train_apm(run, f"apm_{score}", ir, apm.to(run.device), for_apm[score])
            pretrained[score] = apm
        bases = {seed: base_model(run, seed, ir) for seed in run.seeds}
        irft = {seed: train_control(run, bases[seed], seed) for seed in run.seeds}
        plan = [(main_score, True)] + [(s, kl) for s in cfg["ablation"]["scores"]
                                       for kl in cfg["ablation"]["kl"] if (s, kl) != (main_score, True)]
        trained: dict[tuple[str, int], FlexiSteps] = {}
        variants: dict[str, dict] = {}
        for score, kl in plan:
            variant = variant_name(score, kl)
            # with every agent through every sub-decoder and no KL, labels do not enter FSN training: one model
            # (per seed) serves the KL-off row of every score
            shares = not kl and cfg["fsn"]["route"] == "all"
            base = "fsn_nokl" if shares else f"fsn_{variant}"
            entry = variants[variant] = {"score": score, "kl": kl, "fsn": {}, "apm": {}}
            for seed in self.variant_seeds(score, kl):
                if (base, seed) not in trained:
                    trained[base, seed] = train_fsn(run, f"{base}_s{seed}", seed, bases[seed], pretrained[score],
                                                    labels[score]["train"], cfg["fsn"]["lambda_kl"] if kl else 0.0)
                fsn = entry["fsn"][seed] = trained[base, seed]
                apm = pretrained[score]
                if cfg["apm"]["refit"]:
                    apm = copy.deepcopy(pretrained[score])
                    train_apm(run, f"apm_{variant}_s{seed}", fsn.backbone, apm, for_apm[score], seed=seed)
                entry["apm"][seed] = apm
        return {"ir": ir, "bases": bases, "it": it, "irft": irft, "variants": variants, "labels": labels,
                "label_predictions": predictions}

    # ------------------------------------------------------------------ reading the models

    @staticmethod
    def targets(models: dict):
        """``targets(batch)``: the ground truth every row is scored against (the IR model's)."""
        return models["ir"].targets

    @staticmethod
    def val_labels(models: dict) -> dict[str, Labels]:
        """The val split's labels per score, and ``full_future``, as the ``labels`` stage computed them."""
        return {key: value["val"] for key, value in models["labels"].items()}

    def labels_of(self, samples: SampleSet, models: dict) -> dict[str, Labels]:
        """The labels of another split's agents per score, and ``full_future``, from the run's label source."""
        per_score, full = split_labels(self.run, samples, models["label_predictions"], models["ir"].targets)
        return per_score | {"full_future": full}

    def adaptive(self, models: dict) -> dict[str, tuple[FlexiSteps, APMHead]]:
        """Every FSN model with its APM, by row name ``FSN/<variant>/s<seed>`` (the ones that choose horizons)."""
        return {f"FSN/{variant}/s{seed}": (fsn, entry["apm"][seed])
                for variant, entry in models["variants"].items() for seed, fsn in entry["fsn"].items()}

    def figure_models(self, models: dict) -> dict[str, str]:
        """The rows the scene figures draw, by label: IR, IR+ft and Table 1's FSN, each under its first seed."""
        base = f"IR/s{min(models['bases'])}" if self.cfg.get("base_seeds") else "IR"
        return {"IR": base, "IR+ft": f"IR+ft/s{min(models['irft'])}",
                "FSN": f"FSN/{self.main}/s{min(models['variants'][self.main]['fsn'])}"}

    def figure_labels(self, labels: dict[str, Labels]) -> Labels | None:
        """The labels the scene figures show: Table 1's score's (None where the split has none)."""
        return labels.get(self.cfg["labels"]["score"])

    def rows(self, models: dict) -> list[Evaluated]:
        """Every Table 1 and Table 2 model as :class:`Evaluated` (IT, IR, CV, IR+ft and FSN per seed)."""
        horizons, it = self.horizons, models["it"]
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
        rows.append(cv_row(self.run, models["ir"], horizons))
        rows += [Evaluated(f"IR+ft/s{seed}", backbone(view)) for seed, view in models["irft"].items()]
        rows += [Evaluated(name, fsn_rows(fsn, apm)) for name, (fsn, apm) in self.adaptive(models).items()]
        return rows

    def meta(self, models: dict, split: str) -> dict:
        """What the tables are built from: their rows, the control, the variants and the run's settings."""
        run, cfg = self.run, self.cfg
        window = cfg["eval"]["cv_window"]
        it = sorted(models["it"])
        table1 = [["IT", "IT"]] if it != [run.F] else []  # IT at F alone is the IR model: no row of its own
        table1 += [["IR", "IR"], ["IR+ft", "IR+ft"], ["FSN", f"FSN/{self.main}"],
                   [f"CV (mean velocity, last {window} observations)", "CV"]]
        return {"adapter": cfg["adapter"], "split": split, "table1": table1, "control": "IR+ft",
                "control_label": "IR+ft", "main": self.main,
                "variants": {v: {"score": e["score"], "kl": e["kl"], "model": f"FSN/{v}", "seeds": sorted(e["fsn"])}
                             for v, e in models["variants"].items()},
                "miss_threshold_m": cfg["eval"]["miss_threshold_m"], "future": run.F,
                "table_horizons": cfg["horizons"]["table"], "label_horizons": cfg["horizons"]["labels"],
                "labels_source": cfg["labels"]["source"], "cv_window": window,
                "it_model_of": {h: int(round_up(torch.tensor([h]), it)[0]) for h in cfg["horizons"]["table"]},
                "seeds": run.seeds, "ablation_seeds": self.ablation_seeds, "metrics": eval_metrics(cfg),
                "format": cfg["data"]["format"]}

    def results(self, models: dict, columns: dict[str, np.ndarray], split: str) -> dict:
        """``results.json``'s content but the figures: meta, the tables' summary, the convergence gate (IR
        against its control IR+ft) and the train labels' histograms."""
        run, stages = self.run, self.run.manifest.data["stages"]
        meta = self.meta(models, split)
        verdict = gate("IR", "IR+ft", focal_minfde(columns, "IR", run.F),
                       focal_minfde(columns, "CV", run.F) if "minFDE/CV" in columns else None,
                       control_minus_base(columns, "IR+ft", "IR"), run.F, stages["ir"],
                       stages["data"].get("dev_scenes"))
        histogram = stages["labels"]["histogram"]
        return {"meta": meta, "summary": summarize(columns, meta), "gate": verdict,
                "labels_train": {s: histogram[f"{s}/train"] for s in label_scores(self.cfg)}}
