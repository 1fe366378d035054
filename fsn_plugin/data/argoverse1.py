"""Argoverse 1 motion-forecasting sequences (``<split>/data/<id>.csv``) with their city's lanes.

Steps are the ranks of the sorted unique TIMESTAMPs (spacing is irregular in some files); 20 observed +
30 future steps, or 20 only in the test split. Rows of a file: ``TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,
CITY_NAME``. Maps: the official vector-map XML or the centerline npz (see :mod:`fsn_plugin.data.maps`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fsn_plugin.data.maps import city_index, find_city_map
from fsn_plugin.data._files import OneScenePerFile, files_in, read_csv_rows, require_dir, tracks_on_grid
from fsn_plugin.data.scene import DataError, Scene

COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES = ("AGENT", "AV", "OTHERS")
FAR_M = 1e6  # a coordinate beyond this (m) is counted as a warning: city frames span a few km


def _numbers(path: Path, name: str, values: list[str], lines: list[int]) -> np.ndarray:
    """A float column; the error names the line of the first bad value."""
    try:
        column = np.array(values, dtype=np.float64)
    except ValueError:
        for row, value in enumerate(values):
            try:
                float(value)
            except ValueError:
                raise DataError(path, "non-numeric value", f"line {lines[row]}: {name}={value!r}") from None
        raise
    bad = np.flatnonzero(~np.isfinite(column))
    if len(bad):
        raise DataError(path, "non-finite value", f"line {lines[bad[0]]}: {name}={values[bad[0]]!r}")
    return column


class Argoverse1Reader(OneScenePerFile):
    """Read Argoverse 1 sequence CSVs into :class:`~fsn_plugin.data.scene.Scene` s.

    Args:
        map_dir: folder with ``pruned_argoverse_<CITY>_*_vector_map.xml`` or ``<CITY>_centerlines.npz``.
        radius_m: keep lanes with a point within this distance of a track at the last observed step.
        num_observed, num_future: step counts (20 and 30); a file must hold exactly
            ``num_observed + num_future`` timestamps, or ``num_observed`` when ``with_future`` is False.
        with_future: False for the test split (observations only).
    """

    dataset = "argoverse1"
    NUM_FUTURE = 30  # future steps of a scene with a future (the default num_future)

    def __init__(self, map_dir: str | Path, radius_m: float = 50.0, num_observed: int = 20,
                 num_future: int = NUM_FUTURE, with_future: bool = True) -> None:
        self.map_dir, self.radius_m = Path(map_dir), radius_m
        self.num_observed, self.num_future, self.with_future = num_observed, num_future, with_future

    def files(self, folder: str | Path) -> list[Path]:
        """The sequence files of a split folder, sorted by numeric id where ids are numbers."""
        return sorted(require_dir(folder).glob("*.csv"),
                      key=lambda p: (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem))

    def map_files(self, path: Path) -> list[Path]:
        """The files a scene of ``path`` may read its lanes from."""
        return files_in(self.map_dir)

    def read_noted(self, path: Path) -> tuple[Scene, dict[str, int]]:
        table = read_csv_rows(path)
        header, rows = table.header, table.rows
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise DataError(path, "missing column", f"{', '.join(missing)} (header: {','.join(header)!r})")
        columns = dict(zip(header, zip(*rows)))
        stamps = _numbers(path, "TIMESTAMP", columns["TIMESTAMP"], table.lines)
        xy = np.stack([_numbers(path, "X", columns["X"], table.lines),
                       _numbers(path, "Y", columns["Y"], table.lines)], 1)
        tracks, types, cities = list(columns["TRACK_ID"]), list(columns["OBJECT_TYPE"]), set(columns["CITY_NAME"])
        if len(cities) != 1:
            raise DataError(path, "mixed cities", f"CITY_NAME takes values {sorted(cities)}")
        city = cities.pop()
        unknown_type = next((i for i, t in enumerate(types) if t not in OBJECT_TYPES), None)
        if unknown_type is not None:
            raise DataError(path, "unknown object type", f"line {table.lines[unknown_type]}: {types[unknown_type]!r}")

        times, step = np.unique(stamps, return_inverse=True)
        expected = self.num_observed + (self.num_future if self.with_future else 0)
        if len(times) != expected:
            reason = "too few steps" if len(times) < expected else "too many steps"
            raise DataError(path, reason, f"{len(times)} distinct timestamps, expected {expected}")
        order = {}
        for t in tracks:
            order.setdefault(t, len(order))
        track = np.array([order[t] for t in tracks])
        key = track * expected + step
        seen, first = np.unique(key, return_index=True)
        if len(seen) != len(key):
            dup = np.setdiff1d(np.arange(len(key)), first)[0]
            original = first[np.searchsorted(seen, key[dup])]
            raise DataError(path, "duplicate row", f"lines {table.lines[original]} and {table.lines[dup]}: track {tracks[dup]} "
                            f"at timestamp {float(stamps[dup])}")
        num_tracks = len(order)
        track_type = np.array(["OTHERS"] * num_tracks, dtype=object)
        for i, t in enumerate(types):
            if track_type[track[i]] != "OTHERS" and track_type[track[i]] != t:
                raise DataError(path, "inconsistent object type", f"line {table.lines[i]}: track {tracks[i]} is "
                                f"{track_type[track[i]]} and {t}")
            if t != "OTHERS":
                track_type[track[i]] = t
        agents = np.flatnonzero(track_type == "AGENT")
        if len(agents) != 1:
            raise DataError(path, "no focal agent" if not len(agents) else "several focal agents",
                            f"{len(agents)} AGENT tracks")
        av = np.flatnonzero(track_type == "AV")
        notes = {"files with several AV tracks (the first is the AV)": int(len(av) > 1),
                 "files with coordinates beyond 1e6 m": int(bool((np.abs(xy) > FAR_M).any()))}

        grid = tracks_on_grid(track, step, (num_tracks, expected), xy)
        positions, valid = grid["positions"], grid["valid"]
        now = positions[valid[:, self.num_observed - 1], self.num_observed - 1]
        index = city_index(str(find_city_map(self.map_dir, city, path)))
        lanes = index.lanes.subset(index.near(now, self.radius_m))
        focal = track_type == "AGENT"
        notes["AGENT tracks missing observed steps"] = int(not valid[agents[0], :self.num_observed].all())
        return Scene(dataset=self.dataset, source=str(path), scene_id=path.stem, city=city, timestamps=times,
                     num_observed=self.num_observed, track_ids=np.array(list(order), dtype=str),
                     object_types=track_type.astype(str), positions=positions, valid=valid, focal=focal,
                     scored=focal.copy(), av_index=int(av[0]) if len(av) else -1, lanes=lanes), \
            {note: n for note, n in notes.items() if n}
