"""APM head, Dynamic Decoder bank and KL distillation."""
import math

import pytest
import torch
from torch import nn

from fsn_plugin.horizons import parse_horizons, round_up
from fsn_plugin.nn import APMHead, DynamicDecoderBank, kl_distillation
from fsn_plugin.types import DecoderCall


def test_parse_horizons_and_round_up():
    assert parse_horizons("5..30:5", 30) == (5, 10, 15, 20, 25, 30)
    assert parse_horizons("5..30", 30) == tuple(range(5, 31))
    assert parse_horizons([30, 5, 5], 30) == (5, 30)
    with pytest.raises(ValueError, match="bank: horizon 31 outside 1..30"):
        parse_horizons([5, 31], 30, "bank")
    with pytest.raises(ValueError, match="horizon 0 outside"):
        parse_horizons("0..10", 30)
    assert round_up(torch.tensor([1, 5, 6, 30]), (5, 10, 30)).tolist() == [5, 5, 10, 30]
    with pytest.raises(ValueError, match="horizon: 31 outside 1..30"):
        round_up(torch.tensor([31]), (5, 30))


def test_apm_learns_a_toy_problem_and_predicts_horizons():
    torch.manual_seed(0)
    horizons = (5, 10, 15, 20, 25, 30)
    latent = torch.randn(512, 16)
    labels = torch.tensor(horizons)[(latent[:, 0] > 0).long() * 3 + (latent[:, 1] > 0).long()]  # 4 classes
    apm = APMHead(16, horizons, dropout=0.0)
    optimizer = torch.optim.Adam(apm.parameters(), lr=1e-2)
    first = None
    for _ in range(150):
        loss = apm.loss(apm(latent), labels)
        first = first if first is not None else loss["total"].item()
        optimizer.zero_grad()
        loss["total"].backward()
        optimizer.step()
    assert loss["total"].item() < 0.3 * first
    assert (apm.predict(latent) == labels).float().mean() > 0.95
    assert loss["reg"].requires_grad  # the expected-horizon term carries a gradient


def test_apm_loss_ignores_unlabelled_and_rejects_unknown_horizons():
    apm = APMHead(4, (5, 10))
    logits = apm(torch.randn(3, 4))
    all_ignored = apm.loss(logits, torch.tensor([-1, -1, -1]))
    assert all_ignored["total"].item() == 0.0
    with pytest.raises(ValueError, match="labels: horizon 7 is not in the horizon set"):
        apm.loss(logits, torch.tensor([5, 7, -1]))
    with pytest.raises(ValueError, match="labels: expected"):
        apm.loss(logits, torch.tensor([5]))


def test_apm_loss_against_its_closed_form():
    # uniform logits over (5, 10, 30): the expected horizon is 15 and the cross-entropy log 3, whatever the label;
    # L_reg = ((15 - label) / 30)^2 in horizon steps (not class indices), a label of -1 is left out
    apm = APMHead(4, (5, 10, 30))
    logits = torch.zeros(3, 3)
    terms = apm.loss(logits, torch.tensor([10, 30, -1]))
    assert terms["cls"].item() == pytest.approx(math.log(3))
    assert terms["reg"].item() == pytest.approx((((15 - 10) / 30) ** 2 + ((15 - 30) / 30) ** 2) / 2)
    assert terms["total"].item() == pytest.approx(math.log(3) + terms["reg"].item())


class Recorder(nn.Module):
    """A decoder for f steps that counts its calls: out[n, t] = latent[n] * f + t."""

    calls: list = []

    def __init__(self, horizon):
        super().__init__()
        self.horizon = horizon
        self.hidden = nn.Identity()

    def forward(self, latent):
        Recorder.calls.append((self.horizon, len(latent)))
        hidden = self.hidden(latent * self.horizon)
        return hidden[:, None] + torch.arange(self.horizon, dtype=latent.dtype)


def select(call, index):
    return DecoderCall((), {"latent": call.kwargs["latent"][index]})


def test_bank_runs_only_chosen_decoders_once_and_groups_equal_singles():
    bank = DynamicDecoderBank(Recorder, (5, 10, 15, 20, 25, 30), feature_path="hidden")
    latent = torch.arange(6, dtype=torch.float64)
    call = DecoderCall((), {"latent": latent})
    Recorder.calls.clear()
    groups = bank(torch.tensor([5, 12, 5, 30, 7, 12]), call, select)
    assert sorted(Recorder.calls) == [(5, 2), (10, 1), (15, 2), (30, 1)]  # 12 rounds up to 15, 7 to 10
    assert [g.horizon for g in groups] == [5, 10, 15, 30]
    for group in groups:
        for row, agent in enumerate(group.index.tolist()):
            single = Recorder(group.horizon)(latent[agent: agent + 1])
            assert torch.equal(group.output[row], single[0])
            assert group.features[row] == latent[agent] * group.horizon
    Recorder.calls.clear()
    bank(torch.full((6,), 20), call, select)  # a fixed horizon runs one sub-decoder on the whole call
    assert Recorder.calls == [(20, 6)]
    with pytest.raises(ValueError, match="horizon: 31 outside"):
        bank(torch.tensor([31, 5, 5, 5, 5, 5]), call, select)


def test_kl_is_zero_on_equal_features_and_trains_only_the_student():
    torch.manual_seed(0)
    teacher = torch.randn(8, 6, 16, requires_grad=True)
    assert kl_distillation(teacher.detach().clone(), teacher).item() == pytest.approx(0.0, abs=1e-7)
    student = torch.randn(8, 6, 16, requires_grad=True)
    loss = kl_distillation(student, teacher, temperature=2.0)
    loss.backward()
    assert loss.item() > 0 and teacher.grad is None and student.grad.abs().sum() > 0
    p = (teacher / 2).softmax(-1)
    expected = (p * (p.log() - (student / 2).log_softmax(-1))).sum(-1).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    with pytest.raises(ValueError, match="shapes differ"):
        kl_distillation(student, teacher[:2])
    with pytest.raises(ValueError, match="temperature"):
        kl_distillation(student, teacher, temperature=0)


def test_apm_predict_ignores_dropout_in_training_mode():
    torch.manual_seed(0)
    apm = APMHead(16, range(5, 31), dropout=0.9).train()
    latent = torch.randn(64, 16)
    first = apm.predict(latent)
    assert all(torch.equal(apm.predict(latent), first) for _ in range(5))
    assert torch.equal(first, apm.eval().predict(latent))
