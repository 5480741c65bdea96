"""Training windows (paper appendix "Multi-Carrier IMU Training Datasets", docs/contracts.md).

- windows of T = 500 samples at 200 Hz with stride S = 250; input rows of 9 channels from
  `frames.window_l0` with the ground-truth attitude: acc m/s^2 (0:3) and gyro rad/s (3:6) in the
  window's local gravity-aligned frame L0, and up_imu (6:9), the world z axis in the IMU frame
  (unitless); velocity labels R_L0 v^W. A 6-channel model takes the first six channels;
- splits by whole trajectory before windowing: per training trajectory the first 5 % and the last
  15 % (of its time span) are validation, the middle 80 % training. Windows are cut separately inside
  each segment, so none crosses a boundary, and a margin of `margin` samples (default one window
  length) is removed on both sides of each split point, so train and validation windows share no
  raw sample and sit at least 2 * margin samples apart;
- carrier re-weighting: weight = N / (C * N_c) for a window of carrier c, with N windows of C
  carriers in the set, so each carrier's weights sum to N / C (mean weight 1).
Several IMUs of one flight form one trajectory: pass the trajectory's time span so that all of them
are split at the same instants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import CARRIERS
from ..frames import IMU_UP_CHANNELS, quat_to_rotmat, window_l0
from .canonical import Sequence
from .errors import DataError

WINDOW = 500
STRIDE = 250
VAL_HEAD = 0.05
VAL_TAIL = 0.15


@dataclass(frozen=True)
class Segment:
    """Samples [start, stop) of one sequence assigned to a split ('train' or 'val')."""

    split: str
    start: int
    stop: int


def split_segments(t_ns: np.ndarray, span_ns: tuple[int, int] | None = None, window: int = WINDOW,
                   margin: int | None = None, val_head: float = VAL_HEAD, val_tail: float = VAL_TAIL
                   ) -> list[Segment]:
    """Train/validation segments of one sequence (sample indices), see the module docstring.

    t_ns: the sequence's timestamps; span_ns: (first, last) time of the whole trajectory (default:
    this sequence's own); margin: samples removed each side of a split point (default: window).
    """
    t = np.asarray(t_ns, dtype=np.int64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise DataError("split_segments needs at least two timestamps")
    if not (0.0 <= val_head < 1.0 and 0.0 <= val_tail < 1.0 and val_head + val_tail < 1.0):
        raise DataError(f"bad validation fractions {val_head}, {val_tail}")
    m = window if margin is None else int(margin)
    if m < 0:
        raise DataError("margin must be >= 0")
    t0, t1 = (int(t[0]), int(t[-1])) if span_ns is None else (int(span_ns[0]), int(span_ns[1]))
    if t1 <= t0:
        raise DataError("trajectory span must be positive")
    cut_a = t0 + val_head * (t1 - t0)
    cut_b = t0 + (1.0 - val_tail) * (t1 - t0)
    a = int(np.searchsorted(t, cut_a))  # first sample at or after the split instant
    b = int(np.searchsorted(t, cut_b))
    n = t.shape[0]
    segs = [
        Segment("val", 0, max(0, a - m)),
        Segment("train", min(n, a + m), max(0, b - m)),
        Segment("val", min(n, b + m), n),
    ]
    return [s for s in segs if s.stop > s.start]


def window_starts(seg: Segment, window: int = WINDOW, stride: int = STRIDE) -> np.ndarray:
    """Start indices of the windows that fit inside a segment."""
    if window <= 0 or stride <= 0:
        raise DataError("window and stride must be positive")
    last = seg.stop - window
    if last < seg.start:
        return np.zeros(0, dtype=np.int64)
    return np.arange(seg.start, last + 1, stride, dtype=np.int64)


def make_windows(seq: Sequence, starts: np.ndarray, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """(imu_l0 (K, T, 9) float32, vel_l0 (K, T, 3) float32) for the given window starts."""
    if not seq.has_ground_truth:
        raise DataError(f"{seq.name}: training windows need ground truth")
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size and (starts.min() < 0 or starts.max() + window > seq.n):
        raise DataError(f"{seq.name}: window start out of range")
    r = quat_to_rotmat(seq.q_wxyz)
    x = np.empty((starts.shape[0], window, IMU_UP_CHANNELS), dtype=np.float32)
    v = np.empty((starts.shape[0], window, 3), dtype=np.float32)
    for i, s in enumerate(starts):
        sl = slice(int(s), int(s) + window)
        x[i], v[i], _ = window_l0(seq.acc_mps2[sl], seq.gyro_rps[sl], r[sl], seq.v_w_mps[sl])
    return x, v


@dataclass
class WindowSet:
    """Windows of one split with their bookkeeping."""

    imu_l0: np.ndarray
    vel_l0: np.ndarray
    carrier: np.ndarray
    seq: np.ndarray
    start: np.ndarray
    weight: np.ndarray

    @property
    def n(self) -> int:
        return int(self.carrier.shape[0])


class WindowCollector:
    """Accumulates windows of many sequences into a train and a validation set."""

    def __init__(self, window: int = WINDOW, stride: int = STRIDE, margin: int | None = None,
                 val_head: float = VAL_HEAD, val_tail: float = VAL_TAIL):
        self.window, self.stride = window, stride
        self.margin, self.val_head, self.val_tail = margin, val_head, val_tail
        self._parts: dict[str, list] = {"train": [], "val": []}

    def add(self, seq: Sequence, span_ns: tuple[int, int] | None = None) -> dict[str, int]:
        """Splits and windows one sequence; returns the number of windows per split."""
        counts = {"train": 0, "val": 0}
        segs = split_segments(seq.t_ns, span_ns, self.window, self.margin, self.val_head, self.val_tail)
        c = CARRIERS.index(seq.carrier)
        for seg in segs:
            st = window_starts(seg, self.window, self.stride)
            if st.size == 0:
                continue
            x, v = make_windows(seq, st, self.window)
            self._parts[seg.split].append((x, v, np.full(st.shape, c, dtype=np.int64),
                                           np.full(st.shape, seq.name, dtype=object), st))
            counts[seg.split] += int(st.size)
        return counts

    def finish(self, split: str) -> WindowSet:
        parts = self._parts[split]
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            return WindowSet(np.zeros((0, self.window, IMU_UP_CHANNELS), np.float32),
                             np.zeros((0, self.window, 3), np.float32),
                             z, np.zeros(0, dtype=str), z, np.zeros(0, np.float32))
        x = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        car = np.concatenate([p[2] for p in parts])
        names = np.concatenate([p[3] for p in parts]).astype(str)
        st = np.concatenate([p[4] for p in parts])
        return WindowSet(x, v, car, names, st, carrier_weights(car))


def carrier_weights(carrier: np.ndarray) -> np.ndarray:
    """weight_i = N / (C * N_c(i)): each present carrier contributes the same total weight."""
    car = np.asarray(carrier, dtype=np.int64)
    if car.size == 0:
        return np.zeros(0, dtype=np.float32)
    present, counts = np.unique(car, return_counts=True)
    per = {int(c): car.size / (present.size * k) for c, k in zip(present, counts)}
    return np.array([per[int(c)] for c in car], dtype=np.float32)
