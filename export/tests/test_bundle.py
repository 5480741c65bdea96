"""Manifest write/read/verify: a bundle that disagrees with its manifest is rejected, naming why."""

import json
import shutil
from pathlib import Path

import pytest

from mosaic_export.bundle import MANIFEST_KEYS, BundleError, read_manifest, sha256_file, verify_bundle
from mosaic_export.fixture import shared_test_bundle

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def bundle(tmp_path):
    src, _, _ = shared_test_bundle()
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    return dst


def _edit_manifest(bundle, fn):
    path = bundle / "manifest.json"
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))


def test_manifest_round_trip_and_keys(bundle):
    m = verify_bundle(bundle)
    assert set(MANIFEST_KEYS) <= set(m)
    assert m == read_manifest(bundle)
    assert m["carriers"] == ["vehicle", "pedestrian", "quadruped", "drone"]
    assert m["opset"] == 17 and m["format_version"] == 1
    assert set(m["provenance"]) >= {"git_commit", "training_data", "seed", "created_utc"}
    assert m["params"]["adapter"] == m["theta_len"]
    assert m["flops_per_window"]["base"] > 0 and m["flops_per_window"]["adapter"] > 0
    for g in m["graphs"].values():
        assert g["sha256"] == sha256_file(bundle / g["file"])
        for t in g["inputs"] + g["outputs"]:
            assert t["dtype"] == "float32" and t["units"] and t["frame"]
    # every file in the folder is covered by the manifest
    listed = {g["file"] for g in m["graphs"].values()} | set(m["files"]) | {"manifest.json"}
    on_disk = {str(p.relative_to(bundle)) for p in bundle.rglob("*") if p.is_file()}
    assert on_disk == listed


def test_tampered_graph_file_is_named(bundle):
    p = bundle / "head.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"head\.onnx: sha256"):
        verify_bundle(bundle)


def test_tampered_fixture_file_is_named(bundle):
    p = bundle / "fixture" / "encoder.feat.f32"
    data = bytearray(p.read_bytes())
    data[0] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"fixture/encoder\.feat\.f32: sha256"):
        verify_bundle(bundle)


def test_wrong_hash_in_manifest_is_named(bundle):
    _edit_manifest(bundle, lambda m: m["graphs"]["encoder"].__setitem__("sha256", "0" * 64))
    with pytest.raises(BundleError, match=r"encoder\.onnx: sha256 .* does not match"):
        verify_bundle(bundle)


def test_wrong_shape_in_manifest_is_named(bundle):
    def edit(m):
        m["graphs"]["head"]["outputs"][0]["shape"] = [1, 499, 3]
    _edit_manifest(bundle, edit)
    with pytest.raises(BundleError, match=r"head\.onnx: output vel_l0 has shape \[1, 500, 3\], manifest says \[1, 499, 3\]"):
        verify_bundle(bundle)


def test_wrong_input_name_is_named(bundle):
    _edit_manifest(bundle, lambda m: m["graphs"]["adapter_router"]["inputs"][1].__setitem__("name", "weights"))
    with pytest.raises(BundleError, match=r"adapter_router\.onnx: inputs names"):
        verify_bundle(bundle)


def test_missing_file_is_named(bundle):
    (bundle / "theta_init.f32").unlink()
    with pytest.raises(BundleError, match=r"theta_init\.f32: missing"):
        verify_bundle(bundle)


def test_theta_len_disagreement(bundle):
    _edit_manifest(bundle, lambda m: m.__setitem__("theta_len", m["theta_len"] + 1))
    with pytest.raises(BundleError, match=r"theta_init\.f32: .* theta_len"):
        verify_bundle(bundle)


def test_truncated_fixture_array_is_named(bundle):
    p = bundle / "fixture" / "head.vel_l0.f32"
    p.write_bytes(p.read_bytes()[:-4])
    _edit_manifest(bundle, lambda m: m["files"].__setitem__("fixture/head.vel_l0.f32", sha256_file(p)))
    with pytest.raises(BundleError, match=r"fixture/head\.vel_l0\.f32: .* bytes, but fixture/index\.json gives shape"):
        verify_bundle(bundle)


def test_missing_key_and_bad_json(bundle):
    _edit_manifest(bundle, lambda m: m.pop("train_batch"))
    with pytest.raises(BundleError, match=r"manifest\.json: missing keys \['train_batch'\]"):
        verify_bundle(bundle)
    (bundle / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match=r"manifest\.json: not valid JSON"):
        verify_bundle(bundle)


def test_cache_len_disagreement(bundle):
    _edit_manifest(bundle, lambda m: m["cache"].__setitem__("len", m["cache"]["len"] - 1))
    with pytest.raises(BundleError, match=r"manifest\.json: cache len"):
        verify_bundle(bundle)


def test_input_channel_disagreements_are_named(bundle):
    m = verify_bundle(bundle)
    assert m["graphs"]["encoder"]["inputs"][0]["shape"] == [1, m["window"], 9]
    mc_path = bundle / "model_config.json"
    mc = json.loads(mc_path.read_text())
    assert mc["model"]["in_ch"] == 9 and len(mc["normalisation"]["offset"]) == 9

    def rewrite_model_config(fn):
        d = json.loads(mc_path.read_text())
        fn(d)
        mc_path.write_text(json.dumps(d))
        _edit_manifest(bundle, lambda m: m["files"].__setitem__("model_config.json", sha256_file(mc_path)))

    rewrite_model_config(lambda d: d["model"].__setitem__("in_ch", 6))
    with pytest.raises(BundleError, match=r"model_config\.json: model in_ch 6 != the encoder input's 9 channels"):
        verify_bundle(bundle)
    rewrite_model_config(lambda d: (d["model"].__setitem__("in_ch", 9), d["normalisation"]["scale"].pop()))
    with pytest.raises(BundleError, match=r"model_config\.json: normalisation scale has 8 entries"):
        verify_bundle(bundle)


def test_encoder_input_shape_disagreement_is_named(bundle):
    def edit(m):
        m["graphs"]["encoder"]["inputs"][0]["shape"] = [1, m["window"], 7]
    _edit_manifest(bundle, edit)
    with pytest.raises(BundleError, match=r"encoder\.onnx: input imu_l0 has shape \[1, 500, 9\], manifest says \[1, 500, 7\]"):
        verify_bundle(bundle)


def test_anchor_file_size_follows_the_channels(bundle):
    import numpy as np

    m = verify_bundle(bundle)
    data = np.zeros((2, m["window"], 6), "<f4").tobytes()  # 6-channel anchors in a 9-channel bundle
    (bundle / "anchors_imu_l0.f32").write_bytes(data)

    def edit(m):
        m["anchors"] = {"file": "anchors_imu_l0.f32", "windows": 2, "window": m["window"], "channels": 9}
        m["files"]["anchors_imu_l0.f32"] = sha256_file(bundle / "anchors_imu_l0.f32")
    _edit_manifest(bundle, edit)
    with pytest.raises(BundleError, match=r"anchors_imu_l0\.f32: .* bytes, 2 anchor windows of \[500, 9\] need"):
        verify_bundle(bundle)
    _edit_manifest(bundle, lambda m: m["anchors"].__setitem__("channels", 6))
    with pytest.raises(BundleError, match=r"anchors channels 6 != the encoder input's 9"):
        verify_bundle(bundle)


def test_committed_bundle_verifies():
    m = verify_bundle(REPO / "models" / "mosaic-v1")
    assert m["name"] == "mosaic-v1"


def test_malformed_manifest_entry_is_a_bundle_error(bundle):
    _edit_manifest(bundle, lambda m: m.__setitem__("cache", {"feat": [96]}))
    with pytest.raises(BundleError, match=r"manifest\.json: malformed entry"):
        verify_bundle(bundle)
