"""Comparison of canonical sequence folders (imu.csv, gt.csv, meta.json) for regeneration tests.

A regenerated sequence must match the committed one value for value, not byte for byte: numpy's
SIMD kernels round the last bit differently on different CPUs, which moves the ninth significant
digit of a CSV field now and then (seen: 1e-10 m/s^2 on an AMD EPYC against the files written on
the machine that committed them). Timestamps, headers, row counts and every non-float value must
be identical; floats must agree to 1e-9 absolute (1e-7 relative), far below any conversion or
simulator change (a sample of shift at 200 Hz, a unit or an axis error is many orders larger).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mosaic_export.data.canonical import GT_HEADER, IMU_HEADER, _read_csv, read_meta
from mosaic_export.data.errors import FormatError

FLOAT_ATOL = 1e-9
FLOAT_RTOL = 1e-7


def _csv_difference(got: Path, want: Path, header: str) -> str | None:
    try:
        (tg, vg), (tw, vw) = _read_csv(got, header), _read_csv(want, header)
    except FormatError as e:
        return str(e)
    if tg.shape != tw.shape:
        return f"{tg.shape[0]} rows != {tw.shape[0]} rows"
    if not np.array_equal(tg, tw):
        return "t_ns column differs"
    if not np.allclose(vg, vw, rtol=FLOAT_RTOL, atol=FLOAT_ATOL):
        i, j = np.unravel_index(np.argmax(np.abs(vg - vw)), vg.shape)
        # row and column as in the file: row 1 is the first after the header, column 0 is t_ns
        return f"row {i + 1} column {j + 1}: {vg[i, j]!r} != {vw[i, j]!r}"
    return None


def _json_difference(x, y, where: str = "") -> str | None:
    if isinstance(x, dict) and isinstance(y, dict):
        if x.keys() != y.keys():
            return f"{where}: keys {sorted(x)} != {sorted(y)}"
        pairs = [(x[k], y[k], f"{where}.{k}") for k in x]
        return next((e for p, q, w in pairs if (e := _json_difference(p, q, w)) is not None), None)
    if isinstance(x, list) and isinstance(y, list):
        if len(x) != len(y):
            return f"{where}: {len(x)} items != {len(y)}"
        pairs = [(p, q, f"{where}[{i}]") for i, (p, q) in enumerate(zip(x, y))]
        return next((e for p, q, w in pairs if (e := _json_difference(p, q, w)) is not None), None)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (x, y)):
        # rounded numbers in meta.json (e.g. path_length_m to 0.1 mm) may flip a last digit
        same = math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-4)
    else:
        same = x == y and type(x) is type(y)
    return None if same else f"{where}: {x!r} != {y!r}"


def sequence_difference(got: Path, want: Path) -> str | None:
    """None when the two sequence folders hold the same data, else what differs first."""
    for f, header in (("imu.csv", IMU_HEADER), ("gt.csv", GT_HEADER)):
        if (e := _csv_difference(got / f, want / f, header)) is not None:
            return f"{f}: {e}"
    try:
        meta_got, meta_want = read_meta(got), read_meta(want)
    except FormatError as e:
        return str(e)
    if (e := _json_difference(meta_got, meta_want)) is not None:
        return f"meta.json{e}"
    return None
