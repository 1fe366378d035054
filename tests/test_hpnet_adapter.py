"""The HPNet adapter (contract v2) on real Argoverse 1 and INTERACTION data: check_adapter, FSN's rows from
the proposal stage, the baselines from the model's refined output, and training through forward."""
import pytest
import torch
from torch_geometric.data import Batch

from fsn_hpnet.model import HPNet, to_global
from fsn_plugin.backbone import BackboneView
from fsn_plugin.plugins import AdapterManager
from fsn_plugin.retrofit import retrofit
from fsn_plugin.testing import check_adapter
from conftest import read_av1

SMALL = {"hidden_dim": 16, "num_heads": 2}
HORIZONS = (10, 20, 30)


@pytest.fixture(scope="module")
def manager():
    return AdapterManager("hpnet")


def samples(manager, scenes, variant):
    options = {**manager.hook.fsn_model_options(), "variant": variant, "max_agents": 6}
    if variant == "interaction":
        options["num_historical_steps"] = 10
    return Batch.from_data_list([manager.hook.fsn_transform(scene=s, options=options) for s in scenes])


@pytest.fixture(scope="module")
def av1(real_data, manager):
    return samples(manager, read_av1(real_data, "train", 2), "argoverse")


@pytest.fixture(scope="module")
def interaction(real_data, manager):
    from fsn_plugin.data.interaction import InteractionReader

    source = real_data / "interaction-testscenario"
    scenes = InteractionReader(source, location="TestScenarioForScripts").read(source / "vehicle_tracks_000.csv").scenes
    return samples(manager, scenes[:2], "interaction")


@pytest.fixture(scope="module")
def interaction_pairs(manager, tmp_path_factory):
    """Two generated INTERACTION cases with several agents to predict each (the shared test scenario has one)."""
    from fsn_plugin.data.interaction import InteractionReader
    from fsn_plugin.data.synthetic_interaction import generate_interaction_dataset

    data = tmp_path_factory.mktemp("interaction")
    generate_interaction_dataset(data, num_train=8, num_val=1, seed=0, workers=1)
    reader = InteractionReader(data / "maps")
    scenes = [scene for path in sorted((data / "train").glob("*.csv")) for scene in reader.read(path).scenes]
    batch = samples(manager, scenes[:2], "interaction")
    agent = batch["agent"]
    assert all(int((agent["category"][agent["batch"] == k] == 1).sum()) >= 2 for k in range(2))
    return batch


def model(variant):
    torch.manual_seed(0)
    return HPNet(variant, **SMALL).eval()


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_the_hpnet_adapter_passes_check_adapter(variant, av1, interaction):
    check_adapter("hpnet", model(variant), av1 if variant == "argoverse" else interaction)


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_every_row_comes_from_the_proposal_stage(variant, av1, interaction):
    # the paper's setting: the baselines (IT, IR, IR+ft) are the last historical step's proposal, as FSN's bank
    batch = av1 if variant == "argoverse" else interaction
    net = model(variant)
    fsn = retrofit(net, "hpnet", HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    assert fsn.fsn.backbone.stage == "propose" and fsn.fsn.backbone.at_decoder
    with torch.no_grad():
        propose = net(batch)[0]
        baseline = fsn.fsn.backbone.backbone_prediction(batch)
        fixed = {h: fsn(batch, horizon=h).prediction for h in HORIZONS}
    torch.testing.assert_close(baseline.traj, propose[:, -1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(baseline.probs, torch.full_like(baseline.probs, 1 / 6))  # the proposal has no scores
    for h in HORIZONS:  # the warm-started head for h reproduces the last step's proposal over h steps
        torch.testing.assert_close(fixed[h].traj[:, :, :h], propose[:, -1, :, :h], atol=1e-4, rtol=1e-4)
        assert torch.isnan(fixed[h].traj[:, :, h:]).all()
        torch.testing.assert_close(fixed[h].probs, torch.full_like(fixed[h].probs, 1 / 6))
    latent, _ = fsn.fsn.backbone.encode(batch)
    assert latent.shape == (batch["agent"].num_nodes, 16)


REFINEMENT = {"proposal_to_anchor", "t2n_attn_layer", "l2n_attn_layer", "n2n_a_attn_layers", "n2n_h_attn_layers",
              "n2n_s_attn_layers", "traj_refine", "prob_decoder", "m2m_s_emb_layer"}  # the last embeds n2n_s edges


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_the_baselines_train_with_hpnets_proposal_loss_and_leave_refinement_alone(variant, av1, interaction_pairs,
                                                                                    manager):
    batch = av1 if variant == "argoverse" else interaction_pairs
    net = model(variant)
    view = BackboneView(net, manager)
    ran = set()
    hooks = [module.register_forward_hook(lambda m, a, o, name=name: ran.add(name))
             for name, module in net.Backbone.named_children()]
    own = view.training_loss(batch, 30)
    for hook in hooks:
        hook.remove()
    torch.testing.assert_close(own["total"], net.loss(batch)["propose"])  # HPNet's own proposal term
    fsn = retrofit(net, "hpnet", HORIZONS)
    fsn.fsn.warm_start_bank()
    latent, call = fsn.fsn.backbone.encode(batch)
    everyone = torch.arange(len(latent))
    group = fsn.fsn.bank.run(30, call, everyone)  # FSN's loss of the warm-started sub-decoder at F: HPNet's
    bank = fsn.fsn.backbone.loss(batch, group.output, everyone, 30)  # (INTERACTION: its joint mode per scene)
    torch.testing.assert_close(bank["reg"], net.loss(batch)["propose"], atol=1e-5, rtol=1e-5)
    assert own["cls"] == 0 and not REFINEMENT & ran  # the forward ended at traj_propose
    frozen = view.freeze_unreached(batch, 30)
    present = REFINEMENT - ({"prob_decoder"} if variant == "interaction" else set())
    assert {name.split(".")[2] for name in frozen} == present and all(name.startswith("model.Backbone.") for name in frozen)
    assert all(p.requires_grad for name, p in net.named_parameters() if name.split(".")[1] not in present)


def test_the_latent_is_the_mean_over_modes_of_the_last_steps_proposal_tokens(av1):
    # the tokens traj_propose decodes, [N*H*K, D]; those that decode the last historical step's proposal
    # (the one the model predicts with) are the latent's, averaged over the K modes
    net = model("argoverse")
    seen = []
    handle = net.Backbone.traj_propose.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    fsn = retrofit(net, "hpnet", HORIZONS).eval()
    with torch.no_grad():
        propose = net(av1)[0]
        latent, _ = fsn.fsn.backbone.encode(av1)
    handle.remove()
    N, H, K, F = propose.shape[:4]
    tokens = seen[0].view(N, H, K, -1)[:, H - 1]  # [N, K, D]
    agent = av1["agent"]
    decoded = net.Backbone.traj_propose(tokens.reshape(N * K, -1)).view(N, K, F, 2)
    expected = to_global(decoded, agent["position"][:, H - 1, None].expand(N, K, 2),
                         agent["heading"][:, H - 1, None].expand(N, K))
    torch.testing.assert_close(expected, propose[:, -1], atol=1e-4, rtol=1e-4)  # these are the last step's
    torch.testing.assert_close(latent, tokens.mean(1))


def test_targets_mark_each_scenes_focal_agent(av1, manager):
    target = manager.hook.fsn_targets(model=model("argoverse"), batch=av1)
    agent = av1["agent"]
    assert int(target.eval_mask.sum()) == 2
    first = int(agent["ptr"][1])
    assert bool(target.eval_mask[int(agent["agent_index"][0])]) and bool(target.eval_mask[first + int(agent["agent_index"][1])])
    torch.testing.assert_close(target.future, agent["position"][:, 20:])


def test_training_through_forward_with_hpnets_losses(av1):
    net = model("argoverse")  # eval mode: no dropout, so two forwards agree
    fsn = retrofit(net, "hpnet", HORIZONS)
    own = fsn.fsn.backbone.training_loss(av1, 30)
    torch.testing.assert_close(own["total"], net.loss(av1)["propose"])
    labels = torch.tensor(HORIZONS)[torch.arange(av1["agent"].num_nodes) % 3]
    terms = fsn.prepare_training()(av1, labels=labels, mode="loss", route="all", lambda_kl=0.5)
    terms["total"].backward()
    assert terms["kl"] > 0 and terms["cls"] == 0  # the proposal stage has no mode scores
    assert all(d.mlp[3].weight.grad is not None for d in fsn.fsn.bank.decoders.values())
    assert net.Backbone.traj_propose.mlp[3].weight.grad is None  # replaced by the bank


def test_interaction_targets_carry_the_tracks_box_sizes(interaction, manager, real_data):
    # the cross collision rate needs each agent's box: length and width of its track (0 for pedestrians,
    # which the dataset gives no size)
    from fsn_plugin.data.interaction import InteractionReader

    target = manager.hook.fsn_targets(model=model("interaction"), batch=interaction)
    assert target.size is not None and target.size.shape == (target.future.shape[0], 2)
    cars = target.size[:, 0] > 0
    assert cars.any() and bool((target.size[cars, 0] >= target.size[cars, 1]).all())
    source = real_data / "interaction-testscenario"
    scenes = InteractionReader(source, location="TestScenarioForScripts").read(source / "vehicle_tracks_000.csv").scenes
    recorded = {round(float(v), 3) for scene in scenes[:2] for v in scene.size[:, 0] if v == v}
    assert {round(float(v), 3) for v in target.size[cars, 0]} <= recorded


# ------------------------------------------------------------------ stage "refine": the bank covers both stages

REFINE = AdapterManager("hpnet", stage="refine")


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_the_refine_stage_passes_check_adapter(variant, av1, interaction):
    # check_adapter at a stage past the decoder's: a warm-started sub-decoder for F on the call
    # fsn_decoder_call builds reproduces the model's refined prediction
    check_adapter(REFINE, model(variant), av1 if variant == "argoverse" else interaction)


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_at_refine_every_row_is_refined_and_a_shorter_bank_entry_starts_from_the_proposals_first_steps(
        variant, av1, interaction):
    batch = av1 if variant == "argoverse" else interaction
    net = model(variant)
    fsn = retrofit(net, REFINE, HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    view = fsn.fsn.backbone
    assert view.stage == "refine" and view.past_decoder and not view.spec.agent_separable
    with torch.no_grad():
        own = net(batch)
        baseline = view.backbone_prediction(batch)
        latent, call = view.encode(batch)
        everyone = torch.arange(len(latent))
        groups = {h: fsn.fsn.bank.run(h, call, everyone).output for h in HORIZONS}
        full = fsn(batch, horizon=30).prediction
    torch.testing.assert_close(baseline.traj, own[1][:, -1])  # IR's row: the refined output
    torch.testing.assert_close(full.traj, own[1][:, -1], atol=1e-4, rtol=1e-4)  # the bank at F: the model's
    if variant == "argoverse":
        torch.testing.assert_close(full.probs, own[2][:, -1], atol=1e-5, rtol=1e-5)
    for h in (10, 20):  # its own refinement (anchor at h // 2) over h steps, from the proposal's first h steps
        proposal, refined = groups[h][0], groups[h][1]
        assert refined.shape == own[1].shape[:3] + (h, 2)
        torch.testing.assert_close(proposal, own[0][..., :h, :], atol=1e-4, rtol=1e-4)
        assert not torch.allclose(refined, own[1][..., :h, :], atol=1e-3)


@pytest.mark.parametrize("stage", ["propose", "refine"])
@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_fsns_loss_at_f_on_a_warm_bank_is_hpnets_own_loss_of_that_stage(stage, variant, av1, interaction_pairs):
    # INTERACTION's pairs have several agents to predict per scene: HPNet's joint mode per scene decides
    batch = av1 if variant == "argoverse" else interaction_pairs
    net = model(variant)
    fsn = retrofit(net, AdapterManager("hpnet", stage=stage), HORIZONS)
    fsn.fsn.warm_start_bank()
    view = fsn.fsn.backbone
    latent, call = view.encode(batch)
    everyone = torch.arange(len(latent))
    terms = view.loss(batch, fsn.fsn.bank.run(30, call, everyone).output, everyone, 30)
    own = net.loss(batch)
    expected = own["propose"] + (own["refine"] if stage == "refine" else 0.0)
    torch.testing.assert_close(terms["reg"], expected, atol=1e-5, rtol=1e-5)
    if stage == "refine" and variant == "argoverse":
        torch.testing.assert_close(terms["cls"], own["prob"], atol=1e-5, rtol=1e-5)
    else:
        assert terms["cls"] == 0


def test_at_refine_fsn_trains_its_heads_and_the_shared_refinement_but_not_the_backbones_own_heads(av1):
    net = model("argoverse")
    fsn = retrofit(net, REFINE, HORIZONS)  # fresh heads: a warm start would give every entry one feature (KL 0)
    labels = torch.tensor(HORIZONS)[torch.arange(av1["agent"].num_nodes) % 3]
    fsn.prepare_training(batch=av1, labels=labels, route="all", lambda_kl=0.5)
    frozen = {name for name, p in net.Backbone.named_parameters() if not p.requires_grad}
    assert {name.split(".")[0] for name in frozen} == {"traj_propose", "proposal_to_anchor", "traj_refine",
                                                       "prob_decoder"}  # the bank's own heads replace them
    assert all(p.requires_grad for name, p in net.Backbone.named_parameters() if name.startswith("n2n_a_attn"))
    terms = fsn(av1, labels=labels, mode="loss", route="all", lambda_kl=0.5)
    terms["total"].backward()
    assert terms["cls"] > 0 and terms["kl"] > 0
    for decoder in fsn.fsn.bank.decoders.values():
        assert decoder.traj_refine.mlp[3].weight.grad is not None and decoder.prob_decoder.mlp[3].weight.grad is not None
    assert net.Backbone.n2n_s_attn_layers[0].q.weight.grad is not None  # the shared refinement trains
    assert not any(n.startswith("fsn.bank") and "n2n" in n for n, _ in fsn.named_parameters())  # shared, not copied


def test_hpnet_refuses_an_unknown_stage():
    from fsn_plugin.plugins import PluginError

    with pytest.raises(PluginError, match="stage 'final'.*its stages: propose, refine"):
        retrofit(model("argoverse"), AdapterManager("hpnet", stage="final"), HORIZONS)


def test_the_refine_stage_trains_and_evaluates_through_the_cli(synthetic_data, tmp_path):
    # fsn run then fsn eval on the val split: the same per-agent numbers (the propose stage runs through the
    # CLI in test_gpu_check's quick protocol run)
    stage = "refine"
    import json

    import numpy as np
    import yaml
    from test_protocol import fsn, tiny_config

    config = tiny_config(synthetic_data, tmp_path, name=stage, train={"epochs": 1, "batch_size": 8},
                         apm={"epochs": 1}, fsn={"epochs": 1}, ablation={"scores": ["frechet"], "kl": [True]},
                         output={"plots": False, "scene_figures": 0})
    settings = yaml.safe_load(config.read_text())
    settings["data"].update(max_train=16, max_val=4)
    settings["converge"] = {"dev_fraction": 0.25}
    settings.update(adapter="hpnet", model={"hidden_dim": 16, "num_heads": 2}, seeds=[0], backbone_stage=stage)
    settings["horizons"] = {"table": [10, 30], "it": [10], "labels": [10, 30], "bank": [10, 30]}
    config.write_text(yaml.safe_dump(settings))
    done = fsn("run", config, "--quiet")
    assert done.returncode == 0, done.stderr
    run = tmp_path / stage
    again = fsn("eval", run, "--data", synthetic_data / "val" / "data", "--map-dir", synthetic_data / "map_files",
                "--name", "again", "--quiet")
    assert again.returncode == 0, again.stderr
    own, evaluated = np.load(run / "per_agent.npz"), np.load(run / "eval-again" / "per_agent.npz")
    assert sorted(own.files) == sorted(evaluated.files) and any("FSN" in name for name in own.files)
    for name in set(own.files) - {"sample", "group"}:  # the run scored the first 4 val scenes, fsn eval all 40
        # in other batches (the eval's hold more scenes), so equal to float rounding, not bit for bit
        assert np.allclose(own[name], evaluated[name][: len(own[name])], atol=1e-5, rtol=1e-6, equal_nan=True), name
    assert json.loads((run / "manifest.json").read_text())["config"]["backbone_stage"] == stage
