"""Speed read-out of a model bundle: for every window, the horizontal speed the network reads
against the true one, summarised per carrier, data source and speed bin.

The filter cannot undo a network that reads a consistent fraction of the true speed (a shrinkage
toward the training mean, or a car read at a quarter of its speed), so this is the first thing to look
at when a carrier's ATE is far above its floor. Speeds are the norms of the window-mean horizontal
velocity (L0 x, y; m/s). The windows are built with the ground-truth attitude, as the training
windows are: the runtime's own attitude error is not in these numbers. `--tilt-deg D` (with
`--sequences`) builds them from an attitude tilted by D degrees instead, about a horizontal axis
drawn per window and held through it: how much a filter's roll and pitch error of that size (the
replay's `tilt_rms_deg`) would change what the network reads.

    python -m mosaic_export.speed_readout --bundle models/mosaic-v1 --windows export/.cache/windows/val.npz
    python -m mosaic_export.speed_readout --bundle models/mosaic-v1 --sequences data/eval --out out/readout
    python -m mosaic_export.speed_readout --bundle models/mosaic-v1 --sequences data/eval --tilt-deg 4

Per group (carrier, and source: the recording's dataset or `sim`) and bin of true speed: windows,
median read / true speed (windows with a true speed >= 0.1 m/s), mean read - true speed (bias),
RMS speed error and RMS error of the window-mean horizontal velocity vector. With `--out`:
`readout.csv` (one row per window), `summary.json`, `summary.md` and `readout.png` (read against
true speed per carrier).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mosaic_export import CARRIERS
from mosaic_export.runner import BundleRunner

DEFAULT_EDGES_MPS = (0.0, 1.0, 2.0, 4.0, 6.0, 10.0, 20.0, 40.0)
MIN_RATIO_SPEED_MPS = 0.1  # windows slower than this have no meaningful read / true ratio


@dataclass
class Readout:
    """Per window: group labels and the window-mean horizontal velocities (m/s, L0 x and y)."""

    carrier: np.ndarray  # (N,) str
    source: np.ndarray  # (N,) str: the recording's dataset, or "sim"
    seq: np.ndarray  # (N,) str
    start: np.ndarray  # (N,) int64, window start sample
    true_xy: np.ndarray  # (N, 2)
    read_xy: np.ndarray  # (N, 2)

    @property
    def true_speed(self) -> np.ndarray:
        return np.linalg.norm(self.true_xy, axis=1)

    @property
    def read_speed(self) -> np.ndarray:
        return np.linalg.norm(self.read_xy, axis=1)


def source_of(seq: str) -> str:
    """Dataset of a sequence name: `sim` for simulated ones, else the name's first part."""
    return "sim" if seq.startswith("sim") else seq.split("_")[0]


def summarise(r: Readout, edges: tuple[float, ...] = DEFAULT_EDGES_MPS) -> list[dict]:
    """Rows per (carrier, source, speed bin) with at least one window, in carrier order."""
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"speed bin edges must increase, got {edges}")
    ts, rs = r.true_speed, r.read_speed
    verr = np.linalg.norm(r.read_xy - r.true_xy, axis=1)
    order = {c: i for i, c in enumerate(CARRIERS)}
    rows = []
    for car, src in sorted({(c, s) for c, s in zip(r.carrier, r.source)}, key=lambda k: (order.get(k[0], 99), k[1])):
        grp = (r.carrier == car) & (r.source == src)
        for lo, hi in zip(edges, edges[1:]):
            m = grp & (ts >= lo) & (ts < hi)
            if not m.any():
                continue
            fast = m & (ts >= MIN_RATIO_SPEED_MPS)
            rows.append({
                "carrier": str(car), "source": str(src), "bin_mps": [lo, hi], "windows": int(m.sum()),
                "median_read_over_true": float(np.median(rs[fast] / ts[fast])) if fast.any() else None,
                "bias_mps": float(np.mean(rs[m] - ts[m])),
                "speed_rmse_mps": float(np.sqrt(np.mean((rs[m] - ts[m]) ** 2))),
                "vector_rmse_mps": float(np.sqrt(np.mean(verr[m] ** 2))),
            })
    return rows


def markdown(rows: list[dict], title: str) -> str:
    lines = [title, "", "| carrier | source | true speed [m/s] | windows | read / true (median) | bias [m/s] | speed RMSE [m/s] | velocity RMSE [m/s] |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for x in rows:
        ratio = "–" if x["median_read_over_true"] is None else f"{x['median_read_over_true']:.2f}"
        lines.append(f"| {x['carrier']} | {x['source']} | {x['bin_mps'][0]:g}-{x['bin_mps'][1]:g} | {x['windows']} | "
                     f"{ratio} | {x['bias_mps']:+.2f} | {x['speed_rmse_mps']:.2f} | {x['vector_rmse_mps']:.2f} |")
    return "\n".join(lines) + "\n"


def readout_windows(runner: BundleRunner, imu_l0: np.ndarray, vel_l0: np.ndarray, carrier: np.ndarray,
                    seq: np.ndarray, start: np.ndarray) -> Readout:
    """Runs the bundle on windows (N, T, C) with labels (N, T, 3); carrier as CARRIERS names."""
    runner.check_windows(imu_l0, "windows")
    if vel_l0.shape[:2] != imu_l0.shape[:2] or vel_l0.shape[2] != 3:
        raise ValueError(f"vel_l0 of shape {vel_l0.shape} does not match imu_l0 {imu_l0.shape}")
    read = np.stack([runner.predict(x)[0][:, :2].mean(axis=0) for x in imu_l0]) if len(imu_l0) else np.zeros((0, 2))
    return Readout(np.asarray(carrier, dtype=str), np.array([source_of(str(s)) for s in seq], dtype=str),
                   np.asarray(seq, dtype=str), np.asarray(start, dtype=np.int64),
                   vel_l0[:, :, :2].astype(np.float64).mean(axis=1), read.astype(np.float64))


def from_windows_file(runner: BundleRunner, path: Path) -> Readout:
    z = np.load(path)
    missing = [k for k in ("imu_l0", "vel_l0", "carrier", "seq") if k not in z.files]
    if missing:
        raise ValueError(f"{path}: not a windows file (missing {', '.join(missing)})")
    bad = [int(c) for c in z["carrier"] if not 0 <= int(c) < len(CARRIERS)]
    if bad:
        raise ValueError(f"{path}: carrier index {bad[0]} outside 0..{len(CARRIERS) - 1} ({', '.join(CARRIERS)})")
    car = np.array([CARRIERS[int(c)] for c in z["carrier"]])
    start = z["start"] if "start" in z.files else np.zeros(len(car), dtype=np.int64)
    return readout_windows(runner, z["imu_l0"], z["vel_l0"], car, z["seq"], start)


def horizontal_tilts(n: int, tilt_rad: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations by `tilt_rad` about horizontal (world x-y) axes of uniform direction."""
    from scipy.spatial.transform import Rotation

    phi = rng.uniform(0.0, 2 * np.pi, n)
    axes = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=1)
    return Rotation.from_rotvec(tilt_rad * axes).as_matrix()


def tilted_windows(seq, starts: np.ndarray, window: int, tilt_rad: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Windows as `make_windows` builds them, but from the attitude T R_wb with T a tilt of
    `tilt_rad` about a horizontal axis drawn per window (`horizontal_tilts`); the labels are the
    true velocities in the true L0 frame, since a tilt leaves the yaw of the first sample about
    where it was and the filter's segment velocities are compared in that yaw frame."""
    from mosaic_export.data.windows import make_windows
    from mosaic_export.frames import quat_to_rotmat, window_l0

    x, v = make_windows(seq, starts, window)  # the labels, and the inputs when there is no tilt
    if tilt_rad == 0.0:
        return x, v
    r = quat_to_rotmat(seq.q_wxyz)
    for i, (s, t) in enumerate(zip(starts, horizontal_tilts(len(starts), tilt_rad, rng))):
        sl = slice(int(s), int(s) + window)
        x[i], _, _ = window_l0(seq.acc_mps2[sl], seq.gyro_rps[sl], t @ r[sl])
    return x, v


def from_sequences(runner: BundleRunner, folders: list[Path], stride: int, tilt_deg: float = 0.0,
                   seed: int = 0) -> Readout:
    """Windows every `stride` samples of canonical sequences with ground truth (the folders
    themselves, or every sequence folder inside them), from the attitude tilted by `tilt_deg`
    (`tilted_windows`; 0: the ground-truth attitude)."""
    from mosaic_export.data.canonical import read_sequence

    rng = np.random.default_rng(seed)
    seq_dirs = []
    for f in folders:
        seq_dirs += [f] if (f / "imu.csv").is_file() else sorted(d for d in f.iterdir() if (d / "imu.csv").is_file())
    if not seq_dirs:
        raise ValueError(f"no canonical sequence (a folder with imu.csv) in {', '.join(map(str, folders))}")
    parts = []
    for d in seq_dirs:
        s = read_sequence(d)
        if not s.has_ground_truth or s.n < runner.window:
            print(f"skipped {s.name}: {'no ground truth' if not s.has_ground_truth else 'shorter than a window'}", file=sys.stderr)
            continue
        starts = np.arange(0, s.n - runner.window + 1, stride, dtype=np.int64)
        x, v = tilted_windows(s, starts, runner.window, np.radians(tilt_deg), rng)
        parts.append(readout_windows(runner, x, v, np.full(len(starts), s.carrier), np.full(len(starts), s.name), starts))
    if not parts:
        raise ValueError("none of the sequences has ground truth and a full window")
    return Readout(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("carrier", "source", "seq", "start", "true_xy", "read_xy")))


def plot(r: Readout, path: Path, title: str) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # matplotlib's own pyparsing deprecations
        _plot(r, path, title)


def _plot(r: Readout, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cars = [c for c in CARRIERS if (r.carrier == c).any()]
    fig, axes = plt.subplots(1, len(cars), figsize=(4.2 * len(cars), 4.2), squeeze=False)
    for ax, c in zip(axes[0], cars):
        m = r.carrier == c
        top = max(1.0, float(max(r.true_speed[m].max(), r.read_speed[m].max())) * 1.05)
        for src in sorted(set(r.source[m])):
            k = m & (r.source == src)
            ax.scatter(r.true_speed[k], r.read_speed[k], s=6, alpha=0.5, label=f"{src} ({k.sum()})")
        ax.plot([0, top], [0, top], "k--", lw=0.8, label="read = true")
        ax.set(xlim=(0, top), ylim=(0, top), xlabel="true horizontal speed [m/s]", ylabel="read [m/s]", title=c)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(r: Readout, rows: list[dict], out: Path, title: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "readout.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["carrier", "source", "seq", "start_sample", "true_vx_mps", "true_vy_mps", "read_vx_mps", "read_vy_mps",
                    "true_speed_mps", "read_speed_mps"])
        ts, rs = r.true_speed, r.read_speed  # once: each property takes a norm over all windows
        for i in range(len(r.carrier)):
            w.writerow([r.carrier[i], r.source[i], r.seq[i], int(r.start[i]), *(f"{x:.4f}" for x in r.true_xy[i]),
                        *(f"{x:.4f}" for x in r.read_xy[i]), f"{ts[i]:.4f}", f"{rs[i]:.4f}"])
    (out / "summary.json").write_text(json.dumps({"title": title, "rows": rows}, indent=1) + "\n")
    (out / "summary.md").write_text(markdown(rows, title))
    plot(r, out / "readout.png", title)


def parse_edges(spec: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in spec.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"speed bin edges must be comma-separated numbers, got {spec!r}") from e


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, required=True)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--windows", type=Path, help="windows .npz from build_windows (train.npz / val.npz)")
    src.add_argument("--sequences", type=Path, nargs="+", help="canonical sequence folders, or folders of them (data/eval)")
    ap.add_argument("--stride", type=int, default=250, help="window stride for --sequences (samples)")
    ap.add_argument("--edges", type=parse_edges, default=DEFAULT_EDGES_MPS, help="speed bin edges, m/s (0,1,2,4,6,10,20,40)")
    ap.add_argument("--out", type=Path, default=None, help="folder for readout.csv, summary.json/.md, readout.png")
    ap.add_argument("--tilt-deg", type=float, default=0.0,
                    help="with --sequences: build the windows from the attitude tilted by this many degrees about a "
                         "random horizontal axis per window (the filter's roll / pitch error; default 0)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tilt axes (default 0)")
    args = ap.parse_args(argv)
    if args.stride <= 0:
        ap.error("--stride must be positive")
    if not (np.isfinite(args.tilt_deg) and 0.0 <= args.tilt_deg <= 90.0):
        ap.error(f"--tilt-deg must be within 0..90 degrees, got {args.tilt_deg}")
    if args.tilt_deg and args.windows:
        ap.error("--tilt-deg needs --sequences (a windows file holds no attitude to tilt)")
    try:
        runner = BundleRunner(args.bundle)
        r = (from_windows_file(runner, args.windows) if args.windows
             else from_sequences(runner, args.sequences, args.stride, args.tilt_deg, args.seed))
        rows = summarise(r, args.edges)
    except (OSError, ValueError, KeyError) as e:
        print(f"speed_readout: {e}", file=sys.stderr)
        return 2
    title = f"Speed read-out of `{args.bundle}` on `{args.windows or ' '.join(map(str, args.sequences))}` ({len(r.carrier)} windows)"
    if args.tilt_deg:
        title += f", attitude tilted by {args.tilt_deg:g} deg"
    print(markdown(rows, title), end="")
    if args.out:
        write_outputs(r, rows, args.out, title)
        print(f"wrote {args.out}/readout.csv, summary.json, summary.md, readout.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
