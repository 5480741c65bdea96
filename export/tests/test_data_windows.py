"""Training windows: shapes, L0 labels, trajectory splits with margins (no sample shared between train
and validation), carrier re-weighting, and the build_windows command end to end."""

import json

import numpy as np
import pytest

from mosaic_export import CARRIERS
from mosaic_export.data.build_windows import build, foot_mounted, main, sim_plan
from mosaic_export.data.canonical import DT_NS
from mosaic_export.data.convert_eval import EVAL_SIM_SEEDS
from mosaic_export.data.errors import DataError
from mosaic_export.data.sim import simulate_sequence
from mosaic_export.data.windows import (
    STRIDE, WINDOW, Segment, WindowCollector, carrier_weights, make_windows, split_segments, window_starts,
)
from mosaic_export.frames import quat_to_rotmat, rot_z, yaw_of


def test_split_fractions_and_margins():
    n = 100_000
    t = DT_NS * np.arange(n, dtype=np.int64)
    segs = split_segments(t)
    # split instants: 5 % and 85 % of the span -> samples 5000 and 85000 (first at or after)
    assert segs == [Segment("val", 0, 5000 - WINDOW), Segment("train", 5000 + WINDOW, 85000 - WINDOW),
                    Segment("val", 85000 + WINDOW, n)]
    # margins: every split point has a gap of 2 * WINDOW samples around it
    assert segs[1].start - segs[0].stop == 2 * WINDOW
    assert segs[2].start - segs[1].stop == 2 * WINDOW
    # a short trajectory loses its head validation segment but keeps the rest
    short = split_segments(t[:7000])
    assert [s.split for s in short] == ["train", "val"]
    with pytest.raises(DataError):
        split_segments(t, val_head=0.6, val_tail=0.5)


def test_shared_span_splits_all_imus_of_a_trajectory_at_the_same_instants():
    t1 = DT_NS * np.arange(20_000, dtype=np.int64)
    t2 = t1[37:] + 3_000_000  # another IMU of the same flight, starting a little later
    span = (int(t1[0]), int(t1[-1]))
    s1 = split_segments(t1, span)
    s2 = split_segments(t2, span)
    assert [a.split for a in s1] == [b.split for b in s2] == ["val", "train", "val"]
    for k in (0, 1):  # the split instants (ends of head val and train) agree within a sample
        assert abs(int(t1[s1[k].stop - 1]) - int(t2[s2[k].stop - 1])) <= DT_NS
    for k in (1, 2):
        assert abs(int(t1[s1[k].start]) - int(t2[s2[k].start])) <= DT_NS
    own = split_segments(t2)  # without the shared span the second IMU would split elsewhere
    assert abs(int(t2[own[1].start]) - int(t1[s1[1].start])) > DT_NS


def test_windows_inside_segments_never_share_samples():
    n = 60_000
    t = DT_NS * np.arange(n, dtype=np.int64)
    used = {"train": np.zeros(n, bool), "val": np.zeros(n, bool)}
    count = {"train": 0, "val": 0}
    for seg in split_segments(t):
        for s in window_starts(seg):
            assert seg.start <= s and s + WINDOW <= seg.stop  # never crosses a boundary
            used[seg.split][s:s + WINDOW] = True
            count[seg.split] += 1
    assert not np.any(used["train"] & used["val"])
    tr = np.flatnonzero(used["train"])
    va = np.flatnonzero(used["val"])
    pos = np.clip(np.searchsorted(tr, va), 1, tr.size - 1)
    nearest = np.minimum(np.abs(tr[pos] - va), np.abs(tr[pos - 1] - va))
    assert nearest.min() > 2 * WINDOW  # at least the two margins apart
    assert count["train"] == (int(0.85 * n) - WINDOW - (int(0.05 * n) + WINDOW) - WINDOW) // STRIDE + 1


def test_window_labels_are_in_l0():
    seq = simulate_sequence("vehicle", 60.0, seed=3)
    starts = np.array([1000, 5000, 9000])
    x, v = make_windows(seq, starts)
    assert x.shape == (3, WINDOW, 9) and v.shape == (3, WINDOW, 3)
    assert x.dtype == np.float32 and v.dtype == np.float32
    r = quat_to_rotmat(seq.q_wxyz)
    for i, s in enumerate(starts):
        r_l0 = rot_z(yaw_of(r[s])).T
        expect_v = seq.v_w_mps[s:s + WINDOW] @ r_l0.T
        assert np.allclose(v[i], expect_v, atol=1e-4)
        expect_acc = np.einsum("ij,tjk,tk->ti", r_l0, r[s:s + WINDOW], seq.acc_mps2[s:s + WINDOW])
        assert np.allclose(x[i, :, :3], expect_acc, atol=1e-4)
        # up_imu: world z in the body frame (third row of R_B^W), from the same attitude
        assert np.array_equal(x[i, :, 6:9], r[s:s + WINDOW, 2, :].astype(np.float32))
        # the first sample of each window has zero heading in L0 and gravity on +z
        assert abs(yaw_of(r_l0 @ r[s])) < 1e-9
        assert x[i, :, 2].mean() == pytest.approx(9.81, abs=1.0)
        # the car drives along its heading: L0 velocity starts along +x (body x = forward, yaw 0)
    with pytest.raises(DataError):
        make_windows(seq, np.array([seq.n - 10]))


def test_carrier_weights_equalise_carriers():
    car = np.array([0] * 600 + [1] * 100 + [2] * 300 + [3] * 50)
    w = carrier_weights(car)
    totals = [w[car == c].sum() for c in range(4)]
    assert np.allclose(totals, car.size / 4)
    assert w.mean() == pytest.approx(1.0)
    assert w.dtype == np.float32
    w3 = carrier_weights(np.array([0, 0, 2]))
    assert np.allclose([w3[:2].sum(), w3[2]], [1.5, 1.5])


def test_collector_keeps_carriers_and_names():
    coll = WindowCollector()
    for c, seed in zip(CARRIERS, range(4)):
        counts = coll.add(simulate_sequence(c, 30.0 + 10 * seed, seed=100 + seed, name=f"s_{c}"))
        assert counts["train"] > 0
    tr = coll.finish("train")
    assert tr.imu_l0.shape == (tr.n, WINDOW, 9) and tr.vel_l0.shape == (tr.n, WINDOW, 3)
    assert WindowCollector().finish("val").imu_l0.shape == (0, WINDOW, 9)
    assert set(tr.seq) == {f"s_{c}" for c in CARRIERS}
    for i, c in enumerate(CARRIERS):
        assert set(tr.seq[tr.carrier == i]) == {f"s_{c}"}
    assert np.allclose([tr.weight[tr.carrier == i].sum() for i in range(4)], tr.n / 4, rtol=1e-5)


def test_sim_plan_seeds_avoid_evaluation():
    plan = sim_plan(0.5, 10.0, seed=1)
    assert len(plan) == 4 * 3 and {p[0] for p in plan} == set(CARRIERS)
    assert all(p[2] == 600.0 for p in plan)
    assert len({p[1] for p in plan}) == len(plan)
    assert not {p[1] for p in plan} & set(EVAL_SIM_SEEDS.values())
    with pytest.raises(DataError):
        sim_plan(1.0, 10.0, seed=EVAL_SIM_SEEDS["vehicle"] - 1000 * CARRIERS.index("vehicle"))


def test_build_windows_end_to_end(tmp_path):
    summary = build(tmp_path, sim_hours=3.0 / 60, trajectory_min=3.0, use_real=False, data_root=None,
                    seed=77, log=lambda *_: None)
    for split in ("train", "val"):
        with np.load(tmp_path / f"{split}.npz") as z:
            n = z["carrier"].shape[0]
            assert n == summary[split]["windows"] > 0
            assert z["imu_l0"].shape == (n, 500, 9) and z["imu_l0"].dtype == np.float32
            assert np.allclose(np.linalg.norm(z["imu_l0"][..., 6:9], axis=-1), 1.0, atol=1e-6)
            assert z["vel_l0"].shape == (n, 500, 3) and z["vel_l0"].dtype == np.float32
            assert z["carrier"].dtype == np.int64 and z["weight"].dtype == np.float32
            assert z["seq"].shape == (n,) and z["seq"].dtype.kind == "U"
            assert set(np.unique(z["carrier"])) == {0, 1, 2, 3}
            assert np.isfinite(z["imu_l0"]).all() and np.isfinite(z["vel_l0"]).all()
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["train"]["per_carrier"]["quadruped"]["by_source"] == {"sim": on_disk["train"]["per_carrier"]["quadruped"]["windows"]}
    assert on_disk["hours"]["drone"]["sim"] == pytest.approx(0.05, abs=1e-3)
    with np.load(tmp_path / "train.npz") as tr, np.load(tmp_path / "val.npz") as va:
        # no raw sample of a trajectory is in both a train and a validation window
        for name in set(tr["seq"]):
            a = tr["start"][tr["seq"] == name]
            b = va["start"][va["seq"] == name]
            if b.size:
                assert np.min(np.abs(a[:, None] - b[None, :])) >= 2 * WINDOW + WINDOW


def test_foot_mounted_allocation_and_build_flag(tmp_path):
    assert [i for i in range(12) if foot_mounted(i, 0.33)] == [1, 4, 7, 10]
    assert sum(foot_mounted(i, 0.33) for i in range(6)) == 2  # the default 1 h of 10-min trajectories
    assert not any(foot_mounted(i, 0.0) for i in range(20)) and all(foot_mounted(i, 1.0) for i in range(20))
    with pytest.raises(DataError):
        foot_mounted(0, 1.2)
    lines = []
    summary = build(tmp_path, sim_hours=2.0 / 60, trajectory_min=1.0, use_real=False, data_root=None,
                    seed=78, log=lines.append, foot_prob=0.5)
    assert summary["sim_foot_prob"] == 0.5
    modes = {s["seq"]: s["mode"] for s in summary["sources"]}
    ped = [s for s in summary["sources"] if s["carrier"] == "pedestrian"]
    assert ped[0]["mode"] == "foot" and ped[1]["mode"] in ("handheld", "body-worn")  # p = 0.5: indices 0, 2, ..
    assert all(m != "foot" for name, m in modes.items() if not name.startswith("sim_pedestrian"))
    assert any("(foot, " in line for line in lines)
    assert json.loads((tmp_path / "summary.json").read_text())["sim_foot_prob"] == 0.5
    with pytest.raises(DataError):
        build(tmp_path, sim_hours=0.0, trajectory_min=1.0, use_real=False, data_root=None, seed=78,
              log=lambda *_: None, foot_prob=-0.1)


@pytest.mark.parametrize("option", [{"foot_swing_share": (0.55, 0.6)}, {"foot_pivot": True}])
def test_foot_build_flags_change_the_foot_mounted_walkers_only(tmp_path, option):
    with pytest.raises(DataError, match="foot swing share"):
        build(tmp_path / "bad", sim_hours=1.0 / 60, trajectory_min=1.0, use_real=False, data_root=None,
              seed=81, log=lambda *_: None, foot_swing_share=(0.6, 0.5))
    assert main(["--out", str(tmp_path / "cli"), "--no-real", "--sim-hours", "0", "--foot-swing-share", "0.5"]) == 1
    windows = {}
    for name, kw in (("default", {}), ("option", option)):
        summary = build(tmp_path / name, sim_hours=2.0 / 60, trajectory_min=1.0, use_real=False,
                        data_root=None, seed=81, log=lambda *_: None, foot_prob=0.5, **kw)
        share = kw.get("foot_swing_share")
        assert summary["sim_foot_swing_share"] == (None if share is None else list(share))
        assert summary["sim_foot_pivot"] == kw.get("foot_pivot", False)
        with np.load(tmp_path / name / "train.npz") as z:
            windows[name] = {str(q): z["imu_l0"][z["seq"] == q] for q in set(z["seq"].tolist())}
    foot = {s["seq"] for s in summary["sources"] if s["mode"] == "foot"}
    assert foot and windows["default"].keys() == windows["option"].keys()
    for name, w in windows["default"].items():
        same = np.array_equal(w, windows["option"][name])
        assert same != (name in foot), name


def test_vehicle_ride_build_flag(tmp_path):
    with pytest.raises(DataError, match="vehicle ride model"):
        build(tmp_path / "bad", sim_hours=1.0 / 60, trajectory_min=1.0, use_real=False, data_root=None,
              seed=79, log=lambda *_: None, vehicle_ride="bumpy")
    windows = {}
    for ride in ("speed-scaled", "road-profile"):
        summary = build(tmp_path / ride, sim_hours=2.0 / 60, trajectory_min=2.0, use_real=False, data_root=None,
                        seed=79, log=lambda *_: None, vehicle_ride=ride)
        assert summary["sim_vehicle_ride"] == ride
        with np.load(tmp_path / ride / "train.npz") as z:
            windows[ride] = {c: z["imu_l0"][z["carrier"] == CARRIERS.index(c)] for c in ("vehicle", "drone")}
    # only the car's IMU changes; every other carrier's windows are the same
    assert np.array_equal(windows["speed-scaled"]["drone"], windows["road-profile"]["drone"])
    assert windows["speed-scaled"]["vehicle"].shape == windows["road-profile"]["vehicle"].shape
    assert not np.allclose(windows["speed-scaled"]["vehicle"], windows["road-profile"]["vehicle"], atol=1e-3)


def test_drone_wind_build_flag(tmp_path):
    with pytest.raises(DataError, match="sim-drone-wind"):
        build(tmp_path / "bad", sim_hours=1.0 / 60, trajectory_min=1.0, use_real=False, data_root=None,
              seed=80, log=lambda *_: None, drone_wind_mps=-2.0)
    windows = {}
    for wind in (0.0, 8.0):
        summary = build(tmp_path / str(wind), sim_hours=2.0 / 60, trajectory_min=2.0, use_real=False,
                        data_root=None, seed=80, log=lambda *_: None, drone_wind_mps=wind)
        assert summary["sim_drone_wind_mps"] == wind
        drones = [s["seq"] for s in summary["sources"] if s["carrier"] == "drone"]
        assert drones
        with np.load(tmp_path / str(wind) / "train.npz") as z:
            windows[wind] = {c: (z["imu_l0"][z["carrier"] == CARRIERS.index(c)], z["vel_l0"][z["carrier"] == CARRIERS.index(c)])
                             for c in ("vehicle", "drone")}
    # the same flights (their labels differ only by the L0 heading, which the tilt into the wind
    # moves), another drag on the IMU; the other carriers unchanged
    assert np.array_equal(windows[0.0]["vehicle"][0], windows[8.0]["vehicle"][0])
    calm_v, windy_v = windows[0.0]["drone"][1], windows[8.0]["drone"][1]
    assert np.array_equal(calm_v[..., 2], windy_v[..., 2])
    assert np.allclose(np.linalg.norm(calm_v, axis=2), np.linalg.norm(windy_v, axis=2), atol=1e-4)
    assert not np.allclose(windows[0.0]["drone"][0], windows[8.0]["drone"][0], atol=1e-3)


def test_handling_build_flag(tmp_path):
    with pytest.raises(DataError, match="handling-prob"):
        build(tmp_path / "bad", sim_hours=1.0 / 60, trajectory_min=1.0, use_real=False, data_root=None,
              seed=81, log=lambda *_: None, handling_prob=2.0)
    windows, modes = {}, {}
    for p in (0.0, 1.0):
        summary = build(tmp_path / str(p), sim_hours=3.0 / 60, trajectory_min=1.0, use_real=False,
                        data_root=None, seed=81, log=lambda *_: None, foot_prob=0.0, handling_prob=p)
        assert summary["sim_handling_prob"] == p
        modes[p] = [s["mode"] for s in summary["sources"] if s["carrier"] == "pedestrian"]
        with np.load(tmp_path / str(p) / "train.npz") as z:
            windows[p] = {c: z["imu_l0"][z["carrier"] == CARRIERS.index(c)] for c in ("pedestrian", "drone")}
    # every hand-held walker handles the device; body-worn walkers and other carriers are unchanged
    assert "handheld" in modes[0.0] and "handling" not in modes[0.0]
    assert modes[1.0] == ["handling" if m == "handheld" else m for m in modes[0.0]]
    assert np.array_equal(windows[0.0]["drone"], windows[1.0]["drone"])
    assert not np.array_equal(windows[0.0]["pedestrian"], windows[1.0]["pedestrian"])
