"""Reading and writing ``u,y`` sample files (CSV)."""

from __future__ import annotations

import csv
import math
import os
from contextlib import contextmanager
from typing import Iterable, Iterator, Sequence

import numpy as np

from .errors import DataError

__all__ = ["read_csv", "write_csv"]


@contextmanager
def open_csv(path: str | os.PathLike[str], columns: Sequence[str]) -> Iterator[tuple[list[str], Iterator[list[str]]]]:
    """An open CSV file: its header's names (stripped) and the reader of the rows after it.

    The one opening of a CSV file for ``read_csv`` and the timed CSVs of other programs
    (:func:`online_wiener.foreign.read_csv_series`): a file that cannot be opened, is empty,
    has no CSV header or lacks one of ``columns`` is a one-line :class:`DataError` naming row 1;
    the header is shown cut to 80 characters, never whole.
    """
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise DataError(f"{path}: cannot open ({exc.strerror})") from exc
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise DataError(f"{path}: row 1: empty file (expected a header with columns "
                            f"{','.join(columns)})") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: row 1: not a CSV header ({str(exc)[:80]})") from None
        names = [h.strip() for h in header]
        missing = [c for c in columns if c not in names]
        if missing:
            shown = ",".join(names)
            shown = shown if len(shown) <= 80 else f"{shown[:80]}... ({len(names)} columns)"
            raise DataError(f"{path}: row 1: missing column {missing[0][:40]!r} (header is {shown})")
        yield names, reader


def read_csv(path: str | os.PathLike[str], *, min_samples: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV file with a header containing the columns ``u`` and ``y``.

    Other columns are ignored; blank lines are skipped.  Every problem is
    reported as a :class:`DataError` naming the row (1 is the header) and the
    reason: a missing column, an empty file, a header without samples, a
    non-numeric, NaN or infinite value, a short row, or fewer than
    ``min_samples`` samples.

    Examples
    --------
    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "run.csv")
    >>> write_csv(p, [0.5, -0.5], [1.0, 2.0])
    >>> read_csv(p)[1].tolist()
    [1.0, 2.0]
    """
    with open_csv(path, ("u", "y")) as (names, reader):
        iu, iy = names.index("u"), names.index("y")
        us: list[float] = []
        ys: list[float] = []
        row_no = 1
        try:
            for row_no, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) <= max(iu, iy):
                    raise DataError(f"{path}: row {row_no}: expected {len(names)} fields, got {len(row)}")
                vals = []
                for col, idx in (("u", iu), ("y", iy)):
                    text = row[idx].strip()
                    try:
                        val = float(text)
                    except ValueError:
                        raise DataError(f"{path}: row {row_no}: column {col} is not a number: {text[:40]!r}"
                                        + ("..." if len(text) > 40 else "")) from None
                    if not math.isfinite(val):
                        raise DataError(f"{path}: row {row_no}: column {col} is not finite: {text[:40]!r}")
                    vals.append(val)
                us.append(vals[0])
                ys.append(vals[1])
        except (csv.Error, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: row {row_no + 1}: unreadable ({str(exc)[:80]})") from None
    if not us:
        raise DataError(f"{path}: row {row_no + 1}: no samples after the header")
    if len(us) < min_samples:
        raise DataError(
            f"{path}: row {row_no + 1}: end of data after {len(us)} samples, at least {min_samples} needed"
        )
    return np.asarray(us), np.asarray(ys)


def write_csv(path: str | os.PathLike[str], u: Iterable[float], y: Iterable[float]) -> None:
    """Write ``u,y`` with a header; floats in ``repr`` form, so a round trip is exact."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        fh.write("u,y\n")
        for a, b in zip(u, y):
            fh.write(f"{float(a)!r},{float(b)!r}\n")
