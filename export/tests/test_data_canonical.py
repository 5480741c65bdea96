"""Canonical sequence format (docs/contracts.md): writer/reader round trip, validation, and the
committed evaluation sequences under data/eval/."""

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from mosaic_export import CARRIERS
from mosaic_export.data.canonical import (
    DT_NS, GT_HEADER, IMU_HEADER, META_KEYS, SOURCE_KEYS, Sequence, continuous_quaternions, read_sequence,
    write_sequence,
)
from mosaic_export.data.errors import FormatError
from mosaic_export.frames import quat_to_rotmat
from seqfiles import sequence_difference

REPO = Path(__file__).resolve().parents[2]
EVAL = REPO / "data" / "eval"


def _random_seq(n=300, seed=0, gt=True, name="unit_seq"):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Sequence(
        name=name, carrier="quadruped",
        t_ns=1_700_000_000_123_456_789 + DT_NS * np.arange(n, dtype=np.int64),
        acc_mps2=rng.normal(0, 5, (n, 3)), gyro_rps=rng.normal(0, 1, (n, 3)) * 1e-3,
        p_w_m=rng.normal(0, 100, (n, 3)) if gt else None, q_wxyz=q if gt else None,
        v_w_mps=rng.normal(0, 3, (n, 3)) if gt else None,
        init="reference", source={"dataset": "unit", "files": ["a", "b"], "license": "x", "conversion": "y"},
        notes="round trip",
    )


def test_round_trip_keeps_nine_significant_digits(tmp_path):
    seq = _random_seq()
    write_sequence(seq, tmp_path / "s")
    back = read_sequence(tmp_path / "s")
    assert np.array_equal(back.t_ns, seq.t_ns)  # int64 stamps survive exactly (beyond float precision)
    for key in ("acc_mps2", "gyro_rps", "p_w_m", "v_w_mps"):
        a, b = getattr(seq, key), getattr(back, key)
        assert np.allclose(b, a, rtol=1e-8, atol=0), key
        assert not np.array_equal(b, a), "9 digits cannot be bit-exact for random floats"
    # quaternions come back sign-continuous, same rotations
    assert np.allclose(quat_to_rotmat(back.q_wxyz), quat_to_rotmat(seq.q_wxyz), atol=1e-8)
    assert np.all(np.einsum("ij,ij->i", back.q_wxyz[1:], back.q_wxyz[:-1]) >= 0)
    assert back.init == "reference" and back.carrier == "quadruped" and back.notes == "round trip"
    assert back.source == seq.source
    assert back.path_length_m == pytest.approx(seq.path_length_m, rel=1e-7)


def test_written_files_follow_the_contract(tmp_path):
    seq = _random_seq(n=50)
    write_sequence(seq, tmp_path / "s")
    imu = (tmp_path / "s" / "imu.csv").read_text().splitlines()
    gt = (tmp_path / "s" / "gt.csv").read_text().splitlines()
    assert imu[0] == IMU_HEADER and gt[0] == GT_HEADER
    assert len(imu) == len(gt) == 51
    assert [r.split(",")[0] for r in imu[1:]] == [r.split(",")[0] for r in gt[1:]]
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert list(meta) == list(META_KEYS)
    assert list(meta["source"]) == list(SOURCE_KEYS)
    assert meta["rate_hz"] == 200 and meta["gravity_mps2"] == 9.81 and meta["has_ground_truth"] is True
    assert meta["duration_s"] == pytest.approx(49 * 0.005)


def test_sequence_without_ground_truth(tmp_path):
    seq = _random_seq(n=40, gt=False)
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "gt.csv").write_text("stale")
    write_sequence(seq, tmp_path / "s")
    assert not (tmp_path / "s" / "gt.csv").exists()
    back = read_sequence(tmp_path / "s")
    assert not back.has_ground_truth and back.path_length_m is None
    assert json.loads((tmp_path / "s" / "meta.json").read_text())["has_ground_truth"] is False


@pytest.mark.parametrize("change", ["t_gap", "carrier", "init", "quat", "nan", "shape", "partial_gt"])
def test_invalid_sequences_are_rejected(change):
    kw = dict(name="bad", carrier="drone", t_ns=DT_NS * np.arange(10), acc_mps2=np.zeros((10, 3)),
              gyro_rps=np.zeros((10, 3)), p_w_m=np.zeros((10, 3)), q_wxyz=np.tile([1.0, 0, 0, 0], (10, 1)),
              v_w_mps=np.zeros((10, 3)))
    if change == "t_gap":
        kw["t_ns"] = kw["t_ns"].copy()
        kw["t_ns"][5:] += 1
    elif change == "carrier":
        kw["carrier"] = "boat"
    elif change == "init":
        kw["init"] = "moving"
    elif change == "quat":
        kw["q_wxyz"] = np.tile([1.0, 0.1, 0, 0], (10, 1))
    elif change == "nan":
        kw["acc_mps2"] = np.zeros((10, 3))
        kw["acc_mps2"][3, 1] = np.nan
    elif change == "shape":
        kw["gyro_rps"] = np.zeros((9, 3))
    elif change == "partial_gt":
        kw["v_w_mps"] = None
    with pytest.raises(FormatError):
        Sequence(**kw)


def test_reader_rejects_broken_files(tmp_path):
    seq = _random_seq(n=20)
    d = write_sequence(seq, tmp_path / "s")
    lines = (d / "imu.csv").read_text().splitlines()
    (d / "imu.csv").write_text("\n".join([lines[0]] + lines[1:5] + [lines[5] + ",7"] + lines[6:]) + "\n")
    with pytest.raises(FormatError, match="fields"):
        read_sequence(d)
    write_sequence(seq, d)
    (d / "gt.csv").write_text((d / "gt.csv").read_text().replace("t_ns,p_x_m", "t_ns,px"))
    with pytest.raises(FormatError, match="header"):
        read_sequence(d)
    write_sequence(seq, d)
    meta = json.loads((d / "meta.json").read_text())
    meta["rate_hz"] = 100
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="rate_hz"):
        read_sequence(d)


def test_continuous_quaternions_removes_sign_flips():
    ang = np.linspace(0, 6 * np.pi, 200)
    q = np.stack([np.cos(ang / 2), np.zeros_like(ang), np.zeros_like(ang), np.sin(ang / 2)], axis=1)
    q[::3] *= -1
    c = continuous_quaternions(q)
    assert c[0, 0] >= 0
    assert np.all(np.einsum("ij,ij->i", c[1:], c[:-1]) > 0)
    assert np.allclose(np.abs(np.einsum("ij,ij->i", c, q)), 1.0)


# ------------------------------------------------------------------- committed evaluation data
EXPECTED_EVAL = {
    "euroc_V1_01_easy": "drone", "ansfl_h13": "drone", "ansfl_h14": "drone", "ansfl_h15": "drone",
    "ansfl_v12": "drone", "ansfl_v13": "drone", "ansfl_v14": "drone", "comma2k19_example1": "vehicle",
    "gaitmap_walk_left": "pedestrian", "gaitmap_walk_right": "pedestrian", "broad_trial15": "pedestrian",
    "sim_quadruped_eval": "quadruped", "sim_vehicle_eval": "vehicle", "sim_pedestrian_eval": "pedestrian",
    "sim_drone_eval": "drone",
}


@functools.lru_cache(maxsize=None)
def _eval_seq(name):
    return read_sequence(EVAL / name)  # full contract validation


def test_committed_eval_sequences_are_valid_and_documented():
    folders = sorted(p.name for p in EVAL.iterdir() if p.is_dir())
    assert folders == sorted(EXPECTED_EVAL)
    readme = (REPO / "data" / "README.md").read_text()
    total = 0
    for name, carrier in EXPECTED_EVAL.items():
        seq = _eval_seq(name)
        assert seq.name == name and seq.carrier == carrier and seq.carrier in CARRIERS
        assert seq.has_ground_truth
        # gravity: a still or averaged IMU maps to +9.8 on world z
        f_w = np.einsum("tij,tj->ti", quat_to_rotmat(seq.q_wxyz), seq.acc_mps2)
        assert 9.3 < f_w[:, 2].mean() < 10.3, name
        assert f"`{name}`" in readme, f"{name} missing from data/README.md"
        total += sum(f.stat().st_size for f in (EVAL / name).iterdir())
    assert total < 40 * 2**20


def test_static_init_sequences_start_still():
    for name in EXPECTED_EVAL:
        seq = _eval_seq(name)
        speed = np.linalg.norm(seq.v_w_mps[:100], axis=1)  # first 0.5 s
        if seq.init == "static":
            assert speed.max() < 0.1, name
        else:
            assert speed.max() > 0.3, name


def test_convert_eval_regenerates_the_committed_files(tmp_path):
    from mosaic_export.data.convert_eval import main
    from mosaic_export.data.loaders.common import data_root

    names = ["sim_vehicle_eval"]
    if (data_root() / "drone/euroc_V1_01_easy").is_dir():
        names.append("euroc_V1_01_easy")
    assert main(["--out", str(tmp_path), "--only", *names]) == 0
    for name in names:
        assert sequence_difference(tmp_path / name, EVAL / name) is None, name
    assert main(["--out", str(tmp_path), "--only", "no_such_sequence"]) == 2


def test_sequence_comparison_ignores_last_bit_rounding_and_catches_real_changes(tmp_path):
    import shutil

    src = EVAL / "sim_vehicle_eval"
    assert sequence_difference(src, src) is None

    def edited(name: str, f: str, edit) -> Path:
        d = tmp_path / name
        shutil.copytree(src, d)
        (d / f).write_text(edit((d / f).read_text()))
        return d

    def bump_first_value(text: str, by: float) -> str:
        lines = text.splitlines(keepends=True)
        cells = lines[1].rstrip("\n").split(",")
        cells[1] = repr(float(cells[1]) + by)
        lines[1] = ",".join(cells) + "\n"
        return "".join(lines)

    assert sequence_difference(edited("rounding", "imu.csv", lambda t: bump_first_value(t, 1e-11)), src) is None
    assert "imu.csv: row 1 column 1" in sequence_difference(edited("bias", "imu.csv", lambda t: bump_first_value(t, 1e-6)), src)
    dropped = edited("dropped", "gt.csv", lambda t: "".join(t.splitlines(keepends=True)[:-1]))
    assert "gt.csv" in sequence_difference(dropped, src)
    relabelled = edited("relabelled", "meta.json", lambda t: t.replace('"vehicle"', '"drone"', 1))
    assert "meta.json.carrier" in sequence_difference(relabelled, src)


def test_filter_tuning_suite_never_uses_an_evaluation_recording():
    from mosaic_export.data.convert_eval import EVAL_SIM_SEEDS, TUNE_SIM_SEEDS, eval_items, tune_items
    from mosaic_export.data.loaders import list_recordings

    tune = {it.name for it in tune_items()}
    assert len(tune) == 13 and "sim_pedestrian_foot_tune" in tune
    assert not tune & {it.name for it in eval_items()}
    eval_trajectories = {s.trajectory for s in list_recordings() if s.is_eval}
    assert not tune & eval_trajectories
    assert not set(TUNE_SIM_SEEDS.values()) & set(EVAL_SIM_SEEDS.values())


def test_convert_eval_writes_the_tuning_suite(tmp_path):
    from mosaic_export.data.convert_eval import main

    assert main(["--set", "tune", "--out", str(tmp_path), "--only", "sim_quadruped_tune"]) == 0
    meta = json.loads((tmp_path / "sim_quadruped_tune" / "meta.json").read_text())
    assert meta["carrier"] == "quadruped" and meta["duration_s"] == pytest.approx(60.0, abs=0.01)
    # an evaluation name is not part of the tuning set
    assert main(["--set", "tune", "--out", str(tmp_path), "--only", "sim_quadruped_eval"]) == 2


def test_convert_eval_writes_training_recordings_only(tmp_path):
    from mosaic_export.data.convert_eval import eval_items, main, train_items
    from mosaic_export.data.loaders import list_recordings

    names = [it.name for it in train_items()]
    recordings = list_recordings()
    assert len(names) == len(set(names))
    # every IMU of a training flight, the training BROAD trials, nothing of the evaluation split
    assert {"ansfl_h1", "ansfl_h1_imu2", "ansfl_h1_imu4", "ansfl_v11", "broad_trial02", "broad_trial10"} <= set(names)
    eval_trajectories = {s.trajectory for s in recordings if s.is_eval}
    trajectory = {s.rec_id: s.trajectory for s in recordings}
    assert not {trajectory[n] for n in names} & eval_trajectories
    assert not set(names) & {it.name for it in eval_items()}
    assert len(names) == sum(1 for s in recordings if not s.is_eval)

    assert main(["--set", "train", "--out", str(tmp_path), "--only", "ansfl_v11_imu3"]) == 0
    meta = json.loads((tmp_path / "ansfl_v11_imu3" / "meta.json").read_text())
    assert meta["carrier"] == "drone" and meta["rate_hz"] == 200
    assert "IMU_3 of the four DOTs" in meta["source"]["conversion"]
    assert 5.0 < meta["duration_s"] < 20.0
    # an evaluation flight is not part of the training set
    assert main(["--set", "train", "--out", str(tmp_path), "--only", "ansfl_v12"]) == 2
    # no recordings under the data root: an error, not an empty folder
    assert main(["--set", "train", "--out", str(tmp_path / "none"), "--data-root", str(tmp_path / "empty")]) == 1
    assert not (tmp_path / "none").exists()
