import numpy as np
import pytest

from mosaic_export.frames import quat_to_rotmat, rot_z, window_l0, yaw_of


def test_quat_yaw_roundtrip():
    psi = 0.7
    q = np.array([np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2)])
    r = quat_to_rotmat(q)
    assert np.allclose(r, rot_z(psi))
    assert abs(yaw_of(r) - psi) < 1e-12


def test_window_removes_first_yaw_only():
    t = 5
    psis = np.linspace(0.3, 0.5, t)
    r = rot_z(psis)
    acc = np.tile([1.0, 0.0, 9.81], (t, 1))
    gyr = np.zeros((t, 3))
    vel = np.tile([1.0, 0.0, 0.0], (t, 1)) @ rot_z(0.3).T  # heading 0.3 in world
    x, v, psi0 = window_l0(acc, gyr, r, vel)
    assert abs(psi0 - 0.3) < 1e-12
    assert np.allclose(x[0, :3], [1.0, 0.0, 9.81], atol=1e-6)
    assert np.allclose(v[:, 0], 1.0, atol=1e-6) and np.allclose(v[:, 1], 0.0, atol=1e-6)
    # later samples keep their yaw relative to the first
    assert abs(np.arctan2(x[-1, 1], x[-1, 0]) - 0.2) < 1e-6


def _random_attitudes(t, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(t, 4))
    return quat_to_rotmat(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_up_channels_are_world_z_in_the_imu_frame():
    t = 50
    r = _random_attitudes(t, 0)
    rng = np.random.default_rng(1)
    acc, gyr, vel = rng.normal(size=(t, 3)), rng.normal(size=(t, 3)), rng.normal(size=(t, 3))
    x, v, psi0 = window_l0(acc, gyr, r, vel)
    assert x.shape == (t, 9) and x.dtype == np.float32
    up = np.einsum("tji,j->ti", r, [0.0, 0.0, 1.0])  # R^T e_z
    assert np.array_equal(x[:, 6:9], up.astype(np.float32)), "R^T e_z rounded once to f32"
    assert np.array_equal(x[:, 6:9], r[:, 2, :].astype(np.float32)), "the third row of R_B^W"
    assert np.allclose(np.linalg.norm(x[:, 6:9].astype(np.float64), axis=1), 1.0, atol=1e-6)
    # sign: a still IMU's specific force (+9.81 along world up, seen in the body) points along up_imu
    still = np.einsum("tji,j->ti", r, [0.0, 0.0, 9.81])
    xs, _, _ = window_l0(still, gyr, r)
    assert np.allclose(xs[:, 6:9] * 9.81, still, atol=1e-5)
    assert np.allclose(xs[:, 0:3], [0.0, 0.0, 9.81], atol=1e-5)  # and L0 acc is gravity on +z
    # the 6-channel window is the first six channels, bit for bit
    x6, v6, p6 = window_l0(acc, gyr, r, vel, channels=6)
    assert x6.shape == (t, 6) and np.array_equal(x6, x[:, :6]) and np.array_equal(v6, v) and p6 == psi0
    with pytest.raises(ValueError, match="channels"):
        window_l0(acc, gyr, r, vel, channels=7)


def test_up_channels_are_yaw_invariant():
    t = 20
    r = _random_attitudes(t, 2)
    rng = np.random.default_rng(3)
    acc, gyr = rng.normal(size=(t, 3)), rng.normal(size=(t, 3))
    x, _, psi0 = window_l0(acc, gyr, r)
    xr, _, psi0r = window_l0(acc, gyr, rot_z(1.1) @ r)  # the same motion with another heading
    assert abs(np.angle(np.exp(1j * (psi0r - psi0 - 1.1)))) < 1e-9
    assert np.allclose(xr[:, 6:9], x[:, 6:9], atol=1e-7)
    assert np.allclose(xr, x, atol=1e-5)  # the whole L0 window is heading free
