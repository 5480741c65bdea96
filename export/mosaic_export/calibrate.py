"""Calibrates the filter's carrier scaling Lambda_c from validation windows and stores it in a
bundle's manifest (`ekf` key), so the runtime's segment covariance matches the network's real
errors.

For each validation window (never an evaluation sequence) and each of the two segments the
runtime uses (samples T/4..T/2 and T/2..3T/4), the segment-average predicted velocity z, the true
average velocity and the aggregated variance n = sum_t s_t / |I|^2 are computed per axis; then per
carrier and axis lambda^2 = median((z - z_true)^2 / n) / median(chi2_1) (a robust estimate of the
variance ratio; chi2_1's median is 0.455). Errors that are correlated in time, which a per-sample
variance cannot express, are absorbed in lambda. The model gets the bundle's C input channels (the
first C of the windows file's 9: a 6-channel bundle sees acc and gyro only).

The network runs as the runtime runs it, with the bundle's yaw averaging when its manifest has a
`yaw_average` (`mosaic_export.runner`). `--yaw-average pedestrian:8` writes that setting (carriers
joined by commas, then the number of rotated copies) before calibrating, `--yaw-average none`
removes it; without the flag the manifest's setting is kept. `--lambda-from plain` fits Lambda_c
on the windows run as given even so (the calibration records which: `calibration.yaw_average`).

usage: python -m mosaic_export.calibrate --bundle models/mosaic-v1 --windows export/.cache/windows/val.npz
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mosaic_export import CARRIERS
from mosaic_export.runner import BundleRunner, yaw_average_of

CHI2_1_MEDIAN = 0.454936


def calibrate(bundle: Path, windows: Path, max_windows: int = 4000, yaw_average: bool = True) -> dict:
    """Lambda_c from `windows`; `yaw_average=False` runs them as given whatever the manifest asks."""
    runner = BundleRunner(bundle, yaw_average=yaw_average)
    z = np.load(windows)
    imu, vel, car = z["imu_l0"], z["vel_l0"], z["carrier"]
    n = min(len(car), max_windows)
    t = runner.window
    runner.check_windows(imu, str(windows))
    q, h = t // 4, t // 2
    segs = [(q, h), (h, 3 * q)]
    ratios: dict[int, list[np.ndarray]] = {k: [] for k in range(len(CARRIERS))}
    for i in range(n):
        v, s, _ = runner.predict(imu[i])
        v, s = v.astype(np.float64), s.astype(np.float64)
        for a, b in segs:
            m = b - a
            zp = v[a:b].mean(axis=0)
            zt = vel[i, a:b].astype(np.float64).mean(axis=0)
            nv = s[a:b].sum(axis=0) / (m * m)
            ratios[int(car[i])].append((zp - zt) ** 2 / nv)
    lam, stats = [], {}
    for k, name in enumerate(CARRIERS):
        r = np.array(ratios[k])
        if len(r) == 0:
            lam.append([1.0, 1.0, 1.0])
            stats[name] = {"segments": 0}
            continue
        l2 = np.median(r, axis=0) / CHI2_1_MEDIAN
        lk = np.sqrt(np.clip(l2, 1e-2, 1e4))
        lam.append([round(float(x), 4) for x in lk])
        stats[name] = {"segments": int(len(r)), "median_ratio": [round(float(x), 4) for x in np.median(r, axis=0)]}
    return {"lambda": lam, "carriers": list(CARRIERS), "calibration": {"windows": n, "source": str(windows), "per_carrier": stats,
            "yaw_average": runner.manifest.get("yaw_average") if yaw_average else None,
            "method": "lambda^2 = median((z - z_true)^2 / n) / median(chi2_1) per carrier and axis, segments T/4..T/2 and T/2..3T/4"}}


def parse_yaw_average(spec: str) -> dict | None:
    """`CARRIER[,CARRIER...]:COPIES` -> the manifest's `yaw_average`; `none` -> None."""
    if spec == "none":
        return None
    names, sep, copies = spec.rpartition(":")
    if not sep or not names:
        raise argparse.ArgumentTypeError(f"expected CARRIER[,CARRIER...]:COPIES or none, got {spec!r}")
    try:
        out = {"carriers": names.split(","), "copies": int(copies)}
    except ValueError:
        raise argparse.ArgumentTypeError(f"the number of copies in {spec!r} is not an integer") from None
    try:
        yaw_average_of({"yaw_average": out})
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--windows", type=Path, required=True, help="validation windows .npz (never evaluation data)")
    ap.add_argument("--max-windows", type=int, default=4000)
    ap.add_argument("--yaw-average", type=parse_yaw_average, default=argparse.SUPPRESS, metavar="CARRIERS:COPIES",
                    help="write the manifest's yaw averaging (e.g. pedestrian:8; none: off) and calibrate with it")
    ap.add_argument("--lambda-from", choices=("runtime", "plain"), default="runtime",
                    help="fit Lambda_c on the network as the runtime runs it (default) or on the windows as given")
    args = ap.parse_args(argv)
    mpath = args.bundle / "manifest.json"
    if hasattr(args, "yaw_average"):
        manifest = json.loads(mpath.read_text())
        if args.yaw_average is None:
            manifest.pop("yaw_average", None)
        else:
            manifest["yaw_average"] = args.yaw_average
        mpath.write_text(json.dumps(manifest, indent=2) + "\n")
        print(f"yaw averaging: {args.yaw_average or 'off'}")
    ekf = calibrate(args.bundle, args.windows, args.max_windows, yaw_average=args.lambda_from == "runtime")
    manifest = json.loads(mpath.read_text())
    manifest["ekf"] = ekf
    mpath.write_text(json.dumps(manifest, indent=2) + "\n")
    for name, lk in zip(CARRIERS, ekf["lambda"]):
        print(f"lambda {name:<10} {lk}")
    print(f"wrote ekf calibration into {mpath}")


if __name__ == "__main__":
    main()
