"""The base-model training command: data checks, augmentation, variants, resume and export."""

import json
import math

import numpy as np
import pytest
import torch

from mosaic_export import CARRIERS
from mosaic_export.bundle import verify_bundle
from mosaic_export.model import ModelConfig, MosaicNet
from mosaic_export.train import (
    TrainError,
    augment,
    augment_mounting,
    batch_loss,
    cosine_lr,
    load_windows,
    lowpass,
    parse_yaw_aug,
    routing_weights,
    run,
    synthetic_windows,
    write_synthetic_dir,
)


def test_load_windows_rejects_bad_files(tmp_path):
    good = synthetic_windows(4, 0)
    np.savez(tmp_path / "ok.npz", **good)
    assert len(load_windows(tmp_path / "ok.npz")) == 4
    bad = dict(good)
    bad.pop("weight")
    np.savez(tmp_path / "a.npz", **bad)
    with pytest.raises(TrainError, match=r"missing arrays \['weight'\]"):
        load_windows(tmp_path / "a.npz")
    bad = dict(good, vel_l0=good["vel_l0"][:, :499])
    np.savez(tmp_path / "b.npz", **bad)
    with pytest.raises(TrainError, match="vel_l0 shape"):
        load_windows(tmp_path / "b.npz")
    bad = dict(good, carrier=np.array([0, 1, 2, 7]))
    np.savez(tmp_path / "c.npz", **bad)
    with pytest.raises(TrainError, match="carrier must be integers"):
        load_windows(tmp_path / "c.npz")
    imu = good["imu_l0"].copy()
    imu[1, 3, 2] = np.nan
    np.savez(tmp_path / "d.npz", **dict(good, imu_l0=imu))
    with pytest.raises(TrainError, match="non-finite"):
        load_windows(tmp_path / "d.npz")
    with pytest.raises(TrainError, match="not found"):
        load_windows(tmp_path / "missing.npz")


def test_load_windows_channel_counts(tmp_path):
    good = synthetic_windows(4, 0)
    assert good["imu_l0"].shape == (4, 500, 9)
    np.savez(tmp_path / "nine.npz", **good)
    ws = load_windows(tmp_path / "nine.npz")
    assert ws.imu_l0.shape == (4, 500, 9) and torch.equal(ws.imu_l0, torch.from_numpy(good["imu_l0"]))
    ws6 = load_windows(tmp_path / "nine.npz", channels=6)  # a 6-channel model: the first six channels
    assert ws6.imu_l0.shape == (4, 500, 6) and torch.equal(ws6.imu_l0, ws.imu_l0[..., :6])
    old = dict(good, imu_l0=good["imu_l0"][..., :6])  # a windows file from before up_imu
    np.savez(tmp_path / "six.npz", **old)
    assert load_windows(tmp_path / "six.npz", channels=6).imu_l0.shape == (4, 500, 6)
    with pytest.raises(TrainError, match=r"has 6 channels .* 9-channel model needs the up_imu channels .* --in-ch 6"):
        load_windows(tmp_path / "six.npz")
    for c in (3, 7, 12):
        bad = dict(good, imu_l0=np.zeros((4, 500, c), np.float32))
        np.savez(tmp_path / f"c{c}.npz", **bad)
        with pytest.raises(TrainError, match=rf"imu_l0 shape \(4, 500, {c}\), expected \(N, 500, 9\)"):
            load_windows(tmp_path / f"c{c}.npz")
    with pytest.raises(TrainError, match="input channels"):
        load_windows(tmp_path / "nine.npz", channels=8)


def test_augment_rotates_window_and_labels_together():
    d = synthetic_windows(3, 1)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    gen = torch.Generator().manual_seed(0)
    ai, av = augment(imu, vel, gen, 0.0, 0.0)
    # z (gravity) components unchanged, horizontal norms preserved
    assert torch.allclose(ai[..., 2], imu[..., 2]) and torch.allclose(av[..., 2], vel[..., 2])
    assert torch.allclose(ai[..., 0:2].norm(dim=-1), imu[..., 0:2].norm(dim=-1), atol=1e-4)
    # one rotation per window for acc, gyro and velocity: the horizontal angle between acc and v is kept
    def ang(a, b):
        return torch.atan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], (a[..., :2] * b[..., :2]).sum(-1))
    assert torch.allclose(torch.cos(ang(ai[..., 0:3], av)), torch.cos(ang(imu[..., 0:3], vel)), atol=1e-3)
    assert not torch.allclose(av, vel)  # it did rotate
    ni, _ = augment(imu, vel, torch.Generator().manual_seed(0), 0.1, 0.01)
    noise = (ni - ai)
    assert 0.05 < float(noise[..., :3].std()) < 0.2 and 0.005 < float(noise[..., 3:6].std()) < 0.02


def test_augment_passes_the_up_channels_through_bit_identical():
    d = synthetic_windows(32, 4)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    # tilted bodies: any unit up vector (the synthetic windows are level)
    up = torch.randn(32, 500, 3, generator=torch.Generator().manual_seed(2))
    imu[..., 6:9] = up / up.norm(dim=-1, keepdim=True)
    ai, av = augment(imu, vel, torch.Generator().manual_seed(0), 0.1, 0.01, lowpass_prob=1.0)
    assert ai.shape == imu.shape
    assert torch.equal(ai[..., 6:9], imu[..., 6:9]), "yaw, noise and low-pass leave up_imu alone"
    assert not torch.allclose(ai[..., 0:6], imu[..., 0:6], atol=1e-2) and not torch.allclose(av, vel)
    # a 6-channel batch stays 6 channels, with the same acc/gyro as the 9-channel one
    a6, v6 = augment(imu[..., :6].contiguous(), vel, torch.Generator().manual_seed(0), 0.1, 0.01, lowpass_prob=1.0)
    assert a6.shape == (32, 500, 6) and torch.allclose(a6, ai[..., :6], atol=1e-5) and torch.equal(v6, av)


def test_augment_yaw_range_limits_the_rotation():
    d = synthetic_windows(64, 1)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    same, _ = augment(imu, vel, torch.Generator().manual_seed(0), 0.0, 0.0, yaw_range_rad=0.0)
    assert torch.allclose(same, imu, atol=1e-5), "no rotation with a zero range"

    def yaw_of_rotation(a, b):  # rotation angle from b to a, per window, from the first sample's acc
        return torch.atan2(b[:, 0, 0] * a[:, 0, 1] - b[:, 0, 1] * a[:, 0, 0], (a[:, 0, :2] * b[:, 0, :2]).sum(-1))

    lim = math.radians(20.0)
    ai, _ = augment(imu, vel, torch.Generator().manual_seed(1), 0.0, 0.0, yaw_range_rad=2 * lim)
    psi = yaw_of_rotation(ai, imu)
    assert float(psi.abs().max()) <= lim + 1e-3 and float(psi.abs().max()) > 0.5 * lim
    full, _ = augment(imu, vel, torch.Generator().manual_seed(1), 0.0, 0.0)
    assert float(yaw_of_rotation(full, imu).abs().max()) > 2.0, "the default spans the full circle"


def test_augment_per_window_widths_and_the_width_spec():
    d = synthetic_windows(64, 2)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    width = torch.zeros(64)
    width[32:] = 2 * math.pi  # first half kept, second half any heading
    ai, _ = augment(imu, vel, torch.Generator().manual_seed(3), 0.0, 0.0, yaw_range_rad=width)
    assert torch.allclose(ai[:32], imu[:32], atol=1e-5)
    assert not torch.allclose(ai[32:], imu[32:], atol=1e-2)

    assert parse_yaw_aug("360") == [360.0] * len(CARRIERS)
    widths = parse_yaw_aug("pedestrian=360, default=30")
    assert widths == [360.0 if c == "pedestrian" else 30.0 for c in CARRIERS]
    assert parse_yaw_aug("vehicle=0") == [0.0 if c == "vehicle" else 360.0 for c in CARRIERS]
    for bad in ("cat=30", "vehicle", "vehicle=fast", "vehicle=400"):
        with pytest.raises(TrainError):
            parse_yaw_aug(bad)


def test_lowpass_keeps_motion_and_removes_vibration():
    t = torch.arange(500) / 200.0
    slow, fast = torch.sin(2 * math.pi * 2.0 * t), torch.sin(2 * math.pi * 80.0 * t)
    x = torch.stack([slow, fast, torch.full_like(t, 9.81)], dim=1)[None].repeat(2, 1, 1)
    y = lowpass(x, torch.tensor([30.0, 95.0]))
    inner = slice(50, 450)
    ratio = lambda a, b: float(a[inner].std() / b[inner].std())  # noqa: E731
    assert ratio(y[0, :, 0], slow) > 0.99 and ratio(y[0, :, 1], fast) < 0.05  # 30 Hz cutoff
    assert ratio(y[1, :, 1], fast) > 0.5  # a 95 Hz cutoff keeps most of an 80 Hz tone
    assert torch.allclose(y[:, :, 2], x[:, :, 2], atol=1e-4)  # unit gain at DC, edges included
    # augment applies it to the chosen windows only and never to the labels
    d = synthetic_windows(16, 3)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    none, v0 = augment(imu, vel, torch.Generator().manual_seed(5), 0.0, 0.0, 0.0, lowpass_prob=0.0)
    some, v1 = augment(imu, vel, torch.Generator().manual_seed(5), 0.0, 0.0, 0.0, lowpass_prob=1.0)
    assert torch.allclose(none, imu, atol=1e-5) and torch.equal(v0, v1)
    assert not torch.allclose(some, imu, atol=1e-4)


def test_mounting_augmentation_rotates_only_up_imu():
    d = synthetic_windows(400, 4)
    imu = torch.from_numpy(d["imu_l0"])
    gen = torch.Generator().manual_seed(7)
    same = augment_mounting(imu, gen, torch.zeros(400))
    assert torch.allclose(same, imu, atol=1e-6), "zero sigma keeps the mounting"
    any_ = augment_mounting(imu, gen, torch.full((400,), math.inf))
    assert torch.equal(any_[:, :, :6], imu[:, :, :6]), "acc and gyro untouched"
    up = any_[:, :, 6:9]
    assert torch.allclose(up.norm(dim=2), torch.ones(400, 500), atol=1e-5)
    assert torch.allclose(up[:, 0], up[:, -1]), "one rotation per window"
    assert float(up[:, 0].mean(0).norm()) < 0.15 and float(up[:, 0, 2].min()) < -0.9, "any orientation"
    small = augment_mounting(imu, gen, torch.full((400,), math.radians(3.0)))
    ang = torch.rad2deg(torch.acos(small[:, 0, 8].clamp(-1, 1)))  # level body: up was [0, 0, 1]
    assert 1.0 < float(ang.mean()) < 8.0 and float(ang.max()) < 20.0
    six = imu[:, :, :6]
    assert augment_mounting(six, gen, torch.full((400,), math.inf)) is six


def test_variant_routing_semantics():
    logits = torch.tensor([[0.5, 2.0, -1.0, 0.0], [3.0, 0.0, 0.0, 0.0]])
    car = torch.tensor([2, 1])
    for variant in ("mosaic", "onehot", "single_carrier", "single_expert"):
        net = MosaicNet(ModelConfig(variant=variant))
        w = routing_weights(net, logits, car, training=True)
        assert torch.allclose(w.sum(dim=1), torch.ones(2), atol=1e-5), variant
        if variant == "onehot":
            assert torch.equal(w.detach(), torch.tensor([[0.0, 1, 0, 0], [1, 0, 0, 0]]))
        if variant == "single_carrier":
            assert torch.equal(w, torch.tensor([[0.0, 0, 1, 0], [0, 1, 0, 0]]))
        if variant == "mosaic":
            assert float(w.max()) < 1.0 and float(w.min()) > 0.0
        we = routing_weights(net, logits, car, training=False)
        assert torch.allclose(we, torch.softmax(logits * net.cfg.export_logit_scale, dim=1))


@pytest.mark.parametrize("variant", ["mosaic", "single_expert", "onehot", "single_carrier"])
def test_every_variant_trains_a_step(variant):
    torch.manual_seed(0)
    d = synthetic_windows(4, 2)
    net = MosaicNet(ModelConfig(variant=variant))
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    car, wt = torch.from_numpy(d["carrier"]), torch.from_numpy(d["weight"])
    loss, terms, _, _ = batch_loss(net, imu, vel, car, wt, 0.1, 0.1, training=True)
    loss.backward()
    assert math.isfinite(float(loss))
    enc_grad = net.encoder.stem.conv.weight.grad
    assert enc_grad is not None and float(enc_grad.abs().sum()) > 0
    assert float(net.router.prototypes.grad.abs().sum()) > 0
    # the routing loss reaches the encoder only where routing shapes the features (mosaic, onehot)
    grads = []
    for lam in (0.0, 5.0):
        net.zero_grad()
        torch.manual_seed(1)  # same Gumbel draw
        loss, _, _, _ = batch_loss(net, imu, vel, car, wt, 0.0, lam, training=True)
        loss.backward()
        grads.append(net.encoder.stem.conv.weight.grad.clone())
    same = torch.allclose(grads[0], grads[1], rtol=1e-5, atol=1e-8)
    assert same == (variant in ("single_expert", "single_carrier")), variant


def test_cosine_lr_endpoints():
    assert cosine_lr(1, 100, 1e-3, 1e-5) == pytest.approx(1e-3)
    assert cosine_lr(100, 100, 1e-3, 1e-5) == pytest.approx(1e-5)
    assert 1e-5 < cosine_lr(50, 100, 1e-3, 1e-5) < 1e-3


def test_train_resume_and_export(tmp_path):
    win = tmp_path / "windows"
    write_synthetic_dir(win, 24, 8, seed=3)
    out = tmp_path / "run"
    # the single_expert ablation has a structurally different head: train and export it end to end
    common = ["--windows", str(win), "--out", str(out), "--batch", "8", "--seed", "1", "--variant", "single_expert"]
    r = run(common + ["--epochs", "3", "--max-minutes", "0"])  # stops after the first epoch
    assert len(r["history"]) == 1
    for f in ("last.pt", "best.pt", "history.json", "loss_curve.png"):
        assert (out / f).is_file(), f
    bundle = tmp_path / "bundle"
    r = run(common + ["--epochs", "3", "--resume", "--export", str(bundle)])
    hist = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2, 3]
    assert hist[-1]["lr"] == pytest.approx(1e-5)
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert set(hist[-1]["val"]["vel_rmse_mps"]) <= {"vehicle", "pedestrian", "quadruped", "drone"}
    m = verify_bundle(bundle)
    enc_in = m["graphs"]["encoder"]["inputs"][0]
    assert enc_in["shape"] == [1, 500, 9] and "up_imu" in enc_in["units"] and enc_in["frame"] == "L0"
    assert "imu_l0 [1, 500, 9]" in (bundle / "README.md").read_text()
    assert json.loads((bundle / "model_config.json").read_text())["model"]["in_ch"] == 9
    assert "training_report.md" in m["files"] and "loss_curve.png" in m["files"]
    report = (bundle / "training_report.md").read_text()
    assert "velocity RMSE" in report and "Data mix" in report and m["provenance"]["git_commit"]
    assert "training NLL: plain;" in report
    assert m["provenance"]["checkpoint_epoch"] in (1, 2, 3) and m["provenance"]["variant"] == "single_expert"
    assert m["params"]["base"] < 300_000  # one expert instead of four
    with pytest.raises(TrainError, match="trained as single_expert"):
        run(common[:-2] + ["--epochs", "3", "--resume", "--variant", "onehot"])
    with pytest.raises(TrainError, match=r"in_ch 9\) with another config"):
        run(common + ["--epochs", "3", "--resume", "--in-ch", "6"])
    # the export command on a checkpoint goes through the same export_checkpoint; a bad path is an error
    from mosaic_export.export_onnx import main as export_main

    assert export_main(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "b3")]) == 2
    assert not (tmp_path / "b3").exists()


def test_six_channel_model_trains_and_exports_from_nine_channel_windows(tmp_path):
    from mosaic_export.fixture import read_fixture

    win = tmp_path / "windows"
    write_synthetic_dir(win, 16, 4, seed=5)
    with np.load(win / "train.npz") as z:
        assert z["imu_l0"].shape[2] == 9
    out, bundle = tmp_path / "run6", tmp_path / "bundle6"
    r = run(["--windows", str(win), "--out", str(out), "--batch", "8", "--epochs", "1", "--in-ch", "6",
             "--export", str(bundle)])
    assert len(r["history"]) == 1
    ck = torch.load(out / "best.pt", map_location="cpu", weights_only=False)
    assert ck["model_config"]["in_ch"] == 6
    m = verify_bundle(bundle)
    enc_in = m["graphs"]["encoder"]["inputs"][0]
    assert enc_in["shape"] == [1, 500, 6] and "up_imu" not in enc_in["units"]
    mc = json.loads((bundle / "model_config.json").read_text())
    assert mc["model"]["in_ch"] == 6 and len(mc["normalisation"]["offset"]) == 6 == len(mc["normalisation"]["scale"])
    assert read_fixture(bundle)["imu_l0"].shape[-1] == 6
    assert "imu_l0 [1, 500, 6]" in (bundle / "README.md").read_text()
    assert "input channels 6" in (bundle / "training_report.md").read_text()


def test_any_mounting_names_carriers():
    from mosaic_export.train import parse_args

    base = ["--windows", "w", "--out", "o"]
    assert parse_args(base).any_mounting == ["pedestrian"]
    assert parse_args(base + ["--any-mounting", "pedestrian,quadruped"]).any_mounting == ["pedestrian", "quadruped"]
    assert parse_args(base + ["--any-mounting", ""]).any_mounting == []
    with pytest.raises(SystemExit):
        parse_args(base + ["--any-mounting", "pedestrain"])  # a typo must not silently disable it


def test_nll_beta_flag_and_its_effect_on_the_training_loss_only():
    from mosaic_export.train import parse_args

    base = ["--windows", "w", "--out", "o"]
    assert parse_args(base).nll_beta == 0.0
    assert parse_args(base + ["--nll-beta", "0.5"]).nll_beta == 0.5
    for flag in ("--nll-beta", "--lowpass-prob"):  # both take a number in [0, 1]
        for bad in ("-0.1", "1.5", "half"):
            with pytest.raises(SystemExit):
                parse_args(base + [flag, bad])
    assert parse_args(base + ["--lowpass-prob", "0.5"]).lowpass_prob == 0.5
    torch.manual_seed(0)
    d = synthetic_windows(4, 2)
    net = MosaicNet(ModelConfig())
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    car, wt = torch.from_numpy(d["carrier"]), torch.from_numpy(d["weight"])
    out = {}
    for beta in (0.0, 1.0):
        net.zero_grad()
        torch.manual_seed(1)  # same Gumbel draw
        loss, terms, _, _ = batch_loss(net, imu, vel, car, wt, 0.1, 0.1, training=True, nll_beta=beta)
        loss.backward()
        out[beta] = (float(loss), terms["nll"], net.encoder.stem.conv.weight.grad.clone())
    assert out[0.0][0] != pytest.approx(out[1.0][0])
    assert out[0.0][1] != pytest.approx(out[1.0][1])
    assert not torch.allclose(out[0.0][2], out[1.0][2])
    # the default is the plain NLL
    torch.manual_seed(1)
    plain, _, _, _ = batch_loss(net, imu, vel, car, wt, 0.1, 0.1, training=True)
    assert float(plain) == pytest.approx(out[0.0][0])


def test_nll_beta_run_names_it_in_the_training_report(tmp_path):
    win = tmp_path / "windows"
    write_synthetic_dir(win, 16, 8, seed=4)
    bundle = tmp_path / "bundle"
    run(["--windows", str(win), "--out", str(tmp_path / "run"), "--batch", "8", "--epochs", "1",
         "--nll-beta", "0.5", "--export", str(bundle)])
    assert "training NLL: beta-NLL, beta 0.5;" in (bundle / "training_report.md").read_text()
    verify_bundle(bundle)


def test_weight_average_follows_the_weights_and_resumes(tmp_path):
    from mosaic_export.train import WeightAverage

    torch.manual_seed(0)
    net = MosaicNet(ModelConfig())
    avg = WeightAverage(net, 0.9)
    first = [p.detach().clone() for p in net.parameters()]
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    for _ in range(200):
        avg.update(net)
    # after many updates at fixed weights the average has converged onto them ...
    for a, p in zip(avg.net.parameters(), net.parameters()):
        assert torch.allclose(a, p, atol=1e-6)
    # ... and a single update moves it only part of the way (here by 1 - 0.9 of the gap)
    avg2 = WeightAverage(net, 0.9)
    avg2.steps = 1000
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    avg2.update(net)
    for a, p0 in zip(avg2.net.parameters(), first):
        assert torch.allclose(a, p0 + 1.1, atol=1e-5)
    with pytest.raises(TrainError, match="ema-decay"):
        WeightAverage(net, 1.0)

    win = tmp_path / "windows"
    write_synthetic_dir(win, 24, 8, seed=3)
    out = tmp_path / "run"
    common = ["--windows", str(win), "--out", str(out), "--batch", "8", "--seed", "2", "--ema-decay", "0.9"]
    run(common + ["--epochs", "2", "--max-minutes", "0"])
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["ema_steps"] == 3  # 24 windows, batch 8
    # the exported / validated weights are the average, not the raw weights
    assert any(not torch.equal(ck["model"][k], ck["train_model"][k]) for k in ck["model"])
    with pytest.raises(TrainError, match="with --ema-decay"):
        run(common[:-2] + ["--epochs", "2", "--resume"])
    bundle = tmp_path / "bundle"
    run(common + ["--epochs", "2", "--resume", "--export", str(bundle)])
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["ema_steps"] == 6 and ck["epoch"] == 2
    assert "moving average, decay 0.9" in (bundle / "training_report.md").read_text()
    verify_bundle(bundle)


def test_reweight_recordings_shifts_the_real_share_and_keeps_the_carriers_balanced():
    from mosaic_export.train import WindowSet, reweight_recordings

    # drone: 2 recorded + 2 simulated windows; pedestrian: 1 simulated window only
    seq = np.array(["ansfl_h1", "euroc_x", "sim_drone_1", "sim_drone_2", "sim_pedestrian_1"])
    car = torch.tensor([3, 3, 3, 3, 1])
    data = WindowSet(torch.zeros(5, 500, 9), torch.zeros(5, 500, 3), car,
                     torch.tensor([1.0, 1.0, 1.0, 1.0, 4.0]), seq)
    w = reweight_recordings(data, 3.0)
    assert float(w[car == 3].sum()) == pytest.approx(4.0) and float(w[4]) == pytest.approx(4.0)
    assert w[:2].tolist() == pytest.approx([1.5, 1.5]) and w[2:4].tolist() == pytest.approx([0.5, 0.5])
    assert torch.equal(reweight_recordings(data, 1.0), data.weight)
    assert torch.equal(data.weight, torch.tensor([1.0, 1.0, 1.0, 1.0, 4.0]))  # the input is not modified
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(TrainError, match="real-weight"):
            reweight_recordings(data, bad)


def test_context_dilations_train_export_and_resume_check(tmp_path):
    from mosaic_export.fixture import read_fixture
    from mosaic_export.runner import ort_session
    from mosaic_export.train import parse_args

    base = ["--windows", "w", "--out", "o"]
    assert parse_args(base).context_dilations == ()
    assert parse_args(base + ["--context-dilations", "2,4,8"]).context_dilations == (2, 4, 8)
    for bad in ("2,x", "0", "-2"):
        with pytest.raises(SystemExit):
            parse_args(base + ["--context-dilations", bad])
    win = tmp_path / "windows"
    write_synthetic_dir(win, 16, 4, seed=6)
    out, bundle = tmp_path / "runc", tmp_path / "bundlec"
    common = ["--windows", str(win), "--out", str(out), "--batch", "8", "--context-dilations", "2,4"]
    run(common + ["--epochs", "1", "--export", str(bundle)])
    ck = torch.load(out / "best.pt", map_location="cpu", weights_only=False)
    assert tuple(ck["model_config"]["ctx_dilations"]) == (2, 4)
    verify_bundle(bundle)
    assert json.loads((bundle / "model_config.json").read_text())["model"]["ctx_dilations"] == [2, 4]
    assert "feature context dilations [2, 4]" in (bundle / "training_report.md").read_text()
    # the exported encoder carries the dilated convs and reproduces the checkpoint's network
    net = MosaicNet(ModelConfig(**ck["model_config"])).eval()
    net.load_state_dict(ck["model"])
    x = read_fixture(bundle)["imu_l0"][0].astype(np.float32)  # [1, 500, 9]
    got = ort_session(bundle / "encoder.onnx").run(None, {"imu_l0": x})[0]
    with torch.no_grad():
        ref = net.encode(torch.from_numpy(x))[0].numpy()
    assert float(np.max(np.abs(got - ref))) < 1e-4
    with pytest.raises(TrainError, match=r"with another config: ctx_dilations \(2, 4\) -> \(2, 8\)"):
        run(common[:-1] + ["2,8", "--epochs", "2", "--resume"])
    # a checkpoint written before the field existed resumes as the default (no context convs)
    out0 = tmp_path / "run0"
    plain = ["--windows", str(win), "--out", str(out0), "--batch", "8"]
    run(plain + ["--epochs", "1"])
    ck = torch.load(out0 / "last.pt", map_location="cpu", weights_only=False)
    del ck["model_config"]["ctx_dilations"]
    torch.save(ck, out0 / "last.pt")
    assert [h["epoch"] for h in run(plain + ["--epochs", "2", "--resume"])["history"]] == [1, 2]


def test_augment_bias_offsets_are_constant_per_window_and_off_by_default():
    d = synthetic_windows(256, 3)
    imu, vel = torch.from_numpy(d["imu_l0"]), torch.from_numpy(d["vel_l0"])
    plain, pv = augment(imu, vel, torch.Generator().manual_seed(5), 0.0, 0.0, yaw_range_rad=0.0)
    zero, zv = augment(imu, vel, torch.Generator().manual_seed(5), 0.0, 0.0, yaw_range_rad=0.0,
                       acc_bias_sigma=0.0, gyro_bias_sigma=0.0)
    assert torch.equal(plain, zero) and torch.equal(pv, zv), "sigma 0 draws nothing"
    biased, bv = augment(imu, vel, torch.Generator().manual_seed(5), 0.0, 0.0, yaw_range_rad=0.0,
                         acc_bias_sigma=0.2, gyro_bias_sigma=0.01)
    off = biased - plain
    assert torch.equal(bv, pv), "labels keep the true velocity"
    # one offset per window and axis, the same at every sample
    assert float((off[:, :, 0:6] - off[:, :1, 0:6]).abs().max()) < 1e-5
    acc_sd, gyr_sd = float(off[:, 0, 0:3].std()), float(off[:, 0, 3:6].std())
    assert 0.17 < acc_sd < 0.23 and 0.0085 < gyr_sd < 0.0115, (acc_sd, gyr_sd)
    assert torch.equal(off[..., 6:9], torch.zeros_like(off[..., 6:9])), "up_imu untouched"
