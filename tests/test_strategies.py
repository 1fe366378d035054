"""Strategies as plugins: a comparison run end to end on generated scenes, a third-party strategy through
the entry-point group, LaKD's soft-masking and FLN's per-length parameters against direct computations."""
import json
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from fsn_plugin.cli import main
from fsn_plugin.config import ConfigError, load_config
from tests.test_protocol import tiny_config

STRATEGIES = ["orig", "rm", "fln", "isolated", "lakd", "fsn", "fsn+lakd", "fsn+fln"]


def comparison_config(data, out, strategies=STRATEGIES, **sections):
    path = tiny_config(data, out, name="compare", train={"epochs": 1}, apm={"epochs": 1})
    config = yaml.safe_load(path.read_text())
    config.update(strategies=strategies, seeds=[0], compare={"epochs": 1, "lengths": [2, 10]},
                  fln={"lengths": [5, 20]}, isolated={"lengths": [5, 20]}, **sections)
    path.write_text(yaml.safe_dump(config))
    return path


@pytest.fixture(scope="module")
def compared(synthetic_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert main(["run", str(comparison_config(synthetic_data, out)), "--quiet"]) == 0
    return out / "compare"


def test_a_comparison_run_trains_every_strategy_and_its_control_and_fills_the_matrix(compared):
    manifest = json.loads((compared / "manifest.json").read_text())
    stages = manifest["stages"]
    # fln and lakd make 2 and 3 passes per epoch, fsn+lakd 3 + 1: their controls fine-tune 2x, 3x, 4x as long
    for stage in ("ir", "rm_s0", "fln_s0", "lakd_s0", "labels", "apm_frechet", "fsn_frechet_kl_s0",
                  "lakd_s0_labels", "lakd_s0_fsn_frechet_kl_s0", "fln_s0_fsn_frechet_kl_s0", "orig+ft_s0",
                  "orig+ft2x_s0", "orig+ft3x_s0",
                  "orig+ft4x_s0", "matrix"):
        assert stages[stage]["status"] == "done", stage
    assert len(stages["orig+ft3x_s0"]["final"]) and stages["orig+ft3x_s0"]["final"]["epoch"] == 3
    assert {"kl", "xi"} <= set(stages["lakd_s0"]["final"]) and "calibration" in stages["fln_s0"]["final"]
    with np.load(compared / "matrix.npz") as columns:
        keys = set(columns.files)
    for name in STRATEGIES + ["orig+ft", "orig+ft2x", "orig+ft3x", "orig+ft4x"]:
        for length in (2, 10, 20):  # the full history is always evaluated
            assert f"minFDE/{name}/s0@L{length}" in keys
    summary = json.loads((compared / "comparison.json").read_text())
    assert summary["strategies"]["lakd"]["control"] == "orig+ft3x" == summary["strategies"]["fsn+fln"]["control"]
    # FLN's Isolated Training: one model per length, each fine-tuned on its own cut; control of 2 passes
    assert summary["strategies"]["isolated"]["control"] == "orig+ft2x"
    assert stages["isolated_s0_L5"]["status"] == stages["isolated_s0_L20"]["status"] == "done"
    assert summary["meta"]["order"][-4:] == ["orig+ft", "orig+ft2x", "orig+ft3x", "orig+ft4x"]  # added, fewest passes first
    assert summary["strategies"]["lakd"]["cost"] == 1 + 3 and summary["strategies"]["orig"]["cost"] == 1
    text = (compared / "comparison.md").read_text()
    assert "reported by LaKD" in text and "| fsn+lakd" in text
    # the gate reads orig against orig+ft on full histories at F, and the page ends with it
    verdict = json.loads((compared / "gate.json").read_text())
    assert verdict == summary["gate"] and (verdict["base"], verdict["control"]) == ("orig", "orig+ft")
    cells = summary["strategies"]["orig+ft"]["vs_reference"]["cells"]["20"]["30"]["minFDE"]
    assert verdict["control_gain_30"]["mean"] == pytest.approx(cells["mean"])
    assert verdict["curve"] == stages["ir"]["curve"] and verdict["cv_minfde_30"] > 0
    assert "## Convergence gate" in text and (text.startswith("**Not converged") != verdict["converged"])


def test_strategies_see_history_only_through_truncation(compared):
    """orig at the full length is the plain backbone; at 2 steps its errors differ (it saw less)."""
    with np.load(compared / "matrix.npz") as columns:
        full, short = columns["minFDE/orig/s0@L20"], columns["minFDE/orig/s0@L2"]
    counted = ~np.isnan(full)
    assert counted.any() and not np.allclose(full[counted], short[counted])


def test_a_rerun_of_a_finished_comparison_trains_nothing(compared, synthetic_data, capsys):
    config = compared.parent / "compare.yaml"
    assert main(["run", str(config)]) == 0
    assert "==" not in capsys.readouterr().out


@pytest.mark.parametrize("override, message", [
    ("strategies=[orig,nope]", "unknown strategy 'nope'"),
    ("strategies=[rm]", "'compare.reference' is 'orig'"),
    ("lakd.truncations=two", "'lakd.truncations' must be like its default 3"),
    ("compare.lengths=[1,5]", "'compare.lengths' must be a list of observation lengths (steps >= 2"),
    ("strategies=[orig,orig+ft0x]", "unknown strategy 'orig+ft0x'"),
    ("horizons.table=[5,10]", "a comparison reads 'horizons.table' at F = 30"),
    ("fln.lengths=5", "'fln.lengths' must be like its default []"),
])
def test_bad_strategy_keys_are_refused_by_name(synthetic_data, tmp_path, override, message):
    path = comparison_config(synthetic_data, tmp_path)
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(path, [override])


@pytest.mark.parametrize("strategy, override, message", [
    ("rm", "rm.min_length=1", "'rm.min_length' must lie in 2..20"),
    ("lakd", "lakd.min_length=21", "'lakd.min_length' must lie in 2..20"),
    ("lakd", "lakd.truncations=1", "'lakd.truncations' must be at least 2"),
    ("fln", "fln.divergence=l1", "'fln.divergence' must be mse or kl"),
])
def test_bad_strategy_options_are_refused_before_anything_trains(synthetic_data, tmp_path, capsys, strategy,
                                                                 override, message):
    path = comparison_config(synthetic_data, tmp_path, strategies=["orig", strategy])
    assert main(["run", str(path), "-o", override, "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "compare" / "checkpoints" / "ir.pt").exists()


def test_each_stage_depends_on_its_own_strategy_section_only(synthetic_data, tmp_path):
    """Trimming the evaluated lengths or changing LaKD's keys retrains nothing of FSN or FLN; a paper-protocol
    stage recorded before strategies existed still matches."""
    from fsn_plugin.protocol.manifest import stage_keys

    config = load_config(comparison_config(synthetic_data, tmp_path))
    lakd, fln, labels, matrix = (set(stage_keys(s, config)) for s in ("lakd_s0", "fln_s0", "labels", "matrix"))
    assert "lakd.gamma" in lakd and "fln.lengths" not in lakd and "compare.lengths" not in lakd
    assert "fln.lengths" in fln and not any(k.startswith(("lakd.", "rm.", "fln.")) for k in labels)
    assert "lakd.gamma" in stage_keys("lakd_s0_fsn_frechet_kl_s0", config)  # fsn+lakd's stages
    assert {"strategies", "compare.lengths", "lakd.gamma", "fln.lengths", "compare.epochs"} <= matrix
    assert "compare.epochs" in lakd and "strategies" not in labels


def test_bad_fln_lengths_are_refused_before_anything_trains(synthetic_data, tmp_path, capsys):
    path = comparison_config(synthetic_data, tmp_path, strategies=["orig", "fln"])
    assert main(["run", str(path), "-o", "fln.lengths=[5,40]", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "'fln.lengths' must be a list of observation lengths in 2..20" in err
    assert not (tmp_path / "compare" / "checkpoints" / "ir.pt").exists()


# ---------------------------------------------------------------- a strategy from another package

ROOT = Path(__file__).resolve().parents[1]


def documented_strategy() -> str:
    """The third-party strategy of docs/strategies.md, as its reader would copy it."""
    text = (ROOT / "docs" / "strategies.md").read_text()
    return text.split("```python\n# my_strategies.py\n", 1)[1].split("```", 1)[0]


def test_the_documented_third_party_strategy_joins_through_the_entry_point_group(synthetic_data, tmp_path,
                                                                                 monkeypatch, capsys):
    from fsn_plugin import plugins

    (tmp_path / "my_strategies.py").write_text(documented_strategy())
    dist = tmp_path / "my_strategies-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-strategies\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fsn_plugin]\nshort = my_strategies\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "_registry", None)
    try:
        assert main(["plugins"]) == 0
        assert "short          from entry point short = my_strategies (my-strategies)" in capsys.readouterr().out
        path = comparison_config(synthetic_data, tmp_path, strategies=["orig", "short"], short={"length": 3})
        assert main(["run", str(path), "--quiet"]) == 0
        run = tmp_path / "compare"
        summary = json.loads((run / "comparison.json").read_text())
        assert summary["strategies"]["short"]["control"] == "orig+ft"
        assert json.loads((run / "manifest.json").read_text())["stages"]["short_s0"]["status"] == "done"
        assert "| short" in (run / "comparison.md").read_text()
        assert main(["run", str(path), "-o", "short.length=x", "--quiet"]) == 2  # its section is checked too
        assert "'short.length' must be like its default 5" in capsys.readouterr().err
    finally:
        sys.modules.pop("my_strategies", None)
        monkeypatch.setattr(plugins, "_registry", None)


# ---------------------------------------------------------------- LaKD's parts against direct computations


def test_soft_mask_masks_by_the_earlier_variants_importance_and_then_adds_its_own():
    """Eq. 7 scales by the importance accumulated before this update (none at the first), Eq. 4's importance is
    |dL/dg| of a gate g = 1 on each output unit (autograd below), Eq. 5 normalises it per layer, Eq. 6 keeps
    the element-wise max."""
    from fsn_plugin.strategies.lakd import SoftMask

    torch.manual_seed(0)
    layer = nn.Linear(5, 4)
    mask = SoftMask(nn.Sequential(layer))

    def gradients(x):
        layer.zero_grad()
        gate = torch.ones(4, requires_grad=True)
        ((layer(x) * gate) ** 3).sum().backward()
        z = (gate.grad.abs() - gate.grad.abs().mean()) / gate.grad.abs().std()
        return layer.weight.grad.clone(), layer.bias.grad.clone(), (torch.tanh(z) + 1) / 2

    grad_w, grad_b, first = gradients(torch.randn(7, 5))
    mask.apply_(0.5)
    assert torch.equal(layer.weight.grad, grad_w) and torch.equal(layer.bias.grad, grad_b)  # I^(0) = 0
    assert torch.allclose(mask.importance_0, first, atol=1e-6)
    grad_w, grad_b, second = gradients(torch.randn(7, 5))
    mask.apply_(0.5)
    assert torch.allclose(layer.weight.grad, grad_w * (1 - 0.5 * first)[:, None], atol=1e-6)
    assert torch.allclose(layer.bias.grad, grad_b * (1 - 0.5 * first), atol=1e-6)
    assert torch.allclose(mask.importance_0, torch.maximum(first, second), atol=1e-6)
    mask.restart()
    assert not mask.importance_0.any()


def test_soft_mask_covers_attention_projections():
    from fsn_plugin.strategies.lakd import SoftMask

    attention = nn.MultiheadAttention(8, 2)
    mask = SoftMask(nn.Sequential(attention))
    assert [(type(m).__name__, w) for m, w, _ in mask.layers] == [("MultiheadAttention", "in_proj_weight"),
                                                                   ("NonDynamicallyQuantizableLinear", "weight")]
    assert mask.importance_0.shape == (24,)  # query, key and value rows


@pytest.mark.parametrize("reg, gamma, xi", [(-0.3, -1.0, 0.3), (-2.5, -1.0, 1.0), (0.4, -1.0, 0.0), (-0.5, 2.0, -1.0)])
def test_soft_mask_strength_follows_the_paper(reg, gamma, xi):
    from fsn_plugin.strategies.lakd import SoftMask

    assert SoftMask.xi(reg, gamma) == pytest.approx(xi)


def test_lakd_distance_teacher_rule_and_kl_match_the_paper_on_hand_built_cases():
    from fsn_plugin.strategies.lakd import latent_kl, sequential_teacher, trajectory_distance

    traj = torch.tensor([[[[0.0, 0.0], [1.0, 0.0]], [[0.0, 3.0], [0.0, 4.0]]]])  # [1, K=2, T=2, 2]
    future = torch.tensor([[[0.0, 0.0], [2.0, 0.0]]])
    # Eq. 2: min over modes of sqrt(sum of squared displacements): mode 1 gives sqrt(0 + 1), mode 2 sqrt(9 + 20)
    assert float(trajectory_distance(traj, future, torch.tensor([[True, True]]))) == pytest.approx(1.0)
    assert float(trajectory_distance(traj, future, torch.tensor([[True, False]]))) == pytest.approx(0.0)
    assert torch.isinf(trajectory_distance(traj, future, torch.tensor([[False, False]]))).all()
    # an agent distils when its current cut is worse than its good one; a tie or a better cut takes over
    good, current = torch.tensor([1.0, 2.0, 1.0, 3.0]), torch.tensor([0.5, 3.0, 1.0, float("inf")])
    assert sequential_teacher(good, current).tolist() == [False, True, False, False]
    # Eq. 3: KL(V_m || V_good)
    current_latent, good_latent = torch.randn(3, 8), torch.randn(3, 8)
    direct = (current_latent.softmax(-1) * (current_latent.log_softmax(-1) - good_latent.log_softmax(-1))).sum(-1)
    assert torch.allclose(latent_kl(current_latent, good_latent, 1.0), direct, atol=1e-6)


def test_fit_runs_after_backward_between_the_backward_pass_and_the_optimizer_step(tmp_path):
    from fsn_plugin.protocol.training import fit

    torch.manual_seed(0)
    model = nn.Linear(3, 1)
    before = [p.detach().clone() for p in model.parameters()]
    data = [torch.randn(4, 3) for _ in range(3)]

    def zero_grads(terms):
        assert all(p.grad is not None for p in model.parameters())  # after backward
        for p in model.parameters():
            p.grad.zero_()

    fit("t", [model], lambda x, forward: {"total": forward(x).pow(2).mean()}, lambda e: data, epochs=2, lr=0.1,
        weight_decay=0.0, grad_clip=None, checkpoint=tmp_path / "t.pt", seed=0, progress=False, log=lambda m: None,
        after_backward=zero_grads)
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))


# ---------------------------------------------------------------- FLN's per-length parameters


def test_fln_lengths_each_get_their_own_parameters_starting_from_the_trained_ones():
    import copy

    from fsn_plugin.strategies.fln import closest, specialise, use_length

    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 4), nn.LayerNorm(4), nn.Linear(4, 2))
    x = torch.randn(5, 4)
    expected = model(x).detach()
    fln = copy.deepcopy(model)
    specialise(fln, ["1"], [5, 20])
    for length in (5, 20):
        use_length(fln, length)
        assert torch.allclose(fln(x), expected)
    use_length(fln, 5)
    fln(x).sum().backward()
    values = fln[1].parametrizations.weight[0].values
    assert values["5"].grad is not None and values["20"].grad is None
    assert fln[1].parametrizations.weight.original.grad is None
    with torch.no_grad():
        values["5"].mul_(2.0)
    assert not torch.allclose(fln(x), expected)
    use_length(fln, 17)  # the closest trained length is 20
    assert torch.allclose(fln(x), expected)
    assert torch.equal(model(x), expected)  # the model it was copied from is unchanged
    assert closest([5, 20], 12) == 5 and closest([4, 8], 6) == 8 and closest([3, 8, 20], 2) == 3
    reloaded = copy.deepcopy(model)
    specialise(reloaded, ["1"], [5, 20])
    reloaded.load_state_dict(fln.state_dict())
    use_length(reloaded, 5)
    use_length(fln, 5)
    assert torch.allclose(reloaded(x), fln(x))


def test_fine_tuned_strategies_are_selected_on_the_mean_over_the_observation_lengths(compared):
    # every fine-tuning starts from orig and is scored alike: the dev minFDE at F averaged over compare.lengths
    # (2 and 10 of 20 here), worse than orig's own full-history dev minFDE, which selects IR
    stages = json.loads((compared / "manifest.json").read_text())["stages"]
    start = {name: stages[name]["curve"][0][1] for name in ("rm_s0", "fln_s0", "lakd_s0", "orig+ft_s0", "orig+ft3x_s0")}
    assert max(start.values()) - min(start.values()) < 1e-9, start
    ir = stages["ir"]["curve"][stages["ir"]["best_epoch"]][1]
    assert start["rm_s0"] > ir + 0.05, (start, ir)  # the full-history metric would give ir exactly


def test_two_processes_compare_as_one_with_the_doubled_batch(synthetic_data, tmp_path):
    """rm's and LaKD's random cuts are keyed by sample, LaKD's KL, FLN's calibration and the soft-masking
    strength are global means: two DDP ranks train what one process trains on their joined batches."""
    from tests.test_engine import finish, launch

    strategies = ["orig", "rm", "fln", "lakd"]
    one = comparison_config(synthetic_data, tmp_path / "one", strategies=strategies)
    two = comparison_config(synthetic_data, tmp_path / "two", strategies=strategies)
    finish(launch(two, "-o", "train.batch_size=8", "--devices", "2", "--strategy", "ddp"))
    finish(launch(one))
    with np.load(tmp_path / "one" / "compare" / "matrix.npz") as a, np.load(tmp_path / "two" / "compare" / "matrix.npz") as b:
        compared = [key for key in a.files if key.startswith("minFDE/")]
        # the 4 strategies and the controls orig+ft, orig+ft2x, orig+ft3x at 3 lengths, and CV
        assert len(compared) == 7 * 3 + 1
        for key in compared:
            np.testing.assert_allclose(b[key], a[key], rtol=5e-5, atol=1e-5, err_msg=key)
    stages = [json.loads((tmp_path / run / "compare" / "manifest.json").read_text())["stages"] for run in ("one", "two")]
    for name, entry in stages[0].items():  # the convergence rule kept the same epoch of every stage
        assert (entry.get("best_epoch"), entry.get("stopped_epoch")) == \
            (stages[1][name].get("best_epoch"), stages[1][name].get("stopped_epoch")), name


NEGATIVE_ADAPTER = """
from fsn_example.plugin import ExampleAdapter
from fsn_plugin.hookspecs import hookimpl


class NegativeExample(ExampleAdapter):
    \"\"\"The example backbone with its regression loss shifted down by 100: negative, as a Laplace NLL becomes.\"\"\"

    @hookimpl
    def fsn_loss(self, model, batch, output, index, horizon):
        terms = super().fsn_loss(model, batch, output, index, horizon)
        return {**terms, "reg": terms["reg"] - 100.0}


@hookimpl
def fsn_register_adapters(register):
    register("example_negative", NegativeExample)
"""


def test_soft_masking_on_a_negative_loss_trains_the_same_on_two_processes_as_on_one(synthetic_data, tmp_path,
                                                                                   monkeypatch):
    """LaKD's Eq. 8 masks only while L_reg < 0: on a backbone whose loss is negative xi is on at every update,
    and both its value (from the global regression loss) and the importance it scales (from the gradients)
    must be those of the global batch for the two ranks to train what one process trains."""
    from tests.test_engine import finish, launch

    (tmp_path / "negative_example.py").write_text(NEGATIVE_ADAPTER)
    dist = tmp_path / "negative_example-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: negative-example\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fsn_plugin]\nnegative = negative_example\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    runs = {}
    for name, args in (("one", ()), ("two", ("-o", "train.batch_size=8", "--devices", "2", "--strategy", "ddp"))):
        config = comparison_config(synthetic_data, tmp_path / name, strategies=["orig", "lakd"], adapter="example_negative",
                                   lakd={"gamma": -0.001})  # xi = 0.001 * |L_reg| about 0.1: not clipped at 1
        finish(launch(config, *args))
        runs[name] = tmp_path / name / "compare"
    lakd = json.loads((runs["one"] / "manifest.json").read_text())["stages"]["lakd_s0"]["final"]
    assert 0.05 < lakd["xi"] < 0.2  # the masking was on, xi = min(gamma * L_reg, 1)
    with np.load(runs["one"] / "matrix.npz") as a, np.load(runs["two"] / "matrix.npz") as b:
        compared = [key for key in a.files if key.startswith("minFDE/lakd")]
        assert compared
        for key in compared:
            np.testing.assert_allclose(b[key], a[key], rtol=5e-5, atol=1e-5, err_msg=key)


class OneProcessHarness:
    """What lakd_step needs of a harness, for one process (the real one needs a run)."""

    F, history_steps, reduce = 30, 20, None
    cfg = {"horizons": {"table": [10, 30]}}

    def truncate(self, view, batch, steps):
        if isinstance(steps, int):  # as the real harness: one length for every agent
            steps = torch.full((batch.num_nodes,), steps)
        return view.manager.hook.fsn_truncate_history(model=view.model, batch=batch, steps=steps)

    def random_lengths(self, view, batch, low, samples, draw=0):
        return torch.full((batch.num_nodes,), 2 + draw * 5)

    def reduce_mean(self, value):
        return value

    def global_mean(self, total, count):
        return total / max(count, 1)


def lakd_variants(example_model, example_batch, options, mask=None, variants=2):
    """LaKD's first ``variants`` variants of one batch on a copy of the example model, each with its backward
    and after-backward (no optimizer step): [(terms, {parameter: gradient})]."""
    import copy

    from fsn_plugin.backbone import BackboneView
    from fsn_plugin.strategies.lakd import LaKD, SoftMask, lakd_step

    model = copy.deepcopy(example_model)
    view = BackboneView(model, "example")
    mask = SoftMask(model) if mask else None
    step, after_backward = lakd_step(OneProcessHarness(), view, {**LaKD.defaults, **options}, mask)
    out = []
    for m in range(variants):
        model.zero_grad()
        terms = step((example_batch, None, list(range(6)), m), model)
        terms["total"].backward()
        after_backward(terms)
        out.append((terms, {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}))
    return out


@pytest.mark.parametrize("shift, masked", [(0.0, False), (-100.0, True)])
def test_lakd_masks_gradients_only_while_its_regression_loss_is_negative(example_model, example_batch, monkeypatch,
                                                                        shift, masked):
    """The example's SmoothL1 is >= 0: xi = 0 and LaKD with masking steps exactly as without; shifted below 0
    (as a Laplace NLL gets), xi = 1 and, from the second variant on, the units the first found important
    stop moving (every linear layer)."""
    import fsn_example.plugin

    loss = fsn_example.plugin.best_mode_loss
    monkeypatch.setattr(fsn_example.plugin, "best_mode_loss", lambda *a: {**(t := loss(*a)), "reg": t["reg"] + shift})
    plain = lakd_variants(example_model, example_batch, {"soft_mask": False})
    soft = lakd_variants(example_model, example_batch, {"soft_mask": True}, mask=True)
    assert [float(t["xi"]) for t, _ in soft] == [1.0 if masked else 0.0] * 2
    from fsn_plugin.strategies.lakd import unit_layers

    names = {id(module): name for name, module in example_model.named_modules()}
    linear = {f"{names[id(module)]}.{leaf}" for module, weight, bias in unit_layers(example_model)
              for leaf in (weight, bias) if leaf}
    assert "encoder.map_attention.in_proj_weight" in linear  # attention projections are units too
    for m, changed in ((0, False), (1, masked)):  # the first variant has no earlier importance to mask by
        (_, without), (_, with_mask) = plain[m], soft[m]
        assert without.keys() == with_mask.keys() and linear & without.keys()
        for name, grad in without.items():
            assert torch.equal(grad, with_mask[name]) != (changed and name in linear), (m, name)


def test_lakd_later_variants_distil_into_the_agents_they_predict_worse(example_model, example_batch):
    """Variant 1 has no teacher; variant 2's KL term is the mean over the agents whose cut is worse than their
    first one, and it enters the loss with weight lakd.lambda_kl."""
    (first, _), (second, _) = lakd_variants(example_model, example_batch, {"soft_mask": False, "lambda_kl": 2.0})
    assert float(first["kl"].detach()) == 0.0 and float(second["kl"].detach()) > 0
    for terms in (first, second):
        expected = terms["reg"] + terms["cls"] + 2.0 * terms["kl"]
        assert float(terms["total"].detach()) == pytest.approx(float(expected.detach()))


def test_lakd_steps_every_batch_once_per_variant_in_a_row():
    from fsn_plugin.protocol.harness import Repeated

    items = [("a", 0), ("b", 1), ("c", 2), ("d", 3)]
    assert [x[0] + str(x[-1]) for x in Repeated(items, 3, 1)][:6] == ["a0", "a1", "a2", "b0", "b1", "b2"]
    grouped = list(Repeated(items, 2, 2))  # two micro-batches per optimizer step: the group repeats
    assert [x[0] + str(x[-1]) for x in grouped] == ["a0", "b0", "a1", "b1", "c0", "d0", "c1", "d1"]
    assert len(Repeated(items, 3, 2)) == 12


def test_fln_trains_every_length_through_its_own_parameters_and_calibrates(example_model, example_batch):
    """One FLN step: each trained length's per-length parameters get a gradient (the step switches length), and
    the calibration term enters the loss with its weight."""
    import copy

    from fsn_plugin.backbone import BackboneView
    from fsn_plugin.strategies.fln import FLN, fln_step, specialise

    model = copy.deepcopy(example_model)
    view = BackboneView(model, "example")
    lengths = [3, 8, 20]
    specialise(model, view.manager.hook.fsn_length_specific(model=model), lengths)
    options = {**FLN.defaults, "calibration_weight": 3.0}
    terms = fln_step(OneProcessHarness(), view, options, lengths)((example_batch, None, list(range(6))), model)
    terms["total"].backward()
    assert float(terms["calibration"].detach()) > 0
    assert float(terms["total"].detach()) == pytest.approx(float((terms["reg"] + terms["cls"] + 3.0 * terms["calibration"]).detach()))
    per_length = [m for m in model.modules() if type(m).__name__ == "_PerLength"]
    assert per_length
    for module in per_length:
        for length in lengths:
            grad = module.values[str(length)].grad
            assert grad is not None and grad.abs().sum() > 0, length


def test_fln_predicts_each_length_with_that_lengths_parameters(example_model, example_batch):
    import copy

    from fsn_plugin.backbone import BackboneView
    from fsn_plugin.strategies.fln import fln_predictor, specialise

    model = copy.deepcopy(example_model).eval()
    view = BackboneView(model, "example")
    specialise(model, view.manager.hook.fsn_length_specific(model=model), [3, 20])
    predict = fln_predictor(OneProcessHarness(), view).predict
    with torch.no_grad():
        before = {length: predict(example_batch, length)[0][0].traj.clone() for length in (3, 20)}
        for module in model.modules():
            if type(module).__name__ == "_PerLength":
                module.values["20"].add_(1.0)  # only the longest sub-network changes
        assert torch.equal(predict(example_batch, 3)[0][0].traj, before[3])
        assert not torch.equal(predict(example_batch, 20)[0][0].traj, before[20])


def test_rm_trains_on_truncated_histories(example_model, example_batch, monkeypatch):
    from fsn_plugin.backbone import BackboneView
    from fsn_plugin.strategies.base import backbone_step
    from fsn_plugin.strategies.rm import rm_step

    harness, view = OneProcessHarness(), BackboneView(example_model, "example")
    seen = []
    monkeypatch.setattr(harness, "truncate", lambda v, b, steps: seen.append(steps) or OneProcessHarness.truncate(harness, v, b, steps))
    full = backbone_step(harness, view)((example_batch, None, list(range(6))), example_model)
    cut = rm_step(harness, view, 2)((example_batch, None, list(range(6))), example_model)
    assert len(seen) == 1 and int(seen[0].max()) == 2 and float(cut["total"]) != float(full["total"])


def test_reduce_mean_is_the_mean_over_ranks_whatever_their_counts():
    from fsn_plugin.protocol.harness import Harness

    harness = Harness.__new__(Harness)
    other_rank = torch.tensor([4.0, 1.0], dtype=torch.float64)  # another rank's value and its count of 1
    harness.reduce = lambda values: values + other_rank
    assert float(harness.reduce_mean(torch.tensor(2.0))) == pytest.approx(3.0)
    harness.reduce = None
    assert float(harness.reduce_mean(torch.tensor(2.0))) == 2.0


def test_isolated_training_predicts_each_length_with_the_closest_lengths_own_model(example_model, example_batch):
    import copy

    from fsn_plugin.backbone import BackboneView
    from fsn_plugin.strategies.fln import isolated_predictor

    views = {}
    for length, shift in ((5, 0.0), (20, 1.0)):
        model = copy.deepcopy(example_model).eval()
        with torch.no_grad():
            for p in model.parameters():
                p.add_(shift * 0.01)
        views[length] = BackboneView(model, "example")
    harness = OneProcessHarness()
    predict = isolated_predictor(harness, views).predict
    with torch.no_grad():
        for length, expected in ((3, 5), (6, 5), (13, 20), (20, 20)):
            own = views[expected].backbone_prediction(harness.truncate(views[expected], example_batch, length)).traj
            assert torch.equal(predict(example_batch, length)[0][0].traj, own), length
