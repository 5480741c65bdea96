"""Python binding of the MosaicIMU Edge C interface (`capi/include/mosaic.h`), through ctypes.

For Python tools and ROS 2 Python nodes that want the deployed pipeline itself (network through
ONNX Runtime + clone-window EKF, the bundle's calibration and policies) rather than a
re-implementation. No build step: it loads `libmosaic_edge.so` (`cargo build --release -p
mosaic-capi`, or `make install-capi`) from the path given, else `MOSAIC_EDGE_LIB`, else the
first of `lib/`, `target/release/` and `target/debug/` found in a folder above this file (an
installed tree keeps this module in `share/mosaic/python/` and the library in `lib/`).

Units and frames are mosaic.h's: time in ns on the IMU's clock, specific force in m/s^2 and angular
rate in rad/s in the IMU's body frame, poses in the filter's world frame (z up, gravity along -z,
yaw 0 at the start).

    from mosaic_edge import Pipeline
    with Pipeline("models/mosaic-v1", "drone") as p:
        pose = p.push(t_ns, (ax, ay, az), (gx, gy, gz))  # None while initialising
        if pose is not None:
            print(pose.t_ns, list(pose.p_w_m), list(pose.q_wb_wxyz))

Each call into the library checks its arguments; a failure raises `MosaicError` with the library's
message. One pipeline per thread.
"""

from __future__ import annotations

import ctypes
import json
import os
from ctypes import POINTER, c_char_p, c_double, c_float, c_int, c_int64, c_size_t, c_uint8, c_uint32, c_uint64
from pathlib import Path
from typing import Optional, Sequence

# Flags (mosaic.h).
INFERENCE_THREAD = 1
NO_ZUPT = 2
KEEP_STANCE_SEGMENTS = 4
NO_YAW_AVERAGE = 8
ADAPT_NO_ANCHORS = 16
ADAPT_ANCHOR_PER_CARRIER = 32

_POSE, _ERROR = 1, -1


class MosaicError(RuntimeError):
    """A failure the library reported (its `mosaic_last_error()` message)."""


class Pose(ctypes.Structure):
    """`MosaicPose`: t_ns (ns), p_w_m (m, world), q_wb_wxyz (R_B^W), v_w_mps (m/s, world),
    p_sigma_m (1-sigma per world axis, m), updated (1 when a window update landed)."""

    _fields_ = [
        ("t_ns", c_int64),
        ("p_w_m", c_double * 3),
        ("q_wb_wxyz", c_double * 4),
        ("v_w_mps", c_double * 3),
        ("p_sigma_m", c_double * 3),
        ("updated", c_uint8),
    ]


class Window(ctypes.Structure):
    """`MosaicWindow`: the last window's time (ns), routing weights (vehicle, pedestrian,
    quadruped, drone), mismatch for the expected carrier, L0 yaw (rad) and window count."""

    _fields_ = [
        ("t_end_ns", c_int64),
        ("weights", c_float * 4),
        ("mismatch", c_float),
        ("psi0_rad", c_double),
        ("windows", c_uint64),
    ]


class _Options(ctypes.Structure):
    """`MosaicOptions`, field for field (the library checks `struct_size`)."""

    _fields_ = [
        ("struct_size", c_uint32),
        ("bundle_dir", c_char_p),
        ("carrier", c_char_p),
        ("imu_rate_hz", c_double),
        ("ort_library", c_char_p),
        ("flags", c_uint32),
        ("ort_threads", c_uint32),
        ("adapter_path", c_char_p),
        ("adapt_checkpoint", c_char_p),
        ("adapt_round_interval_s", c_double),
        ("adapt_anchor_every", c_uint32),
        ("adapt_anchor_tolerance", c_float),
    ]


def _find_library() -> Path:
    env = os.environ.get("MOSAIC_EDGE_LIB")
    if env:
        return Path(env)
    for up in Path(__file__).resolve().parents:
        for sub in ("lib", "target/release", "target/debug"):
            p = up / sub / "libmosaic_edge.so"
            if p.is_file():
                return p
    raise MosaicError("libmosaic_edge.so not found: pass its path, set MOSAIC_EDGE_LIB, or run "
                      "`cargo build --release -p mosaic-capi`")


def load(path: Optional[os.PathLike] = None) -> ctypes.CDLL:
    """The library with its functions' signatures declared."""
    lib = ctypes.CDLL(str(path if path is not None else _find_library()))
    d3, d4 = POINTER(c_double), POINTER(c_double)
    sig = {
        "mosaic_options_init": (None, [POINTER(_Options), c_size_t]),
        "mosaic_pipeline_open": (ctypes.c_void_p, [POINTER(_Options)]),
        "mosaic_pipeline_push": (c_int, [ctypes.c_void_p, c_int64, d3, d3, POINTER(Pose)]),
        "mosaic_pipeline_push_reference": (c_int, [ctypes.c_void_p, c_int64, d3, c_double]),
        "mosaic_pipeline_adapt_final_rounds": (c_int, [ctypes.c_void_p, c_uint32]),
        "mosaic_pipeline_init_state": (c_int, [ctypes.c_void_p, c_int64, d4, d3, d3]),
        "mosaic_pipeline_last_window": (c_int, [ctypes.c_void_p, POINTER(Window)]),
        "mosaic_pipeline_odom_from_world": (c_int, [ctypes.c_void_p, d3, d4]),
        "mosaic_pipeline_status_json": (c_size_t, [ctypes.c_void_p, c_char_p, c_size_t]),
        "mosaic_pipeline_free": (None, [ctypes.c_void_p]),
        "mosaic_version": (c_char_p, []),
        "mosaic_last_error": (c_char_p, []),
    }
    for name, (res, args) in sig.items():
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    return lib


def _bytes(s: Optional[os.PathLike | str]) -> Optional[bytes]:
    return None if s is None else os.fsencode(s)


def _vec(values: Sequence[float], n: int, what: str):
    if len(values) != n:
        raise ValueError(f"{what} needs {n} values, got {len(values)}")
    return (c_double * n)(*values)


class Pipeline:
    """One pose pipeline on one IMU stream (`mosaic_pipeline_open`)."""

    def __init__(self, bundle_dir: os.PathLike | str, carrier: str, imu_rate_hz: float = 0.0, flags: int = 0,
                 adapter_path: Optional[os.PathLike | str] = None,
                 adapt_checkpoint: Optional[os.PathLike | str] = None, adapt_round_interval_s: float = 1.25,
                 ort_library: Optional[os.PathLike | str] = None, ort_threads: int = 0,
                 lib: Optional[ctypes.CDLL | os.PathLike | str] = None, *,
                 adapt_anchor_every: Optional[int] = None, adapt_anchor_tolerance: Optional[float] = None):
        self._lib = lib if isinstance(lib, ctypes.CDLL) else load(lib)
        o = _Options()
        self._lib.mosaic_options_init(ctypes.byref(o), ctypes.sizeof(o))
        # The strings must outlive the call: keep them on the object.
        self._strings = [_bytes(bundle_dir), carrier.encode(), _bytes(ort_library), _bytes(adapter_path),
                         _bytes(adapt_checkpoint)]
        o.bundle_dir, o.carrier, o.ort_library, o.adapter_path, o.adapt_checkpoint = self._strings
        o.imu_rate_hz, o.flags, o.ort_threads = imu_rate_hz, flags, ort_threads
        o.adapt_round_interval_s = adapt_round_interval_s
        # Left out: mosaic_options_init's values (the library's defaults).
        if adapt_anchor_every is not None:
            o.adapt_anchor_every = adapt_anchor_every
        if adapt_anchor_tolerance is not None:
            o.adapt_anchor_tolerance = adapt_anchor_tolerance
        self._p = self._lib.mosaic_pipeline_open(ctypes.byref(o))
        if not self._p:
            raise MosaicError(f"opening the pipeline: {self._error()}")
        self._pose = Pose()

    def _error(self) -> str:
        return self._lib.mosaic_last_error().decode(errors="replace")

    def _handle(self):
        if not self._p:
            raise MosaicError("the pipeline is closed")
        return self._p

    def push(self, t_ns: int, acc_mps2: Sequence[float], gyro_rps: Sequence[float]) -> Optional[Pose]:
        """Feeds one sample: a copy of the pose, or None while initialising or when the sample was
        dropped (counted; see `status()`)."""
        r = self._lib.mosaic_pipeline_push(self._handle(), t_ns, _vec(acc_mps2, 3, "acc_mps2"),
                                           _vec(gyro_rps, 3, "gyro_rps"), ctypes.byref(self._pose))
        if r == _ERROR:
            raise MosaicError(f"push: {self._error()}")
        if r == _POSE:
            return Pose.from_buffer_copy(self._pose)
        return None

    def init_state(self, t_ns: int, q_wb_wxyz: Sequence[float], v_w_mps: Sequence[float],
                   p_w_m: Sequence[float]) -> None:
        """Starts the filter from a known state (`mosaic_pipeline_init_state`)."""
        r = self._lib.mosaic_pipeline_init_state(self._handle(), t_ns, _vec(q_wb_wxyz, 4, "q_wb_wxyz"),
                                                 _vec(v_w_mps, 3, "v_w_mps"), _vec(p_w_m, 3, "p_w_m"))
        if r != 0:
            raise MosaicError(f"init_state: {self._error()}")

    def push_reference(self, t_ns: int, v_w_mps: Sequence[float], yaw_rad: float) -> bool:
        """Online adaptation's reference sample; False when refused (non-finite, out of order)."""
        r = self._lib.mosaic_pipeline_push_reference(self._handle(), t_ns, _vec(v_w_mps, 3, "v_w_mps"), yaw_rad)
        if r == _ERROR:
            raise MosaicError(f"push_reference: {self._error()}")
        return r == 1

    def adapt_final_rounds(self, rounds: int) -> int:
        """After the stream: `rounds` more adaptation rounds on the buffered windows, then the
        adaptation ends (blocks; `mosaic_pipeline_adapt_final_rounds`). The rounds run."""
        r = self._lib.mosaic_pipeline_adapt_final_rounds(self._handle(), rounds)
        if r == _ERROR:
            raise MosaicError(f"adapt_final_rounds: {self._error()}")
        return r

    def last_window(self) -> Optional[Window]:
        """The last window the network ran on, or None before the first."""
        w = Window()
        r = self._lib.mosaic_pipeline_last_window(self._handle(), ctypes.byref(w))
        if r == _ERROR:
            raise MosaicError(f"last_window: {self._error()}")
        return w if r == 1 else None

    def odom_from_world(self) -> tuple:
        """The world-to-odometry transform as (t_m, q_wxyz): p_o = R(q) p_w + t_m (see
        mosaic_pipeline_odom_from_world)."""
        t, q = (c_double * 3)(), (c_double * 4)()
        if self._lib.mosaic_pipeline_odom_from_world(self._handle(), t, q) == _ERROR:
            raise MosaicError(f"odom_from_world: {self._error()}")
        return tuple(t), tuple(q)

    def status(self) -> dict:
        """The status document (version, options, phase, counters, last window, adaptation)."""
        need = self._lib.mosaic_pipeline_status_json(self._handle(), None, 0)
        if need == 0:
            raise MosaicError(f"status: {self._error()}")
        buf = ctypes.create_string_buffer(need + 1)
        self._lib.mosaic_pipeline_status_json(self._p, buf, need + 1)
        return json.loads(buf.value.decode())

    def close(self) -> None:
        """Frees the pipeline (stops its threads); later calls raise."""
        if self._p:
            self._lib.mosaic_pipeline_free(self._p)
            self._p = None

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_p", None):
            self.close()


def version(lib: Optional[ctypes.CDLL | os.PathLike | str] = None) -> str:
    """The library's version."""
    lib = lib if isinstance(lib, ctypes.CDLL) else load(lib)
    return lib.mosaic_version().decode()
