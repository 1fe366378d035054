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
