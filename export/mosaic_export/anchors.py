"""Picks the bundle's source-domain anchor windows for on-device adaptation and stores them in the
bundle (`anchors_imu_l0.f32` plus the manifest's `anchors` key and its sha256 in `files`).

Adaptation trains only the adapter, on target-domain windows. Without anything else the adapter
(router correction and gated residual) also changes the output on the domains the base model
already handles. The runtime keeps these few windows of the base model's own training domains
beside its online buffer: it labels them with the frozen base model's own prediction (so the
adapter learns to leave them alone: the gate closes on source-like features), trains on them
between target steps and guards each round against a rise of their loss (runtime/src/adapt).

The windows come from the validation split of the training windows (never an evaluation
sequence): `per_carrier` windows per carrier, spread over as many sequences as possible, chosen
deterministically (seed). File layout: raw little-endian f32 `[N, T, C]`, IMU in L0 exactly as
the network's input, C from the bundle's encoder input `imu_l0 [1, T, C]` (acc m/s^2, gyro rad/s,
and with C = 9 up_imu, unitless); the windows files hold 9 channels, a 6-channel bundle gets the
first six. The manifest's `anchors` entry records `channels` (C).

usage: python -m mosaic_export.anchors --bundle models/mosaic-v1 --windows export/.cache/windows/val.npz
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from mosaic_export import CARRIERS
from mosaic_export.bundle import bundle_channels

ANCHOR_FILE = "anchors_imu_l0.f32"


def choose(carrier: np.ndarray, seq: np.ndarray, per_carrier: int, seed: int) -> list[int]:
    """Indices: for each carrier, round-robin over its sequences (shuffled), one window at a time."""
    rng = np.random.default_rng(seed)
    out: list[int] = []
    for k in range(len(CARRIERS)):
        idx = np.flatnonzero(carrier == k)
        if len(idx) == 0:
            continue
        by_seq: dict[str, list[int]] = {}
        for i in idx:
            by_seq.setdefault(str(seq[i]), []).append(int(i))
        names = sorted(by_seq)
        rng.shuffle(names)
        pools = [list(rng.permutation(by_seq[n])) for n in names]
        picked: list[int] = []
        while len(picked) < per_carrier and any(pools):
            for pool in pools:
                if pool and len(picked) < per_carrier:
                    picked.append(int(pool.pop()))
        out.extend(sorted(picked))
    return out


def write_anchors(bundle: Path, windows: Path, per_carrier: int = 8, seed: int = 0) -> dict:
    mpath = bundle / "manifest.json"
    manifest = json.loads(mpath.read_text())
    z = np.load(windows, allow_pickle=False)
    imu, car, seq = z["imu_l0"], z["carrier"], z["seq"]
    t = manifest["window"]
    c = bundle_channels(manifest)
    if imu.ndim != 3 or imu.shape[1] != t or imu.shape[2] < c:
        hint = " (rebuild the windows: they lack the up_imu channels)" if imu.ndim == 3 and imu.shape[2] < c else ""
        raise ValueError(f"{windows}: windows of shape {imu.shape[1:]}, the bundle expects ({t}, {c}){hint}")
    ids = choose(car, seq, per_carrier, seed)
    data = np.ascontiguousarray(imu[ids][..., :c], dtype="<f4")
    if not np.isfinite(data).all():
        raise ValueError(f"{windows}: non-finite values in the chosen anchor windows")
    out = bundle / ANCHOR_FILE
    out.write_bytes(data.tobytes())
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    windows_sha = hashlib.sha256(windows.read_bytes()).hexdigest()
    info = {
        "file": ANCHOR_FILE,
        "windows": len(ids),
        "window": t,
        "channels": c,
        "carrier": [int(car[i]) for i in ids],
        "sequence": [str(seq[i]) for i in ids],
        "source": f"{windows.name} (sha256 {windows_sha[:16]}), validation split of the training windows",
        "selection": f"{per_carrier} per carrier, round-robin over sequences, seed {seed}",
    }
    manifest["anchors"] = info
    manifest.setdefault("files", {})[ANCHOR_FILE] = digest
    mpath.write_text(json.dumps(manifest, indent=2) + "\n")
    return info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--windows", type=Path, required=True, help="val.npz from build_windows")
    ap.add_argument("--per-carrier", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    info = write_anchors(a.bundle, a.windows, a.per_carrier, a.seed)
    counts = {CARRIERS[k]: info["carrier"].count(k) for k in range(len(CARRIERS))}
    print(f"wrote {a.bundle / ANCHOR_FILE}: {info['windows']} windows {counts}, from {len(set(info['sequence']))} sequences")


if __name__ == "__main__":
    main()
