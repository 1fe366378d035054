"""Contract v2 on a two-stage model shaped like HPNet (adapters/fsn_example/two_stage.py): tokens reduced to
the latent, a decoder that attends across agents, probabilities, a post-processed output, its own warm start,
and two stages: rows from the proposals, or from a bank that covers the refinement too (fsn_decoder_call)."""
import copy
import dataclasses

import pytest
import torch

from fsn_example.plugin import to_scene_frame
from fsn_example.two_stage import TwoStageAdapter, TwoStageNet
from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.plugins import AdapterManager, PluginError
from fsn_plugin.types import DecoderCall
from fsn_plugin.retrofit import retrofit
from fsn_plugin.testing import AdapterCheckError, check_adapter

HORIZONS = (10, 20, 30)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return TwoStageNet(dim=32).eval()


def test_the_two_stage_adapter_passes_check_adapter(model, example_batch):
    check_adapter("example_two_stage", model, example_batch)


def test_a_cross_agent_decoder_declared_separable_is_caught(model, example_batch):
    class Separable(TwoStageAdapter):
        @hookimpl
        def fsn_spec(self, model, stage):
            return dataclasses.replace(TwoStageAdapter.fsn_spec(self, model, stage), agent_separable=True)

    with pytest.raises(AdapterCheckError, match="fsn_select_agents: the decoder on a selection"):
        check_adapter(Separable(), model, example_batch)


def test_at_propose_every_row_is_a_proposal(model, example_batch):
    fsn = retrofit(model, "example_two_stage", HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    with torch.no_grad():
        own = model(example_batch)
        baseline = fsn.fsn.backbone.backbone_prediction(example_batch)
        routed = torch.tensor(HORIZONS)[torch.arange(example_batch.num_nodes) % 3]
        mixed = fsn(example_batch, horizon=routed)
        fixed = {h: fsn(example_batch, horizon=h) for h in HORIZONS}
    theta, origin = example_batch.theta, example_batch.origin
    proposal = to_scene_frame(own["proposal"], theta, origin)
    torch.testing.assert_close(baseline.traj, proposal)  # the decoder's stage: IR's row is the proposal
    for h in HORIZONS:  # the warm-started sub-decoder for h reproduces the proposal's first h steps
        torch.testing.assert_close(fixed[h].prediction.traj[:, :, :h], proposal[:, :, :h], atol=1e-4, rtol=1e-4)
        rows = routed == h  # agents routed to h alone: the full call is run and their rows kept
        torch.testing.assert_close(mixed.prediction.traj[rows, :, :h], fixed[h].prediction.traj[rows, :, :h])
    torch.testing.assert_close(mixed.prediction.probs, own["probs"], atol=1e-5, rtol=1e-5)


REFINE = AdapterManager("example_two_stage", stage="refine")


def test_the_refine_stage_passes_check_adapter(model, example_batch):
    check_adapter(REFINE, model, example_batch)


def test_at_refine_every_row_is_refined_by_a_bank_that_covers_both_stages(model, example_batch):
    fsn = retrofit(model, REFINE, HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    with torch.no_grad():
        own = model(example_batch)
        baseline = fsn.fsn.backbone.backbone_prediction(example_batch)
        fixed = {h: fsn(example_batch, horizon=h) for h in HORIZONS}
    theta, origin = example_batch.theta, example_batch.origin
    refined = to_scene_frame(own["refined"], theta, origin)
    torch.testing.assert_close(baseline.traj, refined)
    torch.testing.assert_close(fixed[30].prediction.traj, refined, atol=1e-4, rtol=1e-4)  # at F: the model's
    for h in (10, 20):  # its own refinement over h steps, of a proposal whose first h steps are the backbone's
        group = fixed[h].groups[0].output
        torch.testing.assert_close(group["proposal"], own["proposal"][:, :, :h], atol=1e-4, rtol=1e-4)
        assert group["refined"].shape[2] == h and not torch.allclose(group["refined"], own["refined"][:, :, :h], atol=1e-3)


def test_check_adapter_names_fsn_decoder_call_when_it_is_missing_or_builds_a_wrong_call(model, example_batch):
    class Missing(TwoStageAdapter):
        fsn_decoder_call = None

    with pytest.raises(PluginError, match="captures are handed to the fsn_decoder_call hook"):
        check_adapter(AdapterManager(Missing(), stage="refine"), model, example_batch)

    class WrongContext(TwoStageAdapter):
        @hookimpl
        def fsn_decoder_call(self, model, batch, call, captured, stage):
            return DecoderCall(call.args, {"context": captured["context"][:, :5]})  # [N, 5], not [N, D]

    with pytest.raises(AdapterCheckError, match="fsn_decoder_call: a sub-decoder for F steps fails on the call"):
        check_adapter(AdapterManager(WrongContext(), stage="refine"), model, example_batch)

    class NotACall(TwoStageAdapter):
        @hookimpl
        def fsn_decoder_call(self, model, batch, call, captured, stage):
            return {"context": captured["context"]}

    with pytest.raises(PluginError, match="fsn_decoder_call: must return a DecoderCall, got dict"):
        check_adapter(AdapterManager(NotACall(), stage="refine"), model, example_batch)


def test_without_its_warm_start_the_short_decoders_would_not_reproduce_the_proposal(model, example_batch, monkeypatch):
    monkeypatch.setattr(TwoStageAdapter, "fsn_warm_start", hookimpl(lambda self, model, decoder, horizon: None))
    fsn = retrofit(model, TwoStageAdapter(), HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    with torch.no_grad():
        short = fsn(example_batch, horizon=10).prediction.traj[:, :, :10]
        full = fsn(example_batch, horizon=30).prediction.traj[:, :, :10]
    assert not torch.allclose(short, full, atol=1e-3)


def test_training_goes_through_the_models_own_loss_and_fsns(model, example_batch):
    fsn = retrofit(model.train(), REFINE, HORIZONS)
    own = fsn.fsn.backbone.training_loss(example_batch, 30)
    own["total"].backward()
    assert model.refine.offset.weight.grad is not None  # at refine the baselines train the refinement too
    labels = torch.tensor(HORIZONS)[torch.arange(example_batch.num_nodes) % 3]
    by_label = fsn(example_batch, labels=labels, mode="loss", route="label", lambda_kl=0.5)
    every = fsn(example_batch, labels=labels, mode="loss", route="all", lambda_kl=0.5)
    assert torch.isfinite(by_label["total"]) and by_label["kl"] == 0  # each agent ran at its label only
    assert every["kl"] > 0


def test_mode_scores_must_match_what_the_prediction_holds(model, example_batch):
    class Undeclared(TwoStageAdapter):
        @hookimpl
        def fsn_spec(self, model, stage):
            return dataclasses.replace(TwoStageAdapter.fsn_spec(self, model, stage), mode_scores="logits")

    with pytest.raises(AdapterCheckError, match="fsn_prediction: Prediction\\(scores='probs'\\) but the spec declares"):
        check_adapter(Undeclared(), model, example_batch)


def test_prepare_training_on_a_batch_freezes_the_stage_after_the_decoder(model, example_batch):
    # FSN's forward stops at the proposal head, so the refinement stage gets no gradient from FSN's
    # objective: frozen, DDP does not wait for it; everything the objective reaches stays trainable
    fsn = retrofit(model, "example_two_stage", HORIZONS).train()
    agents = fsn.fsn.backbone.targets(example_batch).future.shape[0]
    labels = torch.tensor([10, 20, 30, -1])[torch.arange(agents) % 4]
    fsn.prepare_training(batch=example_batch, labels=labels, route="all", lambda_kl=0.5)
    frozen = {name for name, p in fsn.named_parameters() if not p.requires_grad}
    assert {f"backbone.refine.{name}" for name, _ in model.refine.named_parameters()} <= frozen
    assert not any(name.startswith(("fsn.bank.", "backbone.encoder")) for name in frozen)
    assert all(p.grad is None for p in fsn.parameters())
    terms = fsn(example_batch, labels=labels, mode="loss", route="all", lambda_kl=0.5)
    terms["total"].backward()
    assert all(p.grad is not None for p in fsn.parameters() if p.requires_grad)  # what DDP needs


def test_prepare_training_keeps_what_any_probe_reaches(model, example_batch):
    # route "label": a batch reaches only its agents' label sub-decoders; the micro-batches of one step
    # are probed together, so a sub-decoder reached by any of them stays trainable
    def trainable_bank(probes):
        fsn = retrofit(copy.deepcopy(model), "example_two_stage", HORIZONS).train()
        fsn.prepare_training(probes=probes, route="label", lambda_kl=0.0)
        return {int(h) for h, sub in fsn.fsn.bank.decoders.items() if any(p.requires_grad for p in sub.parameters())}
    agents = retrofit(copy.deepcopy(model), "example_two_stage", HORIZONS).fsn.backbone.targets(example_batch).future.shape[0]
    ten, twenty = (torch.full((agents,), f) for f in (10, 20))
    assert trainable_bank([(example_batch, ten)]) == {10}
    assert trainable_bank([(example_batch, ten), (example_batch, twenty)]) == {10, 20}
