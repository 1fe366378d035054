"""LaKD's soft-masking strength xi (Eq. 8) per logged training step of a comparison run: how often masking was on.

    python tools/lakd_xi.py   (reads runs/hivt_av1_compare_cpu/logs)
"""
import csv, glob
values = {}
for path in sorted(glob.glob("runs/hivt_av1_compare_cpu/logs/csv/version_*/metrics.csv")):
    for row in csv.DictReader(open(path)):
        for key in ("lakd_s0/xi", "lakd_s1/xi"):
            if row.get(key):
                values.setdefault(key, []).append(float(row[key]))
for key, v in values.items():
    print(f"{key}: {len(v)} logged steps, xi > 0 on {sum(x > 0 for x in v)}, mean {sum(v)/len(v):.4f}, max {max(v):.4f}")
