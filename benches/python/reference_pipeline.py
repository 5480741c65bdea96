#!/usr/bin/env python3
"""Python reference pipeline of the latency benchmark: what a user would run instead of the Rust
runtime. The graphs run through onnxruntime's Python API; the filter is a NumPy port of the
runtime's clone-window EKF (runtime/src/ekf/) and the sample loop mirrors runtime/src/pipeline.rs.

Same equations as the Rust filter (the Rust code is the specification):
- nominal step with the previous sample held: R' = R Exp((w - bg) dt), v' = v + (R(a - ba) + g) dt,
  p' = p + v dt + 1/2 (R(a - ba) + g) dt^2; the quaternion is re-normalised every step;
- error state [dtheta, dv, dp, dbg, dba | clones (dtheta_i, dp_i)], left attitude perturbation;
  Sigma_cc <- A Sigma_cc A^T (symmetrised) + B W B^T + G Q G^T dt, Sigma_c,clones <- A Sigma_c,clones;
- clones copy (R, p); the oldest is marginalised when N are held;
- segment update h = R_z(psi_i)^T (p_j - p_i) / dt_ij with the yaw Jacobian, N = Lambda^2 var + N0,
  chi-square gate after the warm-up with noise inflation up to 100x before a rejection, Joseph-form
  covariance update, injection into the state and every clone, Cholesky check of the covariance
  after every accepted update;
- health checks and the covariance-reset recovery, static initialisation over the last 100 samples
  (gyro-bias sigma 0.001 rad/s after it, 0.005 rad/s from a reference state), and the restart
  after 8 consecutive updates over the gate (rejected or inflated).

The one deliberate difference is storage: the covariance is one dense NumPy matrix (the Rust filter
keeps blocks and defers the cross-block products), which is how this filter is usually written in
Python and is mathematically the same.

Writes a JSON file with every push's duration (ns), the indices of window samples, the counters, an
EKF-only run (N = 4, 8, 16 on ground-truth segment velocities, like the Rust EKF benchmark), window
inference timings on the bundle's fixture windows, and the trajectory as CSV (t_ns,p_x_m,p_y_m,p_z_m).
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import math
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

# ------------------------------------------------------------------------------------------------
# Rotations (quaternions w, x, y, z mapping body to world, as nalgebra's UnitQuaternion)

SMALL_ANGLE_RAD = 1e-6
YAW_DEGENERATE_COS2 = 1e-10


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_normalize(q):
    return q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def quat_to_rot(q):
    w, i, j, k = q
    ww, ii, jj, kk = w * w, i * i, j * j, k * k
    ij, wk, wj, ik, jk, wi = 2 * i * j, 2 * w * k, 2 * w * j, 2 * i * k, 2 * j * k, 2 * w * i
    return np.array([
        [ww + ii - jj - kk, ij - wk, wj + ik],
        [wk + ij, ww - ii + jj - kk, jk - wi],
        [ik - wj, wi + jk, ww - ii - jj + kk],
    ])


def exp_quat(phi):
    t2 = float(phi @ phi)
    if t2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD:
        w, s = 1.0 - t2 / 8.0, 0.5 - t2 / 48.0
    else:
        t = math.sqrt(t2)
        w, s = math.cos(0.5 * t), math.sin(0.5 * t) / t
    return quat_normalize(np.array([w, phi[0] * s, phi[1] * s, phi[2] * s]))


def skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def right_jacobian(phi):
    t2 = float(phi @ phi)
    k = skew(phi)
    if t2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD:
        a, b = 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        t = math.sqrt(t2)
        a, b = (1.0 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t)
    return np.eye(3) - k * a + (k @ k) * b


def yaw_of(r):
    return math.atan2(r[1, 0], r[0, 0])


def yaw_of_quat(q):
    w, x, y, z = q
    return math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))


def rz(psi):
    s, c = math.sin(psi), math.cos(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_jacobian_left(r):
    r00, r10, r20 = r[0, 0], r[1, 0], r[2, 0]
    d = r00 * r00 + r10 * r10
    if not d > YAW_DEGENERATE_COS2:
        return None
    return np.array([-r00 * r20 / d, -r10 * r20 / d, 1.0])


def quat_from_euler(roll, pitch, yaw):
    sr, cr = math.sin(roll * 0.5), math.cos(roll * 0.5)
    sp, cp = math.sin(pitch * 0.5), math.cos(pitch * 0.5)
    sy, cy = math.sin(yaw * 0.5), math.cos(yaw * 0.5)
    return quat_normalize(np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]))


# ------------------------------------------------------------------------------------------------
# The filter (runtime/src/ekf/config.rs defaults, with the pipeline's 0.3 m/s^2 accelerometer noise)

class EkfConfig:
    def __init__(self, gravity_mps2=9.81):
        self.imu_rate_hz = 200.0
        self.gyro_noise_rps = 0.01
        self.acc_noise_mps2 = 0.3  # pipeline::default_filter_config
        self.gyro_bias_rw = 1e-6
        self.acc_bias_rw = 1e-4
        self.init_sigma_roll_pitch_rad = math.radians(1.0)
        self.init_sigma_yaw_rad = math.radians(0.1)
        self.init_sigma_vel_mps = 1.0
        self.init_sigma_pos_m = 1e-3
        self.init_sigma_gyro_bias_rps = 5e-3  # pipeline::default_filter_config
        self.init_sigma_acc_bias_mps2 = 0.02
        self.static_init_sigma_vel_mps = 0.05
        self.static_init_sigma_gyro_bias_rps = 1e-3
        self.gravity_mps2 = gravity_mps2
        self.n0_floor = np.array([1e-4, 1e-4, 1e-4])
        self.lam = np.ones((4, 3))
        self.chi2_gate = 11.345
        self.gate_max_inflation = 100.0  # pipeline::default_filter_config
        self.gate_warmup_s = 10.0
        self.max_gap_s = 0.1
        self.max_abs_acc = 1000.0
        self.max_abs_gyro = 100.0
        self.max_speed = 1e4
        self.max_variance = 1e12

    def nominal_dt(self):
        return 1.0 / self.imu_rate_hz


OK, FAULT, REJECTED = 0, 1, 2
SEL = np.array([0, 1, 2, 6, 7, 8])  # attitude and position rows of the current error state


class Ekf:
    """Clone-window EKF with at most n_max clones; covariance dense, clones oldest first."""

    def __init__(self, cfg: EkfConfig, n_max: int):
        self.cfg = cfg
        self.n_max = n_max
        self.g = np.array([0.0, 0.0, -cfg.gravity_mps2])
        self.running = False
        self.faults = 0
        self.counters = collections.Counter()

    # -- initialisation
    def init_from_state(self, t_ns, q, v, p, bg, ba):
        q = quat_normalize(np.asarray(q, dtype=float))
        state = np.concatenate([q, v, p, bg, ba])
        if not np.all(np.isfinite(state)):
            raise ValueError("initial state is not finite")
        c = self.cfg
        var = np.zeros(15)
        var[0:2] = c.init_sigma_roll_pitch_rad ** 2
        var[2] = c.init_sigma_yaw_rad ** 2
        var[3:6] = c.init_sigma_vel_mps ** 2
        var[6:9] = c.init_sigma_pos_m ** 2
        var[9:12] = c.init_sigma_gyro_bias_rps ** 2
        var[12:15] = c.init_sigma_acc_bias_mps2 ** 2
        self.q, self.v, self.p = q, np.array(v, dtype=float), np.array(p, dtype=float)
        self.bg, self.ba = np.array(bg, dtype=float), np.array(ba, dtype=float)
        self.t_ns = int(t_ns)
        self.t_init_ns = int(t_ns)
        self.last_imu = None
        self.init_var = var
        # First-estimate Jacobians (as runtime/src/ekf with first_estimate_jacobians = true):
        # corrections since the last propagation step.
        self.fej_dv = np.zeros(3)
        self.fej_dp = np.zeros(3)
        self.reset_covariance()
        self.counters = collections.Counter()
        self.running = True

    def init_static(self, est):
        self.init_from_state(est["t_ns"], est["q"], np.zeros(3), np.zeros(3), est["bg"], np.zeros(3))
        self.init_var[3:6] = self.cfg.static_init_sigma_vel_mps ** 2
        self.init_var[9:12] = self.cfg.static_init_sigma_gyro_bias_rps ** 2
        self.reset_covariance()

    def reset_covariance(self):
        self.P = np.diag(self.init_var)
        self.clones = []  # dicts: tag, t_ns, q, p

    # -- health
    def nominal_ok(self):
        state = np.concatenate([self.q, self.v, self.p, self.bg, self.ba])
        return bool(np.all(np.isfinite(state))) and np.linalg.norm(self.v) <= self.cfg.max_speed

    def fault(self):
        if self.nominal_ok():
            self.reset_covariance()
        else:
            self.running = False
        self.faults += 1
        return FAULT

    def check_cheap(self):
        state = np.concatenate([self.q, self.v, self.p, self.bg, self.ba])
        if not np.all(np.isfinite(state)) or np.linalg.norm(self.v) > self.cfg.max_speed:
            return self.fault()
        pcc = self.P[:15, :15]
        if not np.all(np.isfinite(pcc)):
            return self.fault()
        d = np.diag(pcc)
        if not (np.all(d > 0.0) and np.all(d <= self.cfg.max_variance)):
            return self.fault()
        return OK

    def check_full(self):
        if self.check_cheap() != OK:
            return FAULT
        for c in self.clones:
            if not (np.all(np.isfinite(c["q"])) and np.all(np.isfinite(c["p"]))):
                return self.fault()
        # clones taken at the filter time are exact copies of the current state: left out
        keep = list(range(15))
        for i, c in enumerate(self.clones):
            if c["t_ns"] != self.t_ns:
                keep.extend(range(15 + 6 * i, 21 + 6 * i))
        sub = self.P[np.ix_(keep, keep)]
        if not np.all(np.isfinite(sub)):
            return self.fault()
        try:
            np.linalg.cholesky(sub)
        except np.linalg.LinAlgError:
            return self.fault()
        return OK

    # -- propagation
    def propagate(self, t_ns, acc, gyro):
        if not self.running:
            return REJECTED
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            return REJECTED
        if np.any(np.abs(acc) > self.cfg.max_abs_acc) or np.any(np.abs(gyro) > self.cfg.max_abs_gyro):
            return REJECTED
        dt_ns = t_ns - self.t_ns
        if dt_ns < 0 or dt_ns > int(self.cfg.max_gap_s * 1e9):
            return REJECTED
        if dt_ns > 0:
            acc_k, gyro_k = self.last_imu if self.last_imu is not None else (acc, gyro)
            self.step(acc_k, gyro_k, dt_ns * 1e-9)
        self.last_imu = (acc, gyro)
        self.t_ns = t_ns
        return self.check_cheap()

    def step(self, acc, gyro, dt):
        c = self.cfg
        r_k = quat_to_rot(self.q)
        omega = gyro - self.bg
        a_b = acc - self.ba
        dtheta = omega * dt
        dq = exp_quat(dtheta)
        r_next = r_k @ quat_to_rot(dq)
        ra = r_k @ a_b
        jr = right_jacobian(dtheta)
        a = np.eye(15)
        a[3:6, 0:3] = -skew(ra * dt)
        a[6:9, 0:3] = -skew(ra * (0.5 * dt * dt))
        a[6:9, 3:6] = np.eye(3) * dt
        a[0:3, 9:12] = -(r_next @ jr) * dt
        a[3:6, 12:15] = -r_k * dt
        a[6:9, 12:15] = -r_k * (0.5 * dt * dt)
        # linearise at the prior (before the last updates' corrections)
        a[3:6, 0:3] -= skew(self.fej_dv)
        a[6:9, 0:3] -= skew(self.fej_dp + self.fej_dv * dt)
        self.fej_dv = np.zeros(3)
        self.fej_dp = np.zeros(3)
        # nominal state
        acc_w = ra + self.g
        self.q = quat_normalize(quat_mul(self.q, dq))
        self.p = self.p + self.v * dt + acc_w * (0.5 * dt * dt)
        self.v = self.v + acc_w * dt
        # covariance
        pcc = a @ self.P[:15, :15] @ a.T
        pcc = 0.5 * (pcc + pcc.T)
        scale = c.nominal_dt() / dt
        sg2 = c.gyro_noise_rps ** 2 * scale
        sa2 = c.acc_noise_mps2 ** 2 * scale
        b = np.zeros((15, 6))
        b[0:3, 0:3] = (r_next @ jr) * dt
        b[3:6, 3:6] = r_k * dt
        b[6:9, 3:6] = r_k * (0.5 * dt * dt)
        w = np.diag([sg2, sg2, sg2, sa2, sa2, sa2])
        pcc += b @ w @ b.T
        pcc[9:12, 9:12] += np.eye(3) * (c.gyro_bias_rw ** 2 * dt)
        pcc[12:15, 12:15] += np.eye(3) * (c.acc_bias_rw ** 2 * dt)
        self.P[:15, :15] = pcc
        if self.clones:
            cross = a @ self.P[:15, 15:]
            self.P[:15, 15:] = cross
            self.P[15:, :15] = cross.T

    # -- clones
    def clone_index(self, tag):
        for i, c in enumerate(self.clones):
            if c["tag"] == tag:
                return i
        return None

    def clone_pose(self, tag):
        if not self.running:
            return False
        if self.clone_index(tag) is not None:
            return False
        if self.clones and self.clones[-1]["t_ns"] == self.t_ns:
            return False
        if len(self.clones) == self.n_max:
            keep = np.r_[0:15, 21:self.P.shape[0]]
            self.P = self.P[np.ix_(keep, keep)]
            self.clones.pop(0)
        dim = self.P.shape[0]
        new = np.zeros((dim + 6, dim + 6))
        new[:dim, :dim] = self.P
        rows = self.P[SEL, :]
        new[dim:, :dim] = rows
        new[:dim, dim:] = rows.T
        new[dim:, dim:] = rows[:, SEL]
        self.P = new
        self.clones.append({"tag": tag, "t_ns": self.t_ns, "q": self.q.copy(), "p": self.p.copy(),
                            "p_first": self.p - self.fej_dp})
        return True

    def clone_yaw(self, tag):
        i = self.clone_index(tag)
        return None if i is None else yaw_of_quat(self.clones[i]["q"])

    # -- segment update
    def update_segment(self, tag_i, tag_j, z, var, carrier):
        """-> 'accepted' | 'inflated' | 'gate' | 'invalid' | 'fault' | 'error'."""
        if not self.running or not 0 <= carrier < 4:
            return "error"
        i, j = self.clone_index(tag_i), self.clone_index(tag_j)
        if i is None or j is None:
            return "error"
        ci, cj = self.clones[i], self.clones[j]
        dt_ns = cj["t_ns"] - ci["t_ns"]
        if dt_ns <= 0:
            return "error"
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(var)) and np.all(var >= 0.0)):
            return "invalid"
        r_i = quat_to_rot(ci["q"])
        dt = dt_ns * 1e-9
        j_psi = yaw_jacobian_left(r_i)
        if j_psi is None:
            return "invalid"
        rz_t = rz(yaw_of(r_i)).T
        h = rz_t @ (cj["p"] - ci["p"]) / dt
        h_lin = rz_t @ (cj["p_first"] - ci["p_first"]) / dt
        dh_dpsi = skew(h_lin) @ np.array([0.0, 0.0, 1.0])
        n_diag = self.cfg.lam[carrier] ** 2 * var + self.cfg.n0_floor
        dim = self.P.shape[0]
        hm = np.zeros((3, dim))
        oi, oj = 15 + 6 * i, 15 + 6 * j
        hm[:, oi:oi + 3] = np.outer(dh_dpsi, j_psi)
        hm[:, oi + 3:oi + 6] = -rz_t / dt
        hm[:, oj + 3:oj + 6] += rz_t / dt
        m = self.P @ hm.T
        s = hm @ m + np.diag(n_diag)
        s = 0.5 * (s + s.T)
        try:
            l_chol = np.linalg.cholesky(s)
        except np.linalg.LinAlgError:
            # an indefinite S means the covariance itself is suspect
            return "fault" if self.check_full() != OK else "invalid"
        l_inv = np.linalg.inv(l_chol)
        s_inv = l_inv.T @ l_inv
        r = z - h
        nis = float(r @ s_inv @ r)
        if not math.isfinite(nis):
            return "invalid"
        elapsed = (self.t_ns - self.t_init_ns) * 1e-9
        inflated = False
        if elapsed >= self.cfg.gate_warmup_s and nis > self.cfg.chi2_gate:
            found = inflate_to_gate(s - np.diag(n_diag), n_diag, r, self.cfg.chi2_gate, self.cfg.gate_max_inflation)
            if found is None:
                return "gate"
            s = found
            s_inv = np.linalg.inv(s)
            inflated = True
        k = m @ s_inv
        self.P = self.P - k @ m.T - m @ k.T + k @ s @ k.T
        self.P = 0.5 * (self.P + self.P.T)
        dx = k @ r
        self.q = quat_mul(exp_quat(dx[0:3]), self.q)
        self.v = self.v + dx[3:6]
        self.p = self.p + dx[6:9]
        self.bg = self.bg + dx[9:12]
        self.ba = self.ba + dx[12:15]
        self.fej_dv = self.fej_dv + dx[3:6]
        self.fej_dp = self.fej_dp + dx[6:9]
        for n, c in enumerate(self.clones):
            d = dx[15 + 6 * n:21 + 6 * n]
            c["q"] = quat_mul(exp_quat(d[0:3]), c["q"])
            c["p"] = c["p"] + d[3:6]
        if self.check_full() != OK:
            return "fault"
        return "inflated" if inflated else "accepted"


def inflate_to_gate(hph, n_diag, r, gate, max_factor):
    """S(f) = HPH^T + f diag(n) for the smallest f in [1, max_factor] whose NIS is at or below the
    gate, or None (bisection on ln f, as runtime/src/ekf/measurement.rs::inflate_to_gate)."""
    def nis_at(f):
        s = hph + np.diag(n_diag * f)
        try:
            np.linalg.cholesky(s)
        except np.linalg.LinAlgError:
            return None, s
        return float(r @ np.linalg.solve(s, r)), s
    if not (math.isfinite(max_factor) and max_factor >= 1.0 and gate > 0.0):
        return None
    nis1, s1 = nis_at(1.0)
    if nis1 is None:
        return None
    if nis1 <= gate:
        return s1
    nis_max, s_hi = nis_at(max_factor)
    if nis_max is None or nis_max > gate:
        return None
    lo, hi = 0.0, math.log(max_factor)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        nis, s = nis_at(math.exp(mid))
        if nis is None:
            return None
        if nis > gate:
            lo = mid
        else:
            hi, s_hi = mid, s
        if hi - lo < 1e-6:
            break
    return s_hi


class StaticInit:
    """Last `cap` samples; roll/pitch from the mean specific force, gyro bias from the mean rate."""

    def __init__(self, cap=100, max_acc_std=0.5, max_gyro_std=0.1, gravity_tol=1.5):
        self.buf = collections.deque(maxlen=cap)
        self.cap = cap
        self.max_acc_std, self.max_gyro_std, self.gravity_tol = max_acc_std, max_gyro_std, gravity_tol
        self.t_last = 0

    def push(self, t_ns, acc, gyro):
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            return False
        self.buf.append(np.concatenate([acc, gyro]))
        self.t_last = t_ns
        return True

    def estimate(self, gravity):
        n = len(self.buf)
        if n < self.cap:
            return None
        x = np.array(self.buf)
        mean = x.sum(axis=0) / n
        var = ((x - mean) ** 2).sum(axis=0) / (n - 1 if n > 1 else 1)
        acc_std = math.sqrt(max(var[0:3].max(), 0.0))
        gyro_std = math.sqrt(max(var[3:6].max(), 0.0))
        if not (acc_std <= self.max_acc_std and gyro_std <= self.max_gyro_std):
            return None
        f = mean[0:3]
        if not abs(np.linalg.norm(f) - gravity) <= self.gravity_tol:
            return None
        roll = math.atan2(f[1], f[2])
        pitch = math.atan2(-f[0], math.sqrt(f[1] * f[1] + f[2] * f[2]))
        return {"t_ns": self.t_last, "q": quat_from_euler(roll, pitch, 0.0), "bg": mean[3:6].copy()}


# ------------------------------------------------------------------------------------------------
# The graphs


def ort_session(path, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def softmax32(logits):
    l = np.asarray(logits, dtype=np.float32)
    e = np.exp(l - l.max())
    return (e / e.sum()).astype(np.float32)


def softplus(x):
    return np.where(x > 20.0, x, np.log1p(np.exp(np.minimum(x, 20.0)))).astype(np.float32)


class Model:
    def __init__(self, bundle: Path, manifest: dict, threads: int, adapter: bool = False):
        if manifest.get("yaw_average") is not None:
            raise SystemExit(f"{bundle}: the manifest asks for yaw averaging (yaw_average), which this reference "
                             "does not implement; compare on a bundle without it")
        g = manifest["graphs"]
        # input channels C of imu_l0 [1, T, C]: 6 (acc, gyro) or 9 (plus up_imu, world z in the IMU frame)
        self.in_ch = int(next(t for t in g["encoder"]["inputs"] if t["name"] == "imu_l0")["shape"][2])
        self.enc = ort_session(bundle / g["encoder"]["file"], threads)
        self.head = ort_session(bundle / g["head"]["file"], threads)
        self.adapter = adapter
        self.beta = np.float32(manifest["beta"])
        self.ekf_lambda = (manifest.get("ekf") or {}).get("lambda")
        if adapter:
            self.router = ort_session(bundle / g["adapter_router"]["file"], threads)
            self.residual = ort_session(bundle / g["adapter_residual"]["file"], threads)
            self.theta = np.fromfile(bundle / manifest["theta_init"], dtype="<f4")

    def infer(self, imu_l0):
        """imu_l0 [1, T, C] float32 -> (vel [T, 3], var [T, 3])."""
        feat, skip1, skip2, logits = self.enc.run(None, {"imu_l0": imu_l0})
        lg = logits[0]
        if self.adapter:
            delta = self.router.run(None, {"feat": feat, "theta": self.theta})[0][0]
            lg = lg + self.beta * delta
        w = softmax32(lg)[None, :]
        vel, var, fmix = self.head.run(None, {"feat": feat, "skip1": skip1, "skip2": skip2, "routing_weights": w})
        if self.adapter:
            dv, ds, gate = self.residual.run(None, {"feat": feat, "feat_mix": fmix, "skip1": skip1, "skip2": skip2,
                                                    "theta": self.theta})
            a = gate[0, 0]
            vel = vel + a * dv
            var = var + a * softplus(ds)
        return vel[0], var[0]


# ------------------------------------------------------------------------------------------------
# The pipeline (runtime/src/pipeline.rs)

RING_CAP = 1024
MAX_CONSECUTIVE_REJECTIONS = 8  # PipelineConfig::max_consecutive_rejections
CLOCK_JUMP_SAMPLES = 20  # runtime/src/imu.rs
CLOCK_JUMP_MIN_S = 1.0


class Pipeline:
    def __init__(self, model: Model, window: int, carrier: int, gravity: float, n_max: int = 4):
        self.model = model
        self.window = window
        self.stride = window // 2
        self.quarter = window // 4
        self.seg_len = (window // 2) // 2
        self.carrier = carrier
        self.max_gap_s = 0.05
        cfg = EkfConfig(gravity)
        lam = getattr(model, "ekf_lambda", None)
        if lam is not None:
            cfg.lam = np.asarray(lam, dtype=np.float64)  # the bundle's calibration, as the Rust pipeline applies it
        self.ekf = Ekf(cfg, n_max)
        self.static = StaticInit()
        self.running = False
        self.epoch_start = 0
        self.next_index = 0
        self.last_t = None
        self.consecutive_rejections = 0
        self.c = collections.Counter()
        # The run of samples behind last_t: its length and its last sample's time (ns).
        self.behind = (0, 0)
        # A sample more than max_gap_s after last_t, held until the next one (GapHold in
        # runtime/src/imu.rs): its time (ns), or None.
        self.held_t = None
        # ring: samples and the filter attitude at each
        self.r_acc = np.zeros((RING_CAP, 3))
        self.r_gyro = np.zeros((RING_CAP, 3))
        self.r_rot = np.zeros((RING_CAP, 3, 3))
        self.r_len = 0
        self.r_head = 0
        self.since_window = 0
        self.infer_ns = []

    def init_from_state(self, t_ns, q, v, p):
        self.ekf.init_from_state(t_ns, q, v, p, np.zeros(3), np.zeros(3))
        self.restart_epoch()
        self.last_t = t_ns
        self.held_t = None
        self.running = True

    def restart_epoch(self):
        self.r_len = 0
        self.since_window = 0
        self.epoch_start = self.next_index

    def ring_push(self, acc, gyro, q):
        k = self.r_head
        self.r_acc[k] = acc
        self.r_gyro[k] = gyro
        self.r_rot[k] = quat_to_rot(q)
        self.r_head = (k + 1) % RING_CAP
        self.r_len = min(self.r_len + 1, RING_CAP)
        self.since_window += 1
        if self.r_len >= self.window and self.since_window >= self.stride:
            self.since_window = 0
            return True
        return False

    def window_l0(self):
        idx = (self.r_head - self.window + np.arange(self.window)) % RING_CAP
        rot = self.r_rot[idx]
        psi0 = yaw_of(rot[0])
        r = rz(psi0).T[None, :, :] @ rot
        a = np.einsum("tij,tj->ti", r, self.r_acc[idx])
        w = np.einsum("tij,tj->ti", r, self.r_gyro[idx])
        parts = [a, w]
        if getattr(self.model, "in_ch", 6) == 9:
            parts.append(rot[:, 2, :])  # up_imu: world z in the IMU frame, R^T e_z = third row of R
        return np.concatenate(parts, axis=1).astype(np.float32)[None], psi0

    def pose_finite(self):
        return bool(np.all(np.isfinite(self.ekf.p)) and np.all(np.isfinite(self.ekf.v)) and np.all(np.isfinite(self.ekf.q)))

    def restart_filter(self, t_ns):
        self.c["filter_restarts"] += 1
        e = self.ekf
        if self.pose_finite():
            q, v, p = e.q, e.v, e.p
        else:
            q, v, p = np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3)
        bg = e.bg if np.all(np.isfinite(e.bg)) else np.zeros(3)
        ba = e.ba if np.all(np.isfinite(e.ba)) else np.zeros(3)
        e.init_from_state(t_ns, q, v, p, bg, ba)
        self.restart_epoch()

    def push(self, t_ns, acc, gyro):
        """-> (t_ns, position) or None."""
        self.c["samples_in"] += 1
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            self.c["dropped_non_finite"] += 1
            return None
        cfg = self.ekf.cfg
        if np.any(np.abs(acc) > cfg.max_abs_acc) or np.any(np.abs(gyro) > cfg.max_abs_gyro):
            self.c["dropped_out_of_range"] += 1
            return None
        # The sample held after a gap: dropped either way; stamped ahead when this one comes
        # between the last one taken and it, else the first after a real gap.
        after_gap = False
        if self.held_t is not None:
            if self.last_t < t_ns < self.held_t:
                self.c["dropped_stamped_ahead"] += 1
            else:
                self.c["dropped_after_gap"] += 1
                after_gap = True
            self.held_t = None
        if self.last_t is not None:
            if t_ns <= self.last_t:
                # A clock that jumped back: CLOCK_JUMP_SAMPLES in a row behind, advancing among
                # themselves, more than CLOCK_JUMP_MIN_S behind (runtime/src/imu.rs).
                run, prev = self.behind
                follows = run > 0 and prev < t_ns <= prev + int(self.max_gap_s * 1e9)
                self.behind = (run + 1 if follows else 1, t_ns)
                if self.behind[0] < CLOCK_JUMP_SAMPLES or (self.last_t - t_ns) * 1e-9 <= CLOCK_JUMP_MIN_S:
                    self.c["dropped_time_not_advancing"] += 1
                    return None
                self.c["clock_jumps"] += 1
                if self.running:
                    self.restart_filter(t_ns)
                else:
                    self.static = StaticInit()
                    self.restart_epoch()
            elif (t_ns - self.last_t) * 1e-9 > self.max_gap_s:
                if not after_gap:
                    self.held_t = t_ns
                    return None
                self.c["gaps"] += 1
                self.restart_epoch()
        self.last_t = t_ns
        self.behind = (0, 0)
        if not self.running:
            if not self.static.push(t_ns, acc, gyro):
                self.static = StaticInit()
                return None
            est = self.static.estimate(self.ekf.cfg.gravity_mps2)
            if est is not None:
                self.ekf.init_static(est)
                self.running = True
                self.restart_epoch()
            return None
        return self.step(t_ns, acc, gyro)

    def step(self, t_ns, acc, gyro):
        r = self.ekf.propagate(t_ns, acc, gyro)
        if r == FAULT:
            self.c["filter_faults"] += 1
        elif r == REJECTED:
            self.c["filter_rejected_samples"] += 1
            self.restart_filter(t_ns)
        self.c["samples_used"] += 1
        index = self.next_index
        self.next_index += 1
        due = self.ring_push(acc, gyro, self.ekf.q)
        rel = index - self.epoch_start
        if rel >= self.quarter and (rel - self.quarter) % self.seg_len == 0:
            if not self.ekf.clone_pose(index):
                self.c["filter_faults"] += 1
        updated = False
        if due:
            updated = self.run_window(index)
        if not self.pose_finite():
            self.c["filter_faults"] += 1
            self.restart_filter(t_ns)
        return t_ns, self.ekf.p.copy(), updated

    def run_window(self, end_index):
        x, psi0 = self.window_l0()
        t0 = time.perf_counter_ns()
        vel, var = self.model.infer(x)
        self.infer_ns.append(time.perf_counter_ns() - t0)
        self.c["windows"] += 1
        start = end_index + 1 - self.window
        return self.apply_segments(start, psi0, vel, var)

    def apply_segments(self, start, psi0, vel, var):
        any_ok = False
        for m in range((self.window // 2) // self.seg_len):
            a = self.quarter + m * self.seg_len
            b = a + self.seg_len
            ti, tj = start + a, start + b
            if self.ekf.clone_index(ti) is None or self.ekf.clone_index(tj) is None:
                self.c["segments_missing_clone"] += 1
                continue
            n = b - a
            alpha = 1.0 / n
            z_l0 = vel[a:b].astype(np.float64).sum(axis=0) * alpha
            v_l0 = var[a:b].astype(np.float64).sum(axis=0) * (alpha * alpha)
            psi_i = self.ekf.clone_yaw(ti)
            d = psi0 - psi_i
            z_li = rz(d) @ z_l0
            s, c = math.sin(d), math.cos(d)
            var_li = np.array([c * c * v_l0[0] + s * s * v_l0[1], s * s * v_l0[0] + c * c * v_l0[1], v_l0[2]])
            out = self.ekf.update_segment(ti, tj, z_li, var_li, self.carrier)
            if out in ("accepted", "inflated"):
                self.c["updates_accepted"] += 1
                any_ok = True
                if out == "accepted":
                    self.consecutive_rejections = 0
                    continue
                self.c["updates_inflated"] += 1
            elif out == "gate":
                self.c["updates_rejected_gate"] += 1
            elif out == "fault":
                self.c["filter_faults"] += 1
                continue
            else:
                self.c["updates_rejected_invalid"] += 1
                continue
            # over the gate (rejected or inflated): pipeline.rs re-initialises the covariance around
            # the state after a run of them and drops the rest of the window
            self.consecutive_rejections += 1
            if self.consecutive_rejections >= MAX_CONSECUTIVE_REJECTIONS:
                self.consecutive_rejections = 0
                self.c["rejection_resets"] += 1
                self.restart_filter(self.last_t)
                return any_ok
        return any_ok


# ------------------------------------------------------------------------------------------------
# Data


def load_sequence(folder: Path, max_samples):
    meta = json.loads((folder / "meta.json").read_text()) if (folder / "meta.json").is_file() else {}

    def read(path, ncols):
        t, v = [], []
        with open(path, newline="") as f:
            rd = csv.reader(f)
            next(rd)
            for row in rd:
                if not row:
                    continue
                t.append(int(row[0]))
                v.append([float(x) for x in row[1:1 + ncols]])
                if max_samples is not None and len(t) >= max_samples:
                    break
        return np.array(t, dtype=np.int64), np.array(v, dtype=np.float64)

    t, imu = read(folder / "imu.csv", 6)
    gt = None
    if (folder / "gt.csv").is_file():
        gt_t, g = read(folder / "gt.csv", 10)
        gt = {"t": gt_t, "p": g[:, 0:3], "q": g[:, 3:7], "v": g[:, 7:10]}
    carriers = ["vehicle", "pedestrian", "quadruped", "drone"]
    carrier = carriers.index(meta["carrier"]) if meta.get("carrier") in carriers else 3
    init = "reference" if meta.get("init") == "reference" and gt is not None else "static"
    return {"name": meta.get("name", folder.name), "t": t, "acc": imu[:, 0:3], "gyro": imu[:, 3:6], "gt": gt,
            "carrier": carrier, "init": init, "gravity": float(meta.get("gravity_mps2", 9.81))}


def fixture_windows(bundle: Path):
    index = json.loads((bundle / "fixture" / "index.json").read_text())
    a = next(x for x in index["arrays"] if x["name"] == "imu_l0")
    data = np.fromfile(bundle / "fixture" / a["file"], dtype="<f4").reshape(a["shape"])
    return [np.ascontiguousarray(data[i]) for i in range(data.shape[0])]


# ------------------------------------------------------------------------------------------------
# Runs


def run_pipeline(seq, model, window, traj_out: Path):
    p = Pipeline(model, window, seq["carrier"], seq["gravity"])
    if seq["init"] == "reference":
        g = seq["gt"]
        p.init_from_state(int(seq["t"][0]), g["q"][0], g["v"][0], g["p"][0])
    t, acc, gyro = seq["t"], seq["acc"], seq["gyro"]
    n = len(t)
    times = [0] * n
    window_at = []
    rows = []
    clock = time.perf_counter_ns
    t_all = time.perf_counter()
    for k in range(n):
        w0 = p.c["windows"]
        t0 = clock()
        out = p.push(int(t[k]), acc[k], gyro[k])
        times[k] = clock() - t0
        if p.c["windows"] != w0:
            window_at.append(k)
        if out is not None:
            rows.append((out[0], out[1]))
    wall = time.perf_counter() - t_all
    with open(traj_out, "w") as f:
        f.write("t_ns,p_x_m,p_y_m,p_z_m\n")
        for tt, pos in rows:
            f.write(f"{tt},{float(pos[0])!r},{float(pos[1])!r},{float(pos[2])!r}\n")
    return p, times, window_at, wall


def run_ekf_bench(seq, n_max, passes):
    """The Rust EKF benchmark's workload (benches/src/bin/latency/micro.rs): slide a static estimate
    over the first samples until 200 consecutive ones are still, start from the ground truth at the
    last of them with that gyro bias (ground truth at sample 0, zero biases, if none is found in the
    first 4000), clone every 125 samples, two ground-truth segment updates per window."""
    gt = seq["gt"]
    n = min(len(seq["t"]), len(gt["t"]))
    window, stride, quarter, seg, still_n = 500, 250, 125, 125, 200
    cfg = EkfConfig(seq["gravity"])
    still = StaticInit(still_n)
    k0, bg = 0, np.zeros(3)
    for k in range(min(4000, n - window)):
        if not still.push(int(seq["t"][k]), seq["acc"][k], seq["gyro"][k]):
            still = StaticInit(still_n)
            continue
        est = still.estimate(cfg.gravity_mps2)
        if est is not None:
            k0, bg = k + 1, est["bg"]
            break
    g0 = max(k0 - 1, 0)
    prop, clone, upd = [], [], []
    acc_n = rej_n = 0
    clock = time.perf_counter_ns
    for _ in range(passes):
        e = Ekf(cfg, n_max)
        e.init_from_state(int(gt["t"][g0]), gt["q"][g0], gt["v"][g0], gt["p"][g0], bg, np.zeros(3))
        for k in range(k0, n):
            rel = k - k0
            t0 = clock()
            r = e.propagate(int(seq["t"][k]), seq["acc"][k], seq["gyro"][k])
            prop.append(clock() - t0)
            if r == REJECTED:
                raise RuntimeError(f"EKF rejected sample {k}")
            if rel >= quarter and (rel - quarter) % seg == 0:
                t0 = clock()
                e.clone_pose(k)
                clone.append(clock() - t0)
            if rel + 1 >= window and (rel + 1 - window) % stride == 0:
                start = k + 1 - window
                meas = []
                for m in range(2):
                    a = start + quarter + m * seg
                    b = a + seg
                    psi_i = e.clone_yaw(a)
                    if psi_i is None or e.clone_index(b) is None:
                        continue
                    dt = (int(gt["t"][b]) - int(gt["t"][a])) * 1e-9
                    v_w = (gt["p"][b] - gt["p"][a]) / dt
                    meas.append((a, b, rz(psi_i).T @ v_w))
                var = np.full(3, 0.01)
                t0 = clock()
                outs = [e.update_segment(a, b, z, var, 3) for a, b, z in meas]
                upd.append(clock() - t0)
                for o in outs:
                    if o == "accepted":
                        acc_n += 1
                    else:
                        rej_n += 1
    return {"n_clones": n_max, "propagate_ns": prop, "clone_ns": clone, "update_ns": upd, "accepted": acc_n,
            "rejected": rej_n}


def time_windows(model, windows, iters, warm=5):
    for i in range(warm):
        model.infer(windows[i % len(windows)])
    out = []
    clock = time.perf_counter_ns
    for i in range(iters):
        x = windows[i % len(windows)]
        t0 = clock()
        model.infer(x)
        out.append(clock() - t0)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--sequence", type=Path, required=True)
    ap.add_argument("--max-samples", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--pin-cpu", type=int, default=None, help="pin this process to one CPU")
    ap.add_argument("--window-iters", type=int, default=200)
    ap.add_argument("--ekf-passes", type=int, default=1)
    ap.add_argument("--out-json", type=Path, required=True)
    ap.add_argument("--traj-out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.pin_cpu is not None:
        os.sched_setaffinity(0, {args.pin_cpu})
    manifest = json.loads((args.bundle / "manifest.json").read_text())
    window = int(manifest["window"])
    seq = load_sequence(args.sequence, args.max_samples)
    print(f"[reference] {seq['name']}: {len(seq['t'])} samples, pipeline (numpy EKF + onnxruntime {ort.__version__})",
          file=sys.stderr)
    base = Model(args.bundle, manifest, args.threads, adapter=False)
    fx = fixture_windows(args.bundle)
    for w in fx:  # first runs plan memory: outside the timed loop, as in the Rust child
        base.infer(w)
    p, times, window_at, wall = run_pipeline(seq, base, window, args.traj_out)
    print(f"[reference] window inference on the fixture, {args.window_iters} iterations", file=sys.stderr)
    win_base = time_windows(base, fx, args.window_iters)
    adapted = Model(args.bundle, manifest, args.threads, adapter=True)
    win_adapted = time_windows(adapted, fx, args.window_iters)
    ekf = []
    if seq["gt"] is not None:
        print("[reference] numpy EKF, N = 4, 8, 16", file=sys.stderr)
        ekf = [run_ekf_bench(seq, n, args.ekf_passes) for n in (4, 8, 16)]
    counters = {k: int(p.c.get(k, 0)) for k in (
        "samples_in", "samples_used", "dropped_non_finite", "dropped_out_of_range", "dropped_time_not_advancing",
        "clock_jumps", "dropped_stamped_ahead", "dropped_after_gap", "gaps",
        "filter_rejected_samples", "filter_restarts", "windows", "updates_accepted", "updates_inflated",
        "updates_rejected_gate", "updates_rejected_invalid", "segments_missing_clone", "filter_faults",
        "rejection_resets")}
    t = seq["t"]
    out = {
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "onnxruntime": ort.__version__},
        "threads": args.threads,
        "pinned_cpu": args.pin_cpu,
        "duration_s": float((int(t[-1]) - int(t[0])) * 1e-9),
        "wall_s": wall,
        "sample_ns": times,
        "window_at": window_at,
        "window_infer_in_pipeline_ns": p.infer_ns,
        "window_base_ns": win_base,
        "window_adapted_ns": win_adapted,
        "ekf": ekf,
        "counters": counters,
        # ru_maxrss is KiB on Linux
        "peak_rss_kib": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss),
        "trajectory_csv": str(args.traj_out),
    }
    args.out_json.write_text(json.dumps(out))
    print(f"[reference] {counters['windows']} windows, {counters['updates_accepted']} updates accepted, "
          f"wall {wall:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
