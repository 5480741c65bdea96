"""Trains the MosaicIMU base model on prepared windows and exports the bundle.

    python -m mosaic_export.train --windows <dir with train.npz, val.npz> --out <run dir>
        [--variant mosaic|single_expert|onehot|single_carrier] [--epochs N] [--max-minutes M]
        [--resume] [--seed S] [--device cpu|cuda] [--batch B] [--in-ch 9|6] [--export models/<name>]
        [--ema-decay D] [--real-weight F] [--context-dilations D1,D2,...] [--nll-beta B]

Windows files (from `python -m mosaic_export.data.build_windows`): `imu_l0 (N,500,9) f32` (acc m/s^2
0:3 and gyro rad/s 3:6 in frame L0, up_imu 6:9: the world z axis in the IMU frame, unitless),
`vel_l0 (N,500,3) f32` (m/s, L0), `carrier (N,) int64` (index into CARRIERS), `weight (N,) f32`
(per-window loss weight, carrier re-weighting), `seq (N,) str`. `--in-ch` picks the network input:
9 channels (default) or the paper's 6 (acc, gyro: the first six channels of the windows). Older
windows files with 6 channels can train only `--in-ch 6`.

Loss (paper Eq. loss): weighted mean over windows of NLL + velocity MSE + lambda_car * KL(w || q_c),
plus lambda_orth * mean |cos| between prototypes. Adam (weight decay 1e-4), lr 1e-3 cosine-annealed
to 1e-5 over --epochs, batch 128. Augmentation on the fly: a random rotation about gravity (L0 z)
applied to the window and its labels together (acc, gyro and velocity; up_imu is yaw invariant and
passes through unchanged), and Gaussian noise on the acc and gyro channels. `--nll-beta B` (off by
default) weighs the training NLL by the detached predicted variance to the power B (beta-NLL), so
that the mean of an uncertain window is pulled harder (B = 1: as by half the MSE, whatever the
variance); validation keeps B = 0.

Variants (ablations of the paper's appendix):
  mosaic          K = 4 experts, Gumbel-Softmax routing in training, softmax at inference.
  single_expert   one shared expert ("mixture single expert"): routing does not affect the output;
                  the router is kept only as a carrier classifier for the runtime's mismatch score,
                  trained by cross-entropy on detached features.
  onehot          K experts, hard argmax routing with a straight-through gradient (forward uses the
                  one-hot of the router's argmax, backward the softmax); KL and orth terms as mosaic.
  single_carrier  stand-in for "one model per carrier": experts fixed to the label (routing weights =
                  one-hot of the carrier label in training); the router is trained only to classify
                  (cross-entropy on detached features) and picks the expert at inference.
For onehot and single_carrier the exported router logits are scaled by `export_logit_scale` (10) so
that the runtime's plain softmax reproduces their near one-hot routing.

Per epoch: a checkpoint (`last.pt`, and `best.pt` for the lowest validation loss), one progress line
(losses, per-carrier validation velocity RMSE, routing accuracy, ETA), `history.json` and
`loss_curve.png`. `--resume` continues from `last.pt`. At the end the best checkpoint is exported
as a bundle with `training_report.md`.

Weight averaging (`--ema-decay D`, off by default): an exponential moving average of the weights,
updated after every optimiser step (decay min(D, (1 + step) / (10 + step)), so early steps are not
dominated by the random initialisation). When it is on, validation, `best.pt` and the export use the
averaged weights; the checkpoints keep the raw weights too (`train_model`) so that `--resume`
continues the same optimisation.

Recorded windows' share (`--real-weight F`, default 1): each window of a recording (any sequence
not named sim_*) has its loss weight multiplied by F, then every carrier is rescaled to its previous
total, so the carriers stay balanced and only the real-to-simulated mix within a carrier moves.

Feature context (`--context-dilations 2,4,8,16`, off by default): residual kernel-3 convs with those
dilations on the encoder's feature F (ModelConfig.ctx_dilations), widening its receptive field from
73 input samples to about the whole window. The exported graphs keep their inputs and outputs.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mosaic_export import CARRIERS
from mosaic_export.frames import IMU_CHANNELS, IMU_UP_CHANNELS, INPUT_CHANNELS
from mosaic_export.model import (
    VARIANTS,
    ModelConfig,
    MosaicNet,
    carrier_prior,
    count_params,
    kl_to_prior,
    nll_vel_terms,
    prototype_orth,
)

K = len(CARRIERS)
HARD_EXPORT_SCALE = 10.0


class TrainError(ValueError):
    """Bad training input (windows files, checkpoint, arguments); the message names the cause."""


# ----------------------------------------------------------------------------------------------
# Windows


@dataclass
class WindowSet:
    imu_l0: torch.Tensor  # [N, T, C] f32 (C = the model's in_ch)
    vel_l0: torch.Tensor  # [N, T, 3] f32
    carrier: torch.Tensor  # [N] int64
    weight: torch.Tensor  # [N] f32
    seq: np.ndarray  # [N] str

    def __len__(self) -> int:
        return int(self.carrier.shape[0])

    def mix(self) -> dict:
        """Windows and summed loss weight per carrier, and windows per sequence."""
        out = {"windows": len(self), "per_carrier": {}, "per_sequence": {}}
        for k, name in enumerate(CARRIERS):
            sel = self.carrier == k
            out["per_carrier"][name] = {"windows": int(sel.sum()), "weight": round(float(self.weight[sel].sum()), 3)}
        seqs, counts = np.unique(self.seq, return_counts=True)
        out["per_sequence"] = {str(s): int(c) for s, c in zip(seqs, counts)}
        return out


def load_windows(path: Path, window: int = 500, channels: int = IMU_UP_CHANNELS) -> WindowSet:
    """Loads and validates one windows .npz file for a model of `channels` input channels (9 or 6).

    The file holds 9 channels (or 6 in files written before up_imu existed); a 6-channel model keeps
    the first six. A 6-channel file cannot feed a 9-channel model (TrainError)."""
    if channels not in INPUT_CHANNELS:
        raise TrainError(f"input channels must be one of {INPUT_CHANNELS}, got {channels}")
    if not path.is_file():
        raise TrainError(f"{path}: windows file not found")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise TrainError(f"{path}: not a readable .npz ({e})") from e
    need = ("imu_l0", "vel_l0", "carrier", "weight", "seq")
    missing = [k for k in need if k not in z.files]
    if missing:
        raise TrainError(f"{path}: missing arrays {missing}")
    try:
        imu, vel, car, wt, seq = (z[k] for k in need)
    except ValueError as e:  # e.g. an object array (seq must be saved as a numpy str array)
        raise TrainError(f"{path}: cannot read arrays without pickle ({e}); save seq as a str array") from e
    n = imu.shape[0] if imu.ndim == 3 else -1
    if n < 1 or imu.shape[1:] not in ((window, IMU_UP_CHANNELS), (window, IMU_CHANNELS)):
        raise TrainError(f"{path}: imu_l0 shape {imu.shape}, expected (N, {window}, {IMU_UP_CHANNELS}) "
                         f"(or (N, {window}, {IMU_CHANNELS}) from an older build_windows)")
    if imu.shape[2] < channels:
        raise TrainError(f"{path}: imu_l0 has {imu.shape[2]} channels (acc, gyro) but a {channels}-channel model "
                         f"needs the up_imu channels 6:9; rebuild the windows with mosaic_export.data.build_windows "
                         f"or train with --in-ch {imu.shape[2]}")
    imu = imu[..., :channels]
    if vel.shape != (n, window, 3):
        raise TrainError(f"{path}: vel_l0 shape {vel.shape}, expected ({n}, {window}, 3)")
    for name, a in (("carrier", car), ("weight", wt), ("seq", seq)):
        if a.shape != (n,):
            raise TrainError(f"{path}: {name} shape {a.shape}, expected ({n},)")
    if not np.issubdtype(car.dtype, np.integer) or car.min() < 0 or car.max() >= K:
        raise TrainError(f"{path}: carrier must be integers in [0, {K}), got {car.dtype} {car.min()}..{car.max()}")
    if not (np.isfinite(imu).all() and np.isfinite(vel).all() and np.isfinite(wt).all()):
        raise TrainError(f"{path}: non-finite values in imu_l0, vel_l0 or weight")
    if (wt < 0).any() or wt.sum() <= 0:
        raise TrainError(f"{path}: weights must be >= 0 with a positive sum")
    return WindowSet(torch.from_numpy(imu.astype(np.float32)), torch.from_numpy(vel.astype(np.float32)),
                     torch.from_numpy(car.astype(np.int64)), torch.from_numpy(wt.astype(np.float32)),
                     seq.astype(str))


def synthetic_windows(n: int, seed: int, window: int = 500, rate_hz: float = 200.0,
                      channels: int = IMU_UP_CHANNELS) -> dict:
    """Physically consistent synthetic windows (for tests and timing only, not for a real model).

    Velocity in L0 is a smooth random curve with a carrier-dependent speed and bandwidth;
    acc = dv/dt + [0, 0, 9.81] (specific force, level body), gyro = yaw rate of the heading + noise,
    and (channels = 9) up_imu = [0, 0, 1], the level body's view of world up.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(window) / rate_hz
    speed = {0: 10.0, 1: 1.4, 2: 0.8, 3: 2.0}
    freq = {0: 0.1, 1: 1.8, 2: 2.5, 3: 0.5}
    imu = np.zeros((n, window, channels), np.float32)
    if channels == IMU_UP_CHANNELS:
        imu[:, :, 8] = 1.0  # level body: world z is body z
    vel = np.zeros((n, window, 3), np.float32)
    car = rng.integers(0, K, size=n).astype(np.int64)
    for i in range(n):
        c = int(car[i])
        yaw_rate = rng.normal(0, 0.2)
        heading = yaw_rate * t
        s = speed[c] * (1 + 0.3 * np.sin(2 * np.pi * freq[c] * t + rng.uniform(0, 6)))
        v = np.stack([s * np.cos(heading), s * np.sin(heading), 0.2 * np.sin(2 * np.pi * freq[c] * t)], axis=1)
        a = np.gradient(v, 1 / rate_hz, axis=0) + np.array([0, 0, 9.81])
        imu[i, :, 0:3] = a + rng.normal(0, 0.05, a.shape)
        imu[i, :, 5] = yaw_rate + rng.normal(0, 0.01, window)
        imu[i, :, 3:5] = rng.normal(0, 0.01, (window, 2))
        vel[i] = v
    weight = np.ones(n, np.float32)
    seq = np.array([f"synthetic_{CARRIERS[c]}" for c in car])
    return {"imu_l0": imu, "vel_l0": vel, "carrier": car, "weight": weight, "seq": seq}


def write_synthetic_dir(out: Path, n_train: int, n_val: int, seed: int = 0) -> None:
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "train.npz", **synthetic_windows(n_train, seed))
    np.savez(out / "val.npz", **synthetic_windows(n_val, seed + 1))


def parse_yaw_aug(spec: str) -> list[float]:
    """Yaw augmentation width per carrier in degrees, in `CARRIERS` order, from "360" (every
    carrier) or "pedestrian=360,vehicle=20,..." with an optional "default=W" for the others
    (default of the default: 360)."""
    spec = spec.strip()
    try:
        return [float(spec)] * K
    except ValueError:
        pass
    widths: dict[str, float] = {}
    for part in spec.split(","):
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or (name not in CARRIERS and name != "default"):
            raise TrainError(f"--yaw-aug-deg: {part!r} is not CARRIER=DEGREES (carriers: {', '.join(CARRIERS)}, default)")
        try:
            widths[name] = float(value)
        except ValueError:
            raise TrainError(f"--yaw-aug-deg: {value!r} is not a number of degrees") from None
    out = [widths.get(c, widths.get("default", 360.0)) for c in CARRIERS]
    if any(not (0.0 <= w <= 360.0) for w in out):
        raise TrainError("--yaw-aug-deg: widths must lie in [0, 360] degrees")
    return out


def lowpass(imu: torch.Tensor, cutoff_hz: torch.Tensor, rate_hz: float = 200.0, taps: int = 21) -> torch.Tensor:
    """Low-pass filters each window (N, T, C) along time with its own cutoff (N,) in Hz: a
    Hamming-windowed sinc FIR of unit DC gain, edges padded by repetition. Stands in for a sensor
    whose output rate or bandwidth is lower than 200 Hz and was resampled (a phone IMU at ~100 Hz)."""
    b, t, c = imu.shape
    n = torch.arange(taps, dtype=torch.float32) - (taps - 1) / 2
    fc = (cutoff_hz / rate_hz).clamp(1e-3, 0.5)[:, None]  # cycles per sample
    h = 2 * fc * torch.sinc(2 * fc * n) * torch.hamming_window(taps, periodic=False)
    h = h / h.sum(dim=1, keepdim=True)
    x = imu.permute(0, 2, 1).reshape(1, b * c, t)
    x = F.pad(x, ((taps - 1) // 2, taps // 2), mode="replicate")
    w = h.repeat_interleave(c, dim=0)[:, None, :]
    return F.conv1d(x, w, groups=b * c).reshape(b, c, t).permute(0, 2, 1)


def augment(imu: torch.Tensor, vel: torch.Tensor, gen: torch.Generator, acc_sigma: float, gyro_sigma: float,
            yaw_range_rad: float | torch.Tensor = 2 * math.pi, lowpass_prob: float = 0.0,
            lowpass_hz: tuple[float, float] = (20.0, 60.0), acc_bias_sigma: float = 0.0,
            gyro_bias_sigma: float = 0.0):
    """Random yaw rotation about L0 z of IMU and labels together (uniform over `yaw_range_rad`
    centred on 0; the full circle by default; a tensor gives each window its own width), then with
    probability `lowpass_prob` per window a low-pass of the IMU with a cutoff uniform in
    `lowpass_hz`, then Gaussian IMU noise, then (when its sigma is not 0) a constant offset per
    window and axis, N(0, sigma^2), on acc and on gyro: a sensor bias the network sees, since the
    runtime hands it the raw IMU (held constant in L0, which is the body-frame bias where the
    device does not turn within the window). All of them act on acc and gyro (channels 0:6) only;
    the up_imu channels (6:9, when present) pass through unchanged: a rotation about world z
    leaves the world z axis seen from the body as it is. With both bias sigmas 0 the generator is
    drawn exactly as without them."""
    b = imu.shape[0]
    width = torch.as_tensor(yaw_range_rad, dtype=torch.float32).expand(b)
    psi = torch.rand(b, generator=gen) * width
    psi = psi - 0.5 * width * (width < 2 * math.pi)  # the full circle needs no centring
    c, s = torch.cos(psi), torch.sin(psi)
    rz = torch.zeros(b, 3, 3)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    acc = torch.einsum("bij,btj->bti", rz, imu[:, :, 0:3])
    gyr = torch.einsum("bij,btj->bti", rz, imu[:, :, 3:6])
    v = torch.einsum("bij,btj->bti", rz, vel)
    if lowpass_prob > 0:
        lo, hi = lowpass_hz
        cutoff = lo + (hi - lo) * torch.rand(b, generator=gen)
        pick = torch.rand(b, generator=gen) < lowpass_prob
        if bool(pick.any()):
            both = torch.cat([acc, gyr], dim=2)
            both[pick] = lowpass(both[pick], cutoff[pick])
            acc, gyr = both[..., 0:3], both[..., 3:6]
    acc = acc + acc_sigma * torch.randn(acc.shape, generator=gen)
    gyr = gyr + gyro_sigma * torch.randn(gyr.shape, generator=gen)
    if acc_bias_sigma > 0:
        acc = acc + acc_bias_sigma * torch.randn(b, 1, 3, generator=gen)
    if gyro_bias_sigma > 0:
        gyr = gyr + gyro_bias_sigma * torch.randn(b, 1, 3, generator=gen)
    return torch.cat([acc, gyr, imu[:, :, 6:]], dim=2), v


def random_rotations(b: int, gen: torch.Generator, sigma_rad: torch.Tensor) -> torch.Tensor:
    """(b, 3, 3) random rotations: uniform over SO(3) where `sigma_rad` (b,) is infinite, otherwise
    a rotation vector with independent N(0, sigma^2) components."""
    q_uniform = torch.randn(b, 4, generator=gen)
    half = 0.5 * sigma_rad.clamp(max=1e3)[:, None] * torch.randn(b, 3, generator=gen)
    q_small = torch.cat([torch.ones(b, 1), half], dim=1)  # first order in the half angle, renormalised
    q = torch.where(torch.isinf(sigma_rad)[:, None], q_uniform, q_small)
    w, x, y, z = (q / q.norm(dim=1, keepdim=True)).unbind(1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], dim=1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], dim=1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=1),
    ], dim=1)


def augment_mounting(imu: torch.Tensor, gen: torch.Generator, sigma_rad: torch.Tensor) -> torch.Tensor:
    """Re-mounts the device of each window: rotates its up_imu channels (6:9) by one random
    rotation per window (`random_rotations`; infinite sigma: any orientation, as a hand-held phone
    can have). Acc and gyro in L0 do not depend on the mounting apart from the yaw of the first
    sample, which the yaw augmentation covers. Windows without up_imu are returned unchanged."""
    if imu.shape[2] <= IMU_CHANNELS:
        return imu
    r = random_rotations(imu.shape[0], gen, sigma_rad)
    up = torch.einsum("bji,btj->bti", r, imu[:, :, 6:9])  # R^T up: the up vector in the new IMU frame
    up = up / up.norm(dim=2, keepdim=True).clamp(min=1e-6)
    return torch.cat([imu[:, :, :6], up], dim=2)


# ----------------------------------------------------------------------------------------------
# Training forward per variant


def routing_weights(net: MosaicNet, logits: torch.Tensor, carrier: torch.Tensor, training: bool) -> torch.Tensor:
    variant = net.cfg.variant
    if not training:
        return torch.softmax(net.exported_logits(logits), dim=1)
    if variant == "mosaic":
        return F.gumbel_softmax(logits, tau=1.0, hard=False)
    if variant == "onehot":
        soft = torch.softmax(logits, dim=1)
        hard = F.one_hot(soft.argmax(dim=1), K).to(soft.dtype)
        return hard - soft.detach() + soft
    if variant == "single_carrier":
        return F.one_hot(carrier, K).float()
    return torch.full_like(logits, 1.0 / K)  # single_expert: weights do not matter


def reweight_recordings(data: "WindowSet", factor: float) -> torch.Tensor:
    """Per-window loss weights with each recorded (non-simulated) window's weight multiplied by
    `factor`, then every carrier rescaled to its original total: the carriers stay balanced and
    only the share of real data within a carrier changes. factor 1 returns the weights unchanged."""
    if not (factor > 0 and math.isfinite(factor)):
        raise TrainError(f"--real-weight must be a positive number, got {factor}")
    from mosaic_export.data.sim import SIM_NAME_PREFIX

    real = torch.from_numpy(~np.char.startswith(data.seq.astype(str), SIM_NAME_PREFIX))
    w = data.weight.clone()
    w[real] *= factor
    for k in range(K):
        sel = data.carrier == k
        total, now = float(data.weight[sel].sum()), float(w[sel].sum())
        if now > 0:
            w[sel] *= total / now
    return w


def carrier_mse_scale(data: "WindowSet") -> torch.Tensor:
    """Per-carrier mean squared speed of the labels ((m/s)^2, at least 1): `--mse-norm carrier`
    divides each window's velocity MSE by its carrier's value, so a 25 m/s car and a 1 m/s walker
    weigh alike in the MSE term (the NLL is already scale-aware through the predicted variance)."""
    out = torch.ones(K)
    for k in range(K):
        sel = data.carrier == k
        if bool(sel.any()):
            out[k] = max(1.0, float((data.vel_l0[sel] ** 2).sum(dim=2).mean()))
    return out


def batch_loss(net: MosaicNet, imu, vel, carrier, weight, lambda_orth: float, lambda_car: float, training: bool,
               mse_scale: torch.Tensor | None = None, nll_beta: float = 0.0):
    """Returns (total loss, dict of weighted-mean terms, per-window squared error mean, routing weights).

    `mse_scale` (per carrier) normalises the velocity-MSE term; None leaves it in (m/s)^2.
    `nll_beta` weighs the NLL by the detached predicted variance to that power (`nll_vel_terms`);
    validation passes 0, so validation losses and the best checkpoint compare across settings."""
    variant = net.cfg.variant
    feat, u1, u2, logits = net.encode(imu)
    w = routing_weights(net, logits, carrier, training)
    v, s, _ = net.head(feat, u1, u2, w)
    nll, mse = nll_vel_terms(v, s, vel, beta=nll_beta)
    q = carrier_prior(carrier)
    if variant in ("single_expert", "single_carrier"):
        # router as a classifier only: features detached, cross-entropy on the label
        det_logits = net.router(feat.detach())
        route = F.cross_entropy(det_logits, carrier, reduction="none")
        w_eval = torch.softmax(net.exported_logits(det_logits), dim=1)
    else:
        soft = torch.softmax(logits, dim=1) if variant == "onehot" else w
        route = kl_to_prior(soft, q)
        w_eval = torch.softmax(net.exported_logits(logits), dim=1)
    orth = prototype_orth(net.router.prototypes)
    wsum = weight.sum()
    mse_term = mse if mse_scale is None else mse / mse_scale.to(mse.device)[carrier]
    per = nll + mse_term + lambda_car * route
    total = (weight * per).sum() / wsum + lambda_orth * orth
    terms = {"nll": float((weight * nll).sum() / wsum), "mse": float((weight * mse).sum() / wsum),
             "route": float((weight * route).sum() / wsum), "orth": float(orth)}
    return total, terms, mse.detach(), w_eval.detach()


def evaluate(net: MosaicNet, data: WindowSet, batch: int, device, lambda_orth, lambda_car) -> dict:
    net.eval()
    n = len(data)
    tot, terms_acc = 0.0, {}
    sq = torch.zeros(n)
    pred = torch.zeros(n, dtype=torch.long)
    with torch.no_grad():
        for i in range(0, n, batch):
            sl = slice(i, min(n, i + batch))
            imu, vel, car, wt = (a[sl].to(device) for a in (data.imu_l0, data.vel_l0, data.carrier, data.weight))
            loss, terms, mse, w = batch_loss(net, imu, vel, car, wt, lambda_orth, lambda_car, training=False)
            frac = float(wt.sum() / data.weight.sum())
            tot += float(loss) * frac
            for k, v in terms.items():
                terms_acc[k] = terms_acc.get(k, 0.0) + v * frac
            sq[sl] = mse.cpu()
            pred[sl] = w.argmax(dim=1).cpu()
    rmse = {}
    acc = {}
    for k, name in enumerate(CARRIERS):
        sel = data.carrier == k
        if int(sel.sum()):
            rmse[name] = float(torch.sqrt(sq[sel].mean()))  # RMSE of the 3-D velocity error, m/s
            acc[name] = float((pred[sel] == k).float().mean())
    return {"loss": tot, "terms": terms_acc, "vel_rmse_mps": rmse, "route_acc": acc}


# ----------------------------------------------------------------------------------------------
# Checkpoints, history, report


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class WeightAverage:
    """Exponential moving average of a network's parameters (GroupNorm only: no buffers to re-estimate)."""

    def __init__(self, net: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise TrainError(f"--ema-decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.steps = 0
        self.net = copy.deepcopy(net)
        for p in self.net.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, net: torch.nn.Module) -> None:
        d = min(self.decay, (1.0 + self.steps) / (10.0 + self.steps))
        for avg, cur in zip(self.net.parameters(), net.parameters()):
            avg.mul_(d).add_(cur.detach(), alpha=1.0 - d)
        for avg, cur in zip(self.net.buffers(), net.buffers()):
            avg.copy_(cur)
        self.steps += 1


def save_checkpoint(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def plot_history(history: list[dict], path: Path) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # matplotlib's own pyparsing deprecations
        _plot_history(history, path)


def _plot_history(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(ep, [h["train_loss"] for h in history], label="train")
    ax[0].plot(ep, [h["val"]["loss"] for h in history], label="validation")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("loss (NLL + MSE + routing terms)")
    ax[0].legend()
    ax[0].grid(alpha=0.3)
    for name in CARRIERS:
        ys = [h["val"]["vel_rmse_mps"].get(name) for h in history]
        if any(y is not None for y in ys):
            ax[1].plot(ep, [np.nan if y is None else y for y in ys], label=name)
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("validation velocity RMSE (m/s)")
    ax[1].set_yscale("log")
    ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def training_report(state: dict, best: dict, wall_s: float, manifest_hint: dict) -> str:
    hist = state["history"]
    args = state["args"]
    lines = [
        f"# Training report: {manifest_hint.get('name', 'bundle')}",
        "",
        f"- variant: `{state['model_config']['variant']}`; base parameters {manifest_hint.get('params')}; "
        f"input channels {state['model_config'].get('in_ch', 6)}; feature context dilations "
        f"{list(state['model_config'].get('ctx_dilations', ())) or 'none'}",
        f"- epochs run: {len(hist)} of {args['epochs']} planned; exported checkpoint: epoch {best['epoch']} "
        f"(lowest validation loss {best['val']['loss']:.4f})",
        f"- wall time: {wall_s / 60:.1f} min in all ({sum(h['epoch_s'] for h in hist) / max(1, len(hist)):.1f} s per epoch), "
        f"device `{args['device']}`, {args.get('threads', torch.get_num_threads())} CPU threads",
        f"- optimiser: Adam lr {args['lr']} cosine to {args['lr_min']}, weight decay {args['weight_decay']}, "
        f"batch {args['batch']}; lambda_orth {args['lambda_orth']}, lambda_car {args['lambda_car']}; "
        f"training NLL: {'beta-NLL, beta ' + format(args['nll_beta'], 'g') if args.get('nll_beta') else 'plain'}; "
        f"recorded windows' weight x{args.get('real_weight', 1.0):g} within their carrier; "
        f"weights: {'moving average, decay ' + str(args['ema_decay']) if args.get('ema_decay') else 'as trained (no averaging)'}; "
        f"augmentation: yaw rotation over {args.get('yaw_aug_deg', '360')} deg, IMU noise acc {args['acc_noise']} m/s^2, gyro {args['gyro_noise']} rad/s, low-pass on {args.get('lowpass_prob', 0.0):g} of the windows, bias offsets acc {args.get('acc_bias_aug', 0.0):g} m/s^2, gyro {args.get('gyro_bias_aug', 0.0):g} rad/s; up_imu re-mounted: any orientation for {', '.join(args.get('any_mounting', [])) or 'none'}, {args.get('mount_jitter_deg', 0.0):g} deg for the others",
        f"- seed {args['seed']}; command: `{state.get('command', '')}`",
        f"- data: {state['training_data']}",
        "",
        "## Validation errors of the exported checkpoint",
        "",
        "| carrier | val windows | velocity RMSE (m/s) | routing accuracy |",
        "|---|---|---|---|",
    ]
    mix_val = state["data_mix"]["val"]["per_carrier"]
    for name in CARRIERS:
        r = best["val"]["vel_rmse_mps"].get(name)
        a = best["val"]["route_acc"].get(name)
        lines.append(f"| {name} | {mix_val[name]['windows']} | {'-' if r is None else f'{r:.3f}'} | "
                     f"{'-' if a is None else f'{a:.2f}'} |")
    lines += ["", "## Data mix", "", "| carrier | train windows | train weight | val windows |", "|---|---|---|---|"]
    mix_tr = state["data_mix"]["train"]["per_carrier"]
    for name in CARRIERS:
        lines.append(f"| {name} | {mix_tr[name]['windows']} | {mix_tr[name]['weight']} | {mix_val[name]['windows']} |")
    lines += ["", "Sequences (train): " + ", ".join(f"{k} ({v})" for k, v in state["data_mix"]["train"]["per_sequence"].items()),
              "", "Sequences (val): " + ", ".join(f"{k} ({v})" for k, v in state["data_mix"]["val"]["per_sequence"].items()),
              "", "## Loss curves", "", "![loss curves](loss_curve.png)", "",
              "| epoch | lr | train loss | val loss | " + " | ".join(f"{c} RMSE" for c in CARRIERS) + " | s |",
              "|---" * (5 + K) + "|"]
    for h in hist:
        r = h["val"]["vel_rmse_mps"]
        lines.append(f"| {h['epoch']} | {h['lr']:.2e} | {h['train_loss']:.4f} | {h['val']['loss']:.4f} | "
                     + " | ".join("-" if r.get(c) is None else f"{r[c]:.3f}" for c in CARRIERS) + f" | {h['epoch_s']:.1f} |")
    lines += ["", "## Provenance", "", "```", json.dumps(state["provenance"], indent=2), "```", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------


def cosine_lr(epoch: int, epochs: int, lr: float, lr_min: float) -> float:
    """Cosine annealing from lr (epoch 1) to lr_min (last epoch)."""
    if epochs <= 1:
        return lr
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * (epoch - 1) / (epochs - 1)))


def _carrier_list(value: str) -> list[str]:
    """Comma-separated carrier names ('' for none); an unknown name is an argument error."""
    names = [c.strip() for c in value.split(",") if c.strip()]
    unknown = [c for c in names if c not in CARRIERS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown carrier(s) {unknown}; expected some of {list(CARRIERS)}")
    return names


def _non_negative(value: str) -> float:
    """A finite number >= 0 (a sigma); anything else is an argument error."""
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}") from None
    if not (math.isfinite(x) and x >= 0.0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {x:g}")
    return x


def _unit_interval(value: str) -> float:
    """A number in [0, 1] (the beta-NLL exponent, a fraction of windows); anything else is an
    argument error."""
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value!r}") from None
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {x:g}")
    return x


def _dilations(value: str) -> tuple[int, ...]:
    """Comma-separated positive integers ('' for none), checked by ModelConfig itself, so that a bad
    value fails here with the flag's name, before any data is read, by the one rule the config has."""
    try:
        return ModelConfig(ctx_dilations=tuple(int(v) for v in value.split(",") if v.strip())).ctx_dilations
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, got {value!r} ({e})") from None


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=Path, required=True, help="folder with train.npz and val.npz")
    ap.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, history, plots)")
    ap.add_argument("--variant", choices=VARIANTS, default="mosaic")
    ap.add_argument("--in-ch", type=int, choices=INPUT_CHANNELS, default=IMU_UP_CHANNELS,
                    help="network input channels: 9 (acc, gyro, up_imu: world z in the IMU frame) or 6 (acc, gyro)")
    ap.add_argument("--context-dilations", type=_dilations, default=(), metavar="D1,D2,...",
                    help="dilations of extra kernel-3 residual convs on the encoder's feature F (model.py "
                         "ModelConfig.ctx_dilations), e.g. 2,4,8,16; default none, as in mosaic-v1")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--max-minutes", type=float, default=None, help="stop after the epoch that passes this wall time")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-min", type=float, default=1e-5)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--lambda-orth", type=float, default=0.1)
    ap.add_argument("--lambda-car", type=float, default=0.1)
    ap.add_argument("--acc-noise", type=float, default=0.05, help="IMU noise sigma, m/s^2")
    ap.add_argument("--gyro-noise", type=float, default=0.005, help="IMU noise sigma, rad/s")
    ap.add_argument("--yaw-aug-deg", default="360",
                    help="width of the random yaw augmentation, degrees (360: any heading; 0: none), for every "
                         "carrier or per carrier: 'pedestrian=360,default=30'")
    ap.add_argument("--acc-bias-aug", type=_non_negative, default=0.0, metavar="SIGMA",
                    help="constant accelerometer offset per window and axis, N(0, SIGMA^2), m/s^2 (0: none)")
    ap.add_argument("--gyro-bias-aug", type=_non_negative, default=0.0, metavar="SIGMA",
                    help="constant gyroscope offset per window and axis, N(0, SIGMA^2), rad/s (0: none)")
    ap.add_argument("--lowpass-prob", type=_unit_interval, default=0.0,
                    help="fraction of training windows low-passed at a random 20-60 Hz cutoff (sensors that "
                         "sample slower than 200 Hz; 0: none)")
    ap.add_argument("--any-mounting", default="pedestrian", type=_carrier_list,
                    help="carriers whose device may sit in any orientation: their up_imu channels are rotated "
                         "by a uniformly random rotation per window (comma-separated; '' for none)")
    ap.add_argument("--mount-jitter-deg", type=float, default=3.0,
                    help="std of the random mounting rotation of up_imu for the other carriers, degrees per axis")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--real-weight", type=float, default=1.0,
                    help="multiply the loss weight of recorded (non-simulated) windows by this within their "
                         "carrier; carrier totals are kept (default 1: as the windows file gives)")
    ap.add_argument("--ema-decay", type=float, default=0.0,
                    help="exponential moving average of the weights, per step (e.g. 0.998); validation, "
                         "best.pt and the export use the average; 0 = off (default)")
    ap.add_argument("--mse-norm", choices=("none", "carrier"), default="none",
                    help="carrier: divide the velocity MSE by each carrier's mean squared label speed")
    ap.add_argument("--nll-beta", type=_unit_interval, default=0.0,
                    help="weigh the training NLL by the detached predicted variance to this power, in [0, 1] "
                         "(beta-NLL; 1: the mean's gradient is half the MSE's); validation keeps the plain "
                         "NLL; 0 = off (default)")
    ap.add_argument("--export", type=Path, default=None, help="bundle folder to export to at the end, e.g. models/mosaic-v1")
    ap.add_argument("--make-synthetic", type=int, default=None, metavar="N",
                    help="write N synthetic training windows (and N/4 validation) into --windows and exit")
    return ap.parse_args(argv)


def run(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    yaw_widths_deg = parse_yaw_aug(args.yaw_aug_deg)  # a malformed width fails before any data is read
    torch.set_num_threads(args.threads)
    if args.make_synthetic is not None:
        write_synthetic_dir(args.windows, args.make_synthetic, max(4, args.make_synthetic // 4), args.seed)
        print(f"wrote synthetic windows to {args.windows}")
        return {}
    if args.device == "cuda" and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device available")
    device = torch.device(args.device)
    train = load_windows(args.windows / "train.npz", channels=args.in_ch)
    if args.real_weight != 1.0:
        train.weight = reweight_recordings(train, args.real_weight)
    val = load_windows(args.windows / "val.npz", channels=args.in_ch)
    args.out.mkdir(parents=True, exist_ok=True)
    last_path, best_path = args.out / "last.pt", args.out / "best.pt"

    data_files = {f: _sha256(args.windows / f) for f in ("train.npz", "val.npz")}
    desc_path = args.windows / "README.md"
    training_data = (f"{args.windows}: train {len(train)} windows, val {len(val)} windows; "
                     f"sha256 train.npz {data_files['train.npz'][:16]}, val.npz {data_files['val.npz'][:16]}")
    if desc_path.is_file():
        training_data += "; " + desc_path.read_text().strip().splitlines()[0][:200]

    scale = HARD_EXPORT_SCALE if args.variant in ("onehot", "single_carrier") else 1.0
    cfg = ModelConfig(variant=args.variant, in_ch=args.in_ch, export_logit_scale=scale,
                      ctx_dilations=args.context_dilations)
    torch.manual_seed(args.seed)
    net = MosaicNet(cfg).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    ema = WeightAverage(net, args.ema_decay) if args.ema_decay != 0 else None
    gen = torch.Generator().manual_seed(args.seed + 17)
    history: list[dict] = []
    best = None
    start_epoch = 1
    wall_before = 0.0
    if args.resume:
        if not last_path.is_file():
            raise TrainError(f"--resume: {last_path} not found")
        ck = torch.load(last_path, map_location="cpu", weights_only=False)
        # a field the checkpoint predates had its default value then (e.g. ctx_dilations)
        saved, now = {**ModelConfig().to_dict(), **ck["model_config"]}, cfg.to_dict()
        changed = [f"{k} {saved.get(k)} -> {now.get(k)}" for k in sorted(set(saved) | set(now))
                   if saved.get(k) != now.get(k)]
        if changed:
            raise TrainError(f"--resume: {last_path} was trained as {saved['variant']} "
                             f"(in_ch {saved.get('in_ch')}) with another config: {', '.join(changed)}")
        if (ema is not None) != ("train_model" in ck):
            raise TrainError(f"--resume: {last_path} was trained {'with' if 'train_model' in ck else 'without'} "
                             f"--ema-decay; resume it the same way")
        net.load_state_dict(ck["train_model"] if ema is not None else ck["model"])
        if ema is not None:
            ema.net.load_state_dict(ck["model"])
            ema.steps = int(ck["ema_steps"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        history = ck["history"]
        best = ck.get("best")
        start_epoch = ck["epoch"] + 1
        wall_before = ck.get("wall_s", 0.0)
        print(f"resumed from {last_path} at epoch {ck['epoch']}")

    from mosaic_export.export_onnx import git_commit

    provenance = {"git_commit": git_commit(), "seed": args.seed, "data_files": data_files,
                  "torch": torch.__version__, "variant": args.variant}
    command = "python -m mosaic_export.train " + " ".join(sys.argv[1:] if argv is None else argv)
    mix = {"train": train.mix(), "val": val.mix()}
    print(f"training {args.variant} ({args.in_ch} input channels): {count_params(net)} parameters, "
          f"{len(train)} train / {len(val)} val windows, "
          f"batch {args.batch}, epochs {start_epoch}..{args.epochs}, device {device}")
    t_start = time.time()
    n = len(train)
    mse_scale = carrier_mse_scale(train) if args.mse_norm == "carrier" else None
    yaw_width_rad = torch.tensor([math.radians(w) for w in yaw_widths_deg])
    mount_sigma_rad = torch.tensor([math.inf if c in args.any_mounting else math.radians(args.mount_jitter_deg)
                                    for c in CARRIERS])
    if cfg.in_ch == IMU_UP_CHANNELS:
        print("mounting augmentation of up_imu: " + ", ".join(
            f"{c}={'any orientation' if math.isinf(float(m)) else f'{args.mount_jitter_deg:g} deg'}"
            for c, m in zip(CARRIERS, mount_sigma_rad)))
    print("yaw augmentation width per carrier (deg): "
          + ", ".join(f"{c}={math.degrees(float(w)):g}" for c, w in zip(CARRIERS, yaw_width_rad)))
    if mse_scale is not None:
        print("velocity-MSE scale per carrier (m/s)^2: " + ", ".join(f"{c}={float(v):.2f}" for c, v in zip(CARRIERS, mse_scale)))
    for epoch in range(start_epoch, args.epochs + 1):
        t0 = time.time()
        c0 = time.process_time()
        net.train()
        perm = torch.randperm(n, generator=gen)
        lr = cosine_lr(epoch, args.epochs, args.lr, args.lr_min)
        for group in opt.param_groups:
            group["lr"] = lr
        run_loss, run_w = 0.0, 0.0
        for i in range(0, n, args.batch):
            idx = perm[i:i + args.batch]
            car, wt = train.carrier[idx], train.weight[idx]
            imu, vel = augment(train.imu_l0[idx], train.vel_l0[idx], gen, args.acc_noise, args.gyro_noise,
                               yaw_width_rad[car], args.lowpass_prob, acc_bias_sigma=args.acc_bias_aug,
                               gyro_bias_sigma=args.gyro_bias_aug)
            imu = augment_mounting(imu, gen, mount_sigma_rad[car])
            if float(wt.sum()) <= 0:
                continue
            loss, _, _, _ = batch_loss(net, imu.to(device), vel.to(device), car.to(device), wt.to(device),
                                       args.lambda_orth, args.lambda_car, training=True, mse_scale=mse_scale,
                                       nll_beta=args.nll_beta)
            if not torch.isfinite(loss):
                raise TrainError(f"epoch {epoch}: non-finite training loss; lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            if ema is not None:
                ema.update(net)
            run_loss += float(loss) * float(wt.sum())
            run_w += float(wt.sum())
        eval_net = net if ema is None else ema.net
        v = evaluate(eval_net, val, 2 * args.batch, device, args.lambda_orth, args.lambda_car)
        epoch_s = time.time() - t0
        rec = {"epoch": epoch, "lr": lr, "train_loss": run_loss / max(run_w, 1e-12), "val": v, "epoch_s": epoch_s,
               "epoch_cpu_s": time.process_time() - c0}
        history.append(rec)
        wall = wall_before + time.time() - t_start
        state = {
            "model_config": cfg.to_dict(), "model": eval_net.state_dict(), "optimizer": opt.state_dict(),
            "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
            "epoch": epoch, "history": history, "args": {k: (str(x) if isinstance(x, Path) else x) for k, x in vars(args).items()},
            "training_data": training_data, "data_mix": mix, "provenance": provenance, "wall_s": wall,
            "command": command,
        }
        if ema is not None:
            state["train_model"] = net.state_dict()
            state["ema_steps"] = ema.steps
        if best is None or v["loss"] < best["val"]["loss"]:
            best = {"epoch": epoch, "val": v}
            save_checkpoint(best_path, state)
        state["best"] = best
        save_checkpoint(last_path, state)
        (args.out / "history.json").write_text(json.dumps(history, indent=2) + "\n")
        plot_history(history, args.out / "loss_curve.png")
        mean_s = sum(h["epoch_s"] for h in history[-5:]) / len(history[-5:])
        eta_min = mean_s * (args.epochs - epoch) / 60
        rmse = " ".join(f"{c}={r:.3f}" for c, r in v["vel_rmse_mps"].items())
        acc = sum(v["route_acc"].values()) / max(1, len(v["route_acc"]))
        print(f"epoch {epoch}/{args.epochs} lr {lr:.2e} train {rec['train_loss']:.4f} val {v['loss']:.4f} | "
              f"val vel RMSE m/s {rmse} | route acc {acc:.2f} | {epoch_s:.1f} s ({rec['epoch_cpu_s']:.1f} s CPU), "
              f"ETA {eta_min:.1f} min", flush=True)
        if args.max_minutes is not None and (time.time() - t_start) / 60 >= args.max_minutes:
            print(f"stopping: --max-minutes {args.max_minutes} reached after epoch {epoch} (resume with --resume)")
            break

    if args.export is not None:
        export_from_run(args.out, args.export, wall_before + time.time() - t_start)
    return {"history": history, "best": best}


def export_from_run(run_dir: Path, bundle_dir: Path, wall_s: float | None = None) -> dict:
    """Exports best.pt of a run folder as a bundle with training_report.md and loss_curve.png."""
    return export_checkpoint(run_dir / "best.pt", bundle_dir, wall_s)


def export_checkpoint(ckpt_path: Path, bundle_dir: Path, wall_s: float | None = None, train_batch: int = 8) -> dict:
    """Exports one training checkpoint; the report uses the run's full history when last.pt is beside it."""
    from mosaic_export.export_onnx import ExportError, export_bundle, load_checkpoint

    if not ckpt_path.is_file():
        raise TrainError(f"{ckpt_path}: no checkpoint to export")
    try:
        net, ck = load_checkpoint(ckpt_path)
    except (ExportError, RuntimeError, KeyError) as e:
        raise TrainError(f"{ckpt_path}: {e}") from e
    run_dir = ckpt_path.parent
    last_path = run_dir / "last.pt"
    last = torch.load(last_path, map_location="cpu", weights_only=False) if last_path.is_file() else ck
    best = {"epoch": ck["epoch"], "val": ck["history"][-1]["val"]}
    report_state = copy.copy(last)
    wall = last.get("wall_s", 0.0) if wall_s is None else wall_s
    extra = {}
    curve = run_dir / "loss_curve.png"
    if curve.is_file():
        extra["loss_curve.png"] = curve.read_bytes()
    hint = {"name": bundle_dir.name, "params": count_params(net)}
    extra["training_report.md"] = training_report(report_state, best, wall, hint).encode()
    m = export_bundle(net, bundle_dir, name=bundle_dir.name, seed=int(ck["args"]["seed"]),
                      training_data=ck["training_data"], extra_files=extra, train_batch=train_batch,
                      provenance_extra={"checkpoint_epoch": ck["epoch"], "variant": net.cfg.variant,
                                        "data_files": ck["provenance"]["data_files"]})
    print(f"exported epoch {ck['epoch']} of {ckpt_path} to {bundle_dir}")
    return m


def main(argv: list[str] | None = None) -> int:
    try:
        run(argv)
    except TrainError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
