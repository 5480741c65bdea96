"""Runs the export package's BundleRunner with yaw averaging over COPIES copies for every carrier
on a bundle's fixture windows and writes the velocities and variances as raw little-endian float32
files (yaw_vel.f32, yaw_var.f32, [N, T, 3]), for the Rust test that the runtime averages the same
way as the calibration does.

usage: yaw_reference.py <bundle dir> <out dir> <copies>
"""

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "export"))

from mosaic_export import CARRIERS  # noqa: E402
from mosaic_export.fixture import read_fixture  # noqa: E402
from mosaic_export.runner import BundleRunner  # noqa: E402


def main() -> None:
    bundle, out, copies = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    runner = BundleRunner(bundle, threads=1, yaw_average=False)
    runner.yaw = (frozenset(range(len(CARRIERS))), copies)
    imu = read_fixture(bundle)["imu_l0"]
    res = [runner.predict(imu[i, 0]) for i in range(imu.shape[0])]
    np.stack([v for v, _, _ in res]).astype("<f4").tofile(out / "yaw_vel.f32")
    np.stack([s for _, s, _ in res]).astype("<f4").tofile(out / "yaw_var.f32")


if __name__ == "__main__":
    main()
