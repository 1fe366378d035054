"""The example backbone's adapter: every hook against its contract, and the conformance checker."""
import copy
import dataclasses

import pytest
import torch

from fsn_plugin.plugins import AdapterManager
from fsn_plugin.testing import check_adapter
from fsn_plugin.types import DecoderCall


@pytest.fixture
def manager():
    return AdapterManager("example")


def test_conformance(example_model, example_batch):
    check_adapter("example", example_model, example_batch)


@pytest.mark.parametrize("broken", ["prediction", "targets"])
def test_check_adapter_catches_a_loss_and_an_evaluation_in_different_frames(example_model, example_batch, broken):
    # the adapter's loss trains against agent-frame futures; here the evaluation sees another frame
    from fsn_example.plugin import ExampleAdapter
    from fsn_plugin.hookspecs import hookimpl
    from fsn_plugin.testing import AdapterCheckError

    class Turned(ExampleAdapter):
        @hookimpl
        def fsn_prediction(self, model, batch, output, index):
            pred = super().fsn_prediction(model, batch, output, index)
            return pred if broken != "prediction" else type(pred)(pred.traj.flip(-1), pred.logits, pred.horizon,
                                                                   pred.scores)

        @hookimpl
        def fsn_targets(self, model, batch):
            target = super().fsn_targets(model, batch)
            # the ground truth of the agent before
            return target if broken != "targets" else dataclasses.replace(target, future=target.future.roll(1, 0))

    with pytest.raises(AdapterCheckError, match=r"fsn_prediction / fsn_targets / fsn_loss: the decoder output fitted "
                                                r"to minimise fsn_loss is scored \S+ m minFDE at 30 steps"):
        check_adapter(Turned(), example_model, example_batch)


def test_spec_names_real_submodules(manager, example_model):
    spec = manager.hook.fsn_spec(model=example_model, stage=None)
    assert example_model.get_submodule(spec.latent_path) is example_model.encoder
    assert example_model.get_submodule(spec.decoder_path) is example_model.decoder
    assert (spec.latent_dim, spec.future_steps, spec.num_modes) == (64, 30, 6)


def test_prediction_and_targets_share_the_scene_frame(manager, example_model, example_batch):
    """A decoder output equal to the ground truth (agent frame) maps onto the targets exactly."""
    target = manager.hook.fsn_targets(model=example_model, batch=example_batch)
    n = len(target.future)
    output = (example_batch.fut.unsqueeze(1).repeat(1, 6, 1, 1), torch.zeros(n, 6))
    pred = manager.hook.fsn_prediction(model=example_model, batch=example_batch, output=output,
                                       index=torch.arange(n), stage=None)
    valid = target.valid
    assert torch.allclose(pred.traj[:, 0][valid], target.future[valid], atol=1e-4)
    assert target.eval_mask.sum() == 6 and target.scene.max() == 5  # one focal agent per scene


def test_loss_is_zero_for_a_perfect_mode_and_positive_otherwise(manager, example_model, example_batch):
    n = len(example_batch.fut)
    perfect = example_batch.fut.unsqueeze(1).repeat(1, 6, 1, 1)
    perfect[:, 1:] += 5.0
    logits = torch.zeros(n, 6)
    logits[:, 0] = 20.0
    terms = manager.hook.fsn_loss(model=example_model, batch=example_batch, output=(perfect, logits),
                                  index=torch.arange(n), horizon=30, stage=None)
    assert terms["reg"].item() == pytest.approx(0.0, abs=1e-6) and terms["cls"].item() < 1e-6
    shifted = manager.hook.fsn_loss(model=example_model, batch=example_batch, output=(perfect[:, :, :10] + 1.0, logits),
                                    index=torch.arange(n), horizon=10, stage=None)
    assert shifted["reg"].item() > 0.4


def test_select_agents_and_build_decoder(manager, example_model):
    call = DecoderCall((), {"latent": torch.randn(5, 64)})
    picked = manager.hook.fsn_select_agents(model=example_model, call=call, index=torch.tensor([4, 1]), stage=None)
    assert torch.equal(picked.kwargs["latent"], call.kwargs["latent"][[4, 1]])
    decoder = manager.hook.fsn_build_decoder(model=example_model, horizon=12, stage=None)
    traj, logits = decoder(**call.kwargs)
    assert traj.shape == (5, 6, 12, 2) and logits.shape == (5, 6)


def test_protocol_hooks_build_transform_and_collate(manager, synthetic_data):
    from fsn_plugin.data.argoverse1 import Argoverse1Reader

    options = manager.hook.fsn_model_options()
    model = manager.hook.fsn_build_model(options={**options, "dim": 32}, horizon=10)
    scene = Argoverse1Reader(synthetic_data / "map_files").read_scene(synthetic_data / "val" / "data" / "130.csv")
    sample = manager.hook.fsn_transform(scene=scene, options=options)
    now = scene.num_observed - 1
    assert sample.num_nodes == int(scene.valid[:, now].sum())
    assert torch.allclose(sample.hist[:, -1], torch.zeros(sample.num_nodes, 2), atol=1e-5)  # origin at t = 19
    batch = manager.hook.fsn_collate(samples=[sample, copy.copy(sample)])
    traj, logits = model(batch)
    assert traj.shape == (2 * sample.num_nodes, 6, 10, 2)


def test_batches_move_and_cast_to_the_runs_dtype(example_batch):
    from fsn_plugin.types import move_batch

    cast = move_batch(example_batch, "cpu", torch.float64)  # a PyG batch: through its apply()
    for key, value in example_batch.to_dict().items():
        if isinstance(value, torch.Tensor):
            want = torch.float64 if value.is_floating_point() else value.dtype
            assert cast[key].dtype == want and torch.equal(cast[key].to(value.dtype), value), key
    nested = move_batch({"a": [torch.ones(2), torch.arange(3)]}, "cpu", torch.float64)
    assert nested["a"][0].dtype == torch.float64 and nested["a"][1].dtype == torch.int64
    assert move_batch(torch.ones(2), "cpu").dtype == torch.float32  # no dtype: moved only

    class Opaque:
        def to(self, device):
            return self
    with pytest.raises(TypeError, match="cannot cast a batch of type Opaque to torch.float64: it has no apply"):
        move_batch(Opaque(), "cpu", torch.float64)
    from fsn_plugin.protocol.engine import precision_dtype
    opaque = Opaque()
    assert move_batch(opaque, "cpu", precision_dtype("32")) is opaque  # only precision 64 casts


def _adapter_with_decoder(decoder_class, feature_path):
    """The example adapter whose sub-decoders are ``decoder_class`` and whose KL feature is ``feature_path``."""
    from fsn_example.plugin import ExampleAdapter
    from fsn_plugin.hookspecs import hookimpl

    class Adapter(ExampleAdapter):
        @hookimpl
        def fsn_spec(self, model):
            return dataclasses.replace(ExampleAdapter.fsn_spec(self, model), feature_path=feature_path)

        @hookimpl
        def fsn_build_decoder(self, model, horizon):
            return decoder_class(model.dim, horizon, model.num_modes)

    return Adapter()


def test_check_adapter_names_a_kl_feature_module_that_runs_twice_or_mixes_agents_and_modes(example_model, example_batch):
    from fsn_example.model import MultiModalDecoder
    from fsn_plugin.testing import AdapterCheckError

    class Twice(MultiModalDecoder):  # a recurrent-style decoder that runs its feature module once per step
        def forward(self, latent):
            self.hidden(latent.unsqueeze(1) + self.modes)
            return super().forward(latent)

    class Flat(MultiModalDecoder):  # its feature is [N·K, D]
        def __init__(self, *args):
            super().__init__(*args)
            self.flat = torch.nn.Identity()

        def forward(self, latent):
            hidden = self.hidden(latent.unsqueeze(1) + self.modes)
            hidden = self.flat(hidden.reshape(-1, hidden.shape[-1])).view_as(hidden)
            traj = self.traj(hidden).view(len(latent), self.num_modes, self.horizon, 2) * 10.0
            return traj, self.logit(hidden).squeeze(-1)

    with pytest.raises(AdapterCheckError, match="fsn_spec.feature_path: 'hidden' ran 2 times in one call of the decoder"):
        check_adapter(_adapter_with_decoder(Twice, "hidden"), example_model, example_batch)
    model = copy.deepcopy(example_model)
    model.decoder = Flat(model.dim, model.decoder.horizon, model.num_modes)
    model.decoder.load_state_dict(example_model.decoder.state_dict(), strict=False)
    with pytest.raises(AdapterCheckError, match=r"fsn_kl_features: the KL feature is \[N·K=\d+, D\] .* implement "
                                                r"fsn_kl_features"):
        check_adapter(_adapter_with_decoder(Flat, "flat"), model, example_batch)
