"""Rotations and the local gravity-aligned window frame L0 (the runtime's `ring` module mirrors this).

For a window starting at sample s with body-to-world attitudes R_t:
    R_L0 = R_z(yaw(R_s))^T,   x_t = [R_L0 R_t acc_t ; R_L0 R_t gyro_t ; R_t^T e_z],   v_t^L0 = R_L0 v_t^W
with yaw(R) = atan2(R[1,0], R[0,0]). The rows have C channels: 0:3 acc m/s^2 (specific force) and
3:6 gyro rad/s, both in L0, then (C = 9) 6:9 `up_imu`, the world z axis (up; gravity along -z)
expressed in the IMU/body frame, R_t^T e_z = the third row of R_t, unitless. up_imu is yaw
invariant: a rotation about world z leaves it unchanged. C = 6 (no up_imu) is the paper's input and
that of older bundles.
"""

from __future__ import annotations

import numpy as np

IMU_CHANNELS = 6  # acc (0:3), gyro (3:6)
IMU_UP_CHANNELS = 9  # acc, gyro, up_imu (6:9)
INPUT_CHANNELS = (IMU_CHANNELS, IMU_UP_CHANNELS)  # the channel counts a network input may have


def quat_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices R_B^W (float64)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_of(r: np.ndarray) -> np.ndarray:
    """Yaw (rad) of rotation matrices (..., 3, 3): atan2(R[1,0], R[0,0])."""
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def rot_z(psi: np.ndarray | float) -> np.ndarray:
    """Yaw-only rotation(s) about world z: (..., 3, 3)."""
    psi = np.asarray(psi, dtype=np.float64)
    c, s = np.cos(psi), np.sin(psi)
    r = np.zeros(psi.shape + (3, 3), dtype=np.float64)
    r[..., 0, 0] = c
    r[..., 0, 1] = -s
    r[..., 1, 0] = s
    r[..., 1, 1] = c
    r[..., 2, 2] = 1.0
    return r


def up_in_body(r_wb: np.ndarray) -> np.ndarray:
    """World z (up) expressed in the body frame, R^T e_z = the third row of R: (..., 3, 3) -> (..., 3)."""
    return np.asarray(r_wb)[..., 2, :]


def window_l0(
    acc_body_mps2: np.ndarray,
    gyro_body_rps: np.ndarray,
    r_wb: np.ndarray,
    vel_w_mps: np.ndarray | None = None,
    channels: int = IMU_UP_CHANNELS,
) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Builds one network window in L0.

    acc_body_mps2, gyro_body_rps: (T, 3) body-frame readings; r_wb: (T, 3, 3) attitudes R_B^W at
    each sample; vel_w_mps: optional (T, 3) world-frame velocity labels; channels: 9 (acc, gyro,
    up_imu) or 6 (acc, gyro), see the module doc.
    Returns (x_l0 (T, channels) float32, v_l0 (T, 3) float32 or None, psi0 rad).
    The arithmetic is done in float64 and rounded once to float32, as the runtime does.
    """
    if channels not in INPUT_CHANNELS:
        raise ValueError(f"window_l0: channels must be one of {INPUT_CHANNELS}, got {channels}")
    psi0 = float(yaw_of(r_wb[0]))
    r_l0 = rot_z(psi0).T
    r_l0_b = np.einsum("ij,tjk->tik", r_l0, r_wb)
    acc = np.einsum("tij,tj->ti", r_l0_b, acc_body_mps2)
    gyr = np.einsum("tij,tj->ti", r_l0_b, gyro_body_rps)
    parts = [acc, gyr] if channels == IMU_CHANNELS else [acc, gyr, up_in_body(r_wb)]
    x = np.concatenate(parts, axis=1).astype(np.float32)
    v = None if vel_w_mps is None else (vel_w_mps @ r_l0.T).astype(np.float32)
    return x, v, psi0
