"""Multi-carrier trajectory and IMU simulator (vehicle, pedestrian, quadruped, drone).

Every carrier is described by smooth signals whose time derivatives are known exactly at the
sample times, so the ideal IMU is consistent with the trajectory by construction:
  - a "path" attitude R_p = Rz(psi) Ry(theta) Rx(phi) (ZYX Euler angles with their rates) and a
    velocity u(t) expressed in that path frame; world velocity v = R_p u, world acceleration
    a = R_p (u' + omega_p x u), position p = integral of v (trapezoid with the Hermite end
    correction dt^2/12 (a_k - a_k+1), fifth-order accurate);
  - a body attitude offset R_o (ZYX Euler angles: suspension, trunk sway, hand tilt, gait
    oscillation, vibration), R_b = R_p R_o, omega_b = R_o^T omega_p + omega_o;
  - specific force f_b = R_b^T (a - g) with g = [0, 0, -9.81] m/s^2, gyro = omega_b;
  - an IMU mounting rotation R_bi (IMU frame -> carrier body frame): the IMU reads
    f_i = R_bi^T f_b, omega_i = R_bi^T omega_b, and its attitude is R_b R_bi (the canonical body
    frame is the IMU frame).
Smooth signals are Gaussian-kernel sums f(t) = sum_j x_j g(t - t_j); their derivatives at the sample
times are the same sums with the kernel's analytic derivatives (`smooth`). Periodic motions (gait,
foot impacts, engine and rotor vibration) are harmonic series of a phase whose rate is a smooth
frequency signal (`_osc`). Everything is vectorised numpy; one hour of one carrier at 200 Hz takes
a few seconds.

Carriers (body frame x forward, y left, z up):
  vehicle    non-holonomic car: speed legs (stops, urban 6-16 m/s or highway 20-33 m/s, accel
             0.8-2.5 m/s^2, braking 1-3.5 m/s^2), curvature segments (straights, curves of radius
             40-600 m, intersection turns of radius 8-15 m) limited to 3.5 m/s^2 lateral
             acceleration, road grade and bank, suspension pitch/roll from longitudinal and
             lateral acceleration, body bounce, pitch and roll on the suspension (~1-2 Hz) and
             road heave (both speed-dependent), engine vibration (28-85 Hz). With
             `vehicle_ride="road-profile"` the ride comes instead from ISO 8608 road sections
             (classes A-C) under the front and rear wheels, a wheel non-uniformity once per
             revolution and an engine behind a six-speed gearbox (`_road_ride`, `_engine_hz`);
             "road-profile-mount" adds a per-drive mounting gain of 0.5-4 on all that vibration.
  pedestrian walking person with a hand-held device (tilted 20-60 deg, hand sway) or a body-worn
             one (waist/chest, upright, any yaw): speed 0.8-1.6 m/s with stops, step frequency
             1.5-2.2 Hz with vertical bounce, lateral sway at half the step frequency, heel-strike
             harmonics, trunk yaw/roll/pitch oscillation, turns of 20-180 deg, stair flights
             (+-0.2-0.35 m/s vertical). With `handling_prob` > 0 a hand-held walker may also stop
             and move the device by hand in place (mode "handling": slow 0.2-0.45 s and fast
             0.06-0.15 s band-limited displacement of 0.03-0.25 m RMS, turns of 10-45 deg RMS).
             With `foot_prob` > 0 the person instead wears the IMU on
             the shoe instep with that probability (`_foot`, mode "foot"; no stairs): the stride
             frequency is half the step frequency, the foot stands still ~55 % of each stride and
             swings at up to 3.3-3.8 times the walking speed (the stride mean is the walking
             speed), lifts 6-15 cm, pitches toes-down 30-55 deg around toe-off and toes-up 15-30 deg
             at heel strike (gyro peaks ~6-12 rad/s), turns mostly while swinging, and lands with a
             3-8 g heel-strike impact (a 0.5-3 mm Gaussian displacement dip, sigma 4-6 ms;
             accelerometer peaks ~60-130 m/s^2). Foot sequences draw their sensor profile among
             the +-2000 deg/s, >= +-16 g parts (`FOOT_PROFILES`) so normal walking is not clipped.
  quadruped  legged robot: stand, walk (0.2-0.6 m/s, 2-3 Hz) and trot (0.5-1.5 m/s, 2.5-4 Hz)
             gaits with body bounce, diagonal roll, pitch and sharp foot-impact harmonics, lateral
             stepping, turning in place (0.4-1.0 rad/s), motor vibration, gentle terrain slope.
  drone      multirotor: still on the ground with rotors idling, take-off, hover, cruise legs
             (1-8 m/s), aggressive legs (velocity steps up to 10 m/s, ~10 m/s^2), yaw changes,
             turbulence (a random path displacement), rotor vibration (60-95 Hz); attitude from the thrust direction
             (differential flatness: body z along a - g + k v with a linear rotor drag k, yaw free).
             Calm air by default; with `drone_wind_mps` a constant wind w, so the drag is k (v - w).
Sensor errors come from `sensor_model` profiles; `domain="shifted"` draws a different mounting
(arbitrary orientation) and the low-cost error profile, for building an unseen target domain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import oaconvolve
from scipy.spatial.transform import Rotation

from .. import CARRIERS
from .align import wxyz_from_rot
from .canonical import DT_NS, RATE_HZ, Sequence
from .errors import DataError
from .sensor_model import NOMINAL_PROFILES, PROFILES, SHIFTED_PROFILE, apply_errors, get_profile

GRAVITY_MPS2 = 9.81
G_W = np.array([0.0, 0.0, -GRAVITY_MPS2])
"""Gravity vector in the world frame (z up), m/s^2."""
DOMAINS = ("nominal", "shifted")
SIM_NAME_PREFIX = "sim_"
"""Every simulated sequence's name starts with this (sim_<carrier>_<seed>, sim_<carrier>_eval, ...);
no recording's name does, so a window's sequence name tells simulated from recorded data."""
SIM_LICENSE = "generated by this project (mosaic_export.data.sim); same license as the repository"


# ----------------------------------------------------------------------------- smooth signals
def _gauss_kernel(sigma_n: float, order: int) -> np.ndarray:
    r = max(1, int(math.ceil(8.0 * sigma_n)))  # exp(-32): truncation leaves no step at the ends
    k = np.arange(-r, r + 1, dtype=np.float64)
    s2 = sigma_n * sigma_n
    g = np.exp(-0.5 * k * k / s2)
    g /= g.sum()
    if order == 0:
        return g
    if order == 1:
        return -k / s2 * g
    if order == 2:
        return (k * k / (s2 * s2) - 1.0 / s2) * g
    if order == 3:
        return (-(k ** 3) / s2 ** 3 + 3.0 * k / (s2 * s2)) * g
    raise DataError(f"kernel derivative order {order} not supported")


def smooth(x: np.ndarray, sigma_s: float, dt: float, orders: tuple[int, ...] = (0, 1, 2)) -> list[np.ndarray]:
    """Gaussian-kernel smoothing of samples x (N,) or (N, k) and exact time derivatives.

    The smooth function is f(t) = sum_j x_j g(t - t_j) (x padded with its end values); the returned
    arrays are f and its derivatives (per second^order) at the sample times.
    """
    x = np.asarray(x, dtype=np.float64)
    sigma_n = max(sigma_s / dt, 0.5)
    out = []
    for order in orders:
        k = _gauss_kernel(sigma_n, order) / dt ** order
        r = (k.shape[0] - 1) // 2
        if x.ndim == 1:
            xp = np.pad(x, (r, r), mode="edge")
            out.append(oaconvolve(xp, k, mode="valid"))
        else:
            xp = np.pad(x, ((r, r), (0, 0)), mode="edge")
            out.append(oaconvolve(xp, k[:, None], mode="valid", axes=0))
    return out


def integrate(x: np.ndarray, x1: np.ndarray, dt: float, x0=0.0) -> np.ndarray:
    """Integral of x from the first sample, given its derivative x1 (Hermite-corrected trapezoid)."""
    inc = 0.5 * dt * (x[:-1] + x[1:]) + dt * dt / 12.0 * (x1[:-1] - x1[1:])
    out = np.empty_like(x)
    out[0] = x0
    out[1:] = x0 + np.cumsum(inc, axis=0)
    return out


def _osc(phi: np.ndarray, phi1: np.ndarray, phi2: np.ndarray, harmonics) -> tuple[np.ndarray, ...]:
    """x = sum a cos(k phi + c) over (k, a, c) and its first two time derivatives."""
    s0 = np.zeros_like(phi)
    s1 = np.zeros_like(phi)
    s2 = np.zeros_like(phi)
    for k, a, c in harmonics:
        arg = k * phi + c
        co, si = np.cos(arg), np.sin(arg)
        s0 += a * co
        s1 -= a * k * si
        s2 -= a * k * k * co
    return s0, s1 * phi1, s2 * phi1 * phi1 + s1 * phi2


def _modulate(g, g1, g2, x, x1, x2):
    """Product y = g x of two signals with their derivatives."""
    return g * x, g1 * x + g * x1, g2 * x + 2.0 * g1 * x1 + g * x2


def _phase(f: np.ndarray, f1: np.ndarray, dt: float, phase0: float) -> tuple[np.ndarray, ...]:
    """Phase (rad) of a frequency signal f (Hz): phi, phi' = 2 pi f, phi'' = 2 pi f'."""
    w, w1 = 2 * math.pi * f, 2 * math.pi * f1
    return integrate(w, w1, dt, phase0), w, w1


# ----------------------------------------------------------------------------- rotations
def euler_zyx_matrix(psi: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Rz(psi) Ry(theta) Rx(phi) for arrays of angles -> (N, 3, 3)."""
    cps, sps = np.cos(psi), np.sin(psi)
    cth, sth = np.cos(theta), np.sin(theta)
    cph, sph = np.cos(phi), np.sin(phi)
    r = np.empty(np.shape(psi) + (3, 3))
    r[..., 0, 0] = cps * cth
    r[..., 0, 1] = cps * sth * sph - sps * cph
    r[..., 0, 2] = cps * sth * cph + sps * sph
    r[..., 1, 0] = sps * cth
    r[..., 1, 1] = sps * sth * sph + cps * cph
    r[..., 1, 2] = sps * sth * cph - cps * sph
    r[..., 2, 0] = -sth
    r[..., 2, 1] = cth * sph
    r[..., 2, 2] = cth * cph
    return r


def euler_zyx_body_rates(theta, phi, psi1, theta1, phi1) -> np.ndarray:
    """Body angular rate (N, 3) of Rz(psi) Ry(theta) Rx(phi) from the Euler-angle rates."""
    cth, sth = np.cos(theta), np.sin(theta)
    cph, sph = np.cos(phi), np.sin(phi)
    return np.stack([
        phi1 - psi1 * sth,
        theta1 * cph + psi1 * sph * cth,
        -theta1 * sph + psi1 * cph * cth,
    ], axis=-1)


def _mat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("nij,njk->nik", a, b)


def _mat_vec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", a, v)


def _mat_t_vec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nji,nj->ni", a, v)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed rotation matrix."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _axis_aligned_rotations() -> list[np.ndarray]:
    """The 24 proper rotations that permute/flip the coordinate axes."""
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for i, (p, s) in enumerate(zip(perm, signs)):
                m[i, p] = -1.0 if s else 1.0
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


_AXIS_ROTS = _axis_aligned_rotations()


# ----------------------------------------------------------------------------- truth container
@dataclass
class Truth:
    """Noise-free carrier motion at the sample times (world frame z up, body x forward y left z up)."""

    t_s: np.ndarray
    p_w_m: np.ndarray
    v_w_mps: np.ndarray
    a_w_mps2: np.ndarray
    r_wb: np.ndarray
    w_b_rps: np.ndarray
    info: dict = field(default_factory=dict)


def _compose(dt, euler_p, euler_p1, u, u1, euler_o, euler_o1, p0=None, extra_disp=None) -> tuple:
    """Path frame + path-frame velocity + body offset -> (p, v, a, R_b, omega_b)."""
    psi, th, ph = euler_p
    psi1, th1, ph1 = euler_p1
    r_p = euler_zyx_matrix(psi, th, ph)
    w_p = euler_zyx_body_rates(th, ph, psi1, th1, ph1)
    v = _mat_vec(r_p, u)
    a = _mat_vec(r_p, u1 + np.cross(w_p, u))
    p = integrate(v, a, dt, np.zeros(3) if p0 is None else p0)
    if extra_disp is not None:
        d, d1, d2 = extra_disp
        p = p + d
        v = v + d1
        a = a + d2
    r_o = euler_zyx_matrix(*euler_o)
    w_o = euler_zyx_body_rates(euler_o[1], euler_o[2], *euler_o1)
    r_b = _mat_mul(r_p, r_o)
    w_b = _mat_t_vec(r_o, w_p) + w_o
    return p, v, a, r_b, w_b


def _segments(rng, total_s, choose):
    """Plans back-to-back legs until total_s: choose(rng, t) -> (duration_s, payload)."""
    legs, t = [], 0.0
    while t < total_s:
        dur, payload = choose(rng, t)
        dur = max(float(dur), 0.05)
        legs.append((t, dur, payload))
        t += dur
    return legs


def _piecewise(t: np.ndarray, knots_t: list[float], knots_v: list[float]) -> np.ndarray:
    return np.interp(t, np.asarray(knots_t), np.asarray(knots_v))


def _hold(t: np.ndarray, legs, key: str, default: float = 0.0) -> np.ndarray:
    """Piecewise-constant signal from legs' payload[key]."""
    out = np.full(t.shape, default)
    for start, dur, pay in legs:
        if key in pay:
            out[(t >= start) & (t < start + dur)] = pay[key]
    return out


def _noise(rng, n, dt, sigma_s, rms, orders=(0, 1, 2)):
    """Smoothed Gaussian noise and its exact derivatives; rms is the RMS of the order-0 value,
    either a number or an (n,) array (then the white noise is shaped sample by sample before
    smoothing). The white noise runs past both ends, so there are no edge effects."""
    sigma_n = max(sigma_s / dt, 0.5)
    k0 = _gauss_kernel(sigma_n, 0)
    r = (k0.shape[0] - 1) // 2
    amp = np.broadcast_to(np.asarray(rms, dtype=np.float64), (n,))
    w = rng.normal(0.0, 1.0, n + 2 * r) * np.pad(amp, (r, r), mode="edge")
    w /= math.sqrt(float(np.sum(k0 * k0)))
    return [oaconvolve(w, _gauss_kernel(sigma_n, o) / dt ** o, mode="valid") for o in orders]


# ----------------------------------------------------------------------------- vehicle ride
VEHICLE_RIDES = ("speed-scaled", "road-profile", "road-profile-mount")
"""Ride-vibration models of the simulated car (`simulate(vehicle_ride=...)`): "speed-scaled" sets the
amplitudes of road heave, body bounce, pitch and roll as fixed linear functions of the speed and the
engine frequency as 28 + 1.6 v Hz; "road-profile" drives the wheels over a random road surface and
lets the speed set the spectrum the way it does on a road (`_road_ride`); "road-profile-mount" is
the same drive and road seen through a mounting whose transmissibility differs from car to car
(`ROAD_MOUNT_GAIN_RANGE`), so the vibration's amplitude says even less about the speed."""

ROAD_PSD_N0_CPM = 0.1
"""Reference spatial frequency of the ISO 8608 road roughness classes, cycles/m."""
ROAD_PSD_RANGE_M3 = (8e-6, 256e-6)
"""Range of the displacement PSD at n0 drawn per road section (m^3 = m^2 per cycle/m): from the
middle of ISO 8608 class A (16e-6 is its geometric mean) to that of class C (256e-6)."""
ROAD_MOUNT_GAIN_RANGE = (0.5, 4.0)
"""Range (log-uniform, one draw per drive) of the gain between the body's ride and engine vibration
and what the IMU feels, in mode "road-profile-mount": from a module bolted to the body (0.5-1) to a
phone in a windshield holder, whose arm resonates in the wheel-hop band and amplifies it several
times. At 10-21 m/s comma2k19's phone reads 1.4-1.9x the vertical vibration of the median
"road-profile" car at 0.5-3 Hz (0.21-0.30 m/s^2 RMS) and 2.3-5x at 5-40 Hz (0.30-0.64 m/s^2)."""
_ROAD_DS_M = 0.05


def _road_profile(rng, s_end_m: float, gd0_m3: float) -> tuple[np.ndarray, np.ndarray]:
    """A road height profile (m) on a grid of distance (m) from -10 m to s_end_m + 10 m, with the
    ISO 8608 displacement PSD Gd(n) = gd0 (n / n0)^-2: a random walk in distance, whose one-sided
    PSD is 2 sigma^2 / (ds (2 pi n)^2), less its 30 m Gaussian trend (grade is modelled apart)
    and smoothed over 0.15 m (the tyre's contact patch)."""
    s = np.arange(-10.0, s_end_m + 10.0 + _ROAD_DS_M, _ROAD_DS_M)
    sigma = math.sqrt(gd0_m3 * ROAD_PSD_N0_CPM ** 2 * _ROAD_DS_M * (2 * math.pi) ** 2 / 2.0)
    z = np.cumsum(rng.normal(0.0, sigma, s.shape[0]))
    z = z - smooth(z, 30.0, _ROAD_DS_M, (0,))[0]
    return s, smooth(z, 0.15, _ROAD_DS_M, (0,))[0]


def _road_ride(rng, dt: float, v: np.ndarray, v1: np.ndarray, vib: float):
    """Body heave (m, with rates), pitch and roll (rad, with rates) of a car driven at speed v over
    random road sections (ISO 8608 classes A to C, one drawn per 0.3-3 km), wheelbase 2.5-3.0 m and
    track 1.5-1.65 m, plus a once-per-revolution wheel non-uniformity. The body follows the mean of
    its wheels through a ~1.3 Hz low-pass (the sprung mass on the suspension, gain 1-2) and a
    fraction 3-12 % of the wheels' motion up to ~13 Hz passes through (harshness, wheel hop). The
    rear wheels see the front wheels' road wheelbase / v later, so the speed shapes the spectrum
    and the heave/pitch relation; the road class, not the speed, sets the amplitude."""
    s = integrate(v, v1, dt)
    s_end = float(s[-1])
    # road sections: piecewise-constant roughness over distance
    cuts, gd = [0.0], []
    while cuts[-1] <= s_end + 20.0:
        gd.append(math.exp(rng.uniform(*np.log(ROAD_PSD_RANGE_M3))))
        cuts.append(cuts[-1] + rng.uniform(300.0, 3000.0))
    grid, zc = _road_profile(rng, s_end, 1.0)
    _, zd = _road_profile(rng, s_end, 0.25)  # left-right difference: a quarter of the PSD
    amp = np.sqrt(np.asarray(gd))[np.clip(np.searchsorted(np.asarray(cuts), grid, side="right") - 1, 0, len(gd) - 1)]
    zc, zd = vib * amp * zc, vib * amp * zd
    wheelbase, track = rng.uniform(2.5, 3.0), rng.uniform(1.5, 1.65)
    front, rear = np.interp(s, grid, zc), np.interp(s - wheelbase, grid, zc)
    diff = 0.5 * (np.interp(s, grid, zd) + np.interp(s - wheelbase, grid, zd))
    g_body, g_harsh = rng.uniform(1.0, 2.0), rng.uniform(0.03, 0.12)
    mean = 0.5 * (front + rear)
    hb = smooth(mean, 0.1, dt)
    hh = smooth(mean, 0.012, dt)
    # wheel non-uniformity: a constant transmitted displacement once (and twice) per revolution
    r_wheel = rng.uniform(0.29, 0.35)
    d_wheel = vib * rng.uniform(0.002e-3, 0.015e-3)  # m
    f_w = v / (2 * math.pi * r_wheel)
    pw, pw1, pw2 = _phase(f_w, v1 / (2 * math.pi * r_wheel), dt, rng.uniform(0, 2 * math.pi))
    wz = _osc(pw, pw1, pw2, [(1.0, d_wheel, 0.0), (2.0, 0.3 * d_wheel, rng.uniform(0, 6.3))])
    heave = tuple(g_body * b + g_harsh * h + w for b, h, w in zip(hb, hh, wz))
    pitch = smooth((rear - front) / wheelbase, 0.1, dt, (0, 1))  # nose down (+) when the front drops
    roll = smooth(2.0 * diff / track * g_body, 0.1, dt, (0, 1))
    return heave, pitch, roll


def _engine_hz(v_mps: np.ndarray, rng) -> np.ndarray:
    """Firing frequency (Hz) of an engine behind a six-speed gearbox: idle 22-30 Hz, gears a ratio
    1.25-1.5 apart, sixth gear giving 40-70 Hz at 30 m/s, and always the lowest gear that keeps it
    under the shift point (55-90 Hz); so the frequency is a sawtooth in speed whose scale differs
    from car to car."""
    idle = rng.uniform(22.0, 30.0)
    step = rng.uniform(1.25, 1.5)
    k_top = rng.uniform(40.0, 70.0) / 30.0  # Hz per m/s in sixth gear
    shift = rng.uniform(55.0, 90.0)
    ks = k_top * step ** np.arange(5, -1, -1)  # first .. sixth gear
    f = v_mps[:, None] * ks[None, :]
    ok = f <= shift
    gear = np.where(ok.any(axis=1), np.argmax(ok, axis=1), 5)
    return np.maximum(idle, f[np.arange(v_mps.shape[0]), gear])


# ----------------------------------------------------------------------------- vehicle
def _vehicle(n: int, dt: float, rng: np.random.Generator, static_s: float, vib: float,
             vehicle_ride: str = VEHICLE_RIDES[0]) -> Truth:
    t = np.arange(n) * dt
    total = n * dt
    highway = rng.random() < 0.4
    vmax = (20.0, 33.0) if highway else (6.0, 16.0)
    # speed legs: knots of a piecewise-linear command, accel/brake limited
    kt, kv = [0.0, static_s], [0.0, 0.0]
    tt, v = static_s, 0.0
    while tt < total:
        stop = v > 0 and rng.random() < (0.08 if highway else 0.25)
        target = 0.0 if stop else rng.uniform(*vmax)
        acc = rng.uniform(0.8, 2.5) if target > v else rng.uniform(1.0, 3.5)
        ramp = abs(target - v) / acc + 0.1
        hold = rng.uniform(3.0, 20.0) if target == 0 else rng.uniform(8.0, 60.0)
        tt += ramp
        kt.append(tt)
        kv.append(target)
        tt += hold
        kt.append(tt)
        kv.append(target)
        v = target
    v_cmd = _piecewise(t, kt, kv)
    moving = (v_cmd > 0.5).astype(float)
    v_cmd = np.maximum(v_cmd + moving * _noise(rng, n, dt, 3.0, 0.6, (0,))[0], 0.0)
    v, v1, v2 = smooth(v_cmd, 0.6, dt)

    # curvature legs -> yaw-rate command with a lateral-acceleration limit
    def curve(rng, _t):
        u = rng.random()
        if u < 0.45:
            return rng.uniform(5, 40), {"k": rng.normal(0.0, 1 / 3000)}
        if u < 0.85:
            return rng.uniform(4, 25), {"k": rng.choice([-1, 1]) / rng.uniform(40, 600)}
        return rng.uniform(2, 6), {"k": rng.choice([-1, 1]) / rng.uniform(8, 15)}

    kappa = _hold(t, _segments(rng, total, curve), "k")
    a_lat_max = 3.5
    kappa = np.clip(kappa, -a_lat_max / (v * v + 1.0), a_lat_max / (v * v + 1.0))
    r, r1, r2 = smooth(v * kappa, 0.5, dt)
    psi = integrate(r, r1, dt, rng.uniform(-math.pi, math.pi))
    th, th1 = _noise(rng, n, dt, 20.0, math.radians(1.2), (0, 1))   # road grade
    ph, ph1 = _noise(rng, n, dt, 10.0, math.radians(1.0), (0, 1))   # road bank

    road = vehicle_ride != VEHICLE_RIDES[0]  # both road-profile models
    if not road:
        # road heave (m) in the path frame, growing with speed
        heave_rms_acc = vib * (0.05 + 0.03 * v)  # m/s^2 of vertical acceleration
        k0 = _gauss_kernel(max(0.012 / dt, 0.5), 0)
        k2 = _gauss_kernel(max(0.012 / dt, 0.5), 2) / dt ** 2
        heave_rms = heave_rms_acc * math.sqrt(float(np.sum(k0 * k0)) / float(np.sum(k2 * k2)))
        hz, hz1, hz2 = _noise(rng, n, dt, 0.012, heave_rms)
    # engine vibration
    f_cmd = _engine_hz(v_cmd, rng) if road else np.clip(28.0 + 1.6 * v_cmd, 28.0, 85.0)
    f_eng, f_eng1 = smooth(f_cmd, 1.0, dt, (0, 1))
    pe, pe1, pe2 = _phase(f_eng, f_eng1, dt, rng.uniform(0, 2 * math.pi))
    a_eng = vib * rng.uniform(0.08, 0.3)  # m/s^2
    amp, amp1, amp2 = smooth(a_eng / (2 * math.pi * f_eng) ** 2, 1.0, dt)
    ez, ez1, ez2 = _modulate(amp, amp1, amp2, *_osc(pe, pe1, pe2, [(1.0, 1.0, 0.0), (2.0, 0.3, 1.0)]))
    if road:
        (_, hz1, hz2), (bp, bp1), (br, br1) = _road_ride(rng, dt, v, v1, vib)
        vz1, vz2 = hz1 + ez1, hz2 + ez2
    else:
        # body bounce on the suspension (~1-2 Hz), growing with speed: highway ride vibration of a
        # passenger car is a few tenths of m/s^2 RMS vertically (ISO 2631 ride-comfort surveys)
        bounce_rms_acc = vib * (0.03 + 0.012 * v)  # m/s^2
        sb = 0.1 / dt
        bounce_rms = bounce_rms_acc * math.sqrt(float(np.sum(_gauss_kernel(sb, 0) ** 2)) / float(np.sum((_gauss_kernel(sb, 2) / dt ** 2) ** 2)))
        bz, bz1, bz2 = _noise(rng, n, dt, 0.1, bounce_rms)
        vz1, vz2 = hz1 + ez1 + bz1, hz2 + ez2 + bz2
    u = np.zeros((n, 3))
    u1 = np.zeros((n, 3))
    u[:, 0], u1[:, 0] = v, v1
    u[:, 2], u1[:, 2] = vz1, vz2

    # suspension: dive/squat pitch and body roll; engine rocking
    k_pitch, k_roll = rng.uniform(0.004, 0.009), rng.uniform(0.006, 0.012)  # rad per m/s^2
    a_lat, a_lat1 = v * r, v1 * r + v * r1
    rock_amp = vib * rng.uniform(0.003, 0.015) / (2 * math.pi * 40.0)  # rad (rate amplitude / omega)
    rk, rk1, _ = _osc(pe, pe1, pe2, [(1.0, rock_amp, 0.5)])
    if not road:
        # body pitch and roll on the suspension over road unevenness (~1-2 Hz), growing with speed
        bp, bp1 = _noise(rng, n, dt, 0.1, vib * (0.0004 + 0.00008 * v), (0, 1))  # rad
        br, br1 = _noise(rng, n, dt, 0.1, vib * (0.0003 + 0.00005 * v), (0, 1))  # rad
    if vehicle_ride == "road-profile-mount":
        # drawn last, so the drive, road and car are those of "road-profile" with the same seed
        g = math.exp(rng.uniform(*np.log(ROAD_MOUNT_GAIN_RANGE)))
        u[:, 2], u1[:, 2] = g * vz1, g * vz2
        bp, bp1, br, br1, rk, rk1 = (g * x for x in (bp, bp1, br, br1, rk, rk1))
    o_th, o_th1 = -k_pitch * v1 + bp, -k_pitch * v2 + bp1
    o_ph, o_ph1 = k_roll * a_lat + rk + br, k_roll * a_lat1 + rk1 + br1
    zero = np.zeros(n)
    p, vw, aw, rb, wb = _compose(dt, (psi, th, ph), (r, th1, ph1), u, u1,
                                 (zero, o_th, o_ph), (zero, o_th1, o_ph1))
    return Truth(t, p, vw, aw, rb, wb, {"mode": "highway" if highway else "urban"})


# ----------------------------------------------------------------------------- pedestrian
def _step_hz(speed_mps: float, rng: np.random.Generator) -> float:
    """Step frequency of a walker (Hz): 1.5 at 0.8 m/s to 2.2 at 1.6 m/s, plus 0.05 Hz jitter."""
    return float(np.clip(1.5 + 0.7 * (speed_mps - 0.8) / 0.8, 1.5, 2.2) + rng.normal(0, 0.05))


def _walker_turn(rng: np.random.Generator, _t: float) -> tuple[float, dict]:
    """One leg of a walker's turn plan (for `_segments`): straight for 2-15 s, or a turn of
    20-180 deg at 0.8-2.0 rad/s either way; payload {"r": yaw rate rad/s}."""
    if rng.random() < 0.6:
        return rng.uniform(2.0, 15.0), {"r": 0.0}
    rate = rng.choice([-1, 1]) * rng.uniform(0.8, 2.0)
    return math.radians(rng.uniform(20, 180)) / abs(rate), {"r": rate}


def _pedestrian(n: int, dt: float, rng: np.random.Generator, static_s: float, vib: float,
                foot_prob: float = 0.0, handling_prob: float = 0.0,
                foot_swing_share: tuple[float, float] | None = None, foot_pivot: bool = False) -> Truth:
    # with foot_prob == 0 (handling_prob == 0) no extra number is drawn, so every earlier sequence is
    # unchanged
    if foot_prob > 0.0 and rng.random() < foot_prob:
        return _foot(n, dt, rng, static_s, vib, foot_swing_share, foot_pivot)
    t = np.arange(n) * dt
    total = n * dt
    handheld = rng.random() < 0.5
    handles = handheld and handling_prob > 0.0 and rng.random() < handling_prob

    def leg(rng, tt):
        if tt < static_s:
            return static_s, {"v": 0.0, "vz": 0.0, "walk": 0.0, "f": 1.8}
        u = rng.random()
        if handles and u < 0.3:
            # a stop during which the device is moved by hand (instead of the ordinary stops and
            # stairs below): slow and fast components, each at a strength drawn per stop (0: none)
            return rng.uniform(4.0, 30.0), {"v": 0.0, "vz": 0.0, "walk": 0.0, "f": 1.8,
                                             "hs": rng.uniform(0.0, 1.0), "hf": rng.uniform(0.0, 1.0)}
        if u < 0.15:
            return rng.uniform(1.5, 10.0), {"v": 0.0, "vz": 0.0, "walk": 0.0, "f": 1.8}
        if u < 0.27:
            up = rng.random() < 0.5
            return rng.uniform(5.0, 15.0), {"v": rng.uniform(0.35, 0.6),
                                             "vz": (1 if up else -1) * rng.uniform(0.2, 0.35),
                                             "walk": 1.0, "f": rng.uniform(1.5, 1.75)}
        vv = rng.uniform(0.8, 1.6)
        return rng.uniform(5.0, 40.0), {"v": vv, "vz": 0.0, "walk": 1.0,
                                        "f": _step_hz(vv, rng)}

    legs = _segments(rng, total, leg)
    v, v1, _ = smooth(_hold(t, legs, "v"), 0.5, dt)
    vz, vz1, _ = smooth(_hold(t, legs, "vz"), 0.5, dt)
    walk = _hold(t, legs, "walk")
    gg, gg1, gg2 = smooth(walk, 0.35, dt)
    f, f1 = smooth(_hold(t, legs, "f", 1.8), 1.0, dt, (0, 1))
    ph_s, ph_s1, ph_s2 = _phase(f, f1, dt, rng.uniform(0, 2 * math.pi))

    # turns: yaw-rate pulses, mostly while walking, plus slow wander
    r_cmd = _hold(t, _segments(rng, total, _walker_turn), "r") * np.maximum(walk, 0.3)
    r_cmd[t < static_s] = 0.0
    r, r1 = smooth(r_cmd + walk * _noise(rng, n, dt, 2.0, 0.05, (0,))[0], 0.25, dt, (0, 1))
    psi = integrate(r, r1, dt, rng.uniform(-math.pi, math.pi))

    # gait: velocity oscillation in the heading frame from displacement harmonics
    damp = 0.7 if handheld else 1.0  # the arm damps the trunk's bounce
    az = damp * rng.uniform(0.015, 0.028)
    harm_z = [(1.0, az, 0.0), (2.0, damp * 0.004, rng.uniform(0, 6.3)), (3.0, damp * 0.0012, rng.uniform(0, 6.3)),
              (4.0, damp * 0.0005, rng.uniform(0, 6.3))]
    dz = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, harm_z))
    dx = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, [(1.0, rng.uniform(0.008, 0.015), 1.2)]))
    dy = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, [(0.5, rng.uniform(0.015, 0.03), 0.3)]))
    u = np.stack([v + dx[1], dy[1], vz + dz[1]], axis=1)
    u1 = np.stack([v1 + dx[2], dy[2], vz1 + dz[2]], axis=1)

    # device attitude offset: static tilt + sway + gait-coupled trunk oscillation
    gain = 0.5 if handheld else 1.0
    yaw_o = _osc(ph_s, ph_s1, ph_s2, [(0.5, gain * math.radians(rng.uniform(2, 5)), 0.1)])
    roll_o = _osc(ph_s, ph_s1, ph_s2, [(0.5, gain * math.radians(rng.uniform(1.5, 3.0)), 1.7)])
    pitch_o = _osc(ph_s, ph_s1, ph_s2, [(1.0, gain * math.radians(rng.uniform(1.0, 2.0)), 2.5)])
    sway = 4.0 if handheld else 1.5
    calm = 0.15 + 0.85 * gg  # the device is held steadier while standing
    sw = [_noise(rng, n, dt, 1.5, math.radians(sway), (0, 1)) for _ in range(3)]
    sw = [(calm * x, gg1 * 0.85 * x + calm * x1) for x, x1 in sw]
    if handheld:
        tilt = (math.radians(rng.normal(0, 10)), math.radians(-rng.uniform(20, 60)), math.radians(rng.normal(0, 8)))
    else:
        tilt = (rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2]) + math.radians(rng.normal(0, 10)),
                math.radians(rng.normal(0, 6)), math.radians(rng.normal(0, 6)))
    eo = (tilt[0] + sw[0][0] + gg * yaw_o[0], tilt[1] + sw[1][0] + gg * pitch_o[0], tilt[2] + sw[2][0] + gg * roll_o[0])
    eo1 = (sw[0][1] + gg1 * yaw_o[0] + gg * yaw_o[1], sw[1][1] + gg1 * pitch_o[0] + gg * pitch_o[1],
           sw[2][1] + gg1 * roll_o[0] + gg * roll_o[1])
    zero = np.zeros(n)
    disp = None
    info = {"mode": "handling" if handles else "handheld" if handheld else "body-worn"}
    if handles:
        disp, (ho, ho1) = _handling(rng, n, dt, t, legs)
        eo = tuple(a + b for a, b in zip(eo, ho))
        eo1 = tuple(a + b for a, b in zip(eo1, ho1))
        # (start_s, duration_s) of the stops with the device moved by hand
        info["handling_stops"] = [(round(s0, 3), round(d, 3)) for s0, d, pay in legs if "hs" in pay]
    p, vw, aw, rb, wb = _compose(dt, (psi, zero, zero), (r, zero, zero), u, u1, eo, eo1, extra_disp=disp)
    return Truth(t, p, vw, aw, rb, wb, info)


HANDLING_SLOW = {"rms_m": (0.05, 0.25), "sigma_s": (0.2, 0.45)}
"""Slow hand motion of a device handled in place: per-axis displacement RMS (m) and Gaussian
smoothing (s) ranges; sigma 0.3 s puts the corner near 0.6 Hz and 0.2 m RMS gives ~0.5 m/s RMS,
the scale of the recorded slow translation trial (BROAD trial 10: 0.10-0.24 m position SD,
0.33-0.46 m/s velocity RMS per axis, a 0.53 Hz peak)."""
HANDLING_FAST = {"rms_m": (0.03, 0.12), "sigma_s": (0.06, 0.15)}
"""Fast hand motion (shaking, quick gestures): corner 1-3 Hz, 1-3 g RMS per axis at the extreme."""
HANDLING_ROT = {"rms_deg": (10.0, 45.0), "sigma_s": (0.15, 0.4)}
"""Hand rotation of the device on each Euler angle: RMS (deg) and smoothing (s) ranges, so rates
reach ~200 deg/s RMS."""


def _handling(rng: np.random.Generator, n: int, dt: float, t: np.ndarray, legs) -> tuple:
    """A standing walker moving a hand-held device: a world-frame displacement (m, with its first
    two derivatives) and Euler-angle offsets (rad, with rates) that are zero outside the stops whose
    payload has "hs" / "hf" (slow / fast strength, 0-1). Zero-mean band-limited noise, so the
    device comes back to where it is carried and a window's mean velocity stays small, as with a
    device handled in place (a phone shown or gestured with, a hand-held scanner)."""
    env_s = smooth(_hold(t, legs, "hs"), 0.3, dt, (0,))[0]
    env_f = smooth(_hold(t, legs, "hf"), 0.3, dt, (0,))[0]
    d = np.zeros((3, n, 3))  # (order, sample, axis)
    for env, band in ((env_s, HANDLING_SLOW), (env_f, HANDLING_FAST)):
        sigma = rng.uniform(*band["sigma_s"])
        for ax in range(3):
            d[:, :, ax] += np.stack(_noise(rng, n, dt, sigma, rng.uniform(*band["rms_m"]) * env))
    rot_env = np.maximum(env_s, env_f)
    sigma = rng.uniform(*HANDLING_ROT["sigma_s"])
    rot = [_noise(rng, n, dt, sigma, math.radians(rng.uniform(*HANDLING_ROT["rms_deg"])) * rot_env, (0, 1))
           for _ in range(3)]
    return (d[0], d[1], d[2]), (tuple(x for x, _ in rot), tuple(x1 for _, x1 in rot))


# ----------------------------------------------------------------------------- foot-mounted IMU
def _swing_bump(y: np.ndarray, a: float, power: int = 2) -> tuple[np.ndarray, ...]:
    """Periodic bump B = exp(-a (1 - cos y)^power) of a phase y (1 at y = 0) and its first two
    derivatives in y. power 1 is a von Mises bump; power 2 is flatter-topped with steeper flanks
    (a = 4-6: B < 0.05 for |y| > 0.5 pi)."""
    c, s = np.cos(y), np.sin(y)
    q = 1.0 - c
    if power == 1:
        b, h, h1 = np.exp(-a * q), -a * s, -a * c  # h = d ln(B) / dy, h1 = dh / dy
    elif power == 2:
        b, h, h1 = np.exp(-a * q * q), -2.0 * a * q * s, -2.0 * a * (s * s + q * c)
    else:
        raise DataError(f"swing bump power {power} not supported")
    return b, h * b, (h * h + h1) * b


def _skew_bump(y: np.ndarray, k: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Skewed von Mises bump V = exp(k (cos w - 1)), w = y + lam (1 - cos y) (|lam| < 1 keeps w
    monotonic; lam > 0 makes it rise slowly for y < 0 and fall fast for y > 0), and dV/dy."""
    w = y + lam * (1.0 - np.cos(y))
    v = np.exp(k * (np.cos(w) - 1.0))
    return v, -k * np.sin(w) * (1.0 + lam * np.sin(y)) * v


def _bump_mean(a: float) -> float:
    """Mean of `_swing_bump` over a period (periodic trapezoid: exact to rounding for a smooth bump)."""
    y = np.linspace(-math.pi, math.pi, 4096, endpoint=False)
    return float(np.mean(_swing_bump(y, a)[0]))


_FOOT_MIN_GYRO_RANGE = math.radians(2000.0)
_FOOT_MIN_ACC_RANGE = 16.0 * 9.80665
FOOT_PROFILES = tuple(p for p in NOMINAL_PROFILES if PROFILES[p].gyro.range >= _FOOT_MIN_GYRO_RANGE - 1e-9
                      and PROFILES[p].acc.range >= _FOOT_MIN_ACC_RANGE - 1e-9)
"""Nominal profiles a foot-mounted sequence draws from: ranges of at least +-2000 deg/s and +-16 g
(Bosch BMI088: +-2000 deg/s, +-24 g; TDK ICM-42688-P: +-2000 deg/s, +-16 g; see `sensor_model`)."""


FOOT_SWING_SHARE_LIMITS = (0.3, 0.7)
"""Accepted range of `foot_swing_share` values: the share of a stride during which the foot moves."""


def check_foot_swing_share(share) -> tuple[float, float]:
    """(lo, hi) as floats when lo <= hi within `FOOT_SWING_SHARE_LIMITS`, else a DataError."""
    lo, hi = (float(v) for v in share)
    if not FOOT_SWING_SHARE_LIMITS[0] <= lo <= hi <= FOOT_SWING_SHARE_LIMITS[1]:
        raise DataError(f"foot swing share must be LO,HI with LO <= HI within {FOOT_SWING_SHARE_LIMITS}, "
                        f"got {lo:g},{hi:g}")
    return lo, hi


def swing_bump_a(share: float) -> float:
    """Width parameter a of `_swing_bump` (power 2) whose bump exceeds 0.05 of its peak over `share`
    of the period: B > 0.05 where (1 - cos y)^2 < ln(20) / a, i.e. |y| < pi share. The default draw
    a in [4, 6] is a share of 0.41-0.46 (the foot still for 54-59 % of the stride)."""
    if not FOOT_SWING_SHARE_LIMITS[0] <= share <= FOOT_SWING_SHARE_LIMITS[1]:
        raise DataError(f"swing share {share} outside {FOOT_SWING_SHARE_LIMITS}")
    return math.log(20.0) / (1.0 - math.cos(math.pi * share)) ** 2


FOOT_PIVOT_TOE_M = (0.08, 0.14)
"""Range of the distance (m) from the toe joint back to an instep IMU, along the foot."""
FOOT_PIVOT_HEEL_M = (0.10, 0.16)
"""Range of the distance (m) from the heel's contact point forward to an instep IMU, along the foot."""
FOOT_IMU_HEIGHT_M = (0.04, 0.07)
"""Range of the height (m) of an instep IMU above the sole."""


def _pitch_about(theta: np.ndarray, rx: float, rz: float) -> tuple[np.ndarray, np.ndarray]:
    """Displacement (x forward, z up; m) of a point at (rx, rz) from a pivot on the sole when the
    foot pitches by theta (ZYX pitch, + = toes down) about that pivot instead of about the point."""
    c, sn = np.cos(theta), np.sin(theta)
    return rx * (c - 1.0) + rz * sn, -rx * sn + rz * (c - 1.0)


def _foot(n: int, dt: float, rng: np.random.Generator, static_s: float, vib: float,
          swing_share: tuple[float, float] | None = None, pivot: bool = False) -> Truth:
    """Walking person with the IMU on the shoe (body x along the foot, y left, z up).

    A stride phase x (stride frequency = half the step frequency) drives everything; x = 0 is mid
    swing, toe-off is near x = -0.4 pi and heel strike near x = +0.4 pi (swing ~40 % of the stride).
    Forward velocity along the path heading u_x = v S(x), S = B(x; a) / mean(B) (`_swing_bump`):
    mean 1 over a stride, ~0 in stance, peak 3.3-3.8 v in swing; the heading turns mostly while the
    foot swings (psi' = r (0.4 + 0.6 S)). Foot clearance (6-15 cm) and lateral swing are swing bumps of
    displacement in the heading frame. Pitch (skewed von Mises bumps, `_skew_bump`): heel-off and
    toe-off plantarflexion (+30..+55 deg, toes down, positive in ZYX), fast return in early swing,
    dorsiflexion (-15..-30 deg) at heel strike and back to flat within ~10 % of the stride; roll and
    yaw swings of 2-6 deg; a constant toe-out yaw of 3-12 deg. Left or right foot (mirrored roll,
    yaw and lateral swing). `swing_share` (lo, hi) draws the share of the stride the foot moves
    uniformly in [lo, hi] instead (`swing_bump_a`; the same one random number, so the rest of the
    walk is the same): a wider bump is a shorter stance and a lower swing peak. With `pivot` the foot
    turns about its toe joint at heel-off and toe-off and about its heel at heel strike, as a foot
    rolls over the ground, so an instep IMU (`FOOT_PIVOT_TOE_M`, `FOOT_PIVOT_HEEL_M`,
    `FOOT_IMU_HEIGHT_M`: three more draws after all the others) rises and moves with the pitch
    instead of turning in place. Heel strikes while walking add a narrow Gaussian displacement pulse
    (world frame: a 0.5-3 mm downward dip plus a smaller forward part, sigma 4-6 ms, 3-8 g peak
    acceleration at 1.2 m/s) centred on the nearest sample, through `smooth` so that position,
    velocity and acceleration stay exact. There is no vibration source: `vib` is ignored, as for
    the other pedestrian modes. Truth.info: mode "foot" and legs [(start_s, duration_s, speed_mps,
    step_hz)].
    """
    t = np.arange(n) * dt
    total = n * dt

    def leg(rng, tt):
        if tt < static_s:
            return static_s, {"v": 0.0, "walk": 0.0, "f": 1.8}
        if rng.random() < 0.15:
            return rng.uniform(1.5, 10.0), {"v": 0.0, "walk": 0.0, "f": 1.8}
        vv = rng.uniform(0.8, 1.6)
        return rng.uniform(5.0, 40.0), {"v": vv, "walk": 1.0,
                                        "f": _step_hz(vv, rng)}

    legs = _segments(rng, total, leg)
    v, v1, _ = smooth(_hold(t, legs, "v"), 0.35, dt)  # up to speed within a stride or two
    walk = _hold(t, legs, "walk")
    gg, gg1, gg2 = smooth(walk, 0.35, dt)
    f, f1 = smooth(_hold(t, legs, "f", 1.8), 1.0, dt, (0, 1))
    x, x1, x2 = _phase(0.5 * f, 0.5 * f1, dt, rng.uniform(0, 2 * math.pi))  # stride phase

    # forward velocity profile: stance ~0, swing bump, stride mean exactly 1
    a_s = rng.uniform(4.0, 6.0) if swing_share is None else swing_bump_a(rng.uniform(*swing_share))
    sb, sb1, _ = _swing_bump(x, a_s)
    norm = _bump_mean(a_s)
    s0, s1 = sb / norm, sb1 / norm * x1  # S and dS/dt

    # turns (yaw-rate pulses while walking, slow wander): the foot turns mostly while it swings,
    # partly pivoting on the ground
    r_cmd = _hold(t, _segments(rng, total, _walker_turn), "r") * walk
    r, r1 = smooth(r_cmd + walk * _noise(rng, n, dt, 2.0, 0.05, (0,))[0], 0.25, dt, (0, 1))
    psi_rate, psi_rate1 = r * (0.4 + 0.6 * s0), r1 * (0.4 + 0.6 * s0) + r * 0.6 * s1
    psi = integrate(psi_rate, psi_rate1, dt, rng.uniform(-math.pi, math.pi))

    # clearance (vertical) and lateral swing of the foot: displacement bumps in the heading frame
    side = rng.choice([-1.0, 1.0])  # +1 left foot, -1 right foot
    h_z = rng.uniform(0.06, 0.15)
    zb = _swing_bump(x + 0.1 * math.pi, rng.uniform(4.0, 6.0), power=1)  # peaks early in swing
    zb = (zb[0], zb[1] * x1, zb[2] * x1 * x1 + zb[1] * x2)
    dz = _modulate(gg, gg1, gg2, *(h_z * b for b in zb))
    w_y = side * rng.uniform(0.01, 0.03)
    yb = _swing_bump(x, rng.uniform(5.0, 8.0))
    yb = (yb[0], yb[1] * x1, yb[2] * x1 * x1 + yb[1] * x2)
    dy = _modulate(gg, gg1, gg2, *(w_y * b for b in yb))
    u = np.stack([v * s0, dy[1], dz[1]], axis=1)
    u1 = np.stack([v1 * s0 + v * s1, dy[2], dz[2]], axis=1)

    # heel-strike impacts: a narrow Gaussian displacement pulse at each heel strike while walking
    # (downward dip plus a smaller forward-backward part), peak acceleration ~ depth / sigma^2
    x_hs = 0.4 * math.pi
    cycle = np.floor((x - x_hs) / (2 * math.pi))
    hs = np.flatnonzero(np.diff(cycle) > 0) + 1
    hs = hs[gg[hs] > 0.05]
    sig = rng.uniform(0.004, 0.006)  # s; >= 0.8 sample at 200 Hz, so the samples stay consistent
    peak = rng.uniform(3.0, 8.0) * GRAVITY_MPS2  # m/s^2 at 1.2 m/s
    amp = peak * sig * sig * gg[hs] * np.clip(v[hs] / 1.2, 0.6, 1.25) * rng.uniform(0.85, 1.15, hs.size)
    fwd = rng.uniform(0.15, 0.35) * rng.uniform(0.8, 1.2, hs.size)
    imp = np.zeros((n, 3))
    imp[hs, 0] = amp * fwd * np.cos(psi[hs])
    imp[hs, 1] = amp * fwd * np.sin(psi[hs])
    imp[hs, 2] = -amp
    g0 = _gauss_kernel(max(sig / dt, 0.5), 0)
    imp /= g0[(g0.shape[0] - 1) // 2]  # the pulse at its sample equals amp exactly
    d = tuple(smooth(imp, sig, dt))

    # foot attitude: pitch events of the stride, small roll and yaw swings, toe-out
    a_to, a_hs = math.radians(rng.uniform(30.0, 55.0)), math.radians(rng.uniform(15.0, 30.0))
    to_v, to_v1 = _skew_bump(x + 0.37 * math.pi, rng.uniform(5.0, 7.0), 0.35)  # peak just after toe-off
    hs_v, hs_v1 = _skew_bump(x - 0.39 * math.pi, rng.uniform(8.0, 11.0), 0.4)  # peak at heel strike
    pitch = a_to * to_v - a_hs * hs_v
    pitch1 = (a_to * to_v1 - a_hs * hs_v1) * x1
    a_roll = side * math.radians(rng.uniform(2.0, 6.0))
    a_yaw = side * math.radians(rng.uniform(2.0, 6.0))
    ro_v, ro_v1 = _skew_bump(x + 0.1 * math.pi, 4.0, 0.0)
    yo_v, yo_v1 = _skew_bump(x - 0.1 * math.pi, 4.0, 0.0)
    toe_out = side * math.radians(rng.uniform(3.0, 12.0))
    if pivot:
        d_toe, d_heel, h_imu = (rng.uniform(*r) for r in (FOOT_PIVOT_TOE_M, FOOT_PIVOT_HEEL_M, FOOT_IMU_HEIGHT_M))
        tx, tz = _pitch_about(gg * a_to * to_v, -d_toe, h_imu)  # toes down about the toe joint
        hx, hz = _pitch_about(-gg * a_hs * hs_v, d_heel, h_imu)  # toes up about the heel
        piv = np.stack([(tx + hx) * np.cos(psi), (tx + hx) * np.sin(psi), tz + hz], axis=1)
        d = tuple(a + b for a, b in zip(d, smooth(piv, 0.005, dt)))
    eo = (toe_out + gg * a_yaw * yo_v, gg * pitch, gg * a_roll * ro_v)
    eo1 = (gg1 * a_yaw * yo_v + gg * a_yaw * yo_v1 * x1, gg1 * pitch + gg * pitch1,
           gg1 * a_roll * ro_v + gg * a_roll * ro_v1 * x1)
    zero = np.zeros(n)
    p, vw, aw, rb, wb = _compose(dt, (psi, zero, zero), (psi_rate, zero, zero), u, u1, eo, eo1, extra_disp=d)
    plan = [(round(s, 3), round(du, 3), round(pay["v"], 4), round(pay["f"], 4)) for s, du, pay in legs]
    return Truth(t, p, vw, aw, rb, wb, {"mode": "foot", "legs": plan})


# ----------------------------------------------------------------------------- quadruped
def _quadruped(n: int, dt: float, rng: np.random.Generator, static_s: float, vib: float) -> Truth:
    t = np.arange(n) * dt
    total = n * dt

    def leg(rng, tt):
        if tt < static_s:
            return static_s, {"vx": 0.0, "vy": 0.0, "r": 0.0, "gait": 0.0, "f": 2.5, "trot": 0.0}
        u = rng.random()
        if u < 0.1:
            return rng.uniform(1.5, 6.0), {"vx": 0.0, "vy": 0.0, "r": 0.0, "gait": 0.0, "f": 2.5, "trot": 0.0}
        if u < 0.25:  # turn in place, stepping
            return rng.uniform(2.0, 6.0), {"vx": 0.0, "vy": 0.0, "r": rng.choice([-1, 1]) * rng.uniform(0.4, 1.0),
                                           "gait": 1.0, "f": rng.uniform(2.2, 3.0), "trot": 1.0}
        trot = rng.random() < 0.6
        vx = rng.uniform(0.5, 1.5) if trot else rng.uniform(0.2, 0.6)
        vy = rng.normal(0, 0.08) + (rng.choice([-1, 1]) * rng.uniform(0.1, 0.3) if rng.random() < 0.15 else 0.0)
        rr = rng.normal(0, 0.15) if rng.random() < 0.6 else rng.choice([-1, 1]) * rng.uniform(0.2, 0.5)
        f = rng.uniform(2.5, 4.0) if trot else rng.uniform(2.0, 3.0)
        return rng.uniform(3.0, 20.0), {"vx": vx, "vy": vy, "r": rr, "gait": 1.0, "f": f, "trot": float(trot)}

    legs = _segments(rng, total, leg)
    vx, vx1, _ = smooth(_hold(t, legs, "vx"), 0.35, dt)
    vy, vy1, _ = smooth(_hold(t, legs, "vy"), 0.35, dt)
    r, r1 = smooth(_hold(t, legs, "r"), 0.3, dt, (0, 1))
    gg, gg1, gg2 = smooth(_hold(t, legs, "gait"), 0.25, dt)
    trot, _ = smooth(_hold(t, legs, "trot"), 0.5, dt, (0, 1))
    f, f1 = smooth(_hold(t, legs, "f", 2.5), 0.7, dt, (0, 1))
    ph_s, ph_s1, ph_s2 = _phase(f, f1, dt, rng.uniform(0, 2 * math.pi))
    psi = integrate(r, r1, dt, rng.uniform(-math.pi, math.pi))
    th, th1 = _noise(rng, n, dt, 8.0, math.radians(2.0), (0, 1))  # terrain slope under the robot

    # body bounce and foot impacts (displacement harmonics of the step phase)
    bounce = rng.uniform(0.006, 0.014)
    impact = rng.uniform(2.5, 6.0)  # m/s^2, acceleration amplitude of the k = 2 impact harmonic
    fm = float(np.mean(f))
    harm_z = [(1.0, bounce, 0.0)] + [(float(k), impact * math.exp(-(k - 2) / 3.0) / (2 * math.pi * k * fm) ** 2, 0.0)
                                      for k in range(2, 9)]
    dz = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, harm_z))
    dx = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, [(1.0, rng.uniform(0.003, 0.008), 0.8),
                                                          (2.0, 0.0008, 0.3)]))
    dy = _modulate(gg, gg1, gg2, *_osc(ph_s, ph_s1, ph_s2, [(0.5, rng.uniform(0.003, 0.008), 1.3)]))
    # motor vibration
    fv, fv1 = smooth(np.full(n, rng.uniform(50.0, 90.0)) + 5.0 * _noise(rng, n, dt, 5.0, 1.0, (0,))[0], 2.0, dt, (0, 1))
    pv, pv1, pv2 = _phase(fv, fv1, dt, 0.0)
    av = vib * rng.uniform(0.1, 0.4) / (2 * math.pi * float(np.mean(fv))) ** 2
    motor = _modulate(gg, gg1, gg2, *_osc(pv, pv1, pv2, [(1.0, av, 0.0)]))
    u = np.stack([vx + dx[1], vy + dy[1], dz[1] + motor[1]], axis=1)
    u1 = np.stack([vx1 + dx[2], vy1 + dy[2], dz[2] + motor[2]], axis=1)

    # body roll (diagonal support alternation), pitch and yaw wobble; impact pitch harmonics
    roll_amp = math.radians(rng.uniform(1.0, 3.0))
    roll_h = _osc(ph_s, ph_s1, ph_s2, [(0.5, roll_amp, 0.0), (1.5, 0.2 * roll_amp, 0.4)])
    pitch_h = _osc(ph_s, ph_s1, ph_s2, [(1.0, math.radians(rng.uniform(0.8, 2.0)), 1.0)]
                   + [(float(k), math.radians(0.05) / k, 0.2 * k) for k in range(2, 7)])
    yaw_h = _osc(ph_s, ph_s1, ph_s2, [(0.5, math.radians(rng.uniform(0.5, 1.5)), 2.0)])
    mix = 0.5 + 0.5 * trot
    eo = (gg * yaw_h[0], gg * pitch_h[0], gg * mix * roll_h[0])
    eo1 = (gg1 * yaw_h[0] + gg * yaw_h[1], gg1 * pitch_h[0] + gg * pitch_h[1],
           gg1 * mix * roll_h[0] + gg * mix * roll_h[1])
    zero = np.zeros(n)
    p, vw, aw, rb, wb = _compose(dt, (psi, th, zero), (r, th1, zero), u, u1, eo, eo1)
    return Truth(t, p, vw, aw, rb, wb, {"mode": "walk/trot"})


# ----------------------------------------------------------------------------- drone
def _drone(n: int, dt: float, rng: np.random.Generator, static_s: float, vib: float,
           wind_mps: float = 0.0) -> Truth:
    t = np.arange(n) * dt
    total = n * dt
    box = rng.uniform(15.0, 60.0)  # horizontal half-size of the flight area (m)
    z_max = rng.uniform(4.0, 25.0)
    v_cmd = np.zeros((n, 3))
    yaw_kt, yaw_kv = [0.0], [rng.uniform(-math.pi, math.pi)]
    pos = np.zeros(3)
    tt = static_s
    # take-off
    climb = rng.uniform(0.5, 1.5)
    h0 = rng.uniform(1.5, min(8.0, z_max))
    dur = h0 / climb
    v_cmd[(t >= tt) & (t < tt + dur), 2] = climb
    pos[2] = h0
    tt += dur
    while tt < total:
        u = rng.random()
        if u < 0.2:  # hover
            dur, vel = rng.uniform(2.0, 10.0), np.zeros(3)
        elif u < 0.75:  # cruise
            dur = rng.uniform(3.0, 15.0)
            sp = rng.uniform(1.0, 8.0)
            ang = rng.uniform(-math.pi, math.pi)
            vel = np.array([sp * math.cos(ang), sp * math.sin(ang), rng.uniform(-1.0, 1.0)])
        else:  # aggressive: short high-speed leg
            dur = rng.uniform(0.6, 2.5)
            sp = rng.uniform(4.0, 10.0)
            ang = rng.uniform(-math.pi, math.pi)
            vel = np.array([sp * math.cos(ang), sp * math.sin(ang), rng.uniform(-2.0, 2.0)])
        # keep inside the flight area and above 1 m
        end = pos + vel * dur
        for ax in (0, 1):
            if abs(end[ax]) > box:
                vel[ax] = -np.sign(pos[ax]) * abs(vel[ax]) if abs(pos[ax]) > 0.3 * box else -vel[ax]
        end = pos + vel * dur
        if end[2] < 1.0 or end[2] > z_max:
            vel[2] = (rng.uniform(1.0, z_max) - pos[2]) / dur
            vel[2] = float(np.clip(vel[2], -2.0, 2.0))
        sel = (t >= tt) & (t < tt + dur)
        v_cmd[sel] = vel
        pos = pos + vel * dur
        if rng.random() < 0.5 and tt > yaw_kt[-1]:
            yaw_kt += [tt, tt + rng.uniform(1.0, 4.0)]
            yaw_kv += [yaw_kv[-1], yaw_kv[-1] + rng.uniform(-math.pi, math.pi)]
        tt += dur
    flying, flying1 = smooth((t >= static_s).astype(float), 0.3, dt, (0, 1))
    v, a, j = smooth(v_cmd, 0.3, dt)
    # turbulence: a random displacement of the flown path (rms 0.05-0.25 m), so it adds velocity
    # and acceleration without drifting away from the plan
    turb_rms = rng.uniform(0.05, 0.25) * (t > static_s + 2.0)  # none while still on the ground
    turb = [np.stack(x, axis=1) for x in zip(*[_noise(rng, n, dt, 0.5, turb_rms, (1, 2, 3)) for _ in range(3)])]
    v, a, j = v + turb[0], a + turb[1], j + turb[2]
    yaw_kt.append(total + 1.0)
    yaw_kv.append(yaw_kv[-1])
    psi, psi1 = smooth(_piecewise(t, yaw_kt, yaw_kv), 0.5, dt, (0, 1))

    # rotor vibration as body displacement and attitude wobble (world frame)
    fr, fr1 = smooth(60.0 + 35.0 * np.clip(np.linalg.norm(a + [0, 0, GRAVITY_MPS2], axis=1) / 20.0, 0, 1)
                     + rng.normal(0, 2.0), 0.5, dt, (0, 1))
    pr, pr1, pr2 = _phase(fr, fr1, dt, 0.0)
    on, on1, on2 = smooth(0.4 + 0.6 * flying, 0.3, dt)
    a_vib = vib * rng.uniform(0.3, 1.5)
    fmean = float(np.mean(fr))
    disp = []
    for ax in range(3):
        h = [(1.0, a_vib / (2 * math.pi * fmean) ** 2 * (1.0 if ax == 2 else 0.5), rng.uniform(0, 6.3)),
             (2.0, 0.3 * a_vib / (4 * math.pi * fmean) ** 2, rng.uniform(0, 6.3))]
        disp.append(_modulate(on, on1, on2, *_osc(pr, pr1, pr2, h)))
    d = tuple(np.stack([disp[ax][i] for ax in range(3)], axis=1) for i in range(3))

    # attitude from the thrust direction (flatness), yaw free; the thrust also balances a linear
    # rotor drag k v, so the specific force has a small horizontal part opposing the velocity
    k_drag = rng.uniform(0.15, 0.45)  # 1/s
    tw = a - G_W + k_drag * v
    j = j + k_drag * a
    info = {"mode": "flight"}
    if wind_mps > 0.0:
        # a constant horizontal wind once airborne: the drag opposes the airspeed v - w, which is
        # all an IMU can see of it (drawn only with the option, so calm flights stay as they were)
        w_speed, w_dir = rng.uniform(0.0, wind_mps), rng.uniform(-math.pi, math.pi)
        w_xy = np.array([w_speed * math.cos(w_dir), w_speed * math.sin(w_dir), 0.0])
        tw = tw - k_drag * flying[:, None] * w_xy
        j = j - k_drag * flying1[:, None] * w_xy
        info["wind_mps"] = [round(float(x), 3) for x in w_xy[:2]]
    cps, sps = np.cos(psi), np.sin(psi)
    ay = cps * tw[:, 0] + sps * tw[:, 1]
    by = -sps * tw[:, 0] + cps * tw[:, 1]
    cy = tw[:, 2]
    ay1 = cps * j[:, 0] + sps * j[:, 1] + psi1 * by
    by1 = -sps * j[:, 0] + cps * j[:, 1] - psi1 * ay
    cy1 = j[:, 2]
    theta = np.arctan2(ay, cy)
    theta1 = (cy * ay1 - ay * cy1) / (ay * ay + cy * cy)
    h = np.sqrt(ay * ay + cy * cy)
    h1 = (ay * ay1 + cy * cy1) / h
    phi = np.arctan2(-by, h)
    phi1 = (-h * by1 + by * h1) / (by * by + h * h)
    w_amp = vib * rng.uniform(0.02, 0.08) / (2 * math.pi * fmean)
    wob = [_modulate(on, on1, on2, *_osc(pr, pr1, pr2, [(1.0, w_amp, c)])) for c in rng.uniform(0, 6.3, 3)]
    eo = (psi + wob[0][0] * 0.3, theta + wob[1][0], phi + wob[2][0])
    eo1 = (psi1 + wob[0][1] * 0.3, theta1 + wob[1][1], phi1 + wob[2][1])
    zero = np.zeros(n)
    p, vw, aw, rb, wb = _compose(dt, (zero, zero, zero), (zero, zero, zero), v, a, eo, eo1, extra_disp=d)
    return Truth(t, p, vw, aw, rb, wb, info)


_GENERATORS = {"vehicle": _vehicle, "pedestrian": _pedestrian, "quadruped": _quadruped, "drone": _drone}


# ----------------------------------------------------------------------------- public API
@dataclass
class SimResult:
    """A simulated sequence: truth of the IMU (attitude R_imu^W = R_b R_bi) and its readings."""

    carrier: str
    seed: int
    rate_hz: float
    t_s: np.ndarray
    p_w_m: np.ndarray
    v_w_mps: np.ndarray
    a_w_mps2: np.ndarray
    r_wi: np.ndarray
    acc_true_mps2: np.ndarray
    gyro_true_rps: np.ndarray
    acc_mps2: np.ndarray
    gyro_rps: np.ndarray
    mount_r_bi: np.ndarray
    profile: str
    domain: str
    info: dict

    @property
    def q_wxyz(self) -> np.ndarray:
        """Attitude of the IMU, R_imu^W, as (N, 4) quaternions (w, x, y, z)."""
        return wxyz_from_rot(Rotation.from_matrix(self.r_wi))


def draw_mounting(carrier: str, domain: str, rng: np.random.Generator) -> np.ndarray:
    """IMU-to-body rotation R_bi: nominal = an axis-aligned orientation with a few degrees of error:
    any of 24 for hand-held/body-worn devices; x forward for vehicles (z up, or z down as in a
    windscreen unit like comma2k19's) and legged robots (z up), where the IMU is installed along
    the carrier's calibrated axes so its heading in L0 carries the direction of travel; upright
    with any of 4 yaws for drones (a multirotor flies in any direction relative to its body).
    shifted = an arbitrary rotation."""
    if domain == "shifted":
        return random_rotation(rng)
    if carrier == "pedestrian":
        base = _AXIS_ROTS[int(rng.integers(len(_AXIS_ROTS)))]
    elif carrier in ("vehicle", "quadruped"):
        forward = [m for m in _AXIS_ROTS if m[0, 0] == 1.0 and (m[2, 2] == 1.0 or (carrier == "vehicle" and m[2, 2] == -1.0))]
        base = forward[int(rng.integers(len(forward)))]  # vehicle: z up or down; robot: z up
    else:
        ups = [m for m in _AXIS_ROTS if m[2, 2] == 1.0]  # z up, any of 4 yaws
        base = ups[int(rng.integers(len(ups)))]
    tilt = euler_zyx_matrix(*(np.radians(rng.normal(0.0, 2.0, 3))))
    return base @ tilt


def simulate(carrier: str, duration_s: float, seed: int, rate_hz: float = RATE_HZ, profile: str | None = None,
             domain: str = "nominal", static_s: float = 3.0, mount_r_bi: np.ndarray | None = None,
             vibration: float = 1.0, foot_prob: float = 0.0, vehicle_ride: str = VEHICLE_RIDES[0],
             drone_wind_mps: float = 0.0, handling_prob: float = 0.0,
             foot_swing_share: tuple[float, float] | None = None, foot_pivot: bool = False) -> SimResult:
    """Simulates one sequence of a carrier. Deterministic for a given argument set.

    profile: a `sensor_model.PROFILES` name (default: drawn among the nominal ones, or the low-cost
    one for domain='shifted'); static_s: seconds standing still at the start (0: starts moving);
    vibration: scale of the engine/road/motor/rotor vibration (0 turns it off); foot_prob
    (pedestrian only, 0..1; a nonzero value for another carrier is a DataError): probability that
    the pedestrian carries a foot-mounted IMU instead of a hand-held/body-worn one. 0 draws no extra
    random number, so sequences are the same as without the option. A foot-mounted sequence whose
    profile is not given draws among the nominal profiles with +-2000 deg/s and >= +-16 g
    (`FOOT_PROFILES`), since a foot's gyro peaks exceed the MTi-30's +-450 deg/s.
    vehicle_ride (vehicle only; another carrier must leave the default): one of `VEHICLE_RIDES`.
    Each draws the same trajectory for a seed; only the vibration differs.
    drone_wind_mps (drone only, >= 0): the flight has a constant horizontal wind of a speed drawn
    in [0, drone_wind_mps] m/s and any direction, which its rotor drag opposes (f = -k (v - w));
    0 draws nothing, so flights are as without the option. The same seed flies the same path.
    handling_prob (pedestrian only, 0..1): probability that a hand-held walker also handles the device
    in place (mode "handling"): 30 % of its legs are 4-30 s stops during which the device is moved
    and turned by hand (`_handling`), in place of its ordinary stops and stair flights. 0 draws
    nothing, so sequences are as without the option.
    foot_swing_share (pedestrian only; None: the default draw): (lo, hi) range of the share of a
    stride during which a foot-mounted IMU's foot moves (`_foot`, `swing_bump_a`). foot_pivot
    (pedestrian only): the foot rolls about its toe and heel (`_foot`, `pivot`).
    """
    if carrier not in CARRIERS:
        raise DataError(f"unknown carrier {carrier!r}; expected one of {CARRIERS}")
    if domain not in DOMAINS:
        raise DataError(f"unknown domain {domain!r}; expected one of {DOMAINS}")
    if not (duration_s > 0 and rate_hz > 0) or duration_s * rate_hz < 10:
        raise DataError(f"duration_s {duration_s} and rate_hz {rate_hz} give too few samples")
    if static_s < 0:
        raise DataError("static_s must be >= 0")
    if not 0.0 <= foot_prob <= 1.0:
        raise DataError(f"foot_prob must be within [0, 1], got {foot_prob}")
    if foot_prob > 0.0 and carrier != "pedestrian":
        raise DataError(f"foot_prob applies to the pedestrian only, not {carrier!r}")
    if not 0.0 <= handling_prob <= 1.0:
        raise DataError(f"handling_prob must be within [0, 1], got {handling_prob}")
    if handling_prob > 0.0 and carrier != "pedestrian":
        raise DataError(f"handling_prob applies to the pedestrian only, not {carrier!r}")
    if vehicle_ride not in VEHICLE_RIDES:
        raise DataError(f"unknown vehicle_ride {vehicle_ride!r}; expected one of {VEHICLE_RIDES}")
    if vehicle_ride != VEHICLE_RIDES[0] and carrier != "vehicle":
        raise DataError(f"vehicle_ride applies to the vehicle only, not {carrier!r}")
    if not (math.isfinite(drone_wind_mps) and drone_wind_mps >= 0.0):
        raise DataError(f"drone_wind_mps must be >= 0, got {drone_wind_mps}")
    if drone_wind_mps > 0.0 and carrier != "drone":
        raise DataError(f"drone_wind_mps applies to the drone only, not {carrier!r}")
    if foot_swing_share is not None:
        if carrier != "pedestrian":
            raise DataError(f"foot_swing_share applies to the pedestrian only, not {carrier!r}")
        foot_swing_share = check_foot_swing_share(foot_swing_share)
    if foot_pivot and carrier != "pedestrian":
        raise DataError(f"foot_pivot applies to the pedestrian only, not {carrier!r}")
    ss = np.random.SeedSequence([int(seed), CARRIERS.index(carrier)])
    r_traj, r_mount, r_sensor = (np.random.default_rng(s) for s in ss.spawn(3))
    n = int(round(duration_s * rate_hz)) + 1
    dt = 1.0 / rate_hz
    kw = {"foot_prob": float(foot_prob), "handling_prob": float(handling_prob)} if carrier == "pedestrian" else {}
    if foot_swing_share is not None:
        kw["foot_swing_share"] = foot_swing_share
    if foot_pivot:
        kw["foot_pivot"] = True
    if carrier == "vehicle":
        kw["vehicle_ride"] = vehicle_ride
    if drone_wind_mps > 0.0:
        kw["wind_mps"] = float(drone_wind_mps)
    truth = _GENERATORS[carrier](n, dt, r_traj, static_s, float(vibration), **kw)
    if profile is None:
        choices = FOOT_PROFILES if truth.info.get("mode") == "foot" else NOMINAL_PROFILES
        profile = SHIFTED_PROFILE if domain == "shifted" else choices[int(r_sensor.integers(len(choices)))]
    prof = get_profile(profile)
    r_bi = draw_mounting(carrier, domain, r_mount) if mount_r_bi is None else np.asarray(mount_r_bi, dtype=np.float64)
    if r_bi.shape != (3, 3) or not np.allclose(r_bi @ r_bi.T, np.eye(3), atol=1e-9) or np.linalg.det(r_bi) < 0:
        raise DataError("mount_r_bi must be a proper 3x3 rotation")
    f_b = _mat_t_vec(truth.r_wb, truth.a_w_mps2 - G_W)
    f_i = f_b @ r_bi          # R_bi^T f_b, row-wise
    w_i = truth.w_b_rps @ r_bi
    r_wi = truth.r_wb @ r_bi
    acc, gyr, real = apply_errors(f_i, w_i, prof, rate_hz, r_sensor)
    info = dict(truth.info)
    info["sensor_realisation"] = real
    return SimResult(carrier, int(seed), float(rate_hz), truth.t_s, truth.p_w_m, truth.v_w_mps, truth.a_w_mps2,
                     r_wi, f_i, w_i, acc, gyr, r_bi, profile, domain, info)


def simulate_sequence(carrier: str, duration_s: float, seed: int, name: str | None = None,
                      profile: str | None = None, domain: str = "nominal", static_s: float = 3.0,
                      foot_prob: float = 0.0, vehicle_ride: str = VEHICLE_RIDES[0],
                      drone_wind_mps: float = 0.0, handling_prob: float = 0.0,
                      foot_swing_share: tuple[float, float] | None = None, foot_pivot: bool = False) -> Sequence:
    """simulate() at 200 Hz packed as a canonical Sequence (init 'static' when static_s >= 1 s)."""
    res = simulate(carrier, duration_s, seed, RATE_HZ, profile, domain, static_s, foot_prob=foot_prob,
                   vehicle_ride=vehicle_ride, drone_wind_mps=drone_wind_mps, handling_prob=handling_prob,
                   foot_swing_share=foot_swing_share, foot_pivot=foot_pivot)
    # options at their defaults are left out of the conversion note: earlier sources unchanged
    fp = f", foot_prob={foot_prob:g}" if foot_prob else ""
    if handling_prob:
        fp += f", handling_prob={handling_prob:g}"
    if vehicle_ride != VEHICLE_RIDES[0]:
        fp += f", vehicle_ride={vehicle_ride!r}"
    if drone_wind_mps:
        fp += f", drone_wind_mps={drone_wind_mps:g}"
    if foot_swing_share is not None:
        fp += f", foot_swing_share=({foot_swing_share[0]:g}, {foot_swing_share[1]:g})"
    if foot_pivot:
        fp += ", foot_pivot=True"
    name = name or f"{SIM_NAME_PREFIX}{carrier}_{seed}"
    m = res.mount_r_bi
    return Sequence(
        name=name,
        carrier=carrier,
        t_ns=np.arange(res.t_s.shape[0], dtype=np.int64) * DT_NS,
        acc_mps2=res.acc_mps2,
        gyro_rps=res.gyro_rps,
        p_w_m=res.p_w_m,
        q_wxyz=res.q_wxyz,
        v_w_mps=res.v_w_mps,
        init="static" if static_s >= 1.0 else "reference",
        source={
            "dataset": "MosaicIMU multi-carrier simulator (mosaic_export.data.sim)",
            "files": [],
            "license": SIM_LICENSE,
            "conversion": (f"simulate_sequence(carrier={carrier!r}, duration_s={duration_s:g}, seed={seed}, "
                           f"profile={res.profile!r}, domain={domain!r}, static_s={static_s:g}{fp}); generated "
                           f"directly at 200 Hz."),
        },
        notes=(f"Simulated {carrier} ({res.info.get('mode', '')}), IMU error profile {res.profile} "
               f"({get_profile(res.profile).part}), mounting R_bi rows "
               f"{np.round(m, 3).tolist()}; starts with {static_s:g} s standing still."
               + (f" Wind {res.info['wind_mps']} m/s (world x, y) once airborne." if "wind_mps" in res.info else "")),
    )
