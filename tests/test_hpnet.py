"""HPNet: the official state_dict layout (both variants), forward and loss, the data transform on real data,
checkpoints, and the official checkout (optional: FSN_HPNET_REPO)."""
import os
import pickle
import sys

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from fsn_hpnet.model import HPNet, future_targets, load_hpnet_checkpoint, predict_mask, reachable
from fsn_hpnet.transform import (ARGOVERSE_OPTIONS, INTERACTION_OPTIONS, hpnet_argoverse_transform,
                                 hpnet_interaction_transform)
from fsn_plugin.data.scene import DataError
from conftest import read_av1, shared_design

DESIGN = shared_design()
SMALL = {"hidden_dim": 16, "num_heads": 2}
AV1_OPTIONS = {**ARGOVERSE_OPTIONS, "max_agents": 6}


def listing(name: str) -> dict:
    """``key (d0, d1)`` lines of a state_dict listing -> {key: shape}."""
    path = DESIGN / name
    if not path.exists():
        pytest.skip(f"no {path}")
    shapes = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            key, shape = line.rsplit(" (", 1)
            shapes[key] = tuple(int(d) for d in shape.rstrip(")").split(",") if d.strip())
    return shapes


@pytest.mark.parametrize("variant, name, count", [("argoverse", "hpnet_argoverse_state_dict.txt", 4_069_881),
                                                  ("interaction", "hpnet_interaction_state_dict.txt", 5_310_328)])
def test_state_dict_is_the_official_one(variant, name, count):
    model = HPNet(variant)
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == listing(name)
    assert sum(p.numel() for p in model.parameters()) == count
    print(f"HPNet-{variant}: {count:,} parameters")


def test_parameter_counts_command(capsys):
    from fsn_hpnet.bench import main

    assert main(["params"]) == 0
    assert capsys.readouterr().out.strip() == '{"argoverse": 4069881, "interaction": 5310328}'


def test_bad_hyper_parameters():
    with pytest.raises(ValueError, match="unknown variant 'nuscenes'"):
        HPNet("nuscenes")
    with pytest.raises(ValueError, match=r"unknown hyper-parameters \['pos_duration'\]"):
        HPNet("interaction", pos_duration=10)


@pytest.fixture(scope="module")
def av1_scenes(real_data):
    return read_av1(real_data, "train", 2)


@pytest.fixture(scope="module")
def av1_batch(av1_scenes):
    return Batch.from_data_list([hpnet_argoverse_transform(s, AV1_OPTIONS) for s in av1_scenes])


def hpnet_batches(root) -> dict:
    """``{variant: batch}``: the av1_batch and interaction_batch fixtures' batches, built from the data at ``root``
    (the official-equality fixtures are computed on them: tools/make_official_fixtures.py)."""
    return {"argoverse": Batch.from_data_list([hpnet_argoverse_transform(s, AV1_OPTIONS)
                                               for s in read_av1(root, "train", 2)]),
            "interaction": _interaction_batch(root)}


def rotated(scene, angle: float):
    """The scene turned by ``angle`` (rad) about the origin (HPNet's outputs turn with it)."""
    from dataclasses import replace

    turn = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])  # row vectors
    return replace(scene, positions=scene.positions @ turn, velocity=scene.velocity @ turn, heading=scene.heading + angle,
                   lanes=replace(scene.lanes, points=scene.lanes.points @ turn))


@pytest.fixture(scope="module")
def interaction_batch(real_data):
    return _interaction_batch(real_data)


def _interaction_batch(real_data):
    """Three windows of the shared INTERACTION scenario, the second and third turned (its cars all head east)."""
    from fsn_plugin.data.interaction import InteractionReader

    source = real_data / "interaction-testscenario"
    scenes = InteractionReader(source, location="TestScenarioForScripts").read(source / "vehicle_tracks_000.csv").scenes
    scenes = [scenes[0], rotated(scenes[1], 0.7), rotated(scenes[2], -2.0)]
    return Batch.from_data_list([hpnet_interaction_transform(s) for s in scenes])


def test_transform_on_real_argoverse1(av1_scenes, av1_batch):
    scene = av1_scenes[0]
    data = hpnet_argoverse_transform(scene, ARGOVERSE_OPTIONS)
    seen = scene.valid[:, :20].any(1)
    agent = data["agent"]
    assert agent.num_nodes == seen.sum() and agent.visible_mask.shape == (seen.sum(), 50)
    rows = np.flatnonzero(seen)
    assert np.array_equal(agent.visible_mask.numpy(), scene.valid[rows])
    assert np.allclose(agent.position[agent.visible_mask].numpy() + data.origin.numpy(),
                       scene.positions[rows][scene.valid[rows]], atol=1e-3)
    moved = agent.visible_mask[:, 1:20] & agent.visible_mask[:, :19]
    step = agent.position[:, 1:20] - agent.position[:, :19]
    assert torch.allclose(agent.length[:, 1:][moved], step.norm(dim=-1)[moved], atol=1e-4)
    assert (agent.length[:, 0] == 0).all() and (agent.length[:, 1:][~moved] == 0).all()
    assert torch.allclose(torch.cos(agent.heading[:, 1:][moved]) * agent.length[:, 1:][moved], step[..., 0][moved],
                          atol=1e-3)
    assert scene.object_types[rows[agent.agent_index]] == "AGENT"
    lane = data["lane"]
    assert lane.num_nodes == len(scene.lanes) and data["centerline"].num_nodes == len(scene.lanes.points) - len(scene.lanes)
    c2l = data["centerline", "lane"].centerline_to_lane_edge_index
    assert torch.allclose(torch.zeros(lane.num_nodes).index_add_(0, c2l[1], data["centerline"].length), lane.length)
    # the shared Argoverse 1 maps have no topology: geometric successors, where one lane ends the next begins
    assert data.lane_topology == "geometric" and data["lane", "lane"].adjacent_edge_index.shape == (2, 0)
    succ, pred = data["lane", "lane"].successor_edge_index, data["lane", "lane"].predecessor_edge_index
    assert succ.shape[1] > 0 and torch.equal(succ, pred.flip(0))
    ends = np.array([scene.lanes.centerline(k)[-1] for k in pred[0].tolist()])
    starts = np.array([scene.lanes.centerline(k)[0] for k in pred[1].tolist()])
    assert np.abs(ends - starts).max() < 0.1
    kept = hpnet_argoverse_transform(scene, AV1_OPTIONS)
    last = np.array([np.flatnonzero(scene.valid[r, :20])[-1] for r in rows])
    gap = np.linalg.norm(scene.positions[rows, last] - scene.positions[rows[agent.agent_index], 19], axis=-1)
    must = scene.focal[rows] | scene.scored[rows] | (rows == scene.av_index)
    nearest = np.flatnonzero(~must)[np.argsort(gap[~must])[: 6 - must.sum()]]
    expected = np.sort(np.concatenate([np.flatnonzero(must), nearest]))
    assert kept["agent"].num_nodes == 6
    assert np.allclose(kept["agent"].position[:, :20].numpy(), agent.position[expected, :20].numpy())
    assert av1_batch["agent"].num_nodes == 12 and int(av1_batch["lane"].batch.max()) == 1


def test_transform_uses_map_topology_where_the_format_has_it(real_data):
    from fsn_plugin.data.argoverse2 import Argoverse2Reader

    reader = Argoverse2Reader()
    scene = reader.read_scene(reader.files(real_data / "argoverse2" / "train")[0])
    data = hpnet_argoverse_transform(scene, {"num_historical_steps": 50, "num_future_steps": 60, "max_agents": 8})
    lanes = scene.lanes
    assert data.lane_topology == "map"
    assert {tuple(e) for e in data["lane", "lane"].predecessor_edge_index.t().tolist()} == \
        {tuple(e) for e in lanes.successors.tolist()}
    assert data["lane", "lane"].adjacent_edge_index.shape[1] == (lanes.left_neighbor >= 0).sum() + (lanes.right_neighbor >= 0).sum()
    geometric = hpnet_argoverse_transform(scene, {"num_historical_steps": 50, "num_future_steps": 60, "max_agents": 8,
                                                  "lane_topology": "geometric"})
    assert geometric.lane_topology == "geometric"
    with pytest.raises(ValueError, match="lane_topology: 'roads'"):
        hpnet_argoverse_transform(scene, {"num_historical_steps": 50, "num_future_steps": 60, "lane_topology": "roads"})


def test_interaction_transform_on_the_shared_scenario(real_data, interaction_batch):
    from fsn_plugin.data.interaction import InteractionReader

    source = real_data / "interaction-testscenario"
    scene = InteractionReader(source, location="TestScenarioForScripts").read(source / "vehicle_tracks_000.csv").scenes[0]
    data = hpnet_interaction_transform(scene, INTERACTION_OPTIONS)
    agent, rows = data["agent"], np.flatnonzero(scene.valid[:, :10].any(1))
    seen = agent.visible_mask[:, :10]
    assert np.allclose(agent.velocity_length[seen].numpy(), np.linalg.norm(scene.velocity[rows, :10], axis=-1)[seen.numpy()],
                       atol=1e-4)
    assert np.allclose(agent.heading[agent.visible_mask].numpy(), scene.heading[rows][scene.valid[rows]], atol=1e-5)
    assert np.array_equal(agent.category.numpy(), scene.scored[rows].astype(np.uint8))
    assert np.allclose(agent.length.numpy(), scene.size[rows, 0]) and (agent.type == 0).all()
    assert data.lane_topology == "map" and (data["polyline"].side == 1).all()
    assert interaction_batch["agent"].visible_mask.shape[1] == 40


def test_transform_rejects_a_scene_without_focal_agent(av1_scenes):
    from dataclasses import replace

    scene = replace(av1_scenes[0], focal=np.zeros_like(av1_scenes[0].focal))
    with pytest.raises(DataError, match="no focal agent"):
        hpnet_argoverse_transform(scene)


def test_forward_shapes_and_probabilities(av1_batch, interaction_batch):
    torch.manual_seed(0)
    n = av1_batch["agent"].num_nodes
    propose, output, prob = HPNet("argoverse", **SMALL).eval()(av1_batch)
    assert propose.shape == output.shape == (n, 20, 6, 30, 2) and prob.shape == (n, 20, 6)
    assert torch.isfinite(output).all() and torch.allclose(prob.sum(-1), torch.ones(n, 20))
    outputs = HPNet("interaction", **SMALL).eval()(interaction_batch)
    assert len(outputs) == 2 and outputs[1].shape == (interaction_batch["agent"].num_nodes, 10, 6, 30, 2)


def test_loss_closed_form_and_gradients(av1_batch):
    torch.manual_seed(0)
    model = HPNet("argoverse", **SMALL)
    agent = av1_batch["agent"]
    target, mask = future_targets(agent.position, agent.visible_mask, 20, 30)
    exact = target.unsqueeze(2).repeat(1, 1, 6, 1, 1)
    n = agent.num_nodes
    terms = model.loss(av1_batch, (exact, exact + 0.5, torch.full((n, 20, 6), 1 / 6)))
    assert terms["propose"].item() == pytest.approx(0.0, abs=1e-7)
    assert terms["refine"].item() == pytest.approx(2 * 0.5 * 0.5 ** 2, abs=1e-6)  # smooth L1 of 0.5, x and y
    assert terms["prob"].item() == pytest.approx(float(np.log(6)), abs=1e-6)
    keep = predict_mask(agent.visible_mask[:, :20], 2)
    assert torch.equal(keep[:, 1:], agent.visible_mask[:, 1:20] & agent.visible_mask[:, :19]) and not keep[:, 0].any()
    terms = model.loss(av1_batch)
    assert all(torch.isfinite(v) for v in terms.values())
    terms["total"].backward()
    for name in ("Backbone.traj_propose.mlp.3.weight", "Backbone.traj_refine.mlp.3.weight",
                 "Backbone.prob_decoder.mlp.3.weight", "MapEncoder.l2l_attn_layer.q.weight"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_interaction_loss_is_finite(interaction_batch):
    torch.manual_seed(0)
    model = HPNet("interaction", **SMALL)
    terms = model.loss(interaction_batch)
    assert set(terms) == {"propose", "refine", "total"} and torch.isfinite(terms["total"])
    terms["total"].backward()
    assert model.Backbone.traj_refine.mlp[3].weight.grad.abs().sum() > 0


def test_reachable_hops_are_boolean_matrix_powers():
    rng = np.random.default_rng(0)
    edges = rng.integers(0, 12, size=(2, 20))
    adjacency = np.zeros((12, 12), dtype=int)
    adjacency[edges[0], edges[1]] = 1
    power = np.eye(12, dtype=int)
    for hop, pairs in enumerate(reachable(torch.as_tensor(edges), 4, 12), start=1):
        power = (power @ adjacency > 0).astype(int)
        assert pairs.tolist() == [list(r) for r in np.argwhere(power).T], hop


def test_checkpoints_load_strictly(tmp_path):
    from fsn_plugin.io import CheckpointError

    torch.manual_seed(0)
    model = HPNet("argoverse", **SMALL)
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": {**SMALL, "lr": 3e-4, "T_max": 64}},
               tmp_path / "epoch=63.ckpt")
    loaded = load_hpnet_checkpoint(tmp_path / "epoch=63.ckpt")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    torch.save({"state_dict": {"Backbone.mode_tokens.weight": torch.zeros(6, 16)}}, tmp_path / "partial.ckpt")
    with pytest.raises(CheckpointError, match=r"partial.ckpt: not an HPNet \(argoverse\) state_dict"):
        load_hpnet_checkpoint(tmp_path / "partial.ckpt")


# ------------------------------------------------------------------ the official checkout (FSN_HPNET_REPO)

def test_official_importer_rejects_what_is_no_checkout(tmp_path):
    from fsn_hpnet.official import OfficialHPNetError, import_official

    with pytest.raises(OfficialHPNetError, match="not an HPNet checkout"):
        import_official(tmp_path, "argoverse")
    with pytest.raises(OfficialHPNetError, match="unknown HPNet variant 'waymo'"):
        import_official(tmp_path, "waymo")
    (tmp_path / "HPNet-INTERACTION" / "model").mkdir(parents=True)
    (tmp_path / "HPNet-INTERACTION" / "modules").mkdir()
    (tmp_path / "HPNet-INTERACTION" / "model" / "HPNet.py").write_text("")
    (tmp_path / "HPNet-INTERACTION" / "modules" / "backbone.py").write_text("")
    with pytest.raises(OfficialHPNetError, match="an HPNet variant folder, but not HPNet-Argoverse"):
        import_official(tmp_path / "HPNet-INTERACTION", "argoverse")
    pytest.importorskip("lightning")
    (tmp_path / "HPNet-INTERACTION" / "model" / "HPNet.py").write_text("import modules.backbone\nraise RuntimeError('boom')\n")
    with pytest.raises(OfficialHPNetError, match="importing model.HPNet failed: RuntimeError\\('boom'\\)"):
        import_official(tmp_path, "interaction")
    assert not {"model", "modules", "modules.backbone", "model.HPNet"} & set(sys.modules)


@pytest.fixture(scope="module")
def official_repo():
    repo = os.environ.get("FSN_HPNET_REPO")
    if not repo:
        pytest.skip("set FSN_HPNET_REPO to an official HPNet checkout to test against it")
    pytest.importorskip("lightning")
    return repo


def _perturbed(module, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=generator))
    return module


def _double(batch):
    batch = batch.clone()
    for store in batch.stores:
        for key, value in store.items():
            if torch.is_tensor(value) and value.is_floating_point():
                store[key] = value.double()
    return batch


def test_official_checkout_imports_in_isolation(official_repo):
    from fsn_hpnet.official import TOP_LEVEL, import_official

    hpnet = import_official(official_repo, "argoverse")
    interaction = import_official(official_repo, "interaction")
    assert not set(TOP_LEVEL) & set(sys.modules) and "argoverse" not in sys.modules
    assert hpnet.HPNet.__module__ == "fsn_hpnet_official_argoverse.model.HPNet"
    assert interaction.Backbone is not hpnet.Backbone
    model = hpnet.HPNet(**__import__("fsn_hpnet.official").official.official_hparams("argoverse", **SMALL))
    assert type(pickle.loads(pickle.dumps(model))).__name__ == "HPNet"


@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_official_and_ours_give_the_same_outputs_and_loss(official_repo, variant, av1_batch, interaction_batch):
    from fsn_hpnet.official import import_official, official_hparams

    batch = av1_batch if variant == "argoverse" else interaction_batch
    torch.manual_seed(0)
    theirs = _perturbed(import_official(official_repo, variant).HPNet(**official_hparams(variant, hidden_dim=32))).eval()
    theirs.log = lambda *args, **kwargs: None
    ours = HPNet(variant, hidden_dim=32).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    latents = {}
    for name, model in (("ours", ours), ("theirs", theirs)):  # the proposal latent m_embs, where FSN reads it
        model.Backbone.traj_propose.register_forward_pre_hook(lambda module, args, name=name: latents.update({name: args[0]}))
    with torch.no_grad():
        # float32: equal up to rounding, which the refinement stage amplifies (its edges' directions come from
        # differences of nearby proposal points); float64 shows that both compute the same function
        narrow = [(x - y).abs().max().item() for x, y in zip(ours(batch), theirs(batch.clone()))]
        assert max(narrow) < 1e-3 and torch.allclose(latents["ours"], latents["theirs"], atol=1e-4)
        assert torch.allclose(ours.loss(batch)["total"], theirs.training_step(batch.clone(), 0), rtol=1e-4)
        ours.double(), theirs.double()
        wide = _double(batch)
        outputs = ours(wide)
        differences = [(x - y).abs().max().item() for x, y in zip(outputs, theirs(wide.clone()))]
        assert max(differences) < 1e-5
        assert torch.allclose(ours.loss(wide, outputs)["total"], theirs.training_step(wide.clone(), 0), rtol=1e-9)
    print(f"HPNet-{variant} vs official, max |difference| of {len(differences)} outputs: float32 {max(narrow):.2e}, "
          f"float64 {max(differences):.2e}")


@pytest.mark.parametrize("stage", ["propose", "refine"])
@pytest.mark.parametrize("variant", ["argoverse", "interaction"])
def test_fsn_through_the_adapter_on_the_official_model_equals_ours(official_repo, variant, stage, av1_batch,
                                                                   interaction_batch):
    # the adapter serves the authors' LightningModule as it is, at both stages: check_adapter passes (at
    # refine: the warm bank at F reproduces the official refined output), and FSN retrofitted onto it and
    # onto ours (same perturbed weights, same bank) gives the same rows, baselines and losses
    from fsn_hpnet.official import import_official, official_hparams
    from fsn_plugin.plugins import AdapterManager
    from fsn_plugin.retrofit import retrofit
    from fsn_plugin.testing import check_adapter

    adapter = AdapterManager("hpnet", stage=stage)

    narrow = av1_batch if variant == "argoverse" else interaction_batch
    torch.manual_seed(0)
    theirs = _perturbed(import_official(official_repo, variant).HPNet(**official_hparams(variant, hidden_dim=32)))
    check_adapter(adapter, theirs.eval(), narrow.clone())
    theirs, batch = theirs.double(), _double(narrow)
    ours = HPNet(variant, hidden_dim=32).double().eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    fsn = {}
    for name, model in (("ours", ours), ("theirs", theirs)):
        torch.manual_seed(1)
        fsn[name] = retrofit(model, adapter, horizons=(10, 20, 30)).double().eval()
        fsn[name].fsn.warm_start_bank()
    with torch.no_grad():
        out = {name: f(batch.clone(), horizon=torch.tensor([10, 20, 30] * 40)[: len(batch["agent"]["position"])])
               for name, f in fsn.items()}
        gap = (out["ours"].prediction.traj - out["theirs"].prediction.traj).nan_to_num().abs().max().item()
        assert gap < 1e-5 and torch.equal(out["ours"].horizon, out["theirs"].horizon)
        base = {name: f.fsn.backbone.backbone_prediction(batch.clone()).traj for name, f in fsn.items()}
        assert (base["ours"] - base["theirs"]).abs().max().item() < 1e-5
        labels = torch.tensor([10, 30, -1, 20] * 40)[: len(batch["agent"]["position"])]
        loss = {name: f(batch.clone(), labels=labels, mode="loss", route="all", lambda_kl=0.5)["total"]
                for name, f in fsn.items()}
        assert torch.allclose(loss["ours"], loss["theirs"], rtol=1e-9)
        own = {name: f.fsn.backbone.training_loss(batch.clone(), 30)["total"] for name, f in fsn.items()}
        assert torch.allclose(own["ours"], own["theirs"], rtol=1e-9)
    print(f"FSN-HPNet-{variant} at {stage}, official vs ours (float64, perturbed weights): rows {gap:.2e}")


def test_step_benchmark_and_edge_counts(official_repo, av1_scenes, av1_batch):
    from fsn_hpnet.bench import attention_edges, training_step_times
    from fsn_hpnet.official import import_official, official_hparams

    official = import_official(official_repo, "argoverse").HPNet(**official_hparams("argoverse", **SMALL)).eval()
    theirs = {}
    for name, module in official.named_modules():
        if type(module).__name__ == "GraphAttention":
            module.register_forward_pre_hook(
                lambda module, args, kwargs, name=name: theirs.update({name: int(kwargs["edge_index"].shape[1])}),
                with_kwargs=True)
    with torch.no_grad():
        official(av1_batch.clone())
    ours = HPNet("argoverse", **SMALL)
    ours.load_state_dict(official.state_dict())
    assert {name: count["official"] for name, count in attention_edges(av1_batch, ours).items()} == theirs

    batch = Batch.from_data_list([hpnet_argoverse_transform(av1_scenes[0], {**ARGOVERSE_OPTIONS, "max_agents": 3})])
    result = training_step_times(batch, official_repo, hidden_dim=16, repeats=1)
    assert result["agents"] == 3 and set(result["cpu"]) == {"official", "ours", "official_median", "ours_median", "ratio"}
    assert all(t > 0 for t in result["wall"]["official"] + result["wall"]["ours"]) and result["cpu"]["ratio"] > 0
