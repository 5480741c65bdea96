"""Comparison of canonical sequence folders (imu.csv, gt.csv, meta.json) for regeneration tests.

A regenerated sequence must match the committed one value for value, not byte for byte: numpy's
SIMD kernels round the last bit differently on different CPUs, which moves the ninth significant
digit of a CSV field now and then (seen: 1e-10 m/s^2 on an AMD EPYC against the files written on
the machine that committed them). Timestamps, headers, row counts and every non-float value must
be identical; floats must agree to 1e-9 absolute (1e-7 relative), far below any conversion or
simulator change (a sample of shift at 200 Hz, a unit or an axis error is many orders larger).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

FLOAT_ATOL = 1e-9
FLOAT_RTOL = 1e-7


def _csv_same(a: Path, b: Path) -> str | None:
    la, lb = a.read_text().splitlines(), b.read_text().splitlines()
    if la[:1] != lb[:1]:
        return f"header {la[:1]} != {lb[:1]}"
    if len(la) != len(lb):
        return f"{len(la) - 1} rows != {len(lb) - 1} rows"
    va = np.loadtxt(a, delimiter=",", skiprows=1, ndmin=2)
    vb = np.loadtxt(b, delimiter=",", skiprows=1, ndmin=2)
    ta = [r.split(",", 1)[0] for r in la[1:]]
    tb = [r.split(",", 1)[0] for r in lb[1:]]
    if ta != tb:
        return "t_ns column differs"
    if not np.allclose(va, vb, rtol=FLOAT_RTOL, atol=FLOAT_ATOL):
        i, j = np.unravel_index(np.argmax(np.abs(va - vb)), va.shape)
        return f"row {i + 1} column {j}: {va[i, j]!r} != {vb[i, j]!r}"
    return None


def _json_same(x, y, where: str = "") -> str | None:
    if isinstance(x, bool) or isinstance(y, bool) or not isinstance(x, (int, float)) or not isinstance(y, (int, float)):
        if isinstance(x, dict) and isinstance(y, dict):
            if x.keys() != y.keys():
                return f"{where}: keys {sorted(x)} != {sorted(y)}"
            for k in x:
                if (e := _json_same(x[k], y[k], f"{where}.{k}")) is not None:
                    return e
            return None
        if isinstance(x, list) and isinstance(y, list):
            if len(x) != len(y):
                return f"{where}: {len(x)} items != {len(y)}"
            for i, (p, q) in enumerate(zip(x, y)):
                if (e := _json_same(p, q, f"{where}[{i}]")) is not None:
                    return e
            return None
        return None if x == y and type(x) is type(y) else f"{where}: {x!r} != {y!r}"
    # numbers: rounded values in meta.json (e.g. path_length_m to 0.1 mm) may flip a last digit
    return None if math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-4) else f"{where}: {x!r} != {y!r}"


def sequence_difference(got: Path, want: Path) -> str | None:
    """None when the two sequence folders hold the same data, else what differs first."""
    for f in ("imu.csv", "gt.csv"):
        if (e := _csv_same(got / f, want / f)) is not None:
            return f"{f}: {e}"
    ga, wa = json.loads((got / "meta.json").read_text()), json.loads((want / "meta.json").read_text())
    if (e := _json_same(ga, wa)) is not None:
        return f"meta.json{e}"
    return None
