"""Runs a bundle's base network (encoder, softmax routing, head) with ONNX Runtime on single
windows, as the runtime does without an adapter. Used by the calibration and the speed read-out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from mosaic_export.bundle import bundle_channels


def ort_session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """A CPU ONNX Runtime session with `threads` intra-op threads, one inter-op thread."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


class BundleRunner:
    """The base network of a bundle (encoder, softmax routing, head) on single windows."""

    def __init__(self, bundle: Path, threads: int = 2):
        self.manifest = json.loads((bundle / "manifest.json").read_text())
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
        weights (4,)). Only the bundle's first C channels are fed."""
        x = np.ascontiguousarray(imu_l0[None, :, : self.channels], dtype=np.float32)
        feat, s1, s2, logits = self.encoder.run(None, {"imu_l0": x})
        w = softmax(logits).astype(np.float32)
        v, s, _ = self.head.run(None, {"feat": feat, "skip1": s1, "skip2": s2, "routing_weights": w})
        return v[0], s[0], w[0]
