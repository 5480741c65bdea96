"""Simulator: IMU exactly consistent with the trajectory (strapdown reproduces it), determinism,
carrier-specific motion facts, sensor-model statistics and the domain-shift option."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mosaic_export import CARRIERS
from mosaic_export.data.canonical import RATE_HZ
from mosaic_export.data.errors import DataError
from mosaic_export.data.sensor_model import PROFILES, TriadErrors, _triad, get_profile
from mosaic_export.data.sim import (FOOT_PROFILES, G_W, _swing_bump, euler_zyx_body_rates, euler_zyx_matrix,
                                    simulate, simulate_sequence, smooth, swing_bump_a)
from seqfiles import sequence_difference

EVAL_DIR = Path(__file__).resolve().parents[2] / "data" / "eval"


def strapdown(res, k0, seconds):
    """Integrates the noise-free IMU from the true state at k0 (midpoint attitude, trapezoid velocity)."""
    dt = 1.0 / res.rate_hz
    n = int(round(seconds * res.rate_hz))
    f, w = res.acc_true_mps2, res.gyro_true_rps
    steps = Rotation.from_rotvec(0.5 * (w[k0:k0 + n] + w[k0 + 1:k0 + n + 1]) * dt).as_matrix()
    r, v, p = res.r_wi[k0].copy(), res.v_w_mps[k0].copy(), res.p_w_m[k0].copy()
    for i in range(n):
        r_next = r @ steps[i]
        a0 = r @ f[k0 + i] + G_W
        a1 = r_next @ f[k0 + i + 1] + G_W
        v_next = v + 0.5 * dt * (a0 + a1)
        p = p + 0.5 * dt * (v + v_next) + dt * dt / 12.0 * (a0 - a1)
        v, r = v_next, r_next
    k1 = k0 + n
    att = np.degrees(Rotation.from_matrix(r.T @ res.r_wi[k1]).magnitude())
    return np.linalg.norm(p - res.p_w_m[k1]), np.linalg.norm(v - res.v_w_mps[k1]), att


@pytest.mark.parametrize("carrier", CARRIERS)
def test_strapdown_reproduces_trajectory_exactly_at_1khz(carrier):
    # At 1 kHz every modelled motion (gait harmonics, foot impacts, engine/rotor vibration) is
    # resolved, so integrating the noise-free IMU must reproduce the trajectory to numerical accuracy.
    res = simulate(carrier, 25.0, seed=5, rate_hz=1000.0)
    assert np.linalg.norm(res.p_w_m[20000] - res.p_w_m[10000]) > 1.0  # it does move over the 10 s
    pos, vel, att = strapdown(res, 10000, 10.0)
    assert pos < 0.01 and vel < 0.003 and att < 0.005, (carrier, pos, vel, att)


@pytest.mark.parametrize("carrier", CARRIERS)
def test_strapdown_at_the_canonical_rate(carrier):
    # At 200 Hz, content close to Nyquist (quadruped foot impacts up to ~30 Hz, engine/rotor
    # vibration 28-95 Hz) leaves centimetre-level sculling errors in a second-order strapdown.
    res = simulate(carrier, 40.0, seed=11, vibration=0.0)
    assert np.linalg.norm(res.p_w_m[5200] - res.p_w_m[3200]) > 1.0
    pos, vel, att = strapdown(res, 3200, 10.0)
    limit = 0.06 if carrier == "quadruped" else 0.01
    assert pos < limit and vel < 0.3 * limit and att < 0.01, (pos, vel, att)
    res = simulate(carrier, 25.0, seed=5)
    pos, vel, att = strapdown(res, 2000, 10.0)
    assert pos < 0.15 and vel < 0.03 and att < 0.03, (carrier, pos, vel, att)


def test_specific_force_and_gyro_definitions():
    res = simulate("drone", 20.0, seed=2, vibration=0.0)
    f = np.einsum("nji,nj->ni", res.r_wi, res.a_w_mps2 - G_W)
    assert np.allclose(f, res.acc_true_mps2, atol=1e-9)
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", res.r_wi[:-1], res.r_wi[1:])).as_rotvec() * res.rate_hz
    mid = 0.5 * (res.gyro_true_rps[:-1] + res.gyro_true_rps[1:])
    assert np.sqrt(np.mean((rel - mid) ** 2)) < 0.02 * np.sqrt(np.mean(mid ** 2))
    assert np.allclose(np.gradient(res.p_w_m, axis=0) * res.rate_hz, res.v_w_mps, atol=0.05)


def test_smooth_derivatives_and_euler_rates():
    dt = 0.005
    t = np.arange(4000) * dt
    x = np.where(t > 5, 3.0, 0.0) + np.where(t > 12, -1.0, 0.0)
    s0, s1, s2 = smooth(x, 0.4, dt)
    assert np.allclose(np.gradient(s0, dt)[5:-5], s1[5:-5], atol=1e-3)
    assert np.allclose(np.gradient(s1, dt)[5:-5], s2[5:-5], atol=1e-2)
    # Euler-rate kinematics against finite differences of the rotation
    psi, th, ph = 0.3 * np.sin(t), 0.4 * np.sin(0.7 * t), 0.5 * np.cos(1.3 * t)
    r = euler_zyx_matrix(psi, th, ph)
    w = euler_zyx_body_rates(th, ph, 0.3 * np.cos(t), 0.28 * np.cos(0.7 * t), -0.65 * np.sin(1.3 * t))
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", r[:-1], r[1:])).as_rotvec() / dt
    assert np.allclose(rel, 0.5 * (w[:-1] + w[1:]), atol=1e-5)


def test_deterministic_under_seed():
    a = simulate("quadruped", 30.0, seed=3)
    b = simulate("quadruped", 30.0, seed=3)
    c = simulate("quadruped", 30.0, seed=4)
    assert np.array_equal(a.acc_mps2, b.acc_mps2) and np.array_equal(a.p_w_m, b.p_w_m)
    assert not np.allclose(a.p_w_m, c.p_w_m)
    s1 = simulate_sequence("vehicle", 20.0, seed=8)
    s2 = simulate_sequence("vehicle", 20.0, seed=8)
    assert np.array_equal(s1.acc_mps2, s2.acc_mps2) and s1.notes == s2.notes


def test_one_hour_is_fast():
    import time

    t0 = time.perf_counter()
    res = simulate("pedestrian", 1800.0, seed=1)
    elapsed = time.perf_counter() - t0
    assert res.t_s.shape[0] == 1800 * 200 + 1
    assert elapsed < 15.0  # ~3 s here; an hour of one carrier takes seconds, not minutes


def _body_velocity(res):
    r_wb = res.r_wi @ res.mount_r_bi.T
    return np.einsum("nji,nj->ni", r_wb, res.v_w_mps)


def test_vehicle_is_non_holonomic_with_stops():
    res = simulate("vehicle", 600.0, seed=21, vibration=0.0)
    v_b = _body_velocity(res)
    speed = np.linalg.norm(res.v_w_mps, axis=1)
    moving = speed > 2.0
    assert np.abs(v_b[moving, 1]).max() < 0.02 * speed[moving].max()  # no side slip
    assert (speed < 0.05).mean() > 0.005 and speed.max() > 5.0  # stops and driving
    lat = speed * (res.gyro_true_rps @ res.mount_r_bi.T)[:, 2]  # v * yaw rate (body z)
    assert np.abs(lat).max() < 4.5  # lateral acceleration limit (3.5 m/s^2 plus smoothing)


def _dominant_hz(x, rate):
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    freqs = np.fft.rfftfreq(x.size, 1 / rate)
    band = (freqs > 0.8) & (freqs < 6.0)
    return freqs[band][np.argmax(spec[band])]


def test_gait_frequencies():
    for seed in range(3):
        res = simulate("pedestrian", 120.0, seed=seed, static_s=0.0)
        walking = np.linalg.norm(res.v_w_mps, axis=1) > 0.5
        f = _dominant_hz(res.a_w_mps2[walking, 2], 200.0)
        assert 1.45 <= f <= 2.25, f
        res = simulate("quadruped", 120.0, seed=seed, static_s=0.0)
        f = _dominant_hz(res.a_w_mps2[:, 2], 200.0)
        assert 1.9 <= f <= 4.1, f


def test_quadruped_turns_in_place_and_drone_tilts():
    res = simulate("quadruped", 900.0, seed=31)
    speed = np.linalg.norm(res.v_w_mps[:, :2], axis=1)
    yaw_rate = np.abs((res.gyro_true_rps @ res.mount_r_bi.T)[:, 2])
    smooth_yaw = np.convolve(yaw_rate, np.ones(100) / 100, "same")
    assert np.any((speed < 0.1) & (smooth_yaw > 0.35))  # turning in place
    res = simulate("drone", 600.0, seed=32)
    r_wb = res.r_wi @ res.mount_r_bi.T
    tilt = np.degrees(np.arccos(np.clip(r_wb[:, 2, 2], -1, 1)))
    acc_h = np.linalg.norm(res.a_w_mps2[:, :2], axis=1)
    assert acc_h.max() > 6.0 and tilt.max() > 25.0  # aggressive manoeuvres
    assert res.p_w_m[:, 2].min() > -0.05  # never below the take-off point
    assert np.linalg.norm(res.v_w_mps[:400], axis=1).max() < 0.05  # still on the ground first


def test_static_start_is_still():
    for c in CARRIERS:
        seq = simulate_sequence(c, 30.0, seed=41)
        assert seq.init == "static"
        assert np.linalg.norm(seq.v_w_mps[:400], axis=1).max() < 0.1, c  # first 2 s
        assert simulate_sequence(c, 30.0, seed=41, static_s=0.0).init == "reference"


def test_sensor_noise_matches_profile():
    rng = np.random.default_rng(0)
    e = TriadErrors(noise_density=0.01, bias_instability=0.0, bias_tau_s=100.0, random_walk=0.0,
                    turn_on_bias=0.0, scale_sigma=0.0, misalign_sigma=0.0, range=100.0)
    y, real = _triad(np.zeros((200_000, 3)), e, 200.0, rng)
    assert np.std(y) == pytest.approx(0.01 * np.sqrt(200.0), rel=0.01)
    assert np.allclose(real.matrix, np.eye(3))
    e2 = TriadErrors(0.0, 0.05, 10.0, 0.0, 0.2, 0.01, 0.001, 100.0)
    y2, real2 = _triad(np.zeros((100_000, 3)), e2, 200.0, rng)
    gm = y2 - real2.turn_on_bias
    assert np.std(gm) == pytest.approx(0.05, rel=0.35)  # Gauss-Markov bias std
    assert np.all(np.abs(real2.turn_on_bias) <= 0.2)
    y3, _ = _triad(np.full((10, 3), 500.0), e, 200.0, rng)
    assert np.all(y3 <= 100.0)  # clipped at the range


def test_sensor_profiles_are_applied():
    a = simulate("vehicle", 60.0, seed=9, profile="industrial_adis16448")
    b = simulate("vehicle", 60.0, seed=9, profile="lowcost_mpu6050")
    assert np.array_equal(a.acc_true_mps2, b.acc_true_mps2)  # same motion and mounting
    still = slice(0, 400)
    for sensor in ("gyro", "acc"):
        true = getattr(a, f"{sensor}_true_{'rps' if sensor == 'gyro' else 'mps2'}")[still]
        meas_a = getattr(a, f"{sensor}_{'rps' if sensor == 'gyro' else 'mps2'}")[still]
        meas_b = getattr(b, f"{sensor}_{'rps' if sensor == 'gyro' else 'mps2'}")[still]
        for prof, meas in (("industrial_adis16448", meas_a), ("lowcost_mpu6050", meas_b)):
            expect = getattr(get_profile(prof), sensor).noise_density * np.sqrt(200)
            assert np.std(meas - true, axis=0).mean() == pytest.approx(expect, rel=0.25), (sensor, prof)
    # the low-cost part's turn-on offsets are far larger
    off_a = np.abs(np.mean(a.gyro_rps[still] - a.gyro_true_rps[still], axis=0)).max()
    off_b = np.abs(np.mean(b.gyro_rps[still] - b.gyro_true_rps[still], axis=0)).max()
    assert off_b > 5 * off_a
    with pytest.raises(DataError):
        simulate("vehicle", 10.0, seed=1, profile="no_such_imu")
    assert set(PROFILES) >= {"consumer_bmi088", "consumer_icm42688", "industrial_adis16448", "industrial_mti30"}


def test_domain_shift_changes_mounting_and_errors():
    nom = [simulate("pedestrian", 20.0, seed=s) for s in range(6)]
    sh = [simulate("pedestrian", 20.0, seed=s, domain="shifted") for s in range(6)]
    for a, b in zip(nom, sh):
        assert np.allclose(a.p_w_m, b.p_w_m)  # same motion, different sensor domain
        assert b.profile == "lowcost_mpu6050" and a.profile != b.profile
        assert not np.allclose(a.mount_r_bi, b.mount_r_bi)
    # nominal mountings are axis-aligned within a few degrees, shifted ones are arbitrary
    def off_axis(m):
        return np.min(1.0 - np.abs(m), axis=1).max()
    assert max(off_axis(a.mount_r_bi) for a in nom) < 0.01
    assert max(off_axis(b.mount_r_bi) for b in sh) > 0.05
    with pytest.raises(DataError):
        simulate("pedestrian", 10.0, seed=1, domain="alien")


def test_bad_arguments():
    with pytest.raises(DataError):
        simulate("boat", 10.0, seed=1)
    with pytest.raises(DataError):
        simulate("drone", 0.01, seed=1)
    with pytest.raises(DataError):
        simulate("drone", 10.0, seed=1, mount_r_bi=np.diag([1.0, 1.0, -1.0]))
    seq = simulate_sequence("drone", 10.0, seed=1)
    assert seq.n == 10 * RATE_HZ + 1 and seq.carrier == "drone"


# ------------------------------------------------------------------- foot-mounted pedestrian
def _foot(seed, duration_s=240.0, **kw):
    res = simulate("pedestrian", duration_s, seed=seed, foot_prob=1.0, **kw)
    assert res.info["mode"] == "foot"
    return res


def _walking_strides(res, margin_s=1.5, min_s=8.0):
    """(slice, leg speed m/s, step Hz) of the middle of each walking leg, cut to whole strides."""
    out = []
    for start, dur, v, f_step in res.info["legs"]:
        if v == 0.0 or dur < min_s:
            continue
        i0 = int(round((start + margin_s) * res.rate_hz))
        stride_n = 2.0 / f_step * res.rate_hz
        k = int((dur - 2 * margin_s) * res.rate_hz / stride_n)
        i1 = i0 + int(round(k * stride_n))
        if k >= 3 and i1 <= res.t_s.shape[0]:
            out.append((slice(i0, i1), v, f_step))
    assert out, "no long walking leg"
    return out


def _period_s(x, rate, lo_s=0.5, hi_s=2.0):
    """Lag of the autocorrelation maximum within [lo_s, hi_s]."""
    x = x - x.mean()
    spec = np.fft.rfft(x, 2 * x.size)
    ac = np.fft.irfft(spec * np.conj(spec))[: x.size]
    lags = np.arange(x.size) / rate
    band = (lags >= lo_s) & (lags <= hi_s)
    return lags[band][np.argmax(ac[band])]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_foot_stance_swing_speed_and_stride_frequency(seed):
    res = _foot(seed)
    speed = np.linalg.norm(res.v_w_mps, axis=1)
    speed_h = np.linalg.norm(res.v_w_mps[:, :2], axis=1)
    gyro_b = res.gyro_true_rps @ res.mount_r_bi.T
    legs = _walking_strides(res)
    still_all = []
    for seg, v, f_step in legs:
        still = speed[seg] < 0.15
        still_all.append(still)
        assert still.mean() >= 0.45, (v, still.mean())  # the foot stands during stance (~55 %)
        # the stride mean is the walking speed: exactly so horizontally (S has mean 1), a few %
        # more in 3-D from the clearance motion
        assert speed_h[seg].mean() == pytest.approx(v, rel=0.03), (v, speed_h[seg].mean())
        assert speed[seg].mean() == pytest.approx(v, rel=0.10), (v, speed[seg].mean())
        assert 2.0 <= speed[seg].max() / v <= 4.5, speed[seg].max() / v  # swing peak
        # stride frequency = half the step frequency, seen in the pitch rate (body y)
        f_stride = 1.0 / _period_s(gyro_b[seg, 1], res.rate_hz)
        assert 0.7 <= f_stride <= 1.15, f_stride
        assert f_stride == pytest.approx(0.5 * f_step, rel=0.05), (f_stride, f_step)
    assert np.concatenate(still_all).mean() >= 0.5


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_foot_imu_peaks_attitude_and_no_clipping(seed):
    res = _foot(seed)
    gyro_peak = np.linalg.norm(res.gyro_true_rps, axis=1).max()
    acc_peak = np.linalg.norm(res.acc_true_mps2, axis=1).max()
    assert 3.0 <= gyro_peak <= 12.0, gyro_peak
    assert 20.0 <= acc_peak <= 160.0, acc_peak
    prof = get_profile(res.profile)
    assert res.profile in FOOT_PROFILES
    assert prof.gyro.range >= np.radians(2000.0) - 1e-9 and prof.acc.range >= 16 * 9.80665 - 1e-9
    # clipping pins a reading at +-range: none in normal walking
    assert np.abs(res.gyro_rps).max() < prof.gyro.range and np.abs(res.acc_mps2).max() < prof.acc.range
    # foot pitch (ZYX, positive = toes down): toe-off plantarflexion, heel-strike dorsiflexion
    r_wb = res.r_wi @ res.mount_r_bi.T
    pitch = np.degrees(np.arcsin(np.clip(-r_wb[:, 2, 0], -1, 1)))
    assert 25.0 <= pitch.max() <= 60.0 and -32.0 <= pitch.min() <= -10.0, (pitch.max(), pitch.min())


def test_foot_strapdown_reproduces_trajectory():
    # 1 kHz resolves the swing and the heel-strike pulses: same bounds as the other carriers
    res = _foot(5, 25.0, rate_hz=1000.0)
    assert np.linalg.norm(res.p_w_m[20000] - res.p_w_m[10000]) > 5.0
    pos, vel, att = strapdown(res, 10000, 10.0)
    assert pos < 0.01 and vel < 0.003 and att < 0.005, (pos, vel, att)
    # at 200 Hz the test's second-order strapdown leaves coning/sculling error from the 5-10 rad/s
    # pitch swings (it shrinks as dt^2: ~1 cm at 500 Hz, ~2 mm at 1 kHz); seeds 1-5 give
    # 4-17 cm, 1-4 cm/s and 0.02-0.035 deg over 10 s
    for seed in (1, 5):
        res = _foot(seed, 40.0)
        pos, vel, att = strapdown(res, 3200, 10.0)
        assert pos < 0.3 and vel < 0.06 and att < 0.06, (seed, pos, vel, att)


def test_foot_static_start_is_still():
    seq = simulate_sequence("pedestrian", 30.0, seed=41, foot_prob=1.0)
    assert seq.init == "static" and "(foot)" in seq.notes and "foot_prob=1" in seq.source["conversion"]
    assert np.linalg.norm(seq.v_w_mps[:400], axis=1).max() < 0.1


def test_foot_prob_zero_changes_nothing(tmp_path):
    for seed in range(4):
        a = simulate("pedestrian", 30.0, seed=seed)
        b = simulate("pedestrian", 30.0, seed=seed, foot_prob=0.0)
        assert a.info["mode"] in ("handheld", "body-worn") and a.profile == b.profile
        for k in ("p_w_m", "v_w_mps", "r_wi", "acc_mps2", "gyro_rps", "mount_r_bi"):
            assert np.array_equal(getattr(a, k), getattr(b, k)), k
    s1 = simulate_sequence("pedestrian", 20.0, seed=7)
    s2 = simulate_sequence("pedestrian", 20.0, seed=7, foot_prob=0.0)
    assert np.array_equal(s1.acc_mps2, s2.acc_mps2) and s1.notes == s2.notes and s1.source == s2.source
    # as before the option existed: the committed evaluation sequence regenerates value for value
    from mosaic_export.data.convert_eval import main

    assert main(["--out", str(tmp_path), "--only", "sim_pedestrian_eval"]) == 0
    diff = sequence_difference(tmp_path / "sim_pedestrian_eval", EVAL_DIR / "sim_pedestrian_eval")
    assert diff is None, diff


def test_foot_deterministic_and_mixed():
    a, b, c = _foot(3, 30.0), _foot(3, 30.0), _foot(4, 30.0)
    assert np.array_equal(a.acc_mps2, b.acc_mps2) and np.array_equal(a.p_w_m, b.p_w_m)
    assert np.array_equal(a.gyro_rps, b.gyro_rps) and a.info["legs"] == b.info["legs"]
    assert not np.allclose(a.p_w_m, c.p_w_m)
    modes = [simulate("pedestrian", 10.0, seed=s, foot_prob=0.5).info["mode"] for s in range(40)]
    assert 10 <= modes.count("foot") <= 30 and set(modes) - {"foot"}  # both kinds occur
    with pytest.raises(DataError):
        simulate("vehicle", 10.0, seed=1, foot_prob=0.5)
    with pytest.raises(DataError):
        simulate("pedestrian", 10.0, seed=1, foot_prob=1.5)
    assert simulate("drone", 10.0, seed=1, foot_prob=0.0).info["mode"] == "flight"


@pytest.mark.parametrize("share", [0.35, 0.45, 0.53, 0.65])
def test_swing_bump_a_gives_the_share(share):
    y = np.linspace(-np.pi, np.pi, 200_001)
    b = _swing_bump(y, swing_bump_a(share))[0]
    assert np.mean(b > 0.05) == pytest.approx(share, abs=1e-4)
    with pytest.raises(DataError):
        swing_bump_a(0.9)


@pytest.mark.parametrize("share", [0.45, 0.6])
def test_foot_swing_share_sets_the_moving_part_of_the_stride(share):
    seed = 2
    base, res = _foot(seed), _foot(seed, foot_swing_share=(share, share))
    # one random number either way: the same walk (legs, start) with another swing profile
    assert res.info["legs"] == base.info["legs"]
    assert np.allclose(res.p_w_m[:400], base.p_w_m[:400], atol=1e-3)  # the still start, to a mm
    speed_h = np.linalg.norm(res.v_w_mps[:, :2], axis=1)
    shares = []
    for seg, v, _ in _walking_strides(res):
        # the stride mean is still the walking speed; the foot moves for the share asked for
        assert speed_h[seg].mean() == pytest.approx(v, rel=0.03), (v, speed_h[seg].mean())
        shares.append(np.mean(speed_h[seg] > 0.05 * speed_h[seg].max()))
    assert np.median(shares) == pytest.approx(share, abs=0.04), shares
    seq = simulate_sequence("pedestrian", 20.0, seed=seed, foot_prob=1.0, foot_swing_share=(share, 0.6))
    assert f"foot_swing_share=({share:g}, 0.6)" in seq.source["conversion"]


def test_foot_pivot_rolls_the_instep_over_toe_and_heel():
    seed = 2
    base, res = _foot(seed, 60.0), _foot(seed, 60.0, foot_pivot=True)
    assert res.info["legs"] == base.info["legs"]  # the draws come after all the others
    # the IMU state stays consistent: noise-free strapdown at 1 kHz reproduces it
    hi = _foot(5, 25.0, rate_hz=1000.0, foot_pivot=True)
    pos, vel, att = strapdown(hi, 10000, 10.0)
    assert pos < 0.01 and vel < 0.003 and att < 0.005, (pos, vel, att)
    # rolling over the toe lifts the instep before the swing: it moves vertically over more of each
    # stride, and rises with the toes-down pitch, while a flat foot still stands still
    r_wb = res.r_wi @ res.mount_r_bi.T
    pitch = np.arcsin(np.clip(-r_wb[:, 2, 0], -1, 1))
    for seg, v, _ in _walking_strides(res):
        vz_b, vz = np.abs(base.v_w_mps[seg, 2]), np.abs(res.v_w_mps[seg, 2])
        assert np.mean(vz > 0.02 * v) > np.mean(vz_b > 0.02 * v) + 0.15
        z = res.p_w_m[seg, 2] - base.p_w_m[seg, 2]  # the pivot's own lift
        up = pitch[seg] > np.radians(20.0)
        assert z[up].min() > 0.02, z[up].min()
        flat = np.abs(pitch[seg]) < np.radians(1.0)
        assert np.abs(z[flat]).max() < 0.01
        still = np.linalg.norm(res.v_w_mps[seg], axis=1) < 0.05
        assert still.mean() >= 0.2, still.mean()
    with pytest.raises(DataError):
        simulate("quadruped", 10.0, seed=1, foot_pivot=True)
    seq = simulate_sequence("pedestrian", 20.0, seed=seed, foot_prob=1.0, foot_pivot=True)
    assert "foot_pivot=True" in seq.source["conversion"]


def test_foot_swing_share_is_checked():
    for bad in [(0.5, 0.4), (0.2, 0.5), (0.5, 0.8)]:
        with pytest.raises(DataError):
            simulate("pedestrian", 10.0, seed=1, foot_prob=1.0, foot_swing_share=bad)
    with pytest.raises(DataError):
        simulate("drone", 10.0, seed=1, foot_swing_share=(0.4, 0.5))


# ------------------------------------------------------------------- device handled in place
def _handling(seed_from=0, duration_s=120.0, **kw):
    """The first seed from seed_from whose walker handles the device (half the walkers are hand-held)."""
    for seed in range(seed_from, seed_from + 20):
        res = simulate("pedestrian", duration_s, seed=seed, handling_prob=1.0, **kw)
        if res.info["mode"] == "handling" and any(d > 8.0 and s0 + d < duration_s
                                                  for s0, d in res.info["handling_stops"]):
            return res
    raise AssertionError("no handling walker among 20 seeds")


def test_handling_stops_move_the_device_in_place():
    res = _handling()
    t = res.t_s
    v_h = np.linalg.norm(res.v_w_mps[:, :2], axis=1)
    checked = 0
    for s0, dur in res.info["handling_stops"]:
        end = min(s0 + dur, t[-1])  # the last leg may run past the end
        if end - s0 < 8.0:
            continue
        checked += 1
        m = (t > s0 + 1.5) & (t < end - 1.5)  # inside the stop, past the smoothing of its edges
        # the device moves and turns by hand (a standing walker's device sways by millimetres)
        assert res.p_w_m[m].std(axis=0).max() > 0.02, res.p_w_m[m].std(axis=0)
        assert np.sqrt(np.mean(res.gyro_true_rps[m] ** 2)) > np.radians(10.0)
        assert np.sqrt(np.mean(v_h[m] ** 2)) > 0.05
        # ... but in place: bounded displacement, so a 2.5 s window's mean velocity stays small
        assert np.ptp(res.p_w_m[m], axis=0).max() < 2.5
        k = np.flatnonzero(m)
        means = [np.linalg.norm(res.v_w_mps[i:i + 500, :2].mean(axis=0)) for i in range(k[0], k[-1] - 500, 250)]
        assert means and np.median(means) < 0.35, means
    # the walker still walks between the stops
    assert checked >= 1 and np.percentile(v_h, 90) > 0.7


def test_handling_strapdown_reproduces_trajectory():
    res = _handling(duration_s=60.0, rate_hz=1000.0)
    s0, dur = max((sd for sd in res.info["handling_stops"] if sd[0] + sd[1] < 60.0), key=lambda sd: sd[1])
    k0 = int(round((s0 + 1.0) * res.rate_hz))
    seconds = min(10.0, dur - 2.0)
    assert np.linalg.norm(res.gyro_true_rps[k0:k0 + int(seconds * 1000)], axis=1).max() > 1.0  # it turns
    pos, vel, att = strapdown(res, k0, seconds)
    assert pos < 0.01 and vel < 0.003 and att < 0.005, (pos, vel, att)


def test_handling_prob_zero_and_body_worn_change_nothing():
    body_worn = 0
    for seed in range(8):
        a = simulate("pedestrian", 20.0, seed=seed)
        b = simulate("pedestrian", 20.0, seed=seed, handling_prob=0.0)
        assert np.array_equal(a.acc_mps2, b.acc_mps2) and np.array_equal(a.p_w_m, b.p_w_m)
        if a.info["mode"] == "body-worn":  # the option draws nothing for a body-worn device
            c = simulate("pedestrian", 20.0, seed=seed, handling_prob=1.0)
            assert c.info["mode"] == "body-worn" and np.array_equal(a.acc_mps2, c.acc_mps2)
            body_worn += 1
    assert body_worn >= 1
    seq = simulate_sequence("pedestrian", 20.0, seed=_handling().seed, handling_prob=1.0)
    assert "(handling)" in seq.notes and "handling_prob=1" in seq.source["conversion"]
    assert "handling_prob" not in simulate_sequence("pedestrian", 20.0, seed=1).source["conversion"]
    with pytest.raises(DataError, match="handling_prob"):
        simulate("pedestrian", 10.0, seed=1, handling_prob=1.5)
    with pytest.raises(DataError, match="pedestrian only"):
        simulate("vehicle", 10.0, seed=1, handling_prob=0.5)


# ------------------------------------------------------------------- vehicle ride models
@pytest.mark.parametrize("ride", ["road-profile", "road-profile-mount"])
def test_road_profile_ride_strapdown_reproduces_trajectory_at_1khz(ride):
    res = simulate("vehicle", 25.0, seed=5, rate_hz=1000.0, vehicle_ride=ride)
    assert np.linalg.norm(res.p_w_m[20000] - res.p_w_m[10000]) > 1.0
    pos, vel, att = strapdown(res, 10000, 10.0)
    assert pos < 0.01 and vel < 0.003 and att < 0.005, (pos, vel, att)


def test_road_profile_matches_its_iso_8608_class():
    # Welch estimate of the one-sided displacement PSD over distance, against Gd(n) = gd0 (n/n0)^-2
    from scipy.signal import welch

    from mosaic_export.data.sim import _ROAD_DS_M, ROAD_PSD_N0_CPM, _road_profile

    gd0 = 64e-6  # ISO 8608 class B
    _, z = _road_profile(np.random.default_rng(3), 20_000.0, gd0)
    n, pxx = welch(z, fs=1.0 / _ROAD_DS_M, nperseg=8192)
    for n_cpm in (0.1, 0.3, 0.6):
        i = int(np.argmin(np.abs(n - n_cpm)))
        band = slice(i - 3, i + 4)
        ratio = float(np.mean(pxx[band] / (gd0 * (ROAD_PSD_N0_CPM / n[band]) ** 2)))
        assert 0.7 < ratio < 1.3, (n_cpm, ratio)


def _bandpass(x, lo_hz, hi_hz, rate_hz=RATE_HZ):
    from scipy.signal import butter, sosfiltfilt

    return sosfiltfilt(butter(4, [lo_hz, hi_hz], btype="band", fs=rate_hz, output="sos"), x)


def test_road_profile_ride_keeps_the_trajectory_and_unties_amplitude_from_speed():
    # The same seed drives the same route; only the vibration differs. Under "speed-scaled" the
    # body's 0.5-3 Hz vertical vibration is a fixed function of speed, so at 12-20 m/s it has about
    # the same level in every car; over road sections of ISO classes A-C it spreads by a factor > 2.
    levels = {"speed-scaled": [], "road-profile": []}
    for seed in range(6):
        runs = {ride: simulate("vehicle", 600.0, seed=seed, vehicle_ride=ride, vibration=1.0)
                for ride in levels}
        a, b = runs["speed-scaled"], runs["road-profile"]
        np.testing.assert_allclose(np.linalg.norm(a.v_w_mps[:, :2], axis=1),
                                   np.linalg.norm(b.v_w_mps[:, :2], axis=1), atol=0.02)
        assert np.max(np.abs(a.p_w_m[:, :2] - b.p_w_m[:, :2])) < 1.0
        for ride, res in runs.items():
            speed = np.linalg.norm(res.v_w_mps, axis=1)
            m = (speed > 12.0) & (speed < 20.0)
            if m.sum() > 20 * RATE_HZ:
                levels[ride].append(float(np.sqrt(np.mean(_bandpass(res.a_w_mps2[:, 2], 0.5, 3.0)[m] ** 2))))
    assert len(levels["road-profile"]) >= 3
    spread = {ride: max(v) / min(v) for ride, v in levels.items()}
    assert spread["speed-scaled"] < 1.5 and spread["road-profile"] > 2.0, (spread, levels)


def test_mount_gain_scales_the_road_profile_ride_and_keeps_the_drive():
    # Same seed: the same drive, road and car as "road-profile", all vibration through one gain.
    from mosaic_export.data.sim import ROAD_MOUNT_GAIN_RANGE

    gains = []
    for seed in range(4):
        a = simulate("vehicle", 300.0, seed=seed, vehicle_ride="road-profile")
        b = simulate("vehicle", 300.0, seed=seed, vehicle_ride="road-profile-mount")
        # the vibration's vertical velocity, tilted by the road grade, reaches the horizontal
        np.testing.assert_allclose(a.v_w_mps[:, :2], b.v_w_mps[:, :2], atol=0.005)
        assert np.max(np.abs(a.p_w_m[:, :2] - b.p_w_m[:, :2])) < 0.05
        ratios = [float(np.sqrt(np.mean(_bandpass(b.a_w_mps2[:, 2], lo, hi) ** 2)
                                / np.mean(_bandpass(a.a_w_mps2[:, 2], lo, hi) ** 2)))
                  for lo, hi in ((0.5, 3.0), (5.0, 50.0))]
        assert abs(ratios[0] / ratios[1] - 1.0) < 0.05, ratios
        assert ROAD_MOUNT_GAIN_RANGE[0] * 0.95 < ratios[0] < ROAD_MOUNT_GAIN_RANGE[1] * 1.05, ratios
        gains.append(ratios[0])
    assert max(gains) / min(gains) > 1.3, gains  # drawn per drive, not one constant


def test_road_profile_ride_is_still_when_stopped_and_engine_frequency_is_a_sawtooth():
    from mosaic_export.data.sim import _engine_hz, _road_ride

    dt = 1.0 / RATE_HZ
    t = np.arange(int(20.0 * RATE_HZ)) * dt
    v = np.where(t < 5.0, 0.0, 10.0)  # parked, then rolling at 10 m/s (a step is enough here)
    heave, pitch, roll = _road_ride(np.random.default_rng(2), dt, v, np.zeros_like(v), 1.0)
    still, rolling = t < 4.0, t > 6.0  # 0.1 s smoothing reaches 0.8 s
    for rate in (heave[1], heave[2], pitch[1], roll[1]):
        assert np.max(np.abs(rate[still])) < 1e-12
        assert np.sqrt(np.mean(rate[rolling] ** 2)) > 1e-4
    f = _engine_hz(np.linspace(0.0, 35.0, 3501), np.random.default_rng(0))
    assert np.all(f >= 22.0) and np.all(f <= 90.0)
    assert np.sum(np.diff(f) < -5.0) >= 3  # drops at each upshift
    assert f[0] == f[10] and f[-1] > f[0]  # idle at a standstill


def test_vehicle_ride_arguments():
    with pytest.raises(DataError, match="unknown vehicle_ride"):
        simulate("vehicle", 10.0, seed=1, vehicle_ride="bumpy")
    with pytest.raises(DataError, match="vehicle only"):
        simulate("drone", 10.0, seed=1, vehicle_ride="road-profile")
    seq = simulate_sequence("vehicle", 10.0, seed=1, vehicle_ride="road-profile")
    assert "vehicle_ride='road-profile'" in seq.source["conversion"]
    assert "vehicle_ride" not in simulate_sequence("vehicle", 10.0, seed=1).source["conversion"]
