"""``fln``: FlexiLength Network (Xu & Fu, CVPR 2024; method.md, "FLN and LaKD").

Training: every sample at each length of ``fln.lengths`` through the shared encoder; FlexiLength
Calibration pulls each shorter length's latent towards the (detached) latent of the longest
(``fln.divergence``: ``mse`` or ``kl`` over the latent's softmax, weight ``fln.calibration_weight``);
FlexiLength Adaptation (``fln.adapt``) gives each length its own copy of the parameters the adapter's
``fsn_length_specific`` hook names (positional encodings, normalisation layers), installed as
parametrizations on a copy of the backbone, so the user's model is never changed. Inference at an
observation length uses the sub-network of the closest trained length (the longer on a tie), on the
observed steps only. The lengths, the divergence and its weight are not public: config keys. FLN here
fine-tunes the shared ``orig`` model (the paper trains from scratch).
"""
from __future__ import annotations

from torch import Tensor, nn
from torch.nn.utils import parametrize

from fsn_plugin.backbone import BackboneView
from fsn_plugin.config import ConfigError
from fsn_plugin.plugins import PluginError
from fsn_plugin.strategies.base import Harness, Strategy, Trained, backbone_predictor, backbone_step
from fsn_plugin.strategies.lakd import latent_kl


class _Active:
    """The observation length whose parameters a model with :class:`_PerLength` parametrizations uses now."""

    def __init__(self, length: int) -> None:
        self.length = length


class _PerLength(nn.Module):
    """A parametrization: the tensor of the active length (its own copy per trained length)."""

    def __init__(self, value: Tensor, lengths: list[int], active: _Active) -> None:
        super().__init__()
        self.lengths = lengths
        self.values = nn.ParameterDict({str(n): nn.Parameter(value.detach().clone()) for n in lengths})
        self.active = active

    def forward(self, original: Tensor) -> Tensor:  # the original is frozen and unused
        return self.values[str(self.active.length)]


def specialise(model: nn.Module, names: list[str], lengths: list[int]) -> None:
    """Give each of ``lengths`` its own copy of the parameters ``names`` of ``model`` (edited in place: pass a
    copy), each starting from the current value; ``names`` are dotted parameter names, or module names whose
    parameters all specialise. The longest length is active (:func:`use_length` switches)."""
    lengths, active = sorted(lengths), _Active(max(lengths))
    targets = []
    for name in names:
        try:
            module = model.get_submodule(name)
            targets += [(sub, leaf) for sub in module.modules() for leaf, _ in sub.named_parameters(recurse=False)]
        except AttributeError:
            owner, _, leaf = name.rpartition(".")
            try:
                model.get_submodule(owner).get_parameter(leaf)
            except AttributeError:
                raise PluginError(f"fsn_length_specific: {type(model).__name__} has no parameter or module "
                                  f"{name!r}") from None
            targets.append((model.get_submodule(owner), leaf))
    if not targets:
        raise PluginError(f"fsn_length_specific: {names} hold no parameters")
    for module, leaf in dict.fromkeys(targets):
        parametrize.register_parametrization(module, leaf, _PerLength(getattr(module, leaf), lengths, active))
        module.parametrizations[leaf].original.requires_grad_(False)


def closest(lengths: list[int], length: int) -> int:
    """The trained length closest to ``length`` (the longer on a tie)."""
    return min(lengths, key=lambda n: (abs(n - length), -n))


def use_length(model: nn.Module, length: int) -> None:
    """Switch every per-length parameter of ``model`` (and of copies made of it) to the trained length
    closest to ``length``; a model without any is left as it is."""
    for module in model.modules():
        if isinstance(module, _PerLength):
            module.active.length = closest(module.lengths, length)


def calibration(short: Tensor, long: Tensor, divergence: str, temperature: float) -> Tensor:
    """[N] per-agent distance of short-history latents [N, D] from the long-history ones (detached by the
    caller): the mean squared difference over D (``mse``) or KL over the latent's softmax (``kl``)."""
    if divergence == "mse":
        return (short - long).pow(2).mean(-1)
    return latent_kl(long, short, temperature)


class FLN(Strategy):
    """FLN: `orig` fine-tuned at every length of `fln.lengths` with FlexiLength Calibration and (`fln.adapt`)
    per-length parameters; each observation length predicted by the closest trained length's sub-network."""

    name = "fln"
    section = "fln"
    defaults = {"lengths": [], "calibration_weight": 1.0, "divergence": "mse", "temperature": 1.0, "adapt": True}

    def passes(self, harness: Harness) -> int:
        return len(self.lengths(harness))

    def lengths(self, harness: Harness) -> list[int]:
        """``fln.lengths``; empty (the default): 3, 0.4 H and H steps (3, 8, 20 on Argoverse 1; 3, 4, 10 on INTERACTION)."""
        H = harness.history_steps
        return sorted(set(self.options(harness)["lengths"] or [3, round(0.4 * H), H]))

    def check(self, harness: Harness) -> None:
        options = self.options(harness)
        lengths = options["lengths"]
        if (not isinstance(lengths, list)
                or any(isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= harness.history_steps
                       for n in lengths)):
            raise ConfigError(f"config: 'fln.lengths' must be a list of observation lengths in "
                              f"2..{harness.history_steps}, got {lengths!r}")
        if options["divergence"] not in ("mse", "kl"):
            raise ConfigError(f"config: 'fln.divergence' must be mse or kl, got {options['divergence']!r}")
        if options["adapt"] and not harness.manager.implements("fsn_length_specific"):
            raise PluginError(f"adapter {harness.manager.name!r} has no fsn_length_specific hook (fln.adapt "
                              "needs it; set fln.adapt: false to train FLN without FlexiLength Adaptation)")

    def train(self, harness: Harness, seed: int) -> Trained:
        options, lengths = self.options(harness), self.lengths(harness)
        view = harness.copy(harness.orig())
        if options["adapt"]:
            specialise(view.model, view.manager.hook.fsn_length_specific(model=view.model), lengths)
        harness.finetune(f"fln_s{seed}", seed, [view.model], fln_step(harness, view, options, lengths))
        return fln_predictor(harness, view)


def fln_predictor(harness: Harness, view: BackboneView) -> Trained:
    """FLN's prediction at an observation length: the sub-network of the closest trained length."""
    return backbone_predictor(harness, view, at_length=use_length)


def fln_step(harness: Harness, view: BackboneView, options: dict, lengths: list[int]):
    """FLN's training step on ``view``: every sample at each of ``lengths`` (the longest first, through its
    own sub-network), each shorter length's latent calibrated towards the longest's (detached)."""
    def step(item, forward):
        batch = item[0]
        terms, latents = [], {}
        for length in reversed(lengths):  # the longest first: its latent is the calibration target
            use_length(view.model, length)
            loss, latent, _ = view.training_step(harness.truncate(view, batch, length), harness.F,
                                                 forward=forward, reduce=harness.reduce)
            terms.append(loss)
            latents[length] = latent
        use_length(view.model, lengths[-1])
        target = latents[lengths[-1]].detach()
        shorter = [n for n in lengths if n != lengths[-1]]
        calib = sum(calibration(latents[n], target, options["divergence"], options["temperature"]).sum()
                    for n in shorter) if shorter else target.sum() * 0.0
        calib = harness.global_mean(calib, len(shorter) * len(target))  # over (shorter length, agent) pairs
        reg = sum(t["reg"] for t in terms) / len(terms)
        cls = sum(t["cls"] for t in terms) / len(terms)
        return {"reg": reg, "cls": cls, "calibration": calib,
                "total": reg + cls + options["calibration_weight"] * calib}
    return step


class IsolatedLengths(Strategy):
    """FLN's Isolated Training baseline: one copy of `orig` per length of `isolated.lengths`, each fine-tuned on
    histories cut to that length; each observation length predicted by the model of the closest trained length."""

    name = "isolated"
    section = "isolated"
    defaults = {"lengths": []}

    def lengths(self, harness: Harness) -> list[int]:
        """``isolated.lengths``; empty (the default): FLN's default lengths (3, 0.4 H and H steps)."""
        H = harness.history_steps
        return sorted(set(self.options(harness)["lengths"] or [3, round(0.4 * H), H]))

    def passes(self, harness: Harness) -> int:
        return len(self.lengths(harness))  # one model per length, one pass per epoch each

    def check(self, harness: Harness) -> None:
        lengths = self.options(harness)["lengths"]
        if (not isinstance(lengths, list)
                or any(isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= harness.history_steps
                       for n in lengths)):
            raise ConfigError(f"config: 'isolated.lengths' must be a list of observation lengths in "
                              f"2..{harness.history_steps}, got {lengths!r}")

    def train(self, harness: Harness, seed: int) -> Trained:
        lengths = self.lengths(harness)
        views = {}
        for length in lengths:
            view = views[length] = harness.copy(harness.orig())
            harness.finetune(f"isolated_s{seed}_L{length}", seed, [view.model],
                             backbone_step(harness, view, lambda batch, samples, cut=length: cut))
        return isolated_predictor(harness, views)


def isolated_predictor(harness: Harness, views: dict[int, BackboneView]) -> Trained:
    """Each observation length predicted by the model trained at the closest length (the longer on a tie)."""
    horizons, trained = harness.cfg["horizons"]["table"], sorted(views)

    def predict(batch, length):
        view = views[closest(trained, length)]
        return [(view.backbone_prediction(harness.truncate(view, batch, length)), horizons)]
    return Trained(predict, views[trained[-1]])
