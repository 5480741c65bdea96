"""The export's IMU conversion (`export/mosaic_export/data/resample.py`, the one the training data
went through) applied to a stream the Rust test wrote, at the times the Rust resampler gave out,
for `runtime/tests/resample_stream.rs`.

usage: resample_reference.py <bundle dir (unused)> <out dir>
  reads  <out>/stream.csv (t_s, acc x y z m/s^2, gyro x y z rad/s; times relative to the start)
         <out>/grid_t.csv (t_s of the Rust resampler's output samples, same time base)
  writes <out>/python.csv (the six channels at those times)
"""

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "export"))
from mosaic_export.data.resample import resample_imu  # noqa: E402


def main() -> None:
    out = pathlib.Path(sys.argv[2])
    src = np.loadtxt(out / "stream.csv", delimiter=",", ndmin=2)
    t_eval = np.loadtxt(out / "grid_t.csv", delimiter=",", ndmin=1)
    y = resample_imu(src[:, 0], src[:, 1:7], t_eval)
    np.savetxt(out / "python.csv", y, delimiter=",", fmt="%.12g")


if __name__ == "__main__":
    main()
