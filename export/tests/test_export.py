"""Every exported graph against PyTorch on real IMU windows, and the graphs' structural rules."""

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from mosaic_export.bundle import verify_bundle
from mosaic_export.fixture import read_fixture, real_windows, shared_test_bundle
from mosaic_export.model import adapted_forward
from mosaic_export.runner import ort_session

TOL = 1e-4
REPO = Path(__file__).resolve().parents[2]
COMMITTED = REPO / "models" / "mosaic-v1"
GRAPHS = ("encoder", "head", "adapter_router", "adapter_residual", "adapter_train_step")


@pytest.fixture(scope="module")
def built():
    bundle, net, adapter = shared_test_bundle()
    m = verify_bundle(bundle)
    sessions = {g: ort_session(bundle / m["graphs"][g]["file"]) for g in GRAPHS}
    return bundle, net, adapter, m, sessions


@pytest.fixture(scope="module")
def windows():
    ws, desc = real_windows(6)
    return ws


def _maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def test_graphs_match_torch_on_real_windows(built, windows):
    bundle, net, adapter, m, s = built
    theta = torch.from_numpy(np.fromfile(bundle / "theta_init.f32", dtype="<f4"))
    theta_alt = theta + 0.1 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(7))
    worst = {}
    for w in windows:
        x = torch.from_numpy(w.imu_l0).unsqueeze(0)
        with torch.no_grad():
            f, u1, u2, lg = net.encode(x)
            lg = net.exported_logits(lg)
        enc = s["encoder"].run(None, {"imu_l0": x.numpy()})
        for name, ref, got in zip(("feat", "skip1", "skip2", "router_logits"), (f, u1, u2, lg), enc):
            worst[f"encoder.{name}"] = max(worst.get(f"encoder.{name}", 0), _maxdiff(ref, got))
        # downstream graphs take the ORT encoder outputs, as the runtime does
        fe, s1, s2, lo = (torch.from_numpy(a) for a in enc)
        wb = torch.softmax(lo, dim=1)
        with torch.no_grad():
            v, var, fm = net.head(fe, s1, s2, wb)
        hv, hs, hf = s["head"].run(None, {"feat": enc[0], "skip1": enc[1], "skip2": enc[2], "routing_weights": wb.numpy()})
        worst["head.vel"] = max(worst.get("head.vel", 0), _maxdiff(v, hv))
        worst["head.var"] = max(worst.get("head.var", 0), _maxdiff(var, hs))
        worst["head.feat_mix"] = max(worst.get("head.feat_mix", 0), _maxdiff(fm, hf))
        assert np.all(hs > 0)
        for th in (theta, theta_alt):
            with torch.no_grad():
                delta = adapter.router_delta(fe, th)
                va, sa, wa, fma = adapted_forward(net, adapter, fe, s1, s2, lo, th)
                dv, ds, gate = adapter.residual(fe, fma, s1, s2, th)
            d = s["adapter_router"].run(None, {"feat": enc[0], "theta": th.numpy()})[0]
            worst["adapter_router"] = max(worst.get("adapter_router", 0), _maxdiff(delta, d))
            # composed in numpy from ORT outputs, exactly as the runtime composes
            wp = torch.softmax(lo + m["beta"] * torch.from_numpy(d), dim=1).numpy()
            ov, os_, ofm = s["head"].run(None, {"feat": enc[0], "skip1": enc[1], "skip2": enc[2], "routing_weights": wp})
            rdv, rds, rg = s["adapter_residual"].run(None, {"feat": enc[0], "feat_mix": ofm, "skip1": enc[1],
                                                           "skip2": enc[2], "theta": th.numpy()})
            worst["adapter_residual.dvel"] = max(worst.get("adapter_residual.dvel", 0), _maxdiff(dv, rdv))
            worst["adapter_residual.gate"] = max(worst.get("adapter_residual.gate", 0), _maxdiff(gate, rg))
            vel = ov + rg.reshape(1, 1, 1) * rdv
            var2 = os_ + rg.reshape(1, 1, 1) * np.log1p(np.exp(rds))
            worst["adapted.vel"] = max(worst.get("adapted.vel", 0), _maxdiff(va, vel))
            worst["adapted.var"] = max(worst.get("adapted.var", 0), _maxdiff(sa, var2))
    assert all(v <= TOL for v in worst.values()), worst
    # the two thetas really produce different adapted outputs (the swap is visible)
    assert _maxdiff(adapter.router_delta(fe, theta), adapter.router_delta(fe, theta_alt)) > 1e-3


def test_input_windows_carry_the_model_channels(built, windows):
    bundle, net, _, m, _ = built
    assert net.cfg.in_ch == 9 and m["graphs"]["encoder"]["inputs"][0]["shape"] == [1, 500, 9]
    assert read_fixture(bundle)["imu_l0"].shape[-1] == 9
    assert all(w.imu_l0.shape == (500, 9) for w in windows)
    ws6, _ = real_windows(6, channels=6)  # a 6-channel model's windows: the first six channels
    assert [w.source for w in ws6] == [w.source for w in windows]
    assert all(np.array_equal(a.imu_l0, b.imu_l0[:, :6]) for a, b in zip(ws6, windows))


def test_graph_structure_opset_domain_and_io_limits(built):
    bundle, _, _, m, _ = built
    for g in GRAPHS:
        model = onnx.load(str(bundle / m["graphs"][g]["file"]))
        onnx.checker.check_model(model, full_check=True)
        assert {o.domain for o in model.opset_import} <= {"", "ai.onnx"}
        assert [o.version for o in model.opset_import] == [17]
        assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}, g
        init = {i.name for i in model.graph.initializer}
        ins = [i for i in model.graph.input if i.name not in init]
        assert len(ins) <= 6 and len(model.graph.output) <= 4
        for v in list(ins) + list(model.graph.output):  # fixed shapes, no symbolic dims
            dims = v.type.tensor_type.shape.dim
            assert all(d.HasField("dim_value") and d.dim_value > 0 for d in dims), (g, v.name)
    names = {g: [i["name"] for i in m["graphs"][g]["inputs"]] for g in GRAPHS}
    assert names["encoder"] == ["imu_l0"]
    assert names["head"] == ["feat", "skip1", "skip2", "routing_weights"]
    assert names["adapter_router"] == ["feat", "theta"]
    assert names["adapter_residual"] == ["feat", "feat_mix", "skip1", "skip2", "theta"]
    assert names["adapter_train_step"] == ["cache", "target_vel", "carrier_prior", "theta", "adam_mv", "step_lr"]
    outs = {g: [o["name"] for o in m["graphs"][g]["outputs"]] for g in GRAPHS}
    assert outs["encoder"] == ["feat", "skip1", "skip2", "router_logits"]
    assert outs["head"] == ["vel_l0", "var_l0", "feat_mix"]
    assert outs["adapter_residual"] == ["dvel", "dvar_raw", "gate"]
    assert outs["adapter_train_step"] == ["loss", "theta_out", "adam_mv_out"]


def _fixture_replays(bundle: Path):
    m = verify_bundle(bundle)
    fx = read_fixture(bundle)
    s = {g: ort_session(bundle / m["graphs"][g]["file"]) for g in GRAPHS}
    theta = np.fromfile(bundle / m["theta_init"], dtype="<f4")
    worst = 0.0
    for i in range(fx["imu_l0"].shape[0]):
        enc = s["encoder"].run(None, {"imu_l0": fx["imu_l0"][i]})
        worst = max(worst, _maxdiff(enc[0], fx["encoder/feat"][i]), _maxdiff(enc[3], fx["encoder/router_logits"][i]))
        w = fx["base/routing_weights"][i]
        hv, hs, _ = s["head"].run(None, {"feat": enc[0], "skip1": enc[1], "skip2": enc[2], "routing_weights": w})
        worst = max(worst, _maxdiff(hv, fx["head/vel_l0"][i]), _maxdiff(hs, fx["head/var_l0"][i]))
        for tag, th in (("adapted", theta), ("adapted_alt", fx["theta_alt"])):
            d = s["adapter_router"].run(None, {"feat": enc[0], "theta": th})[0]
            lo = enc[3] + m["beta"] * d
            wp = np.exp(lo - lo.max()) / np.exp(lo - lo.max()).sum()
            ov, os_, ofm = s["head"].run(None, {"feat": enc[0], "skip1": enc[1], "skip2": enc[2], "routing_weights": wp.astype(np.float32)})
            dv, ds, g = s["adapter_residual"].run(None, {"feat": enc[0], "feat_mix": ofm, "skip1": enc[1], "skip2": enc[2], "theta": th})
            worst = max(worst, _maxdiff(ov + g * dv, fx[f"{tag}/vel_l0"][i]),
                        _maxdiff(os_ + g * np.log1p(np.exp(ds)), fx[f"{tag}/var_l0"][i]))
    lo, th1, mv1 = s["adapter_train_step"].run(None, {
        "cache": fx["train_step/cache"], "target_vel": fx["train_step/target_vel"],
        "carrier_prior": fx["train_step/carrier_prior"], "theta": theta,
        "adam_mv": fx["train_step/adam_mv"], "step_lr": fx["train_step/step_lr"]})
    worst = max(worst, _maxdiff(lo, fx["train_step/loss"]) / max(1.0, abs(float(lo[0]))), _maxdiff(th1, fx["train_step/theta_out"]))
    le, th2, mv2 = s["adapter_train_step"].run(None, {
        "cache": fx["train_step/cache"], "target_vel": fx["train_step/target_vel"],
        "carrier_prior": fx["train_step/carrier_prior"], "theta": th1, "adam_mv": mv1,
        "step_lr": fx["train_step_eval/step_lr"]})
    assert np.array_equal(th2, th1) and np.array_equal(mv2, mv1)
    worst = max(worst, _maxdiff(le, fx["train_step_eval/loss"]) / max(1.0, abs(float(le[0]))))
    return worst


def test_fixture_replays_in_onnxruntime(built):
    assert _fixture_replays(built[0]) <= TOL


def test_committed_bundle_verifies_and_its_fixture_replays():
    assert (COMMITTED / "manifest.json").is_file(), "models/mosaic-v1 is missing: run mosaic_export.export_onnx"
    assert _fixture_replays(COMMITTED) <= TOL

