"""The convergence gate of a results page: has its base model stopped improving?

A comparison between models that are still improving measures training length, not methods. Every run
therefore reads its equal-compute control against its base: IR+ft (the IR model fine-tuned further with its
own loss) against IR in the paper's protocol, ``orig+ft`` against ``orig`` in a comparison run. The base
has **not converged** when the control still beats it: the paired 95% interval of ``control − base``
(minFDE at F on the reported split's focal agents, over scenes and seeds) lies below 0 *and* the gain is
more than :data:`GAIN_SHARE` of the base's minFDE at F; or when the base stage kept epoch 0 (it never
improved on its initialisation, so its control cannot either). Then the page's first line says so and its reading
makes no claim about methods.

The gate (``gate.json`` of a run, ``results.json`` beside a page under ``docs/results/``) holds
``base_minfde_<F>``, ``cv_minfde_<F>``, ``control_gain_<F>`` ({mean, low, high}: control − base in m, negative
where the control is better), ``converged``, ``stopped_epoch``, ``best_epoch``, ``budget`` and ``curve``
(the base stage's dev curve: [epoch, dev minFDE in m]), ``dev_size`` (dev scenes), and
``control_minus_base`` at every table horizon.
"""
from __future__ import annotations

import numpy as np

from fsn_plugin.protocol.summary import _interval, focal_mean, groups_of, model_columns

GAIN_SHARE = 0.02


def control_minus_base(columns: dict[str, np.ndarray], control: str, base: str) -> dict[int, dict]:
    """``{h: interval}`` of ``control`` (seeded) minus ``base`` (seeded alike, or unseeded: paired with
    every control seed) in minFDE over the focal agents (:func:`fsn_plugin.protocol.summary._interval`)."""
    focal = np.asarray(columns["focal"], dtype=bool)
    ours, theirs = model_columns(columns, control), model_columns(columns, base)
    if len(theirs) not in (1, len(ours)):
        raise ValueError(f"gate: {base!r} has {len(theirs)} seeds, {control!r} {len(ours)}: not paired")
    diff = (ours - theirs)[:, focal]  # [S, focal agents, H]
    seeds = list(range(len(ours)))
    groups = groups_of(columns, focal)
    return {int(h): _interval(diff[..., i], seeds, groups=groups) for i, h in enumerate(columns["horizons"].tolist())}


def focal_minfde(columns: dict[str, np.ndarray], model: str, horizon: int) -> float:
    """``model``'s minFDE (m) at ``horizon`` over the focal agents, the mean over its seeds."""
    at = columns["horizons"].tolist().index(horizon)
    return float(focal_mean(model_columns(columns, model)[..., at], np.asarray(columns["focal"], bool)).mean())


def control_beats(base_minfde: float, gain: dict) -> bool:
    """Whether the control beats the base: ``gain`` (control − base) has its interval below 0 and a mean
    more than :data:`GAIN_SHARE` of ``base_minfde``."""
    return gain["high"] < 0 and -gain["mean"] > GAIN_SHARE * base_minfde


def gate(base: str, control: str, base_minfde: float, cv_minfde: float | None, differences: dict[int, dict],
         future: int, stage: dict, dev_size: int) -> dict:
    """The gate (module docstring) of ``base`` and its ``control`` (the names a page shows): ``base_minfde``
    and ``cv_minfde`` (None: no CV row) at ``future`` (m), ``differences`` {h: interval of control − base};
    ``stage`` is the base stage's manifest entry (``stopped_epoch``, ``best_epoch``, ``budget``, ``curve``)."""
    gain = differences[future]
    return {
        "base": base, "control": control, "future": future,
        f"base_minfde_{future}": base_minfde, f"cv_minfde_{future}": cv_minfde,
        f"control_gain_{future}": {key: gain[key] for key in ("mean", "low", "high")},
        # a base that kept epoch 0 never improved on its initialisation: stopped, but not converged
        "converged": not control_beats(base_minfde, gain) and stage.get("best_epoch") != 0,
        "gain_share": GAIN_SHARE,
        **{key: stage.get(key) for key in ("stopped_epoch", "best_epoch", "budget", "curve")},
        "dev_size": dev_size,
        "control_minus_base": {str(h): interval for h, interval in sorted(differences.items())},
    }
