"""A user's duty trajectory from CSV (columns ``t,pcsv_duty,sol_duty``), resampled to 10 ms."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from rig.errors import ProfileError
from rig.profiles.profile import DUTY_MAX, DUTY_MIN
from rig.vocab import STEP_S

COLUMNS = ("t", "pcsv_duty", "sol_duty")


#: A trajectory file larger than this is refused before it is read.
MAX_CSV_BYTES = 16 << 20


def read_columns(
    path: str | Path,
    columns: tuple[str, ...],
    ranges: dict[str, tuple[float, float, str]],
) -> list[np.ndarray]:
    """``columns`` of a CSV file with a header line, as arrays, the first strictly increasing.

    Other columns are ignored (a ``rig simulate`` output reads back as is); blank
    lines and lines starting with ``#`` are skipped. ``ranges`` bounds columns as
    ``{name: (lo, hi, text)}``, ``text`` naming the range in the error. Every problem
    is one :class:`ProfileError` naming the file, the line and the column.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CSV_BYTES:
            raise ProfileError(f"{path}: {size} bytes, more than {MAX_CSV_BYTES} allowed")
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{path}: cannot read: {exc}") from None
    rows = (
        (number, row)
        for number, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and "".join(row).strip() and not row[0].lstrip().startswith("#")
    )
    header_line, header = next(rows, (0, None))
    if header is None:
        raise ProfileError(f"{path}: empty file, expected a header '{','.join(columns)}'")
    names = [name.strip().lower() for name in header]
    missing = [column for column in columns if column not in names]
    if missing:
        raise ProfileError(
            f"{path}:{header_line}: header lacks column(s) {', '.join(missing)} "
            f"(expected '{','.join(columns)}')"
        )
    index = [names.index(column) for column in columns]
    data: list[tuple[float, ...]] = []
    for number, row in rows:
        if len(row) != len(names):
            raise ProfileError(f"{path}:{number}: expected {len(names)} fields, got {len(row)}")
        values = tuple(
            _number(path, number, column, row[i]) for column, i in zip(columns, index, strict=True)
        )
        for column, value in zip(columns, values, strict=True):
            if column in ranges and not ranges[column][0] <= value <= ranges[column][1]:
                raise ProfileError(
                    f"{path}:{number}: {column} {value:g} is outside {ranges[column][2]}"
                )
        if data and values[0] <= data[-1][0]:
            raise ProfileError(
                f"{path}:{number}: {columns[0]} {values[0]:g} does not increase "
                f"(previous {data[-1][0]:g})"
            )
        data.append(values)
    if len(data) < 2:
        raise ProfileError(f"{path}: needs at least 2 data rows, found {len(data)}")
    return [np.array(column) for column in zip(*data, strict=True)]


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read ``t, pcsv_duty, sol_duty`` (duties in 0-100 %) with :func:`read_columns`."""
    duty = (DUTY_MIN, DUTY_MAX, "0-100 %")
    t, pcsv, sol = read_columns(path, COLUMNS, {"pcsv_duty": duty, "sol_duty": duty})
    return t, pcsv, sol


def _number(path: Path, line: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ProfileError(f"{path}:{line}: {column} {text.strip()!r} is not a finite number")
    return value


def resample(t: np.ndarray, values: np.ndarray, n: int, interp: str) -> np.ndarray:
    """``values(t)`` on ``n`` samples of the 10 ms grid from ``t[0]``.

    ``interp`` is ``linear`` or ``hold`` (zero order).
    """
    grid = t[0] + STEP_S * np.arange(n)
    if interp == "linear":
        return np.interp(grid, t, values)
    return values[np.searchsorted(t, grid + 1e-9, side="right") - 1]


def span_samples(t: np.ndarray) -> int:
    """Number of 10 ms samples from ``t[0]`` to ``t[-1]`` inclusive."""
    return math.floor((t[-1] - t[0]) / STEP_S + 1e-6) + 1
