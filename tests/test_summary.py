"""Seed means, paired bootstrap intervals and adaptive comparisons computed from per-agent columns."""
import numpy as np
import pytest

from fsn_plugin.protocol.summary import label_split, majority_share, paired_bootstrap, summarize


def test_bootstrap_interval_over_agents_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    diff = rng.normal(0.3, 2.0, size=(1, 4000))
    mean, low, high, agents = paired_bootstrap(diff)
    half = 1.96 * diff.std(ddof=1) / np.sqrt(4000)  # closed form for the mean of iid draws
    assert agents == 4000 and mean == pytest.approx(diff.mean())
    assert low == pytest.approx(mean - half, abs=0.15 * half) and high == pytest.approx(mean + half, abs=0.15 * half)


def test_bootstrap_adds_the_spread_between_seeds_and_leaves_out_nan_agents():
    rng = np.random.default_rng(2)
    agent_noise = rng.normal(0, 0.01, size=500)
    same = np.stack([agent_noise + 0.5] * 3)
    shifted = np.stack([agent_noise + 0.5 + offset for offset in (-1.0, 0.0, 1.0)])
    shifted[1, 7] = np.nan
    _, low_same, high_same, _ = paired_bootstrap(same)
    _, low_shift, high_shift, agents = paired_bootstrap(shifted)
    assert high_same - low_same < 0.01  # one tight agent distribution, identical seeds
    assert high_shift - low_shift > 0.5  # seeds 1 m apart: the seed resampling widens the interval
    assert agents == 499


def test_overlapping_windows_resampled_by_recording_give_the_interval_of_the_recordings():
    # every recording seen as 4 windows with equal differences (copies): grouped by recording, each resample
    # is that of the recordings alone (the same draws), so the interval is theirs exactly; taken as
    # independent rows the copies would narrow it by about sqrt(4)
    rng = np.random.default_rng(3)
    recordings = rng.normal(0.2, 1.0, size=(2, 300))
    windows = np.repeat(recordings, 4, axis=1)
    groups = np.repeat(np.arange(300) * 7 + 11, 4)  # any ids
    alone = paired_bootstrap(recordings)
    grouped = paired_bootstrap(windows, groups=groups)
    naive = paired_bootstrap(windows)
    assert grouped[:3] == pytest.approx(alone[:3], abs=1e-12) and grouped[3] == 1200
    assert (naive[2] - naive[1]) < 0.6 * (grouped[2] - grouped[1])
    with_nan = windows.copy()
    with_nan[0, :4] = np.nan  # one recording's windows left out: the rest resampled by recording
    assert paired_bootstrap(with_nan, groups=groups)[3] == 1196


def test_the_gate_and_table_1_intervals_read_the_group_column():
    columns, meta = _columns(0.1)
    wide = summarize({**columns, "group": np.arange(200) // 40}, meta)["fsn_minus_control"]["fde_kl"][30]
    plain = summarize(columns, meta)["fsn_minus_control"]["fde_kl"][30]
    assert wide["mean"] == pytest.approx(plain["mean"]) and wide["agents"] == plain["agents"] == 100
    assert plain["low"] == pytest.approx(plain["high"], abs=1e-9)  # a constant offset: no spread at all
    rows = _columns(0.0)[0]
    rng = np.random.default_rng(4)  # rows of one group share most of their difference, as overlapping windows do
    shared = rng.normal(0, 1, 5)[np.arange(200) // 40, None] + rng.normal(0, 0.1, (200, 3))
    for s in (0, 1):
        rows[f"minFDE/FSN/fde_kl/s{s}"] = rows[f"minFDE/FSN/fde_kl/s{s}"] + shared
    one = summarize(rows, meta)["fsn_minus_control"]["fde_kl"][30]
    five = summarize({**rows, "group": np.arange(200) // 40}, meta)["fsn_minus_control"]["fde_kl"][30]
    assert five["high"] - five["low"] > 2 * (one["high"] - one["low"])  # 5 units of 20 focal agents each


def _columns(offset: float, seeds=(0, 1)) -> tuple[dict, dict]:
    """Two agents per sample, 100 focal agents; FSN's FDE is the control's plus ``offset`` everywhere."""
    rng = np.random.default_rng(0)
    n, horizons = 200, np.array([10, 20, 30])
    columns = {"horizons": horizons, "focal": np.arange(n) % 2 == 0, "full_future": np.arange(n) % 4 != 1,
               "label/fde": np.where(np.arange(n) % 5 == 0, -1, np.array([10, 20, 30])[np.arange(n) % 3])}
    for s in seeds:
        base = rng.uniform(0.5, 3.0, size=(n, 3)) * horizons / 30
        for model, shift in (("IR+ft", 0.0), ("FSN/fde_kl", offset)):
            columns[f"minFDE/{model}/s{s}"] = base + shift
            columns[f"minADE/{model}/s{s}"] = (base + shift) / 2
            columns[f"p_best/{model}/s{s}"] = np.full((n, 3), 0.5)
        chosen = np.array([10, 20, 30])[(np.arange(n) + s) % 3]
        columns[f"chosen/FSN/fde_kl/s{s}"] = chosen
        at = np.searchsorted(horizons, chosen)
        columns[f"adaptive_minFDE/FSN/fde_kl/s{s}"] = base[np.arange(n), at] + offset
        columns[f"adaptive_minADE/FSN/fde_kl/s{s}"] = (base[np.arange(n), at] + offset) / 2
    meta = {"table1": [["IR+ft", "IR+ft"], ["FSN", "FSN/fde_kl"]], "control": "IR+ft", "main": "fde_kl",
            "variants": {"fde_kl": {"score": "fde", "kl": True, "model": "FSN/fde_kl"}},
            "miss_threshold_m": 2.0, "future": 30, "label_horizons": [10, 20, 30]}
    return columns, meta


def test_summary_of_a_constant_offset():
    columns, meta = _columns(-0.2)
    out = summarize(columns, meta)
    control, fsn = out["table1"]["IR+ft"][30], out["table1"]["FSN"][30]
    assert fsn["minFDE"][0] == pytest.approx(control["minFDE"][0] - 0.2) and fsn["seeds"] == 2
    per_seed = [columns[f"minFDE/IR+ft/s{s}"][columns["focal"], 2].mean() for s in (0, 1)]
    assert control["minFDE"] == pytest.approx([np.mean(per_seed), np.std(per_seed, ddof=1)])
    interval = out["fsn_minus_control"]["fde_kl"][30]
    assert interval["low"] == pytest.approx(-0.2) and interval["high"] == pytest.approx(-0.2)
    assert interval["excludes_zero"] and interval["agents"] == 100
    adaptive = out["table2"]["fde_kl"]["adaptive"]
    assert adaptive["minFDE"][0] == pytest.approx(adaptive["control_minFDE"][0] - 0.2)
    assert adaptive["vs_control_same_horizons"]["mean"] == pytest.approx(-0.2)
    apm = adaptive["apm"]
    labels, focal = columns["label/fde"], columns["focal"]
    agents = (labels > 0) & focal
    expected = np.mean([(columns[f"chosen/FSN/fde_kl/s{s}"][agents] == labels[agents]).mean() for s in (0, 1)])
    assert apm["focal"]["accuracy"][0] == pytest.approx(expected) and apm["focal"]["agents"] == agents.sum()
    assert np.sum(apm["confusion"]["counts"]) == 2 * agents.sum()


def test_a_difference_of_float_rounding_is_no_difference():
    # a warm-started head against the head it copies: about 1e-6 m apart on every agent, a tight interval
    columns, meta = _columns(1e-6)
    interval = summarize(columns, meta)["fsn_minus_control"]["fde_kl"][30]
    assert 0 < interval["low"] <= interval["high"] < 1e-5 and not interval["excludes_zero"]
    assert summarize(*_columns(1e-3))["fsn_minus_control"]["fde_kl"][30]["excludes_zero"]  # a millimetre counts


def test_no_difference_gives_an_interval_around_zero():
    out = summarize(*_columns(0.0))
    interval = out["fsn_minus_control"]["fde_kl"][20]
    assert interval["low"] <= 0 <= interval["high"] and not interval["excludes_zero"]


def test_label_split_and_chance_level():
    labels = np.array([5, 5, 10, -1, 30, 5])
    full = np.array([True, True, False, False, True, False])
    split = label_split(labels, full, [5, 10, 30])
    assert split["full_future"] == {"5": 2, "10": 0, "30": 1, "none": 0}
    assert split["censored"] == {"5": 1, "10": 1, "30": 0, "none": 1}
    assert majority_share(labels[labels > 0]) == pytest.approx(3 / 5) and majority_share(labels[:0]) is None


def test_the_report_warns_where_the_base_model_is_not_better_than_constant_velocity():
    from fsn_plugin.protocol.report import base_model_check

    def cells(*means):
        return {h: {"count": 10, "minFDE": [m, None]} for h, m in zip((5, 30), means)}

    def results(ir, cv):
        return {"meta": {"table1": [("IR", "IR"), ("CV (mean velocity)", "CV")], "table_horizons": [5, 30]},
                "summary": {"table1": {"IR": cells(*ir), "CV (mean velocity)": cells(*cv)}}}

    assert base_model_check(results((0.4, 3.7), (0.8, 7.2))) is None
    warning = base_model_check(results((0.9, 16.7), (0.8, 7.2)))
    assert "not better than constant velocity (minFDE: 5 steps 0.900 against 0.800 m, 30 steps 16.700 against " \
           "7.200 m)" in warning
    assert "30 steps" in base_model_check(results((0.4, 7.2), (0.8, 7.2))) and "5 steps" not in \
        base_model_check(results((0.4, 7.2), (0.8, 7.2)))  # a tie is not better


def test_the_quoted_paper_numbers_are_the_papers_table_1_on_both_datasets():
    """Every quoted Table 1 cell against the paper's own LaTeX rows (its bold and its notes stripped)."""
    import re

    from conftest import shared_data
    from fsn_plugin.protocol import paper

    source = shared_data().parent / "paper" / "000_191cab03d5478f19.txt"
    if not source.is_file():
        pytest.skip(f"the paper's text is not at {source}")
    found, dataset = {}, None
    for line in source.read_text().splitlines():
        if "multirow{" in line and ("Argoverse 1" in line or "INTERACTION" in line):
            dataset = "interaction" if "INTERACTION" in line else "argoverse1"
        row = re.search(r"(HiVT|HPNet)-(IT|IR|FSN)[^&]*&(.*)\\\\", line)
        if dataset and row:
            cells = [tuple(float(v) for v in re.findall(r"\d+\.\d+", cell)) for cell in row.group(3).split("&")]
            found[(dataset, row.group(1).lower(), row.group(2))] = tuple(cells)
    quoted = {("argoverse1", b, name.split(" ")[0]): cells for b, rows in paper.TABLE1.items() for name, cells in rows.items()}
    quoted |= {("interaction", b, name): cells for b, rows in paper.TABLE1_INTERACTION.items() for name, cells in rows.items()}
    assert len(quoted) == 12 and quoted == {key: found[key] for key in quoted}
    page = paper.markdown("hpnet", "interaction")
    assert "INTERACTION validation set" in page and "| FSN | 0.0064/0.0066 |" in page and "Table 2" not in page
    assert paper.markdown("hivt").count("\n| ") == (1 + 3) + (1 + 4)  # header and rows, Table 1 and 2
    assert paper.markdown("example", "interaction") == "" and paper.markdown("hivt", "argoverse2") == ""
    assert paper.dataset_of({"format": "argoverse1", "metrics": "joint"}) == "argoverse1"  # the data decides
    assert paper.dataset_of({"metrics": "joint"}) == "interaction"  # a results.json of an earlier version
