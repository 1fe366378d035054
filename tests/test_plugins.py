"""Plugin discovery, error isolation, adapter validation, and the hook documentation contract."""
import sys

import pytest

from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.plugins import AdapterManager, PluginError, build_registry

@pytest.fixture
def third_party(tmp_path, monkeypatch):
    """A fake installed distribution with one good and one broken ``fsn_plugin`` entry point."""
    (tmp_path / "toy_adapter.py").write_text(
        "from fsn_plugin.hookspecs import hookimpl\n"
        "class Toy:\n    pass\n"
        "@hookimpl\ndef fsn_register_adapters(register):\n    register('toy', Toy)\n"
        "@hookimpl\ndef fsn_register_scores(register):\n    register('zero', lambda p, g, m, h: p.sum() * 0)\n")
    dist = tmp_path / "toy_adapter-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-adapter\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fsn_plugin]\ntoy = toy_adapter\nbroken = no_such_module_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("toy_adapter", None)


def test_bundled_adapter_registers_through_its_entry_point():
    registry = build_registry()
    assert "example" in registry.adapters
    assert registry.adapters["example"].source.startswith("entry point example = fsn_example.plugin")
    assert {"frechet", "fdk", "soft_frechet", "ade", "fde"} <= set(registry.scores)


def test_third_party_entry_points_and_a_broken_one(third_party, monkeypatch):
    monkeypatch.delenv("FSN_STRICT_PLUGINS", raising=False)
    with pytest.warns(UserWarning, match="skipped broken entry point broken = no_such_module_xyz"):
        registry = build_registry()
    assert registry.adapters["toy"].source.startswith("entry point toy = toy_adapter (toy-adapter)")
    assert "zero" in registry.scores
    assert [label for label, _ in registry.broken] == ["broken = no_such_module_xyz (toy-adapter)"]


def test_strict_mode_makes_a_broken_entry_point_fatal(third_party, monkeypatch):
    monkeypatch.setenv("FSN_STRICT_PLUGINS", "1")
    with pytest.raises(PluginError, match="no_such_module_xyz"):
        build_registry()


def test_autoload_off_loads_only_builtins(third_party):
    registry = build_registry(autoload=False)
    assert registry.adapters == {} and "frechet" in registry.scores and registry.broken == []


def test_incomplete_adapter_is_refused_with_the_missing_hooks():
    class HalfAdapter:
        @hookimpl
        def fsn_spec(self, model):
            return None

        @hookimpl
        def fsn_targets(self, model, batch):
            return None

    with pytest.raises(PluginError, match="missing required hooks: fsn_build_decoder, fsn_prediction, fsn_loss"):
        AdapterManager(HalfAdapter())


def test_the_defaults_answer_after_the_adapter_and_only_where_it_gives_none(example_model, example_batch):
    # every manager holds the defaults plugin (trylast): HiVT has no fsn_warm_start, HPNet's returns None at
    # its proposal stage; both fall through to the default, which copies the decoder's leading rows
    import torch

    from fsn_example.plugin import ExampleAdapter

    calls = []

    class Declining(ExampleAdapter):
        @hookimpl
        def fsn_warm_start(self, model, decoder, horizon):
            calls.append(horizon)
            return None

    manager = AdapterManager(Declining())
    assert manager.implements("fsn_warm_start") and not manager.implements("fsn_decoder_call")
    assert len(manager.hook.fsn_warm_start.get_hookimpls()) == 2  # the adapter's and the default
    assert not AdapterManager("example").implements("fsn_warm_start")
    decoder = manager.hook.fsn_build_decoder(model=example_model, horizon=12, stage=None)
    assert manager.hook.fsn_warm_start(model=example_model, decoder=decoder, horizon=12, stage=None) is True
    assert calls == [12]
    source = example_model.decoder.state_dict()
    for key, value in decoder.state_dict().items():  # equal shapes copied, the output layer's leading rows
        assert torch.equal(value, source[key][: value.shape[0]] if value.shape != source[key].shape else source[key])


def test_fsn_select_agents_is_required_for_an_agent_separable_decoder_only(example_model):
    import dataclasses

    from fsn_example.plugin import ExampleAdapter
    from fsn_plugin.backbone import BackboneView

    class NoSelect(ExampleAdapter):
        fsn_select_agents = None  # not a hook any more

    with pytest.raises(PluginError, match="an agent-separable decoder .* needs the fsn_select_agents hook"):
        BackboneView(example_model, NoSelect())

    class Across(NoSelect):
        @hookimpl
        def fsn_spec(self, model):
            return dataclasses.replace(ExampleAdapter.fsn_spec(self, model), agent_separable=False)

        @hookimpl
        def fsn_select_output(self, model, output, index):
            return tuple(part[index] for part in output)

    BackboneView(example_model, Across()).remove()  # runs the full call and keeps rows: no selection needed


def test_adapter_with_a_wrong_hook_signature_is_refused():
    class Wrong:
        @hookimpl
        def fsn_spec(self, model, extra):
            return None

    with pytest.raises(PluginError, match="adapter 'Wrong'"):
        AdapterManager(Wrong())


def test_unknown_adapter_name():
    with pytest.raises(PluginError, match="adapter 'nope' is not installed; installed adapters: .*example"):
        AdapterManager("nope")


def test_register_plugin_by_hand(monkeypatch):
    from fsn_plugin import plugins

    monkeypatch.setattr(plugins, "_registry", build_registry())

    class Manual:
        @hookimpl
        def fsn_register_scores(self, register):
            register("endpoint_x", lambda pred, gt, mask, horizons: (pred - gt)[..., [h - 1 for h in horizons], 0].abs())

    plugins.register_plugin(Manual(), name="manual scores")
    assert plugins.get_registry().scores["endpoint_x"].source == "manual scores"
    import torch

    from fsn_plugin.score.scores import horizon_scores

    gt = torch.zeros(1, 30, 2)
    pred = torch.ones(1, 1, 30, 2)
    endpoint_x = plugins.get_score("endpoint_x")
    assert torch.allclose(horizon_scores(pred, gt, [5, 10], score=endpoint_x), torch.tensor([[1 / 5, 1 / 10]]))
