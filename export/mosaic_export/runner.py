"""Runs a bundle's base network (encoder, softmax routing, head) with ONNX Runtime on single
windows, as the runtime does without an adapter, with the yaw averaging the bundle's manifest
asks for (`yaw_average`, as `mosaic_runtime::model::YawAverage`). Used by the calibration and the
speed read-out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from mosaic_export.bundle import bundle_channels, yaw_average_of


def ort_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU ONNX Runtime session with `threads` intra-op threads, one inter-op thread."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def rotated_copy(x: np.ndarray, psi: float) -> np.ndarray:
    """Window (T, C) with acc (0:3) and gyro (3:6) rotated by R_z(psi) about L0 z; the up_imu
    channels (6:9) are unchanged by a rotation about gravity."""
    c, s = np.float32(np.cos(psi)), np.float32(np.sin(psi))
    out = x.copy()
    for i in (0, 3):
        out[:, i] = c * x[:, i] - s * x[:, i + 1]
        out[:, i + 1] = s * x[:, i] + c * x[:, i + 1]
    return out


def rotate_back(v: np.ndarray, s: np.ndarray, psi: float) -> tuple[np.ndarray, np.ndarray]:
    """A copy's velocity (T, 3) and variance (T, 3) in the window's own L0: R_z(psi)^T v, and the
    diagonal of R_z(psi)^T diag(s) R_z(psi)."""
    c, n = np.float32(np.cos(psi)), np.float32(np.sin(psi))
    vb = np.stack([c * v[:, 0] + n * v[:, 1], -n * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1)
    sb = np.stack([c * c * s[:, 0] + n * n * s[:, 1], n * n * s[:, 0] + c * c * s[:, 1], s[:, 2]], axis=1)
    return vb, sb


class BundleRunner:
    """The base network of a bundle (encoder, softmax routing, head) on single windows;
    `yaw_average=False` runs every window as given, whatever the manifest asks."""

    def __init__(self, bundle: Path, threads: int = 2, yaw_average: bool = True):
        self.manifest = json.loads((bundle / "manifest.json").read_text())
        self.yaw = yaw_average_of(self.manifest) if yaw_average else None
        graphs = self.manifest["graphs"]
        self.encoder = ort_session(bundle / graphs["encoder"]["file"], threads)
        self.head = ort_session(bundle / graphs["head"]["file"], threads)
        self.window = int(self.manifest["window"])
        self.channels = bundle_channels(self.manifest)

    def check_windows(self, imu_l0: np.ndarray, what: str) -> None:
        """Raises ValueError unless imu_l0 is (N, window, >= channels)."""
        if imu_l0.ndim != 3 or imu_l0.shape[1] != self.window or imu_l0.shape[2] < self.channels:
            raise ValueError(f"{what}: imu_l0 windows of shape {imu_l0.shape[1:]}, the bundle's encoder "
                             f"takes ({self.window}, {self.channels})")

    def predict(self, imu_l0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One window (T, >= C) -> (velocity (T, 3) m/s in L0, variance (T, 3) (m/s)^2, routing
        weights (4,)). Only the bundle's first C channels are fed. With yaw averaging, a window
        whose top routing weight is an averaged carrier's gives the mean over its rotated copies
        (the routing weights stay those of the window as given)."""
        x = np.ascontiguousarray(imu_l0[:, : self.channels], dtype=np.float32)
        v, s, w = self.predict_once(x)
        if self.yaw is None or int(np.argmax(w)) not in self.yaw[0]:
            return v, s, w
        copies = self.yaw[1]
        v_sum, s_sum = v.copy(), s.copy()
        for k in range(1, copies):
            psi = 2.0 * np.pi * k / copies
            vk, sk, _ = self.predict_once(rotated_copy(x, psi))
            vb, sb = rotate_back(vk, sk, psi)
            v_sum += vb
            s_sum += sb
        inv = np.float32(1.0 / copies)
        return v_sum * inv, s_sum * inv, w

    def predict_once(self, imu_l0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`predict` without yaw averaging."""
        x = np.ascontiguousarray(imu_l0[None, :, : self.channels], dtype=np.float32)
        feat, s1, s2, logits = self.encoder.run(None, {"imu_l0": x})
        w = softmax(logits).astype(np.float32)
        v, s, _ = self.head.run(None, {"feat": feat, "skip1": s1, "skip2": s2, "routing_weights": w})
        return v[0], s[0], w[0]
