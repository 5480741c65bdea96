"""Yaw averaging in the export package: the manifest setting is checked, the bundle runner's
average turns with the input as the runtime's does (whose Rust test compares the two), and the
calibration writes the setting and calibrates with it."""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mosaic_export import CARRIERS
from mosaic_export.bundle import BundleError, verify_bundle, yaw_average_of
from mosaic_export.calibrate import parse_yaw_average
from mosaic_export.fixture import read_fixture
from mosaic_export.runner import BundleRunner, rotate_back, rotated_copy

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "models" / "mosaic-v1"


def test_manifest_setting_is_parsed_and_checked():
    assert yaw_average_of({}) is None
    assert yaw_average_of({"yaw_average": {"carriers": ["pedestrian", "drone"], "copies": 8}}) == (frozenset({1, 3}), 8)
    for bad, match in [({"carriers": ["walker"], "copies": 8}, "unknown carrier 'walker'"),
                       ({"carriers": ["pedestrian"], "copies": 1}, "2..64 copies, got 1"),
                       ({"carriers": ["pedestrian"], "copies": 65}, "2..64 copies, got 65"),
                       ({"carriers": ["pedestrian"], "copies": 8.0}, "copies, got 8.0"),
                       ({"carriers": ["pedestrian"]}, "exactly the keys")]:
        with pytest.raises(ValueError, match=match):
            yaw_average_of({"yaw_average": bad})


def test_verify_bundle_rejects_a_bad_setting(tmp_path):
    d = tmp_path / "b"
    shutil.copytree(BUNDLE, d)
    m = json.loads((d / "manifest.json").read_text())
    m["yaw_average"] = {"carriers": ["pedestrian"], "copies": 8}
    (d / "manifest.json").write_text(json.dumps(m))
    verify_bundle(d)
    m["yaw_average"]["copies"] = 100
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: yaw_average needs 2..64 copies, got 100"):
        verify_bundle(d)


def test_rotate_back_undoes_the_rotation():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 9)).astype(np.float32)
    psi = 0.7
    xr = rotated_copy(x, psi)
    np.testing.assert_array_equal(xr[:, 6:9], x[:, 6:9])
    np.testing.assert_allclose(np.linalg.norm(xr[:, 0:3], axis=1), np.linalg.norm(x[:, 0:3], axis=1), rtol=1e-5)
    back, _ = rotate_back(xr[:, 0:3], np.ones((50, 3), np.float32), psi)
    np.testing.assert_allclose(back, x[:, 0:3], atol=1e-5)
    s = np.abs(rng.normal(size=(50, 3))).astype(np.float32)
    _, sq = rotate_back(np.zeros((50, 3), np.float32), s, np.pi / 2)  # a quarter turn swaps x and y
    np.testing.assert_allclose(sq, s[:, [1, 0, 2]], rtol=1e-6)


def test_runner_average_turns_with_the_input():
    runner = BundleRunner(BUNDLE, threads=1, yaw_average=False)
    x = read_fixture(BUNDLE)["imu_l0"][0, 0]
    v0, s0, w0 = runner.predict(x)
    runner.yaw = (frozenset(range(len(CARRIERS))), 4)
    v, s, w = runner.predict(x)
    np.testing.assert_array_equal(w, w0)  # the routing of the window as given
    assert np.abs(v - v0).max() > 1e-3
    vq, sq, _ = runner.predict(rotated_copy(x, np.pi / 2))
    scale = max(1.0, float(np.abs(v).max()))
    np.testing.assert_allclose(vq, np.stack([-v[:, 1], v[:, 0], v[:, 2]], axis=1), atol=1e-4 * scale)
    np.testing.assert_allclose(sq, s[:, [1, 0, 2]], rtol=1e-4, atol=1e-6)
    runner.yaw = (frozenset(c for c in range(len(CARRIERS)) if c != int(np.argmax(w0))), 4)
    vn, sn, _ = runner.predict(x)  # the top-routed carrier is not averaged: a single run
    np.testing.assert_array_equal(vn, v0)
    np.testing.assert_array_equal(sn, s0)


def test_calibrate_flag_parses_carriers_and_copies():
    assert parse_yaw_average("pedestrian:8") == {"carriers": ["pedestrian"], "copies": 8}
    assert parse_yaw_average("pedestrian,quadruped:4") == {"carriers": ["pedestrian", "quadruped"], "copies": 4}
    assert parse_yaw_average("none") is None
    for bad, match in [("pedestrian", "CARRIER"), ("walker:8", "unknown carrier"), ("pedestrian:x", "not an integer"),
                       ("pedestrian:1", "2..64")]:
        with pytest.raises(argparse.ArgumentTypeError, match=match):
            parse_yaw_average(bad)


def test_calibrate_writes_the_setting_and_calibrates_with_it(tmp_path):
    from mosaic_export.calibrate import main

    d = tmp_path / "b"
    shutil.copytree(BUNDLE, d)
    imu = read_fixture(BUNDLE)["imu_l0"][:, 0]
    rng = np.random.default_rng(1)
    win = tmp_path / "val.npz"
    np.savez(win, imu_l0=imu, vel_l0=rng.normal(size=imu.shape[:2] + (3,)).astype(np.float32),
             carrier=np.ones(len(imu), dtype=np.int64))  # all pedestrian: every window is averaged

    def lam(*flags):
        main(["--bundle", str(d), "--windows", str(win), *flags])
        m = json.loads((d / "manifest.json").read_text())
        return m.get("yaw_average"), m["ekf"]["calibration"]["yaw_average"], m["ekf"]["lambda"][1]

    plain = lam("--yaw-average", "none")
    assert plain[:2] == (None, None)
    averaged = lam("--yaw-average", "pedestrian:8")
    assert averaged[:2] == ({"carriers": ["pedestrian"], "copies": 8},) * 2
    assert averaged[2] != plain[2]  # the averaged network was calibrated
    assert lam() == averaged  # without the flag the manifest's setting is kept
    kept, fitted_on, lam_plain = lam("--lambda-from", "plain")  # the setting stays, Lambda_c as without it
    assert (kept, fitted_on, lam_plain) == (averaged[0], None, plain[2])
