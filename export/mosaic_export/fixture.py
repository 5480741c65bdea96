"""Real IMU windows for the bundle fixture and the parity tests, and the fixture writer.

Windows come from the canonical sequences `data/eval/<seq>/{imu.csv, gt.csv, meta.json}`
(docs/contracts.md) when any with ground truth exist; otherwise from the raw EuRoC V1_01 copy in
`shared/data/drone/euroc_V1_01_easy` (20 Hz TUM poses: attitude slerped to the IMU stamps, velocity
from a cubic spline of the positions). Each window is built in L0 with `frames.window_l0`, with the
model's C input channels (9: acc, gyro, up_imu; 6: acc, gyro).

The fixture (`fixture/index.json` + raw little-endian float32 files) holds the input windows and
the PyTorch reference outputs of every graph and of the composed model (base, adapted with
theta_init, adapted with a second theta), plus one train step and one lr = 0 evaluation.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mosaic_export import CARRIERS
from mosaic_export.bundle import write_f32
from mosaic_export.data.loaders.common import data_root
from mosaic_export.frames import IMU_UP_CHANNELS, quat_to_rotmat, window_l0

REPO_ROOT = Path(__file__).resolve().parents[2]
EVAL_DIR = REPO_ROOT / "data" / "eval"
SHARED_DATA = data_root()
EUROC_DIR = SHARED_DATA / "drone" / "euroc_V1_01_easy"


class FixtureDataError(ValueError):
    """No usable real windows could be built (names the folder or file that failed)."""


@dataclass
class Window:
    imu_l0: np.ndarray  # [T, C] f32: acc m/s^2, gyro rad/s, frame L0 (+ up_imu, unitless, when C = 9)
    vel_l0: np.ndarray  # [T, 3] f32: m/s, frame L0
    carrier: int  # index into CARRIERS
    source: str  # "<sequence>@<start sample>"


def _read_csv(path: Path, header_prefix: str) -> np.ndarray:
    with open(path) as f:
        header = f.readline().strip()
    if not header.startswith(header_prefix):
        raise FixtureDataError(f"{path}: header {header!r} does not start with {header_prefix!r}")
    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    return data


def canonical_windows(seq_dir: Path, window: int, stride: int, max_windows: int,
                      channels: int = IMU_UP_CHANNELS) -> list[Window]:
    """Windows of one canonical sequence with ground truth (evenly spread over the sequence)."""
    meta = json.loads((seq_dir / "meta.json").read_text())
    carrier = meta.get("carrier")
    if carrier not in CARRIERS:
        raise FixtureDataError(f"{seq_dir / 'meta.json'}: carrier {carrier!r} not in {CARRIERS}")
    imu = _read_csv(seq_dir / "imu.csv", "t_ns,acc_x_mps2")
    gt = _read_csv(seq_dir / "gt.csv", "t_ns,p_x_m")
    if imu.shape[0] != gt.shape[0] or imu.shape[1] != 7 or gt.shape[1] != 11:
        raise FixtureDataError(f"{seq_dir}: imu.csv {imu.shape} and gt.csv {gt.shape} do not pair row by row")
    r = quat_to_rotmat(gt[:, 4:8])
    return _cut(imu[:, 1:4], imu[:, 4:7], r, gt[:, 8:11], CARRIERS.index(carrier), seq_dir.name, window, stride,
                max_windows, channels)


@functools.lru_cache(maxsize=64)
def _cached_canonical(seq_dir: str, _mtime_ns: int, window: int, stride: int, max_windows: int, channels: int) -> tuple:
    return tuple(canonical_windows(Path(seq_dir), window, stride, max_windows, channels))


def _cut(acc, gyr, r, vel, carrier, name, window, stride, max_windows, channels) -> list[Window]:
    n = acc.shape[0]
    starts = list(range(0, n - window + 1, stride))
    if not starts:
        return []
    if len(starts) > max_windows:
        pick = np.linspace(0, len(starts) - 1, max_windows).round().astype(int)
        starts = [starts[i] for i in pick]
    out = []
    for s in starts:
        sl = slice(s, s + window)
        x, v, _ = window_l0(acc[sl], gyr[sl], r[sl], vel[sl], channels=channels)
        if np.isfinite(x).all() and np.isfinite(v).all():
            out.append(Window(x, v, carrier, f"{name}@{s}"))
    return out


def euroc_windows(window: int, stride: int, max_windows: int, root: Path = EUROC_DIR,
                  channels: int = IMU_UP_CHANNELS) -> list[Window]:
    """Windows from the raw EuRoC V1_01 copy (drone). IMU frame = body frame (T_BS = I)."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, Slerp

    imu_path = root / "imu0" / "data.csv"
    gt_path = root / "groundtruth" / "V101_gt_tum_20hz.txt"
    if not imu_path.is_file() or not gt_path.is_file():
        raise FixtureDataError(f"{root}: EuRoC files missing")
    imu = np.loadtxt(imu_path, delimiter=",", comments="#")
    gt = np.loadtxt(gt_path, comments="#")
    t_imu = imu[:, 0] * 1e-9
    t_gt = gt[:, 0]
    keep = (t_imu >= t_gt[0]) & (t_imu <= t_gt[-1])
    t_imu, imu = t_imu[keep], imu[keep]
    rot = Slerp(t_gt, Rotation.from_quat(gt[:, 4:8]))(t_imu)  # TUM order qx qy qz qw
    vel = CubicSpline(t_gt, gt[:, 1:4], axis=0)(t_imu, 1)
    return _cut(imu[:, 4:7], imu[:, 1:4], rot.as_matrix(), vel, CARRIERS.index("drone"), "euroc_V1_01_easy",
                window, stride, max_windows, channels)


def real_windows(n: int, window: int = 500, stride: int = 250, eval_dir: Path = EVAL_DIR,
                 channels: int = IMU_UP_CHANNELS) -> tuple[list[Window], str]:
    """n real windows of `channels` input channels (9 or 6), spread over carriers first, then
    sequences; returns (windows, description).

    Within a carrier, recorded sequences come before simulated ones (`sim_*`).
    """
    by_carrier: dict[int, list[list[Window]]] = {}
    names = []
    if eval_dir.is_dir():
        seqs = sorted((p for p in eval_dir.iterdir() if (p / "gt.csv").is_file() and (p / "meta.json").is_file()),
                      key=lambda p: (p.name.startswith("sim_"), p.name))
        for seq in seqs:
            try:
                ws = list(_cached_canonical(str(seq), (seq / "gt.csv").stat().st_mtime_ns, window, stride, n, channels))
            except (FixtureDataError, ValueError, OSError, json.JSONDecodeError):
                continue  # a sequence still being written or malformed is skipped
            if ws:
                by_carrier.setdefault(ws[0].carrier, []).append(ws)
                names.append(seq.name)
    if by_carrier:
        desc = "canonical sequences in data/eval: " + ", ".join(sorted(names))
    else:
        by_carrier = {CARRIERS.index("drone"): [euroc_windows(window, stride, n, channels=channels)]}
        desc = "raw EuRoC V1_01_easy (shared/data/drone), GT velocity from a spline of 20 Hz poses"
    out: list[Window] = []
    turn = {c: 0 for c in by_carrier}
    while len(out) < n and any(any(s) for s in by_carrier.values()):
        for c in sorted(by_carrier):
            seqs = [s for s in by_carrier[c] if s]
            if not seqs or len(out) >= n:
                continue
            seq = seqs[turn[c] % len(seqs)]
            turn[c] += 1
            out.append(seq.pop(len(seq) // 2))
    if len(out) < n:
        raise FixtureDataError(f"only {len(out)} real windows available, {n} needed")
    return out, desc


# ----------------------------------------------------------------------------------------------
# Fixture writer


class _FixtureWriter:
    def __init__(self, out_dir: Path):
        self.dir = Path(out_dir)
        self.arrays: list[dict] = []

    def add(self, name: str, arr, note: str = "") -> None:
        a = arr.detach().cpu().numpy() if isinstance(arr, torch.Tensor) else np.asarray(arr)
        fname = name.replace("/", ".") + ".f32"
        write_f32(self.dir / fname, a.astype(np.float32))
        entry = {"name": name, "shape": list(a.shape), "dtype": "float32", "file": fname}
        if note:
            entry["note"] = note
        self.arrays.append(entry)


def build_fixture(net, adapter, theta_init: torch.Tensor, theta_alt: torch.Tensor, windows: list[Window],
                  n_infer: int, train_batch: int, train_step, out_dir: Path, description: str) -> list[str]:
    """Writes fixture/ and returns the file paths relative to the bundle folder."""
    from mosaic_export.model import adapted_forward
    from mosaic_export.train_step import build_cache

    out_dir = Path(out_dir)
    fx = _FixtureWriter(out_dir)
    k = len(CARRIERS)
    imu = torch.from_numpy(np.stack([w.imu_l0 for w in windows]))
    vel_gt = torch.from_numpy(np.stack([w.vel_l0 for w in windows]))
    net = net.eval()
    with torch.no_grad():
        rows = [net.encode(imu[i:i + 1]) for i in range(len(windows))]
        feats = [(f, u1, u2, net.exported_logits(lg)) for f, u1, u2, lg in rows]

        def stack(idx):
            return torch.stack([feats[i][idx] for i in range(n_infer)])

        c = imu.shape[-1]
        fx.add("imu_l0", imu[:n_infer].unsqueeze(1),
               f"input windows [N, 1, T, {c}]; acc m/s^2, gyro rad/s, L0" + (", up_imu unitless (6:9)" if c > 6 else ""))
        fx.add("vel_l0_gt", vel_gt[:n_infer].unsqueeze(1), "ground-truth velocity m/s, L0")
        fx.add("carrier", torch.tensor([[w.carrier] for w in windows[:n_infer]], dtype=torch.float32),
               "carrier index of each window (float), order of manifest carriers")
        fx.add("encoder/feat", stack(0))
        fx.add("encoder/skip1", stack(1))
        fx.add("encoder/skip2", stack(2))
        fx.add("encoder/router_logits", stack(3))
        base_w, base_v, base_s, base_m = [], [], [], []
        for i in range(n_infer):
            f, u1, u2, lg = feats[i]
            w = torch.softmax(lg, dim=1)
            v, s, m = net.head(f, u1, u2, w)
            base_w.append(w), base_v.append(v), base_s.append(s), base_m.append(m)
        fx.add("base/routing_weights", torch.stack(base_w), "softmax(router_logits): head input")
        fx.add("head/vel_l0", torch.stack(base_v), "head with base weights = base model velocity, m/s, L0")
        fx.add("head/var_l0", torch.stack(base_s), "(m/s)^2")
        fx.add("head/feat_mix", torch.stack(base_m))
        for tag, theta in (("adapted", theta_init), ("adapted_alt", theta_alt)):
            d_l, w_l, vo, so, fm, dv, ds, al, vv, ss = ([] for _ in range(10))
            for i in range(n_infer):
                f, u1, u2, lg = feats[i]
                delta = adapter.router_delta(f, theta)
                w = torch.softmax(lg + adapter.acfg.beta * delta, dim=1)
                v_o, s_o, fmix = net.head(f, u1, u2, w)
                a_dv, a_ds, alpha = adapter.residual(f, fmix, u1, u2, theta)
                v, s, w2, _ = adapted_forward(net, adapter, f, u1, u2, lg, theta)
                for lst, val in zip((d_l, w_l, vo, so, fm, dv, ds, al, vv, ss), (delta, w, v_o, s_o, fmix, a_dv, a_ds, alpha, v, s)):
                    lst.append(val)
            theta_name = "theta_init" if tag == "adapted" else "theta_alt"
            fx.add(f"{tag}/adapter_router/delta_logits", torch.stack(d_l), f"with {theta_name}")
            fx.add(f"{tag}/routing_weights", torch.stack(w_l), "softmax(router_logits + beta * delta_logits)")
            fx.add(f"{tag}/head/vel_l0", torch.stack(vo))
            fx.add(f"{tag}/head/var_l0", torch.stack(so))
            fx.add(f"{tag}/head/feat_mix", torch.stack(fm))
            fx.add(f"{tag}/adapter_residual/dvel", torch.stack(dv))
            fx.add(f"{tag}/adapter_residual/dvar_raw", torch.stack(ds))
            fx.add(f"{tag}/adapter_residual/gate", torch.stack(al))
            fx.add(f"{tag}/vel_l0", torch.stack(vv), "composed: v_o + gate * dvel, m/s, L0")
            fx.add(f"{tag}/var_l0", torch.stack(ss), "composed: s_o + gate * softplus(dvar_raw), (m/s)^2")
        fx.add("theta_alt", theta_alt, "second adapter theta (theta_init + small noise) for a swap test")

        # one train step from zero moments, then an lr = 0 evaluation at the updated theta
        b = train_batch
        idx = [i % len(windows) for i in range(b)]
        cache = build_cache(*(torch.cat([feats[i][j] for i in idx]) for j in range(4)))
        target = vel_gt[idx]
        carrier0 = windows[idx[0]].carrier
        prior = torch.full((1, k), 0.15 / (k - 1))
        prior[0, carrier0] = 0.85
        mv0 = torch.zeros(2, theta_init.numel())
        lr = 1e-3
        loss1, theta1, mv1 = train_step(cache, target, prior, theta_init, mv0, torch.tensor([1.0, lr]))
        loss_eval, theta_eval, mv_eval = train_step(cache, target, prior, theta1, mv1, torch.tensor([2.0, 0.0]))
        fx.add("train_step/cache", cache, f"rows: windows {idx} of this fixture (feat|skip1|skip2|router_logits)")
        fx.add("train_step/target_vel", target, "m/s, L0")
        fx.add("train_step/carrier_prior", prior, f"prior of carrier {CARRIERS[carrier0]}")
        fx.add("train_step/adam_mv", mv0, "zeros")
        fx.add("train_step/step_lr", torch.tensor([1.0, lr]), "theta input: theta_init")
        fx.add("train_step/loss", loss1, "at theta_init")
        fx.add("train_step/theta_out", theta1)
        fx.add("train_step/adam_mv_out", mv1)
        fx.add("train_step_eval/step_lr", torch.tensor([2.0, 0.0]), "inputs theta = train_step/theta_out, adam_mv = train_step/adam_mv_out")
        fx.add("train_step_eval/loss", loss_eval, "theta_out and adam_mv_out equal the inputs exactly")

    index = {
        "format_version": 1,
        "windows": n_infer,
        "source": description,
        "window_sources": [w.source for w in windows[:n_infer]],
        "train_step_sources": [windows[i].source for i in idx],
        "layout": "raw little-endian float32, row-major; first axis of per-window arrays is the window",
        "arrays": fx.arrays,
    }
    (out_dir / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    return ["fixture/index.json"] + [f"fixture/{a['file']}" for a in fx.arrays]


def read_fixture(bundle_dir: Path) -> dict[str, np.ndarray]:
    """name -> array for a bundle's fixture."""
    from mosaic_export.bundle import read_f32

    d = Path(bundle_dir) / "fixture"
    index = json.loads((d / "index.json").read_text())
    return {a["name"]: read_f32(d / a["file"], a["shape"]) for a in index["arrays"]}


# ----------------------------------------------------------------------------------------------
# A bundle built once per process for the test modules (export, bundle, train-step tests).

_TEST_BUNDLE: dict = {}


def shared_test_bundle(seed: int = 1234):
    """(bundle_dir, net, adapter) of a freshly exported, seeded, untrained bundle in a temp dir.

    Built on first use and shared by every test module of the same pytest process; removed at exit.
    """
    import atexit
    import shutil
    import tempfile

    from mosaic_export.export_onnx import export_bundle
    from mosaic_export.model import Adapter, AdapterConfig, ModelConfig, MosaicNet

    if seed not in _TEST_BUNDLE:
        root = Path(tempfile.mkdtemp(prefix="mosaic-test-bundle-"))
        atexit.register(shutil.rmtree, root, True)
        torch.manual_seed(seed)
        net = MosaicNet(ModelConfig()).eval()
        export_bundle(net, root / "bundle", name="test-bundle", seed=seed,
                      training_data="untrained test bundle", log=lambda *_: None)
        _TEST_BUNDLE[seed] = (root / "bundle", net, Adapter(net.cfg, AdapterConfig()))
    return _TEST_BUNDLE[seed]
