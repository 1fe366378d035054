"""The paper's own numbers, quoted to print beside a run's (never used as measurements).

Source: /work/shared/paper/000_191cab03d5478f19.txt, Table 1 (Argoverse 1 validation: FDE/ADE/MR at 5..30
steps; INTERACTION: the two joint cells it prints, FDE/ADE in its header's order) and Table 2 (HiVT ablation
at 30 steps). Entries the authors marked "need real data" or "need to reconsider" (HPNet IT and FSN on
Argoverse 1) are quoted with that note.
"""
from __future__ import annotations

HORIZONS = (5, 10, 15, 20, 25, 30)

TABLE1 = {  # backbone -> row -> FDE/ADE/MR per horizon, in HORIZONS order
    "hivt": {
        "IT": ((0.1710, 0.2203, 0.0024), (0.2782, 0.2910, 0.0052), (0.4103, 0.3638, 0.0153),
               (0.5714, 0.4470, 0.0331), (0.7626, 0.5442, 0.0592), (0.9701, 0.6602, 0.0923)),
        "IR": ((0.3635, 0.2904, 0.0107), (0.5244, 0.3753, 0.0240), (0.6701, 0.4542, 0.0433),
               (0.8038, 0.5283, 0.0672), (0.9219, 0.5974, 0.0915), (0.9698, 0.6611, 0.0921)),
        "FSN": ((0.1632, 0.2121, 0.0020), (0.2678, 0.2804, 0.0045), (0.3952, 0.3501, 0.0129),
                (0.5503, 0.4302, 0.0287), (0.7501, 0.5393, 0.0512), (0.9602, 0.6571, 0.0904)),
    },
    "hpnet": {
        "IT (the paper's note: need real data)": (
            (0.1621, 0.2102, 0.0023), (0.2990, 0.2905, 0.0045), (0.4177, 0.3717, 0.0111),
            (0.5813, 0.4576, 0.0278), (0.7685, 0.5579, 0.0501), (0.9751, 0.6790, 0.0838)),
        "IR": ((0.3818, 0.3037, 0.0109), (0.5491, 0.3933, 0.0238), (0.6924, 0.4747, 0.0419),
               (0.8232, 0.5490, 0.0657), (0.9340, 0.6169, 0.0873), (0.9741, 0.6784, 0.0829)),
        "FSN (the paper's note: need to reconsider)": (
            (0.1583, 0.2064, 0.0019), (0.2853, 0.2862, 0.0042), (0.4001, 0.3602, 0.0118),
            (0.5726, 0.4403, 0.0269), (0.7574, 0.5504, 0.0487), (0.9624, 0.6678, 0.0786)),
    },
}

TABLE1_INTERACTION = {  # backbone -> row -> the paper's two joint cells (FDE/ADE) per horizon, HORIZONS order
    "hivt": {
        "IT": ((0.0067, 0.0069), (0.0197, 0.0153), (0.0587, 0.0245), (0.1577, 0.0578), (0.3058, 0.1104),
               (0.5963, 0.2034)),
        "IR": ((0.0140, 0.0087), (0.0368, 0.0179), (0.0930, 0.0347), (0.1980, 0.0644), (0.3577, 0.1096),
               (0.5954, 0.2057)),
        "FSN": ((0.0067, 0.0066), (0.0172, 0.0139), (0.0496, 0.0186), (0.1496, 0.0584), (0.2874, 0.1058),
                (0.5829, 0.1927)),
    },
    "hpnet": {
        "IT": ((0.0068, 0.0069), (0.0205, 0.0146), (0.0634, 0.0280), (0.1501, 0.0549), (0.3008, 0.1053),
               (0.5721, 0.1761)),
        "IR": ((0.0148, 0.0092), (0.0388, 0.0188), (0.0962, 0.0364), (0.2029, 0.0670), (0.3625, 0.1133),
               (0.5754, 0.1765)),
        "FSN": ((0.0064, 0.0066), (0.0194, 0.0122), (0.0542, 0.0201), (0.1378, 0.0468), (0.2976, 0.0936),
                (0.5645, 0.1647)),
    },
}

TABLE2 = {  # backbone -> (score, KL) -> FDE/ADE/MR at 30 steps; the paper gives KL on/off for Fréchet only
    "hivt": {("fde", None): (0.9705, 0.6602, 0.0922), ("ade", None): (0.9727, 0.6594, 0.0923),
             ("frechet", False): (0.9683, 0.6647, 0.0921), ("frechet", True): (0.9602, 0.6571, 0.0904)},
}


def dataset_of(meta: dict) -> str:
    """The dataset a run's tables read (``meta["format"]``; for a ``results.json`` of an earlier version,
    INTERACTION where its metrics are joint, else Argoverse 1)."""
    return meta.get("format") or ("interaction" if meta.get("metrics") == "joint" else "argoverse1")


def markdown(backbone: str, dataset: str = "argoverse1") -> str:
    """The paper's Table 1 (and Table 2) rows for ``backbone`` on ``dataset`` (``argoverse1`` or
    ``interaction``) as Markdown; '' if the paper has none."""
    rows = {"argoverse1": TABLE1, "interaction": TABLE1_INTERACTION}.get(dataset, {}).get(backbone)
    if rows is None:
        return ""
    joint = dataset == "interaction"
    where = ("INTERACTION validation set (quoted from its Table 1, not measured here; its two joint cells per "
             "horizon, FDE/ADE in its header's order and in its own units: not comparable with metres measured "
             "on other data)") if joint else \
        "full Argoverse 1 validation split (quoted from its Table 1, not measured here; cells FDE/ADE/MR in m)"
    lines = [f"The paper's numbers for {backbone} on the {where}:", "",
             "| Method (paper) | " + " | ".join(f"{h} steps" for h in HORIZONS) + " |",
             "|---" * (len(HORIZONS) + 1) + "|"]
    for name, cells in rows.items():
        lines.append(f"| {name} | " + " | ".join("/".join(f"{v:.4f}" for v in cell) for cell in cells) + " |")
    if joint:
        return "\n".join(lines)
    ablation = TABLE2.get(backbone)
    if ablation:
        lines += ["", "The paper's Table 2 (30 steps; KL on/off reported for the Fréchet score only):", "",
                  "| Score | KL | FDE | ADE | MR |", "|---|---|---|---|---|"]
        for (score, kl), cell in ablation.items():
            lines.append(f"| {score} | {'-' if kl is None else ('on' if kl else 'off')} | "
                         + " | ".join(f"{v:.4f}" for v in cell) + " |")
    return "\n".join(lines)
