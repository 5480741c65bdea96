import math

import pytest
import torch

from mosaic_export import CARRIERS
from mosaic_export.model import (
    Adapter,
    AdapterConfig,
    ModelConfig,
    MosaicNet,
    VAR_FLOOR_MPS2,
    adapted_forward,
    adapter_init_theta,
    adapter_layout,
    carrier_prior,
    count_params,
    interp_matrix,
    kl_to_prior,
    nll_vel_terms,
    norm_offset_scale,
    prototype_orth,
)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return MosaicNet(ModelConfig()).eval()


def test_shapes_lengths_and_cache_dims(net):
    cfg = net.cfg
    assert cfg.lengths() == (250, 125, 63)
    x = torch.randn(2, 500, net.cfg.in_ch)
    with torch.no_grad():
        f, u1, u2, lg = net.encode(x)
        v, s, fm = net.head(f, u1, u2, torch.softmax(lg, dim=1))
    assert f.shape == (2, 96, 63) and u1.shape == (2, 48, 250) and u2.shape == (2, 64, 125)
    assert lg.shape == (2, 4) and v.shape == (2, 500, 3) and s.shape == (2, 500, 3) and fm.shape == f.shape
    assert bool((s >= VAR_FLOOR_MPS2).all())
    cd = cfg.cache_dims()
    assert cd["len"] == 96 * 63 + 48 * 250 + 64 * 125 + 4


def test_input_channels_and_their_normalisation():
    assert ModelConfig().in_ch == 9, "new models take acc, gyro and up_imu"
    off9, sc9 = norm_offset_scale(9)
    assert off9[6:] == [0.0, 0.0, 0.0] and sc9[6:] == [1.0, 1.0, 1.0], "up_imu is not normalised"
    assert norm_offset_scale(6) == (off9[:6], sc9[:6]) and off9[2] == 9.81
    for c in (6, 9):
        torch.manual_seed(0)
        n = MosaicNet(ModelConfig(in_ch=c)).eval()
        assert n.encoder.stem.conv.weight.shape[1] == c
        assert n.norm_offset.flatten().tolist() == pytest.approx(norm_offset_scale(c)[0])
        assert n.norm_scale.flatten().tolist() == pytest.approx(norm_offset_scale(c)[1])
        with torch.no_grad():
            f, _, _, lg = n.encode(torch.randn(1, 500, c))
        assert f.shape == (1, 96, 63) and lg.shape == (1, 4)
    with pytest.raises(ValueError, match="in_ch"):
        MosaicNet(ModelConfig(in_ch=7))


def test_parameter_budget(net):
    base = count_params(net)
    assert 300_000 <= base <= 600_000, base
    p = Adapter(net.cfg).theta_len
    assert 50_000 <= p <= 150_000, p


def test_router_logits_bounded_by_gamma_over_tau(net):
    x = torch.randn(3, 500, net.cfg.in_ch) * 3
    with torch.no_grad():
        _, _, _, lg = net.encode(x)
    bound = abs(float(net.router.gamma)) / net.cfg.tau
    assert float(lg.abs().max()) <= bound + 1e-5
    # logits follow gamma linearly (e_k = gamma cos / tau)
    with torch.no_grad():
        net.router.gamma.mul_(2.0)
        _, _, _, lg2 = net.encode(x)
        net.router.gamma.div_(2.0)
    assert torch.allclose(lg2, 2 * lg, atol=1e-5)


def test_batch_independence(net):
    # GroupNorm, no BatchNorm: a window's output does not depend on its batch mates
    x = torch.randn(3, 500, net.cfg.in_ch)
    with torch.no_grad():
        v_all, _, _, _ = net(x)
        v_one, _, _, _ = net(x[1:2])
    assert torch.allclose(v_all[1:2], v_one, atol=1e-5)


def test_experts_are_independent(net):
    # perturbing expert 2's weights changes the output only through w_2
    x = torch.randn(1, 500, net.cfg.in_ch)
    with torch.no_grad():
        f, u1, u2, _ = net.encode(x)
        w = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
        v0, _, _ = net.head(f, u1, u2, w)
        saved = net.experts.conv2.weight.clone()
        c = net.cfg.cf
        net.experts.conv2.weight[2 * c:3 * c] += 0.5
        v1, _, _ = net.head(f, u1, u2, w)
        v2, _, _ = net.head(f, u1, u2, torch.tensor([[0.0, 0.0, 1.0, 0.0]]))
        net.experts.conv2.weight.copy_(saved)
        v3, _, _ = net.head(f, u1, u2, torch.tensor([[0.0, 0.0, 1.0, 0.0]]))
    assert torch.allclose(v0, v1, atol=1e-6)
    assert float((v2 - v3).abs().max()) > 1e-3


def test_interp_matrix_is_a_resampler():
    m = interp_matrix(63, 125)
    assert torch.allclose(m.sum(dim=0), torch.ones(125), atol=1e-6)
    x = torch.linspace(0, 1, 63)
    y = x @ m
    assert float(y.min()) >= 0 and float(y.max()) <= 1 and bool((y[1:] >= y[:-1] - 1e-6).all())
    const = torch.full((1, 250), 3.0) @ interp_matrix(250, 500)
    assert torch.allclose(const, torch.full((1, 500), 3.0))


def test_theta_layout_covers_theta_without_overlap():
    cfg, acfg = ModelConfig(), AdapterConfig()
    lay = adapter_layout(cfg, acfg)
    end = 0
    for name, shape, off in lay.entries:
        assert off == end, name
        end += math.prod(shape)
    assert end == lay.length
    theta = torch.arange(lay.length, dtype=torch.float32)
    p = lay.unpack(theta)
    flat = torch.cat([p[n].reshape(-1) for n, _, _ in lay.entries])
    assert torch.equal(flat, theta)


def test_adapter_starts_near_identity(net):
    cfg = net.cfg
    ad = Adapter(cfg)
    theta = adapter_init_theta(cfg, ad.acfg, seed=3)
    x = torch.randn(2, 500, net.cfg.in_ch)
    with torch.no_grad():
        f, u1, u2, lg = net.encode(x)
        v_b, s_b, _ = net.head(f, u1, u2, torch.softmax(lg, dim=1))
        delta = ad.router_delta(f, theta)
        v_a, s_a, w_a, _ = adapted_forward(net, ad, f, u1, u2, lg, theta)
        _, _, gate = ad.residual(f, net.head(f, u1, u2, w_a)[2], u1, u2, theta)
    assert float(delta.abs().max()) == 0.0  # router-adapter output layer starts at zero
    assert torch.allclose(w_a, torch.softmax(lg, dim=1))
    assert float(gate.max()) < 0.2
    assert float((v_a - v_b).abs().max()) < 5e-3
    assert float((s_a - s_b).abs().max()) < 1e-3
    # a different theta does change the output (the adapter is not dead)
    theta2 = theta + 0.05 * torch.randn(theta.shape)
    with torch.no_grad():
        v_c, _, _, _ = adapted_forward(net, ad, f, u1, u2, lg, theta2)
    assert float((v_c - v_b).abs().max()) > 1e-2


def test_nll_and_mse_match_the_formula():
    torch.manual_seed(1)
    v = torch.randn(2, 5, 3)
    s = torch.rand(2, 5, 3) + 0.1
    y = torch.randn(2, 5, 3)
    nll, mse = nll_vel_terms(v, s, y)
    for b in range(2):
        ref = 0.0
        ref_m = 0.0
        for t in range(5):
            r = (y[b, t] - v[b, t]).double()
            ref += 0.5 * float((r * r / s[b, t].double()).sum()) + 0.5 * math.log(float(s[b, t].double().prod()))
            ref_m += float((r * r).sum())
        assert abs(float(nll[b]) - ref / 5) < 1e-5
        assert abs(float(mse[b]) - ref_m / 5) < 1e-5


def test_beta_nll_weighs_by_the_detached_variance():
    torch.manual_seed(2)
    v = torch.randn(2, 5, 3, requires_grad=True)
    s = (torch.rand(2, 5, 3) + 0.1).requires_grad_(True)
    y = torch.randn(2, 5, 3)
    nll0, _ = nll_vel_terms(v, s, y)
    nll1, _ = nll_vel_terms(v, s, y, beta=1.0)
    r = (y - v).detach()
    ref = (0.5 * (r * r / s.detach() + torch.log(s.detach())) * s.detach()).sum(dim=2).mean(dim=1)
    assert torch.allclose(nll1, ref, atol=1e-6)
    assert not torch.allclose(nll0, nll1)
    # beta = 1: the mean's gradient is half the MSE's, whatever the variance
    (gv,) = torch.autograd.grad(nll1.sum(), v, retain_graph=True)
    assert torch.allclose(gv, -r / 5, atol=1e-6)
    (gv0,) = torch.autograd.grad(nll0.sum(), v)
    assert not torch.allclose(gv0, gv)
    # the variance's gradient is the plain NLL's times var^beta, so its optimum stays at var = r^2:
    # at var = r^2 + d it is 0.5 d / var^(2 - beta) per element (1/5: the mean over the 5 samples)
    d = 1e-2
    s_off = (r * r + d).requires_grad_(True)
    for beta in (0.0, 0.5, 1.0):
        n, _ = nll_vel_terms(v.detach(), s_off, y, beta=beta)
        (gs,) = torch.autograd.grad(n.sum(), s_off)
        scaled = gs * 5 * s_off.detach() ** (2 - beta)
        assert torch.allclose(scaled, torch.full_like(scaled, 0.5 * d), rtol=1e-3, atol=1e-6), beta


def test_carrier_prior_and_kl():
    q = carrier_prior(torch.tensor([2, 0]))
    assert torch.allclose(q.sum(dim=1), torch.ones(2))
    assert float(q[0, 2]) == pytest.approx(0.85) and float(q[0, 0]) == pytest.approx(0.05)
    assert float(kl_to_prior(q, q).abs().max()) < 1e-5
    w = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    assert float(kl_to_prior(w, q[:1])) == pytest.approx(math.log(1 / 0.05), rel=1e-3)


def test_prototype_orth():
    eye = torch.eye(4, 8)
    assert float(prototype_orth(eye)) == pytest.approx(0.0, abs=1e-6)
    same = torch.ones(4, 8)
    assert float(prototype_orth(same)) == pytest.approx(1.0, abs=1e-5)
    anti = torch.stack([torch.ones(8), -torch.ones(8), torch.ones(8), -torch.ones(8)])
    assert float(prototype_orth(anti)) == pytest.approx(1.0, abs=1e-5)


def test_single_expert_variant_ignores_weights():
    torch.manual_seed(0)
    net = MosaicNet(ModelConfig(variant="single_expert")).eval()
    x = torch.randn(1, 500, net.cfg.in_ch)
    with torch.no_grad():
        f, u1, u2, _ = net.encode(x)
        a, _, _ = net.head(f, u1, u2, torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
        b, _, _ = net.head(f, u1, u2, torch.tensor([[0.1, 0.2, 0.3, 0.4]]))
    assert torch.allclose(a, b, atol=1e-6)
    assert len(CARRIERS) == 4


def test_unknown_variant_rejected():
    with pytest.raises(ValueError, match="unknown variant"):
        MosaicNet(ModelConfig(variant="nope"))


def _input_support(net: MosaicNet, t_feat: int) -> tuple[int, int]:
    """First and last input sample that feat[:, :, t_feat] depends on through its convolutions.

    GroupNorm mixes the whole window into every step, so it is swapped for identity here: what is
    left is the receptive field of the convolutions alone."""
    for mod in net.modules():
        for name, child in list(mod.named_children()):
            if isinstance(child, torch.nn.GroupNorm):
                setattr(mod, name, torch.nn.Identity())
    x = torch.randn(1, net.cfg.window, net.cfg.in_ch, requires_grad=True)
    feat, _, _, _ = net.encode(x)
    feat[0, :, t_feat].abs().sum().backward()
    nz = (x.grad[0].abs().sum(dim=1) > 0).nonzero().flatten()
    return int(nz.min()), int(nz.max())


def test_feature_context_dilations_widen_the_receptive_field_only():
    torch.manual_seed(0)
    plain = MosaicNet(ModelConfig()).eval()
    torch.manual_seed(0)
    ctx = MosaicNet(ModelConfig(ctx_dilations=(2, 4, 8, 16))).eval()
    assert len(plain.encoder.ctx) == 0 and not any(k.startswith("encoder.ctx") for k in plain.state_dict())
    convs = [blk.body.conv for blk in ctx.encoder.ctx]
    assert [(c.dilation[0], c.padding[0], c.kernel_size[0]) for c in convs] == [(d, d, 3) for d in (2, 4, 8, 16)]
    # the graphs' interfaces (and so the runtime cache and the adapter) do not change
    assert ctx.cfg.cache_dims() == plain.cfg.cache_dims()
    with torch.no_grad():
        f, u1, u2, lg = ctx.encode(torch.randn(2, 500, 9))
    assert f.shape == (2, 96, 63) and u1.shape == (2, 48, 250) and u2.shape == (2, 64, 125) and lg.shape == (2, 4)
    # receptive field of the middle feature step: 73 samples without, the whole window with
    lo, hi = _input_support(plain, 31)
    assert 60 <= hi - lo + 1 <= 90, (lo, hi)
    lo, hi = _input_support(ctx, 31)
    assert (lo, hi) == (0, 499), (lo, hi)
    with pytest.raises(ValueError, match="ctx_dilations"):
        MosaicNet(ModelConfig(ctx_dilations=(2, 0)))
