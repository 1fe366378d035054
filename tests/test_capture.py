"""Capture per call: threads, nesting, repeated decoders, backbones that catch Exception, hook removal,
deep copies, and check_adapter's named errors (also under ``python -O``)."""
import copy
import dataclasses
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from fsn_plugin.capture import CaptureError, hook_count
from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.plugins import PluginError
from fsn_plugin.retrofit import retrofit
from fsn_plugin.testing import AdapterCheckError, check_adapter
from tiny_backbone import CatchingNet, TinyAdapter, TinyNet, TwiceNet, tiny_batch

HORIZONS = (4, 8, 12)


def adapter(repeated="error"):
    a = TinyAdapter()
    a.repeated_calls = repeated
    return a


def all_hooks(model):
    return sum(hook_count(m) for m in model.modules())


def test_a_plain_forward_in_another_thread_is_untouched_while_fsn_encodes():
    torch.manual_seed(0)
    model = TinyNet().eval()
    fsn = retrofit(model, adapter(), HORIZONS)
    other = tiny_batch(5, seed=1)
    expected = model(other)["traj"]
    results, errors = [], []

    def plain():
        try:
            results.append(model(other)["traj"])
        except BaseException as error:  # the old shared capture state raised its stop signal here
            errors.append(error)

    def meanwhile():  # runs inside FSN's forward, between the encoder and the decoder
        if threading.current_thread() is not threading.main_thread():
            return
        thread = threading.Thread(target=plain)
        thread.start()
        thread.join()

    for _ in range(10):
        model.on_latent = meanwhile
        out = fsn(tiny_batch(3), horizon=8)
        model.on_latent = None
        assert out.prediction.traj.shape[0] == 3
    assert not errors and len(results) == 10
    assert all(torch.equal(r, expected) for r in results)


def test_an_encode_nested_in_observe_keeps_both_records():
    model = TinyNet()
    fsn = retrofit(model, adapter(), HORIZONS)
    with fsn.fsn.observe() as outer:
        model(tiny_batch(3))
        inner_latent, _ = fsn.fsn.backbone.encode(tiny_batch(7))
    latent, call = fsn.fsn.backbone.captured(outer, None)
    assert latent.shape[0] == 3 and call.args[0].shape[0] == 3 and inner_latent.shape[0] == 7


def test_a_forward_nested_inside_a_forward_is_recorded_by_its_own_capture():
    model = TinyNet()
    fsn = retrofit(model, adapter(), HORIZONS)
    inner = []
    model.on_latent = lambda: (setattr(model, "on_latent", None), inner.append(fsn(tiny_batch(7), horizon=4)))
    out = fsn(tiny_batch(3), horizon=12)
    assert out.latent.shape[0] == 3 and inner[0].latent.shape[0] == 7


def test_a_repeated_decoder_is_refused_unless_declared():
    torch.manual_seed(0)
    model = TwiceNet()
    with pytest.raises(CaptureError, match="ran a second time in one forward; declare AdapterSpec"):
        check_adapter(adapter(), model, tiny_batch(4))
    for policy, shift in (("first", 0.0), ("last", 1.0)):
        fsn = retrofit(model, adapter(policy), HORIZONS)
        latent = model.encoder(tiny_batch(4).x)
        _, call = fsn.fsn.backbone.encode(tiny_batch(4))
        with fsn.fsn.observe() as seen:
            model(tiny_batch(4))
        assert torch.allclose(call.args[0], latent + shift)
        assert torch.allclose(fsn.fsn.backbone.captured(seen, None)[1].args[0], latent + shift)
        fsn.remove()
    check_adapter(adapter("last"), model, tiny_batch(4))  # the model's output is the last call's


def test_a_backbone_catching_exception_does_not_swallow_the_stop():
    model = CatchingNet()
    fsn = retrofit(model, adapter(), HORIZONS)
    latent, _ = fsn.fsn.backbone.encode(tiny_batch(3))
    assert latent.shape == (3, 8) and not model.caught


def test_hooks_are_counted_removed_and_restored():
    model = TinyNet()
    fsns = [retrofit(model, adapter(), HORIZONS) for _ in range(3)]
    assert hook_count(model.encoder) == 2 and hook_count(model.decoder) == 2  # one pair, three users
    fsns[0].remove()
    assert fsns[1](tiny_batch(2), horizon=4).latent.shape[0] == 2  # the others still capture
    with pytest.raises(PluginError, match="hooks were removed"):
        fsns[0](tiny_batch(2))
    fsns[1].remove()
    fsns[2].remove()
    assert all_hooks(model) == 0
    with retrofit(model, adapter(), HORIZONS).fsn as flexi:
        assert flexi(tiny_batch(2), horizon=8).horizon.tolist() == [8, 8]
    assert all_hooks(model) == 0


def test_check_adapter_restores_the_model_when_it_fails():
    class WrongPrediction(TinyAdapter):
        @hookimpl
        def fsn_prediction(self, model, batch, output, index):
            return super().fsn_prediction(model, batch, output, index).select(torch.arange(1))

    model = TinyNet().train()
    with pytest.raises(AdapterCheckError, match=r"fsn_prediction: traj must be \[N=4, K=3, F=12, 2\], got \(1, 3, 12, 2\)"):
        check_adapter(WrongPrediction(), model, tiny_batch(4))
    assert model.training and all_hooks(model) == 0
    check_adapter(adapter(), model, tiny_batch(4))  # a decoder returning a dict with a string in it
    assert model.training and all_hooks(model) == 0


def test_a_deep_copy_of_a_retrofitted_model_captures_its_own_modules():
    torch.manual_seed(0)
    model = TinyNet().eval()
    retrofit(model, adapter(), HORIZONS)
    twin = copy.deepcopy(model)
    with torch.no_grad():
        twin.encoder[0].weight.mul_(2.0)
    fsn = retrofit(twin, adapter(), HORIZONS)
    assert hook_count(twin.encoder) == 2 and hook_count(twin.decoder) == 2
    latent, _ = fsn.fsn.backbone.encode(tiny_batch(3))
    assert torch.allclose(latent, twin.encoder(tiny_batch(3).x))
    assert not torch.allclose(latent, model.encoder(tiny_batch(3).x))
    torch.testing.assert_close(model(tiny_batch(3))["traj"], TinyNet.forward(model, tiny_batch(3))["traj"])


def test_a_missing_module_path_names_fsn_spec():
    class Misplaced(TinyAdapter):
        @hookimpl
        def fsn_spec(self, model):
            return dataclasses.replace(super().fsn_spec(model), decoder_path="head")

    with pytest.raises(PluginError, match="fsn_spec.decoder_path: TinyNet has no submodule 'head'"):
        retrofit(TinyNet(), Misplaced(), HORIZONS)


def test_check_adapter_raises_under_python_O():
    script = (
        "import torch\n"
        "from fsn_plugin.testing import AdapterCheckError, check_adapter\n"
        "from fsn_plugin.hookspecs import hookimpl\n"
        "from tiny_backbone import TinyAdapter, TinyNet, tiny_batch\n"
        "class Wrong(TinyAdapter):\n"
        "    @hookimpl\n"
        "    def fsn_select_agents(self, model, call, index):\n"
        "        return call\n"
        "try:\n"
        "    check_adapter(Wrong(), TinyNet(), tiny_batch(4))\n"
        "except AdapterCheckError as error:\n"
        "    print('refused', error.hook)\n")
    done = subprocess.run([sys.executable, "-O", "-c", script], capture_output=True, text=True,
                          cwd=Path(__file__).parent, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("refused fsn_select_agents")
