"""The bundle's anchor windows: chosen from validation windows only, spread over sequences, and
recorded in the manifest with their hash."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

from mosaic_export import CARRIERS
import pytest

from mosaic_export.anchors import ANCHOR_FILE, choose, write_anchors
from mosaic_export.bundle import bundle_channels

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "models" / "mosaic-v1"


def test_choose_spreads_over_sequences_and_carriers():
    carrier = np.array([0] * 6 + [1] * 3 + [3] * 10)
    seq = np.array(["a", "a", "a", "b", "b", "c"] + ["p", "p", "p"] + [f"d{i % 2}" for i in range(10)])
    ids = choose(carrier, seq, per_carrier=3, seed=0)
    picked = [(int(carrier[i]), str(seq[i])) for i in ids]
    assert [c for c, _ in picked] == [0, 0, 0, 1, 1, 1, 3, 3, 3]
    assert {s for c, s in picked if c == 0} == {"a", "b", "c"}, "one window from each sequence first"
    assert len(set(ids)) == len(ids)
    assert choose(carrier, seq, 3, 0) == ids, "deterministic"
    assert choose(carrier, seq, 10, 0).count(ids[3]) == 1 and len(choose(carrier, seq, 10, 0)) == 6 + 3 + 10


@pytest.mark.parametrize("channels", [6, 9])
def test_write_anchors_records_file_hash_and_provenance(tmp_path, channels):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    m = json.loads((BUNDLE / "manifest.json").read_text())
    m["graphs"]["encoder"]["inputs"][0]["shape"][2] = channels  # a C-channel bundle
    (bundle / "manifest.json").write_text(json.dumps(m))
    t = m["window"]
    rng = np.random.default_rng(1)
    n = 24
    win = tmp_path / "val.npz"
    imu = rng.normal(size=(n, t, 9)).astype(np.float32)  # windows files hold 9 channels
    np.savez(win, imu_l0=imu, carrier=np.arange(n) % 4, seq=np.array([f"s{i % 5}" for i in range(n)]))
    info = write_anchors(bundle, win, per_carrier=2, seed=0)
    m = json.loads((bundle / "manifest.json").read_text())
    data = (bundle / ANCHOR_FILE).read_bytes()
    assert len(data) == info["windows"] * t * channels * 4 == 8 * t * channels * 4
    assert m["anchors"]["channels"] == channels
    ids = choose(np.arange(n) % 4, np.array([f"s{i % 5}" for i in range(n)]), 2, 0)
    assert np.array_equal(np.frombuffer(data, dtype="<f4").reshape(8, t, channels), imu[ids][..., :channels])
    assert m["files"][ANCHOR_FILE] == hashlib.sha256(data).hexdigest()
    assert m["anchors"]["carrier"] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert "validation" in m["anchors"]["source"]
    if channels == 9:  # an old 6-channel windows file cannot feed a 9-channel bundle
        np.savez(win, imu_l0=imu[..., :6], carrier=np.arange(n) % 4, seq=np.array([f"s{i % 5}" for i in range(n)]))
        with pytest.raises(ValueError, match="lack the up_imu channels"):
            write_anchors(bundle, win, per_carrier=2, seed=0)


def test_shipped_anchors_never_come_from_evaluation_sequences():
    m = json.loads((BUNDLE / "manifest.json").read_text())
    a = m["anchors"]
    data = (BUNDLE / a["file"]).read_bytes()
    assert hashlib.sha256(data).hexdigest() == m["files"][a["file"]]
    c = bundle_channels(m)
    assert c in (6, 9) and a.get("channels", c) == c
    assert len(data) == a["windows"] * m["window"] * c * 4
    assert sorted(set(a["carrier"])) == list(range(len(CARRIERS)))
    eval_names = {p.name for p in (ROOT / "data" / "eval").iterdir() if p.is_dir()}
    for s in a["sequence"]:
        assert s not in eval_names and not any(s.startswith(e) for e in eval_names), s
    assert np.isfinite(np.frombuffer(data, dtype="<f4")).all()
