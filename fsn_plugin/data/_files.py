"""What the readers share: CSV rows with the file and line in every error, folder checks, one-scene files."""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fsn_plugin.data.scene import DataError, ReadResult, Scene


def require_dir(folder: str | Path) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(folder, "missing data directory", "not a directory")
    return folder


@dataclass
class CsvRows:
    """A CSV file's header and rows (fields unquoted and stripped).

    Attributes:
        header: the column names.
        rows: the rows with as many fields as the header.
        lines: [R] the 1-based line number of each row (the header is line 1).
        dropped: lines left out with ``lenient`` (wrong field count or the header again), one message each.
    """

    header: list[str]
    rows: list[list[str]]
    lines: list[int]
    dropped: list[str] = field(default_factory=list)


def files_in(folder: Path) -> list[Path]:
    """The files directly in ``folder`` (none if it is missing): a reader's map files, for the cache key."""
    return sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []


def file_stamp(path: Path) -> tuple[int, int] | None:
    """(size, mtime in ns) of a file, None if it is missing: keys the in-process caches of maps."""
    try:
        info = path.stat()
    except OSError:
        return None
    return info.st_size, info.st_mtime_ns


def read_csv_rows(path: Path, lenient: bool = False) -> CsvRows:
    """Read a CSV file (UTF-8 with or without a byte-order mark, quoted fields allowed).

    A row whose field count differs from the header's, or that repeats the header, raises
    :class:`DataError` naming its line, or with ``lenient`` is left out and listed in ``dropped``.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(path, "unreadable file", str(error)) from None
    rows = csv.reader(io.StringIO(text))
    try:
        parsed = [(rows.line_num, [f.strip() for f in row]) for row in rows]
    except csv.Error as error:
        raise DataError(path, "unreadable file", str(error)) from None
    parsed = [(k, row) for k, row in parsed if any(row)]
    if not parsed:
        raise DataError(path, "empty file", "no header")
    header = parsed[0][1]
    out = CsvRows(header, [], [])
    for k, row in parsed[1:]:
        problem = _row_problem(row, header)
        if problem is None:
            out.rows.append(row)
            out.lines.append(k)
        elif lenient:
            out.dropped.append(f"line {k}: {problem}")
        else:
            raise DataError(path, "bad row", f"line {k}: {problem}")
    if not out.rows:
        raise DataError(path, "empty file", f"a header and no readable rows ({len(out.dropped)} bad)" if out.dropped
                        else "a header and no rows")
    return out


def _row_problem(row: list[str], header: list[str]) -> str | None:
    if row == header:
        return "the header again (two files joined?)"
    if len(row) == len(header):
        return None
    glued = len(row) > len(header) and row[-len(header) + 1:] == header[1:]
    return f"{len(row)} fields, header has {len(header)}" + \
        (" (the header follows a row without a line break: two files joined?)" if glued else "")


class OneScenePerFile:
    """Readers whose files hold one record each: ``read`` and ``read_scene`` wrap ``read_noted``."""

    def read_noted(self, path: Path) -> tuple[Scene, dict[str, int]]:
        """The file's scene and counted warnings about it (e.g. ``{"files with several AV tracks": 1}``)."""
        raise NotImplementedError

    def read_scene(self, path: str | Path) -> Scene:
        """The file's scene; a bad file raises :class:`DataError`."""
        return self.read_noted(Path(path))[0]

    def read(self, path: str | Path, lenient: bool = False) -> ReadResult:
        """The file's scene; a bad file raises :class:`DataError`, or is skipped and counted when ``lenient``."""
        try:
            scene, notes = self.read_noted(Path(path))
        except DataError as error:
            if not lenient:
                raise
            return ReadResult([], [error])
        return ReadResult([scene], [], notes)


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
