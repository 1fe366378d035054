"""retrofit(): hooks that leave the model alone, the bank and APM on the captured latent, the training terms."""
import pytest
import torch

from fsn_example.model import ExampleNet
from fsn_plugin.retrofit import retrofit
from fsn_plugin.train import FSNTrainingMixin

HORIZONS = (5, 10, 15, 20, 25, 30)


def labels_for(batch):
    g = torch.Generator().manual_seed(0)
    labels = torch.tensor(HORIZONS)[torch.randint(0, 6, (batch.num_nodes,), generator=g)]
    labels[::7] = -1
    return labels


def test_retrofit_leaves_the_models_own_outputs_unchanged(example_model, example_batch):
    example_model.eval()
    before = example_model(example_batch)
    fsn = retrofit(example_model, "example", HORIZONS)
    fsn(example_batch)
    after = example_model(example_batch)
    assert all(torch.equal(a, b) for a, b in zip(before, after))
    assert fsn.backbone is example_model


def test_warm_started_bank_reproduces_the_backbone(example_model, example_batch):
    example_model.eval()
    fsn = retrofit(example_model, "example", HORIZONS).eval()
    fsn.fsn.warm_start_bank()
    own = fsn.fsn.backbone.backbone_prediction(example_batch)
    for h in HORIZONS:
        out = fsn(example_batch, horizon=h)
        assert torch.allclose(out.prediction.traj[:, :, :h], own.traj[:, :, :h], atol=1e-5)
        assert torch.isnan(out.prediction.traj[:, :, h:]).all()
        assert [g.horizon for g in out.groups] == [h]


def test_adaptive_mode_follows_the_apm_and_coarse_banks_round_up(example_model, example_batch):
    fsn = retrofit(example_model, "example", horizons=range(5, 31), bank_horizons=HORIZONS).eval()
    out = fsn(example_batch)
    chosen = out.horizon
    assert torch.equal(chosen, fsn.fsn.apm.predict(out.latent))
    reached = (~torch.isnan(out.prediction.traj[:, 0, :, 0])).sum(1)
    assert torch.equal(reached, chosen)
    assert {g.horizon for g in out.groups} <= set(HORIZONS)
    for group in out.groups:
        assert (chosen[group.index] <= group.horizon).all() and (chosen[group.index] > group.horizon - 5).all()
    per_agent = torch.full((len(chosen),), 7)
    assert fsn(example_batch, horizon=per_agent).groups[0].horizon == 10
    with pytest.raises(ValueError, match="horizon: expected an int or"):
        fsn(example_batch, horizon=torch.tensor([5, 10]))
    with pytest.raises(ValueError, match="horizon: 31 outside"):
        fsn(example_batch, horizon=31)
    with pytest.raises(ValueError, match="horizon: expected None, an int or .* got 10.0"):
        fsn(example_batch, horizon=10.0)
    with pytest.raises(ValueError, match="horizon: expected an integer tensor of steps, got dtype torch.float32"):
        fsn(example_batch, horizon=per_agent.float())
    with pytest.raises(ValueError, match="horizon: expected None, an int or .* got True"):
        fsn(example_batch, horizon=True)


def test_an_adapter_class_instead_of_an_instance_is_a_one_line_error(example_model):
    from fsn_example.plugin import ExampleAdapter
    from fsn_plugin.plugins import PluginError

    with pytest.raises(PluginError, match="adapter: got the class ExampleAdapter, not an instance; pass ExampleAdapter()"):
        retrofit(example_model, adapter=ExampleAdapter)


def test_retrofit_rejects_horizons_beyond_the_backbone(example_model):
    from fsn_plugin.capture import hook_count

    with pytest.raises(ValueError, match=r"horizons: \(5, 40\) must lie in 1..30"):
        retrofit(example_model, "example", (5, 40))
    assert all(hook_count(module) == 0 for module in example_model.modules())  # refused before any hook went on


def test_remove_gives_back_every_flag_prepare_training_changed(example_model, example_batch):
    example_model.decoder.hidden.requires_grad_(False)  # the user's own freeze stays as it was
    before = {name: p.requires_grad for name, p in example_model.named_parameters()}
    assert not all(before.values())
    with retrofit(example_model, "example", HORIZONS) as fsn:
        fsn.prepare_training(batch=example_batch, labels=labels_for(example_batch), route="label", lambda_kl=0.5)
        assert not all(p.requires_grad for p in example_model.decoder.parameters())
        assert not any(p.requires_grad for p in fsn.fsn.apm.parameters())
    assert {name: p.requires_grad for name, p in example_model.named_parameters()} == before
    assert all(p.requires_grad for p in fsn.fsn.apm.parameters())


@pytest.mark.parametrize("route", ["all", "label", "apm"])
def test_losses_are_the_sum_of_their_parts(example_model, example_batch, route):
    fsn = retrofit(example_model, "example", HORIZONS)
    terms = fsn.losses(example_batch, labels_for(example_batch), route=route, lambda_kl=0.5, apm_weight=0.3)
    assert torch.allclose(terms["total"], terms["reg"] + terms["cls"] + 0.5 * terms["kl"] + 0.3 * terms["apm"])
    assert torch.allclose(terms["dd"], terms["reg"] + terms["cls"])
    assert terms["kl"] >= 0 and terms["apm"] > 0
    terms["total"].backward()
    assert example_model.encoder.norm.weight.grad is not None


def test_kl_vanishes_when_every_agent_runs_at_its_label(example_model, example_batch):
    fsn = retrofit(example_model, "example", HORIZONS)
    terms = fsn.losses(example_batch, labels_for(example_batch), route="label")
    assert terms["kl"].item() == 0.0


class HostNet(ExampleNet):
    """The user's model class, with its own training step (here: squared error on every mode)."""

    def training_step(self, batch, batch_idx):
        traj, logits = self(batch)
        return {"loss": ((traj - batch.fut.unsqueeze(1)) ** 2).mean(), "extra": 1}


class FSNHostNet(FSNTrainingMixin, HostNet):
    def __init__(self):
        super().__init__(dim=64)
        self.attach_fsn("example", HORIZONS, lambda_kl=0.5)

    def fsn_labels(self, batch):
        return labels_for(batch)


def test_mixin_adds_the_fsn_terms_to_the_hosts_own_loss(example_batch, monkeypatch):
    torch.manual_seed(0)
    host = FSNHostNet()
    calls = []
    original = host.encoder.forward
    monkeypatch.setattr(host.encoder, "forward", lambda b: calls.append(1) or original(b))
    out = host.training_step(example_batch, 0)
    assert len(calls) == 1  # the backbone's forward ran once for both losses
    parts = host.fsn_terms
    assert out["extra"] == 1
    assert torch.allclose(out["loss"], parts["own"] + parts["reg"] + parts["cls"] + 0.5 * parts["kl"])
    assert torch.allclose(parts["own"], HostNet.training_step(host, example_batch, 0)["loss"])
    assert "fsn.bank.decoders.5.traj.weight" in host.state_dict()  # the FSN parts are the host's submodules


def test_mixin_in_a_lightning_module(example_samples):
    lightning = pytest.importorskip("lightning")
    from torch_geometric.loader import DataLoader

    class LitNet(ExampleNet, lightning.LightningModule):
        def training_step(self, batch, batch_idx):
            traj, _ = self(batch)
            return ((traj - batch.fut.unsqueeze(1)) ** 2).mean()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=1e-3)

    class FSNLitNet(FSNTrainingMixin, LitNet):
        def __init__(self):
            super().__init__(dim=64)
            self.attach_fsn("example", HORIZONS, lambda_kl=0.5)
            self.seen = []

        def fsn_labels(self, batch):
            return labels_for(batch)

        def on_train_batch_end(self, outputs, batch, batch_idx):
            self.seen.append((float(outputs["loss"]), {k: float(v) for k, v in self.fsn_terms.items()}))

    module = FSNLitNet()
    trainer = lightning.Trainer(max_steps=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(module, DataLoader(example_samples, batch_size=4))
    assert len(module.seen) == 2
    for loss, parts in module.seen:
        assert loss == pytest.approx(parts["own"] + parts["reg"] + parts["cls"] + 0.5 * parts["kl"], rel=1e-5)


def test_batch_labels_is_the_argmin_of_the_backbones_own_scores(example_model, example_batch):
    from fsn_plugin import batch_labels

    def frechet(a, b):  # the textbook recursion (Eiter and Mannila), in plain Python
        d = [[float((a[i] - b[j]).norm()) for j in range(len(b))] for i in range(len(a))]
        c = [[0.0] * len(b) for _ in a]
        for i in range(len(a)):
            for j in range(len(b)):
                prev = [c[i - 1][j] if i else None, c[i][j - 1] if j else None, c[i - 1][j - 1] if i and j else None]
                prev = [p for p in prev if p is not None]
                c[i][j] = max(min(prev), d[i][j]) if prev else d[i][j]
        return c[-1][-1]

    fsn = retrofit(example_model.eval(), "example", HORIZONS)
    labels = batch_labels(fsn.fsn.backbone, example_batch, HORIZONS)
    assert (labels > 0).sum() > len(labels) // 2
    pred = fsn.fsn.backbone.backbone_prediction(example_batch)
    target = fsn.fsn.backbone.targets(example_batch)
    for i in range(0, len(labels), 5):  # a direct per-agent computation: min over modes of d_F / f
        q = []
        for f in HORIZONS:
            if not target.valid[i, f - 1]:
                q.append(float("inf"))
                continue
            keep = target.valid[i, :f]
            d = min(frechet(pred.traj[i, k, :f][keep].double(), target.future[i, :f][keep].double())
                    for k in range(pred.traj.shape[1]))
            q.append(d / f)
        best = min(q)
        want = -1 if best == float("inf") else max(f for f, v in zip(HORIZONS, q) if abs(v - best) < 1e-9)
        assert int(labels[i]) == want


def _reached_on_rank(rank: int, init: str, out: str) -> None:
    from fsn_plugin.backbone import reached_on_any_rank

    torch.distributed.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        mine = torch.tensor([True, False, False]) if rank == 0 else torch.tensor([False, False, True])
        torch.save(reached_on_any_rank(mine), f"{out}.{rank}")
    finally:
        torch.distributed.destroy_process_group()


def test_ranks_freeze_only_what_no_rank_reached(tmp_path):
    """Two gloo ranks whose probe batches reached different parameters keep the union trainable, both."""
    import torch.multiprocessing as mp

    from fsn_plugin.backbone import reached_on_any_rank

    mp.spawn(_reached_on_rank, args=(f"file://{tmp_path / 'store'}", str(tmp_path / "reached")), nprocs=2)
    for rank in (0, 1):
        assert torch.load(tmp_path / f"reached.{rank}", weights_only=True).tolist() == [True, False, True]
    assert reached_on_any_rank(torch.tensor([True, False])).tolist() == [True, False]  # one process: its own


SMALL_MODELS = {"example": {"dim": 16, "heads": 2}, "hivt": {"embed_dim": 16},
                "hpnet": {"hidden_dim": 16, "num_heads": 2, "num_attn_layers": 1, "num_hops": 2, "max_agents": 6}}


def _retrofitted(name: str, real_data, example_batch):
    """A small bundled backbone with FSN on it (warm-started bank) and a batch it takes."""
    from conftest import read_av1

    from fsn_plugin.plugins import AdapterManager

    torch.manual_seed(0)
    if name == "example_two_stage":
        from fsn_example.two_stage import TwoStageNet

        model, batch = TwoStageNet(dim=32).eval(), example_batch
    else:
        manager = AdapterManager(name)
        options = {**manager.hook.fsn_model_options(), **SMALL_MODELS[name], "future_steps": 30}
        model = manager.hook.fsn_build_model(options=options, horizon=30).eval()
        batch = manager.hook.fsn_collate(samples=[manager.hook.fsn_transform(scene=scene, options=options)
                                                  for scene in read_av1(real_data, "train", 2)])
    fsn = retrofit(model, name, [10, 20, 30]).eval()
    fsn.fsn.warm_start_bank()
    return fsn, batch


@pytest.mark.parametrize("name", ["example", "example_two_stage", "hivt", "hpnet"])
def test_deepcopy_and_pickle_of_an_fsn_model_capture_their_own_backbone(name, real_data, example_batch):
    import copy
    import pickle

    fsn, batch = _retrofitted(name, real_data, example_batch)

    def predict(model):
        with torch.no_grad():
            return model(batch.clone() if hasattr(batch, "clone") else batch, horizon=20).prediction.traj

    before = predict(fsn)
    for twin in (copy.deepcopy(fsn), pickle.loads(pickle.dumps(fsn))):
        torch.testing.assert_close(predict(twin), before, equal_nan=True)
        assert twin.fsn.backbone.model is twin.backbone and twin.backbone is not fsn.backbone
        with torch.no_grad():  # the copy's backbone, not the original's, feeds the copy's bank
            for parameter in twin.backbone.parameters():
                parameter.add_(0.05 * torch.randn_like(parameter))
        assert not torch.allclose(predict(twin), before, atol=1e-4, equal_nan=True)
        torch.testing.assert_close(predict(fsn), before, equal_nan=True)
