"""How numbers are written in the results tables, and what of ``results.json`` they read: one leaf module the
reports and plots share."""
from __future__ import annotations

import re

MARGINAL_CELL = ("minFDE", "minADE", "MR")  # Table 1's cells, per agent


def pm(value: list | None, digits: int = 3) -> str:
    """``[mean, std]`` -> 'mean ± std' ('mean' for one seed, '-' for none)."""
    if value is None:
        return "-"
    mean, std = value
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def cell(values: dict | None, keys: tuple[str, ...] = MARGINAL_CELL) -> str:
    """A table cell: the ``keys`` of a summary cell as 'm ± s / m ± s' ('-' when it counts nothing)."""
    if not values or not values["count"]:
        return "-"
    return " / ".join(pm(values[key]) for key in keys)


def interval(interval: dict, unit: str = "agents") -> str:
    """'-0.123 [-0.200, -0.050]*' (* where the 95% interval excludes 0); '-' when no ``unit`` was left."""
    if interval[unit] == 0:
        return "-"
    mark = "*" if interval["excludes_zero"] else ""
    return f"{interval['mean']:+.3f} [{interval['low']:+.3f}, {interval['high']:+.3f}]{mark}"


def file_stem(strategy: str) -> str:
    """A strategy name as part of a file name ('+' kept, anything but letters, digits, '+', '.', '-' -> '_')."""
    return re.sub(r"[^A-Za-z0-9+.\-]", "_", strategy)


def apm_confusion(results: dict) -> tuple[list[int], list[list[int]], float, float] | None:
    """Table 1's FSN's APM on the agents to predict: (horizons, counts[label][chosen], accuracy, chance of the
    majority label), or None where the evaluation kept no confusion matrix."""
    apm = results["summary"]["table2"][results["meta"]["main"]]["adaptive"].get("apm")
    if not apm or not apm["confusion"]["horizons"]:
        return None
    return apm["confusion"]["horizons"], apm["confusion"]["counts"], apm["focal"]["accuracy"][0], apm["focal"]["chance"]
