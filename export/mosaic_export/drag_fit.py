"""Rotor-drag and wind fit of multirotor flights with ground truth.

A multirotor's IMU reads, across its rotor axis, the rotor drag: f_xy = -k (v - w), with k
the airframe's drag coefficient (1/s), v its ground velocity and w the wind, both world frame. The
IMU shows the airspeed v - w, never the wind: a constant w is the same IMU reading as none. This
fits k and a constant horizontal w per flight from window means (the specific force across the
rotor axis, taken as the IMU axis nearest the mean specific force, turned into the world by the
ground-truth attitude; windows of 500 samples every `stride`) with a least-squares fit in the
world's horizontal plane: f = a v + b with complex a, b (so a rotation between f and -v shows as
an angle), k = |a|, w = -b / a. The same fit without wind (b = 0) is given beside it.

    python -m mosaic_export.drag_fit --sequences data/eval/ansfl_* data/eval/sim_drone_eval [--out DIR]
    python -m mosaic_export.drag_fit --recordings ansfl_h2 ansfl_v1 [--data-root DIR]

`--recordings` takes recording ids of the shared data (`data.loaders.list_recordings`; `all-drone`
for every multirotor flight with its first IMU), loaded and resampled as for training.
Prints a table; `--out` also writes drag_fit.json and drag_fit.md. Exit code 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mosaic_export.data.canonical import Sequence, read_sequence
from mosaic_export.data.errors import DataError
from mosaic_export.data.windows import WINDOW
from mosaic_export.frames import quat_to_rotmat

DEFAULT_STRIDE = 125
MIN_WINDOWS = 4


@dataclass(frozen=True)
class DragFit:
    """One flight's fit (world frame, z up; angles counter-clockwise from world x)."""

    sequence: str
    windows: int
    median_speed_mps: float  # window-mean horizontal ground speed
    k_per_s: float  # drag coefficient with the wind fitted
    angle_deg: float  # angle between the drag and -(v - w), world z up
    wind_mps: float  # |w|
    wind_toward_deg: float  # direction the air moves to, counter-clockwise from world x (ENU: east)
    residual_mps: float  # RMS of the fit's force residual / k, as a velocity
    k_no_wind_per_s: float  # the fit with w = 0
    residual_no_wind_mps: float


def thrust_axis(acc_mps2: np.ndarray) -> np.ndarray:
    """The rotor axis in the IMU frame, unit (3,): the IMU axis nearest the mean specific force,
    which the thrust dominates (z for a level IMU, x for EuRoC's). An axis, not the mean direction
    itself: a flight held into a steady wind tilts the mean force away from the rotor axis by the
    mean drag, which is what the fit is after. Assumes an IMU mounted along the airframe's axes."""
    m = np.asarray(acc_mps2, dtype=np.float64).mean(axis=0)
    n = float(np.linalg.norm(m))
    if not (np.isfinite(n) and n > 1.0):
        raise DataError(f"mean specific force {n:.2f} m/s^2: no thrust axis to fit the drag across")
    j = int(np.argmax(np.abs(m)))
    axis = np.zeros(3)
    axis[j] = np.sign(m[j])
    return axis


def window_means(seq: Sequence, window: int = WINDOW, stride: int = DEFAULT_STRIDE) -> tuple[np.ndarray, np.ndarray]:
    """Window means of the force across the rotor axis (`thrust_axis`), turned into the world by
    the ground-truth attitude, and of the ground velocity: world x + i y (complex, m/s^2 and m/s),
    one per window of `window` samples every `stride`."""
    if not seq.has_ground_truth:
        raise DataError(f"{seq.name}: the drag fit needs ground truth")
    starts = np.arange(0, seq.n - window + 1, stride)
    if starts.size < MIN_WINDOWS:
        raise DataError(f"{seq.name}: {starts.size} windows of {window} samples, the fit needs {MIN_WINDOWS}")
    axis = thrust_axis(seq.acc_mps2)
    across = seq.acc_mps2 - np.outer(seq.acc_mps2 @ axis, axis)
    f_w = np.einsum("tij,tj->ti", quat_to_rotmat(seq.q_wxyz), across)
    f_c, v_c = f_w[:, 0] + 1j * f_w[:, 1], seq.v_w_mps[:, 0] + 1j * seq.v_w_mps[:, 1]
    cf, cv = np.r_[0, np.cumsum(f_c)], np.r_[0, np.cumsum(v_c)]
    return (cf[starts + window] - cf[starts]) / window, (cv[starts + window] - cv[starts]) / window


def fit(name: str, f: np.ndarray, v: np.ndarray) -> DragFit:
    """The fit of complex horizontal force f and velocity v (world, one value per window)."""
    if f.shape != v.shape or f.ndim != 1 or f.size < MIN_WINDOWS:
        raise ValueError(f"{name}: needs at least {MIN_WINDOWS} matching windows, got {f.shape} / {v.shape}")
    design = np.c_[v, np.ones_like(v)]
    (a, b), *_ = np.linalg.lstsq(design, f, rcond=None)
    a0 = np.linalg.lstsq(v[:, None], f, rcond=None)[0][0]
    if abs(a) < 1e-9 or abs(a0) < 1e-9:
        raise ValueError(f"{name}: no drag in the force (the ground velocity does not vary)")
    wind = -b / a
    res = f - design @ np.array([a, b])
    res0 = f - a0 * v
    return DragFit(name, int(f.size), float(np.median(np.abs(v))), float(abs(a)),
                   float(np.degrees(np.angle(-a))), float(abs(wind)), float(np.degrees(np.angle(wind))),
                   float(np.sqrt(np.mean(np.abs(res) ** 2)) / abs(a)), float(abs(a0)),
                   float(np.sqrt(np.mean(np.abs(res0) ** 2)) / abs(a0)))


def markdown(rows: list[DragFit]) -> str:
    lines = ["| sequence | windows | median ground speed [m/s] | k [1/s] | angle [deg] | wind [m/s] | wind toward [deg] "
             "| residual [m/s] | k without wind [1/s] | residual without wind [m/s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.sequence} | {r.windows} | {r.median_speed_mps:.1f} | {r.k_per_s:.2f} | {r.angle_deg:+.0f} | "
                     f"{r.wind_mps:.1f} | {r.wind_toward_deg:.0f} | {r.residual_mps:.2f} | {r.k_no_wind_per_s:.2f} | "
                     f"{r.residual_no_wind_mps:.2f} |")
    return "\n".join(lines) + "\n"


def _sequences(folders: list[Path], recordings: list[str], data_root):
    """Canonical sequences from folders, then from recording ids of the shared data."""
    for folder in folders:
        yield read_sequence(folder)
    if not recordings:
        return
    from mosaic_export.data.loaders import list_recordings, load_recording
    from mosaic_export.data.resample import to_canonical

    for rid in recordings:
        if rid == "all-drone":
            for spec in list_recordings(data_root):
                if spec.carrier == "drone" and spec.rec_id == spec.trajectory:
                    yield to_canonical(spec.load())
        else:
            yield to_canonical(load_recording(rid, data_root))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="+", default=[], type=Path, help="canonical sequence folders (with ground truth)")
    ap.add_argument("--recordings", nargs="+", default=[],
                    help="recording ids in the shared data (e.g. ansfl_h2), or all-drone")
    ap.add_argument("--data-root", default=None, help="shared data folder (default $MOSAIC_DATA_ROOT, else shared/data beside the checkout)")
    ap.add_argument("--stride", type=int, default=DEFAULT_STRIDE, help="samples between window starts")
    ap.add_argument("--out", type=Path, default=None, help="folder for drag_fit.json and drag_fit.md")
    args = ap.parse_args(argv)
    if args.stride < 1 or not (args.sequences or args.recordings):
        print("error: give --sequences and/or --recordings, and --stride >= 1", file=sys.stderr)
        return 2
    rows = []
    try:
        for seq in _sequences(args.sequences, args.recordings, args.data_root):
            if seq.carrier != "drone":
                raise DataError(f"{seq.name}: a {seq.carrier} sequence; the rotor-drag model is a multirotor's")
            rows.append(fit(seq.name, *window_means(seq, stride=args.stride)))
    except (DataError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = markdown(rows)
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "drag_fit.json").write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n")
        (args.out / "drag_fit.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
