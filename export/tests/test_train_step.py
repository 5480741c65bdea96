"""The exported adapter train step against torch autograd and torch.optim.Adam."""

import numpy as np
import pytest
import torch

from mosaic_export.bundle import verify_bundle
from mosaic_export.fixture import real_windows, shared_test_bundle
from mosaic_export.model import carrier_prior
from mosaic_export.runner import ort_session
from mosaic_export.train_step import TrainStep, build_cache, split_cache


@pytest.fixture(scope="module")
def setup():
    bundle, net, adapter = shared_test_bundle()
    m = verify_bundle(bundle)
    sess = ort_session(bundle / m["graphs"]["adapter_train_step"]["file"], threads=2)
    b = m["train_batch"]
    ws, _ = real_windows(2 * b)
    x = torch.from_numpy(np.stack([w.imu_l0 for w in ws]))
    y = torch.from_numpy(np.stack([w.vel_l0 for w in ws]))
    with torch.no_grad():
        f, u1, u2, lg = net.encode(x)
        cache = build_cache(f, u1, u2, net.exported_logits(lg))
    theta = torch.from_numpy(np.fromfile(bundle / m["theta_init"], dtype="<f4"))
    prior = carrier_prior(torch.tensor([ws[0].carrier]))
    step = TrainStep(net, adapter)
    return m, sess, step, cache, y, prior, theta


def _run(sess, cache, y, prior, theta, mv, t, lr):
    return sess.run(None, {"cache": cache.numpy(), "target_vel": y.numpy(), "carrier_prior": prior.numpy(),
                           "theta": np.asarray(theta, np.float32), "adam_mv": np.asarray(mv, np.float32),
                           "step_lr": np.array([t, lr], np.float32)})


def test_cache_roundtrip(setup):
    m, _, step, cache, _, _, _ = setup
    parts = split_cache(cache, step.net.cfg.cache_dims())
    assert torch.equal(build_cache(*parts), cache)
    assert cache.shape[1] == m["cache"]["len"]


def test_gradient_matches_autograd(setup):
    m, sess, step, cache, y, prior, theta = setup
    b = m["train_batch"]
    # perturb theta so that every part of the adapter (incl. the zero-initialised router output) is active
    th = theta + 0.02 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(5))
    for rows in (slice(0, b), slice(b, 2 * b)):
        loss, _, mv = _run(sess, cache[rows], y[rows], prior, th, np.zeros((2, th.numel())), 1.0, 1e-3)
        g_onnx = mv[0] / (1.0 - m["adam"]["beta1"])  # from zero moments, m = (1 - beta1) g
        t = th.clone().requires_grad_(True)
        ref_loss = step.loss(cache[rows], y[rows], prior, t)
        (g_ref,) = torch.autograd.grad(ref_loss, t)
        g_ref = g_ref.numpy()
        rel = np.linalg.norm(g_onnx - g_ref) / np.linalg.norm(g_ref)
        assert rel <= 1e-4, rel
        assert abs(float(loss[0]) - float(ref_loss)) <= 1e-4 * max(1.0, abs(float(ref_loss)))
        # the second moment is (1 - beta2) g^2 of the same gradient
        assert np.allclose(mv[1], (1 - m["adam"]["beta2"]) * g_onnx ** 2, rtol=1e-4, atol=1e-12)


def test_ten_adam_steps_match_torch_optim(setup):
    m, sess, step, cache, y, prior, theta = setup
    b = m["train_batch"]
    a = m["adam"]
    lr = 1e-3
    p = torch.nn.Parameter(theta.clone())
    opt = torch.optim.Adam([p], lr=lr, betas=(a["beta1"], a["beta2"]), eps=a["eps"])
    th = theta.numpy().copy()
    mv = np.zeros((2, th.size), np.float32)
    for k in range(1, 11):
        rows = slice(0, b) if k % 2 else slice(b, 2 * b)  # alternate mini-batches
        opt.zero_grad()
        step.loss(cache[rows], y[rows], prior, p).backward()
        opt.step()
        _, th, mv = _run(sess, cache[rows], y[rows], prior, th, mv, float(k), lr)
    diff = float(np.abs(th - p.detach().numpy()).max())
    assert diff <= 1e-4, diff
    moved = float(np.abs(th - theta.numpy()).max())
    assert moved > 5e-3  # 10 steps of lr 1e-3 really moved theta


def test_lr_zero_is_an_evaluation(setup):
    m, sess, step, cache, y, prior, theta = setup
    b = m["train_batch"]
    mv = np.random.default_rng(0).random((2, theta.numel())).astype(np.float32)
    loss, th_out, mv_out = _run(sess, cache[:b], y[:b], prior, theta, mv, 4.0, 0.0)
    assert np.array_equal(th_out, theta.numpy())
    assert np.array_equal(mv_out, mv)
    ref = float(step.loss(cache[:b], y[:b], prior, theta))
    assert abs(float(loss[0]) - ref) <= 1e-4 * max(1.0, abs(ref))
    # t = 0 with lr = 0 (never a real step) must not poison theta with NaN
    _, th0, _ = _run(sess, cache[:b], y[:b], prior, theta, np.zeros_like(mv), 0.0, 0.0)
    assert np.array_equal(th0, theta.numpy())


def test_train_step_reduces_the_loss(setup):
    m, sess, step, cache, y, prior, theta = setup
    b = m["train_batch"]
    th = theta.numpy().copy()
    mv = np.zeros((2, th.size), np.float32)
    first = None
    for k in range(1, 21):
        loss, th, mv = _run(sess, cache[:b], y[:b], prior, th, mv, float(k), 3e-3)
        first = float(loss[0]) if first is None else first
    final = float(_run(sess, cache[:b], y[:b], prior, th, mv, 21.0, 0.0)[0][0])
    assert final < first
