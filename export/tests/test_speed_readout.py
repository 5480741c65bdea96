"""The speed read-out: the bundle runner reproduces the fixture, the summary bins and ratios are
computed as documented, and the command writes its files and rejects bad input with exit code 2."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from mosaic_export.fixture import read_fixture
from mosaic_export.runner import BundleRunner
from mosaic_export.speed_readout import Readout, horizontal_tilts, main, source_of, summarise, tilted_windows

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "models" / "mosaic-v1"


@pytest.fixture(scope="module")
def runner():
    return BundleRunner(BUNDLE, threads=1)


def _readout(carrier, source, true_xy, read_xy):
    n = len(carrier)
    return Readout(np.array(carrier), np.array(source), np.array([f"{s}_x" for s in source]), np.arange(n),
                   np.asarray(true_xy, dtype=float), np.asarray(read_xy, dtype=float))


def test_runner_reproduces_the_bundle_fixture(runner):
    fx = read_fixture(BUNDLE)
    for i in range(fx["imu_l0"].shape[0]):
        v, s, w = runner.predict(fx["imu_l0"][i, 0])
        np.testing.assert_allclose(w, fx["base/routing_weights"][i, 0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(v, fx["head/vel_l0"][i, 0], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(s, fx["head/var_l0"][i, 0], rtol=1e-4, atol=1e-6)


def test_runner_rejects_windows_of_the_wrong_shape(runner):
    with pytest.raises(ValueError, match=r"the bundle's encoder takes \(500, 9\)"):
        runner.check_windows(np.zeros((2, 400, 9), dtype=np.float32), "w.npz")
    with pytest.raises(ValueError, match="encoder takes"):
        runner.check_windows(np.zeros((2, 500, 6), dtype=np.float32), "w.npz")
    runner.check_windows(np.zeros((2, 500, 12), dtype=np.float32), "w.npz")  # extra channels are not fed


def test_summary_bins_ratios_bias_and_rmse():
    # pedestrians read at half their speed along the true direction; drones read 1 m/s across it
    true_ped = [[0.5, 0.0], [0.0, 1.5], [1.2, 0.0]]
    read_ped = [[0.25, 0.0], [0.0, 0.75], [0.6, 0.0]]
    true_dr = [[3.0, 0.0], [0.0, 5.0]]
    read_dr = [[3.0, 1.0], [1.0, 5.0]]
    r = _readout(["pedestrian"] * 3 + ["drone"] * 2, ["sim"] * 3 + ["ansfl"] * 2,
                 true_ped + true_dr, read_ped + read_dr)
    rows = summarise(r, (0.0, 1.0, 2.0, 4.0, 6.0))
    got = {(x["carrier"], x["source"], tuple(x["bin_mps"])): x for x in rows}
    assert list(got) == [("pedestrian", "sim", (0.0, 1.0)), ("pedestrian", "sim", (1.0, 2.0)),
                         ("drone", "ansfl", (2.0, 4.0)), ("drone", "ansfl", (4.0, 6.0))], "carrier order, empty bins left out"
    fast_ped = got[("pedestrian", "sim", (1.0, 2.0))]
    assert fast_ped["windows"] == 2
    assert fast_ped["median_read_over_true"] == pytest.approx(0.5)
    assert fast_ped["bias_mps"] == pytest.approx(-(0.75 + 0.6) / 2)
    assert fast_ped["speed_rmse_mps"] == pytest.approx(np.sqrt((0.75 ** 2 + 0.6 ** 2) / 2))
    assert fast_ped["vector_rmse_mps"] == pytest.approx(fast_ped["speed_rmse_mps"])  # same direction
    d = got[("drone", "ansfl", (2.0, 4.0))]
    assert d["vector_rmse_mps"] == pytest.approx(1.0)
    assert d["bias_mps"] == pytest.approx(np.hypot(3.0, 1.0) - 3.0)


def test_summary_leaves_the_ratio_out_below_the_speed_floor():
    r = _readout(["quadruped"] * 2, ["sim"] * 2, [[0.01, 0.0], [0.0, 0.05]], [[0.3, 0.0], [0.0, 0.4]])
    (row,) = summarise(r, (0.0, 1.0))
    assert row["median_read_over_true"] is None and row["windows"] == 2
    assert row["bias_mps"] == pytest.approx(((0.3 - 0.01) + (0.4 - 0.05)) / 2)


@pytest.mark.parametrize("edges", [(0.0,), (0.0, 2.0, 1.0), (1.0, 1.0)])
def test_summary_rejects_bin_edges_that_do_not_increase(edges):
    r = _readout(["drone"], ["sim"], [[1.0, 0.0]], [[1.0, 0.0]])
    with pytest.raises(ValueError, match="must increase"):
        summarise(r, edges)


def test_source_names():
    assert source_of("sim_drone_eval") == "sim" and source_of("sim3_vehicle") == "sim"
    assert source_of("ansfl_h13_imu2") == "ansfl" and source_of("comma2k19_example1") == "comma2k19"


def test_command_on_a_windows_file_reads_labels_that_equal_its_own_output(tmp_path, runner):
    fx = read_fixture(BUNDLE)
    imu = fx["imu_l0"][:, 0]
    own = np.stack([runner.predict(x)[0] for x in imu])  # labels = the network's own velocities
    path = tmp_path / "w.npz"
    np.savez(path, imu_l0=imu, vel_l0=own, carrier=np.array([0, 1, 3, 3]), seq=np.array(["sim_a", "broad_x", "ansfl_h1", "sim_b"]),
             start=np.array([0, 250, 500, 750]))
    out = tmp_path / "out"
    assert main(["--bundle", str(BUNDLE), "--windows", str(path), "--out", str(out)]) == 0
    rows = json.loads((out / "summary.json").read_text())["rows"]
    assert sum(x["windows"] for x in rows) == 4
    assert all(x["vector_rmse_mps"] < 1e-5 for x in rows)
    assert {(x["carrier"], x["source"]) for x in rows} == {("vehicle", "sim"), ("pedestrian", "broad"), ("drone", "ansfl"), ("drone", "sim")}
    with open(out / "readout.csv") as f:
        table = list(csv.DictReader(f))
    assert [int(t["start_sample"]) for t in table] == [0, 250, 500, 750]
    assert float(table[2]["true_speed_mps"]) == pytest.approx(float(table[2]["read_speed_mps"]), abs=1e-3)
    assert (out / "readout.png").stat().st_size > 1000 and (out / "summary.md").read_text().startswith("Speed read-out")


def test_command_on_canonical_sequences_windows_every_stride(tmp_path):
    seq = ROOT / "data" / "eval" / "sim_drone_eval"
    out = tmp_path / "out"
    assert main(["--bundle", str(BUNDLE), "--sequences", str(seq), "--stride", "1000", "--out", str(out)]) == 0
    with open(out / "readout.csv") as f:
        table = list(csv.DictReader(f))
    n = sum(1 for _ in open(seq / "imu.csv")) - 1
    assert len(table) == (n - 500) // 1000 + 1
    assert {t["carrier"] for t in table} == {"drone"} and {t["source"] for t in table} == {"sim"}
    assert max(float(t["true_speed_mps"]) for t in table) > 2.0, "the flight's own velocities are the truth"


def test_command_rejects_bad_input_with_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, imu_l0=np.zeros((1, 500, 9), dtype=np.float32))
    assert main(["--bundle", str(BUNDLE), "--windows", str(bad)]) == 2
    assert "not a windows file (missing vel_l0, carrier, seq)" in capsys.readouterr().err
    odd = tmp_path / "odd.npz"
    np.savez(odd, imu_l0=np.zeros((1, 500, 9), dtype=np.float32), vel_l0=np.zeros((1, 500, 3), dtype=np.float32),
             carrier=np.array([7]), seq=np.array(["sim_a"]))
    assert main(["--bundle", str(BUNDLE), "--windows", str(odd)]) == 2
    assert "carrier index 7 outside 0..3" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["--bundle", str(BUNDLE), "--sequences", str(empty)]) == 2
    assert "no canonical sequence" in capsys.readouterr().err
    assert main(["--bundle", str(tmp_path / "nowhere"), "--windows", str(bad)]) == 2
    assert "manifest.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--bundle", str(BUNDLE), "--windows", str(bad), "--edges", "0,a"])


def test_horizontal_tilts_are_rotations_that_tilt_world_z_by_the_angle():
    r = horizontal_tilts(64, np.radians(4.0), np.random.default_rng(3))
    assert np.allclose(r @ np.transpose(r, (0, 2, 1)), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    assert np.allclose(np.degrees(np.arccos(r[:, 2, 2])), 4.0)
    axes = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    assert np.allclose(axes[:, 2], 0.0, atol=1e-12), "the rotation axis is horizontal"
    assert np.ptp(np.arctan2(axes[:, 1], axes[:, 0])) > 5.0, "axes of every direction"


def test_tilted_windows_tilt_the_inputs_and_keep_the_labels():
    from mosaic_export.data.canonical import read_sequence
    from mosaic_export.data.windows import make_windows

    seq = read_sequence(ROOT / "data" / "eval" / "sim_vehicle_eval")
    starts = np.array([0, 2000, 4000])
    x0, v0 = make_windows(seq, starts, 500)
    x, v = tilted_windows(seq, starts, 500, np.radians(5.0), np.random.default_rng(0))
    assert np.array_equal(v, v0), "labels stay in the true L0 frame"
    # The up_imu channels (world z seen from the body) move by the tilt at every sample.
    cos = np.einsum("kti,kti->kt", x[:, :, 6:9], x0[:, :, 6:9])
    assert np.allclose(np.degrees(np.arccos(np.clip(cos, -1, 1))), 5.0, atol=1e-3)
    # A car's mean specific force is nearly vertical, so about a horizontal axis it turns by the tilt.
    m, m0 = x[:, :, 0:3].mean(axis=1), x0[:, :, 0:3].mean(axis=1)
    turn = np.degrees(np.arccos(np.einsum("ki,ki->k", m, m0) / np.linalg.norm(m, axis=1) / np.linalg.norm(m0, axis=1)))
    assert np.all(np.abs(turn - 5.0) < 0.3), turn
    same, _ = tilted_windows(seq, starts, 500, 0.0, np.random.default_rng(0))
    assert np.array_equal(same, x0)


def test_tilt_needs_sequences_and_a_sane_angle(tmp_path, capsys):
    seq = str(ROOT / "data" / "eval" / "sim_drone_eval")
    for bad in (["--windows", str(tmp_path / "w.npz"), "--tilt-deg", "2"], ["--sequences", seq, "--tilt-deg", "-1"],
                ["--sequences", seq, "--tilt-deg", "nan"]):
        with pytest.raises(SystemExit) as e:
            main(["--bundle", str(BUNDLE), *bad])
        assert e.value.code == 2
    assert "--tilt-deg" in capsys.readouterr().err
