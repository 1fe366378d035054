"""What the readers share: CSV rows with the file and line in every error, folder checks, one-scene files."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fsn_plugin.data.scene import DataError, ReadResult, Scene


def require_dir(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, "missing data directory", "not a directory")
    return folder


def read_csv_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    """The header and the rows (fields split on commas) of a CSV file; the row of line k is ``rows[k - 2]``."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(path, "unreadable file", str(error)) from None
    if not lines:
        raise DataError(path, "empty file", "no header")
    header = [h.strip() for h in lines[0].split(",")]
    rows = [line.split(",") for line in lines[1:] if line.strip()]
    bad = next((i for i, r in enumerate(rows) if len(r) != len(header)), None)
    if bad is not None:
        raise DataError(path, "bad row", f"line {bad + 2}: {len(rows[bad])} fields, header has {len(header)}")
    return header, rows


class OneScenePerFile:
    """Readers whose files hold one record each: ``read`` wraps ``read_scene``."""

    def read_scene(self, path: str | Path) -> Scene:
        raise NotImplementedError

    def read(self, path: str | Path, lenient: bool = False) -> ReadResult:
        """The file's scene; a bad file raises :class:`DataError`, or is skipped and counted when ``lenient``."""
        try:
            return ReadResult([self.read_scene(path)])
        except DataError as error:
            if not lenient:
                raise
            return ReadResult([], [error])


def on_grid(track: np.ndarray, step: np.ndarray, shape: tuple[int, int], values, fill=np.nan) -> np.ndarray:
    """Per-row ``values`` ([R] or [R, C]) placed at [track, step] of an [N, T(, C)] array filled with ``fill``."""
    values = np.asarray(values)
    grid = np.full(shape + values.shape[1:], fill, dtype=np.result_type(values, np.asarray(fill)))
    grid[track, step] = values
    return grid


def tracks_on_grid(track, step, shape, xy, heading=None, velocity=None) -> dict[str, np.ndarray]:
    """``positions`` [N, T, 2] (NaN where missing), ``valid`` [N, T] and, if given, ``heading`` and ``velocity``."""
    out = {"positions": on_grid(track, step, shape, xy), "valid": on_grid(track, step, shape, np.ones(len(track), bool),
                                                                        False)}
    if heading is not None:
        out["heading"] = on_grid(track, step, shape, heading)
    if velocity is not None:
        out["velocity"] = on_grid(track, step, shape, velocity)
    return out
