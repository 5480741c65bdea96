"""mosaic_export.drag_fit: the rotor-drag coefficient and the wind of multirotor flights."""

import dataclasses
import json

import numpy as np
import pytest

from mosaic_export.data.canonical import write_sequence
from mosaic_export.data.sim import simulate_sequence
from mosaic_export.drag_fit import fit, main, thrust_axis, window_means


@pytest.fixture(scope="module")
def flight():
    return simulate_sequence("drone", 150.0, seed=21)


def _in_wind(seq, wind_xy):
    """The same flight in an air mass moving at wind_xy (m/s, world): the IMU reads the same, the
    ground track moves with the air."""
    w = np.array([wind_xy[0], wind_xy[1], 0.0])
    t = (seq.t_ns - seq.t_ns[0]) * 1e-9
    return dataclasses.replace(seq, name=seq.name + "_wind", v_w_mps=seq.v_w_mps + w, p_w_m=seq.p_w_m + t[:, None] * w)


def test_a_simulated_flight_has_its_drag_and_no_wind(flight):
    r = fit(flight.name, *window_means(flight))
    assert 0.15 <= r.k_per_s <= 0.45 and abs(r.angle_deg) < 10  # the simulator draws k in [0.15, 0.45]
    # the simulator has no wind; what the fit finds comes from manoeuvres the linear model misses
    assert r.wind_mps < 1.5 and r.residual_mps < 3.0
    assert r.k_no_wind_per_s == pytest.approx(r.k_per_s, rel=0.1)


def test_a_constant_wind_is_recovered_and_does_not_change_k(flight):
    calm = fit(flight.name, *window_means(flight))
    windy = fit("windy", *window_means(_in_wind(flight, (3.0, -4.0))))
    # the IMU reads the same, so the fitted wind moves by exactly the air mass's velocity
    vec = lambda r: r.wind_mps * np.exp(1j * np.radians(r.wind_toward_deg))  # noqa: E731
    assert abs(vec(windy) - vec(calm) - (3.0 - 4.0j)) < 0.05
    assert windy.k_per_s == pytest.approx(calm.k_per_s, rel=1e-3)
    assert windy.residual_mps == pytest.approx(calm.residual_mps, rel=1e-3)
    # without the wind in the model, the same force is a poor fit
    assert windy.residual_no_wind_mps > 2 * windy.residual_mps


def test_the_rotor_axis_is_the_imu_axis_nearest_the_mean_force():
    from mosaic_export.data.errors import DataError

    rng = np.random.default_rng(0)
    tilted = np.array([9.6, 1.5, -1.2]) + rng.normal(0, 0.5, (400, 3))  # EuRoC-like: x up, tilted
    assert np.array_equal(thrust_axis(tilted), [1.0, 0.0, 0.0])
    assert np.array_equal(thrust_axis(-tilted[:, [2, 1, 0]]), [0.0, 0.0, -1.0])
    with pytest.raises(DataError, match="no thrust axis"):
        thrust_axis(rng.normal(0, 0.1, (400, 3)))


def test_fit_refuses_too_few_or_constant_windows():
    with pytest.raises(ValueError, match="at least"):
        fit("short", np.zeros(3, complex), np.ones(3, complex))
    with pytest.raises(ValueError, match="no drag"):
        fit("still", np.zeros(8, complex), np.zeros(8, complex))


def test_command_writes_the_table_and_json_and_refuses_bad_input(flight, tmp_path, capsys):
    folder = write_sequence(_in_wind(flight, (0.0, 6.0)), tmp_path / "seq")
    out = tmp_path / "fit"
    assert main(["--sequences", str(folder), "--out", str(out)]) == 0
    rows = json.loads((out / "drag_fit.json").read_text())
    calm = fit(flight.name, *window_means(flight))
    assert len(rows) == 1 and rows[0]["k_per_s"] == pytest.approx(calm.k_per_s, rel=1e-3)
    assert rows[0]["wind_mps"] == pytest.approx(abs(calm.wind_mps * np.exp(1j * np.radians(calm.wind_toward_deg)) + 6.0j), abs=0.05)
    assert (out / "drag_fit.md").read_text() in capsys.readouterr().out
    assert main(["--sequences", str(tmp_path / "missing")]) == 2
    short = write_sequence(simulate_sequence("drone", 3.0, seed=1), tmp_path / "short")
    assert main(["--sequences", str(short)]) == 2
    assert "the fit needs" in capsys.readouterr().err
    assert main(["--sequences", str(folder), "--stride", "0"]) == 2
    walk = write_sequence(simulate_sequence("pedestrian", 30.0, seed=2), tmp_path / "walk")
    assert main(["--sequences", str(walk)]) == 2
    assert "multirotor" in capsys.readouterr().err


def test_the_simulators_wind_is_what_the_fit_finds_and_keeps_the_path():
    from mosaic_export.data.errors import DataError
    from mosaic_export.data.sim import simulate

    calm = simulate_sequence("drone", 300.0, seed=23)
    windy = simulate_sequence("drone", 300.0, seed=23, drone_wind_mps=9.0)
    drawn = simulate("drone", 300.0, seed=23, drone_wind_mps=9.0).info["wind_mps"]
    assert np.hypot(*drawn) > 2.0, drawn  # this seed draws a wind worth finding
    assert np.array_equal(windy.p_w_m, calm.p_w_m), "the same seed flies the same path"
    assert not np.allclose(windy.acc_mps2, calm.acc_mps2), "the drag now opposes the airspeed"
    assert "drone_wind_mps=9" in windy.source["conversion"] and "Wind" in windy.notes
    r = fit(windy.name, *window_means(windy))
    got = r.wind_mps * np.exp(1j * np.radians(r.wind_toward_deg))
    assert abs(got - complex(*drawn)) < 1.0, (got, drawn)
    assert np.array_equal(simulate_sequence("drone", 20.0, seed=5, drone_wind_mps=0.0).acc_mps2,
                          simulate_sequence("drone", 20.0, seed=5).acc_mps2), "0: the option is off"
    with pytest.raises(DataError, match="drone only"):
        simulate("vehicle", 20.0, seed=1, drone_wind_mps=3.0)
    with pytest.raises(DataError, match=">= 0"):
        simulate("drone", 20.0, seed=1, drone_wind_mps=-1.0)


def test_recordings_of_the_shared_data_load_by_id(tmp_path, capsys):
    from mosaic_export.data.loaders.common import data_root

    assert main(["--recordings", "no_such_flight"]) == 2
    assert "no recording 'no_such_flight'" in capsys.readouterr().err
    assert main([]) == 2
    if not (data_root() / "drone/ansfl_quadrotor_mimu").is_dir():
        pytest.skip("shared data not found")
    out = tmp_path / "fit"
    assert main(["--recordings", "ansfl_h2", "--out", str(out)]) == 0
    (row,) = json.loads((out / "drag_fit.json").read_text())
    # a training flight of the recorded quadrotor, flown in a north-easterly wind
    assert row["sequence"] == "ansfl_h2" and row["wind_mps"] > 4.0 and 0.0 < row["wind_toward_deg"] < 90.0
    assert 0.1 < row["k_per_s"] < 0.5
