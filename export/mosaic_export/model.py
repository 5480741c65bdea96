"""The MosaicIMU network (paper Section 3.1) and its light-weight adapter (Section 3.3).

Data flow for one window (time-major input, channel-major inside):

    imu_l0 [B, T, C]  (acc m/s^2 and gyro rad/s in frame L0; C = 9 adds up_imu, the world z axis
                       in the IMU frame, unitless; C = 6 is the paper's input: mosaic_export.frames)
      -> fixed normalisation -> encoder E -> F [B, Cf, Tf], skips u1 [B, C1, T1], u2 [B, C2, T2]
      -> router g(F) = z; logits e_k = gamma * cos(z, p_k) / tau           (router_logits [B, 4])
      -> w = Gumbel-Softmax(e) in training, softmax(e) at inference
      -> F_moe = sum_k w_k G_k(F)                                          (feat_mix [B, Cm, Tf])
      -> decoder D(F_moe, u1, u2) -> v [B, T, 3] (m/s, L0), s [B, T, 3] ((m/s)^2, > 0)

The adapter keeps the base frozen and lives in ONE flat parameter vector `theta` (float32), so the
exported graphs take it as an input and the runtime can swap it per run:

    delta = A(F; theta)                          router adapter, delta logits [B, 4]
    w' = softmax(e + beta * delta)
    (v_o, s_o, F_old) = head(F, u1, u2, w')      frozen experts + decoder
    F_new = G_new(F; theta)
    (dv, ds) = D_new([F_old, F_new], u1, u2; theta)
    alpha = sigmoid(q(F; theta))                 gate [B, 1]
    v = v_o + alpha * dv,   s = s_o + alpha * softplus(ds)

Only smooth activations (SiLU, softplus, sigmoid) and GroupNorm are used, so the exported graphs and
the on-device train step stay close to PyTorch and batch size 1 behaves like training.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from mosaic_export import CARRIERS
from mosaic_export.frames import IMU_UP_CHANNELS, INPUT_CHANNELS

# ----------------------------------------------------------------------------------------------
# Fixed input normalisation (part of the encoder graph): x_norm = (x - NORM_OFFSET) / NORM_SCALE.
# Offsets remove the +9.81 m/s^2 specific force that a level IMU reads on L0 z. One entry per input
# channel of the 9-channel input; a C-channel model uses the first C (`norm_offset_scale`).
NORM_OFFSET = (0.0, 0.0, 9.81, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # acc m/s^2, gyro rad/s, up_imu (x, y, z each)
NORM_SCALE = (5.0, 5.0, 5.0, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
VEL_SCALE_MPS = 4.0  # the decoder's velocity channels are multiplied by this (m/s)
VAR_FLOOR_MPS2 = 1e-4  # lower bound of the predicted velocity variance, (m/s)^2
GN_EPS = 1e-5
POOL_EPS = 1e-5
COS_EPS = 1e-8

VARIANTS = ("mosaic", "single_expert", "onehot", "single_carrier")


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the base network. Time lengths follow from `window` and the three stride-2 convs."""

    window: int = 500
    in_ch: int = IMU_UP_CHANNELS  # input channels C: 9 (acc, gyro, up_imu) or 6 (acc, gyro; older bundles)
    c_stem: int = 32
    c1: int = 48  # skip1 channels (at T/2)
    c2: int = 64  # skip2 channels (at T/4)
    cf: int = 96  # feat channels (at ceil(T/8))
    n_experts: int = 4
    expert_hidden: int = 64
    router_hidden: int = 64
    z_dim: int = 32
    tau: float = 0.25
    gamma_init: float = 1.0
    dec_c2: int = 64
    dec_c1: int = 48
    dec_c0: int = 32
    groups: int = 8
    # Dilations of extra residual convs (kernel 3) on F, after the encoder's last block. At stride 8
    # each adds 16 * d input samples to the receptive field of F (73 samples, 0.37 s, without them),
    # so (2, 4, 8, 16) lets every feature see ~550 samples, about the whole window.
    # () = none (the shipped mosaic-v1 and every bundle before it).
    ctx_dilations: tuple[int, ...] = ()
    variant: str = "mosaic"
    # Factor applied to the exported router logits for the hard-routing variants (onehot,
    # single_carrier), so that the runtime's plain softmax reproduces their near one-hot routing.
    export_logit_scale: float = 1.0

    def __post_init__(self):
        # a checkpoint or JSON may hold a list; the config keeps a tuple so that it compares equal
        dil = tuple(int(d) for d in self.ctx_dilations)
        if any(d < 1 for d in dil):
            raise ValueError(f"ctx_dilations must be positive integers, got {self.ctx_dilations}")
        object.__setattr__(self, "ctx_dilations", dil)

    def lengths(self) -> tuple[int, int, int]:
        """(T1, T2, Tf): lengths of skip1, skip2 and feat."""
        t1 = conv_out_len(self.window, 5, 2, 2)
        t2 = conv_out_len(t1, 5, 2, 2)
        tf = conv_out_len(t2, 5, 2, 2)
        return t1, t2, tf

    def cache_dims(self) -> dict:
        t1, t2, tf = self.lengths()
        d = self.cf * tf + self.c1 * t1 + self.c2 * t2 + len(CARRIERS)
        return {"feat": [self.cf, tf], "skip1": [self.c1, t1], "skip2": [self.c2, t2], "len": d}

    def to_dict(self) -> dict:
        return asdict(self)


def norm_offset_scale(in_ch: int) -> tuple[list[float], list[float]]:
    """The fixed input normalisation (offset, scale) of a C-channel model, C entries each."""
    if in_ch not in INPUT_CHANNELS:
        raise ValueError(f"in_ch must be one of {INPUT_CHANNELS}, got {in_ch}")
    return list(NORM_OFFSET[:in_ch]), list(NORM_SCALE[:in_ch])


def conv_out_len(n: int, k: int, stride: int, pad: int) -> int:
    return (n + 2 * pad - k) // stride + 1


def interp_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """[n_in, n_out] linear-interpolation matrix (half-pixel centres, edges clamped).

    `x @ M` resamples the last (time) axis of x from n_in to n_out samples. A constant matrix keeps
    the exported graphs and their gradients to plain MatMul nodes.
    """
    m = torch.zeros(n_in, n_out, dtype=torch.float64)
    scale = n_in / n_out
    for j in range(n_out):
        src = (j + 0.5) * scale - 0.5
        src = min(max(src, 0.0), n_in - 1.0)
        i0 = int(math.floor(src))
        i1 = min(i0 + 1, n_in - 1)
        f = src - i0
        m[i0, j] += 1.0 - f
        m[i1, j] += f
    return m.float()


def pool_mean_std(x: torch.Tensor) -> torch.Tensor:
    """[B, C, T] -> [B, 2C]: mean and (smooth) standard deviation over time."""
    mean = x.mean(dim=2)
    var = ((x - mean.unsqueeze(2)) ** 2).mean(dim=2)
    return torch.cat([mean, torch.sqrt(var + POOL_EPS)], dim=1)


def cosine_logits(z: torch.Tensor, protos: torch.Tensor, gamma: torch.Tensor, tau: float) -> torch.Tensor:
    """e_k = gamma * cos(z, p_k) / tau: z [B, Z], protos [K, Z] -> [B, K]."""
    zn = z / torch.sqrt((z * z).sum(dim=1, keepdim=True) + COS_EPS)
    pn = protos / torch.sqrt((protos * protos).sum(dim=1, keepdim=True) + COS_EPS)
    return gamma * (zn @ pn.t()) / tau


def variance_from_raw(raw: torch.Tensor) -> torch.Tensor:
    """Positive velocity variance (m/s)^2 from the decoder's raw channels."""
    return F.softplus(raw) + VAR_FLOOR_MPS2


# ----------------------------------------------------------------------------------------------
# Base network


class ConvGN(nn.Module):
    """Conv1d -> GroupNorm -> SiLU. Length-preserving for stride 1 (padding dilation * (k // 2))."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, groups: int = 8, conv_groups: int = 1,
                 dilation: int = 1):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, k, stride=stride, padding=dilation * (k // 2), groups=conv_groups,
                              dilation=dilation)
        self.norm = nn.GroupNorm(groups, cout, eps=GN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.silu(self.norm(self.conv(x)))


class ResGN(nn.Module):
    """x + SiLU(GN(Conv(x)))."""

    def __init__(self, c: int, k: int, groups: int, dilation: int = 1):
        super().__init__()
        self.body = ConvGN(c, c, k, groups=groups, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class Encoder(nn.Module):
    """E: normalised [B, C, T] -> (F [B, Cf, Tf], u1 [B, C1, T1], u2 [B, C2, T2])."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        g = cfg.groups
        self.stem = ConvGN(cfg.in_ch, cfg.c_stem, 5, groups=g)
        self.down1 = ConvGN(cfg.c_stem, cfg.c1, 5, stride=2, groups=g)
        self.res1 = ResGN(cfg.c1, 5, g)
        self.down2 = ConvGN(cfg.c1, cfg.c2, 5, stride=2, groups=g)
        self.res2 = ResGN(cfg.c2, 5, g)
        self.down3 = ConvGN(cfg.c2, cfg.cf, 5, stride=2, groups=g)
        self.res3 = ResGN(cfg.cf, 3, g)
        # no module at all when empty, so mosaic-v1's state dict and initialisation are unchanged
        self.ctx = nn.Sequential(*(ResGN(cfg.cf, 3, g, dilation=d) for d in cfg.ctx_dilations))

    def forward(self, x: torch.Tensor):
        x = self.stem(x)
        u1 = self.res1(self.down1(x))
        u2 = self.res2(self.down2(u1))
        feat = self.ctx(self.res3(self.down3(u2)))
        return feat, u1, u2


class Router(nn.Module):
    """g: F -> z (mean/std pool + MLP); prototypes p_k and the learnable scale gamma."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fc1 = nn.Linear(2 * cfg.cf, cfg.router_hidden)
        self.fc2 = nn.Linear(cfg.router_hidden, cfg.z_dim)
        self.prototypes = nn.Parameter(torch.randn(len(CARRIERS), cfg.z_dim))
        self.gamma = nn.Parameter(torch.tensor(float(cfg.gamma_init)))
        self.tau = cfg.tau

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        z = self.fc2(F.silu(self.fc1(pool_mean_std(feat))))
        return cosine_logits(z, self.prototypes, self.gamma, self.tau)


class Experts(nn.Module):
    """K residual conv experts G_k(F) = F + Conv(SiLU(GN(Conv(F)))), run as one grouped conv.

    Returns [B, K, Cf, Tf]. GroupNorm groups never straddle two experts (groups per expert = cfg.groups
    and K * cfg.groups groups in all), so the experts are independent.
    """

    def __init__(self, cfg: ModelConfig, n_experts: int):
        super().__init__()
        k, h, c = n_experts, cfg.expert_hidden, cfg.cf
        self.k = k
        self.conv1 = nn.Conv1d(k * c, k * h, 3, padding=1, groups=k)
        self.norm1 = nn.GroupNorm(k * cfg.groups, k * h, eps=GN_EPS)
        self.conv2 = nn.Conv1d(k * h, k * c, 3, padding=1, groups=k)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        b, c, t = feat.shape
        x = feat.repeat(1, self.k, 1) if self.k > 1 else feat
        y = self.conv2(F.silu(self.norm1(self.conv1(x))))
        return feat.unsqueeze(1) + y.reshape(b, self.k, c, t)


class Decoder(nn.Module):
    """D(F_moe, u1, u2) -> raw [B, 6, T]: 3 velocity channels and 3 raw variance channels."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        g = cfg.groups
        t1, t2, tf = cfg.lengths()
        self.register_buffer("up_f2", interp_matrix(tf, t2), persistent=False)
        self.register_buffer("up_21", interp_matrix(t2, t1), persistent=False)
        self.register_buffer("up_10", interp_matrix(t1, cfg.window), persistent=False)
        self.fuse2 = ConvGN(cfg.cf + cfg.c2, cfg.dec_c2, 5, groups=g)
        self.res2 = ResGN(cfg.dec_c2, 3, g)
        self.fuse1 = ConvGN(cfg.dec_c2 + cfg.c1, cfg.dec_c1, 5, groups=g)
        self.res1 = ResGN(cfg.dec_c1, 3, g)
        self.fuse0 = ConvGN(cfg.dec_c1, cfg.dec_c0, 5, groups=g)
        self.out = nn.Conv1d(cfg.dec_c0, 6, 1)

    def forward(self, fmoe: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
        x = torch.cat([fmoe @ self.up_f2, u2], dim=1)
        x = self.res2(self.fuse2(x))
        x = torch.cat([x @ self.up_21, u1], dim=1)
        x = self.res1(self.fuse1(x))
        x = self.fuse0(x @ self.up_10)
        return self.out(x)


class MosaicNet(nn.Module):
    """The base MosaicIMU model. See the module doc for the data flow."""

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"unknown variant {cfg.variant!r}; expected one of {VARIANTS}")
        self.cfg = cfg
        off, scale = norm_offset_scale(cfg.in_ch)
        self.register_buffer("norm_offset", torch.tensor(off).view(1, cfg.in_ch, 1), persistent=False)
        self.register_buffer("norm_scale", torch.tensor(scale).view(1, cfg.in_ch, 1), persistent=False)
        self.encoder = Encoder(cfg)
        self.router = Router(cfg)
        n_exp = 1 if cfg.variant == "single_expert" else cfg.n_experts
        self.experts = Experts(cfg, n_exp)
        self.decoder = Decoder(cfg)

    # -- graph pieces (the exported graphs call exactly these) --
    def encode(self, imu_l0: torch.Tensor):
        """imu_l0 [B, T, C] -> (feat, skip1, skip2, router_logits [B, 4] as exported)."""
        x = (imu_l0.transpose(1, 2) - self.norm_offset) / self.norm_scale
        feat, u1, u2 = self.encoder(x)
        logits = self.router(feat)
        return feat, u1, u2, logits

    def head(self, feat, skip1, skip2, weights):
        """(feat, skip1, skip2, routing weights [B, 4]) -> (vel [B,T,3] m/s, var [B,T,3] (m/s)^2, feat_mix)."""
        g = self.experts(feat)  # [B, K, Cf, Tf]
        if self.experts.k == 1:
            # single_expert: one expert; the weights (which sum to 1) scale nothing
            fmoe = g[:, 0] * weights.sum(dim=1).view(-1, 1, 1)
        else:
            fmoe = (weights.view(weights.shape[0], -1, 1, 1) * g).sum(dim=1)
        raw_v, raw_s = torch.split(self.decoder(fmoe, skip1, skip2), [3, 3], dim=1)
        vel = (raw_v * VEL_SCALE_MPS).transpose(1, 2)
        var = variance_from_raw(raw_s).transpose(1, 2)
        return vel, var, fmoe

    def exported_logits(self, logits: torch.Tensor) -> torch.Tensor:
        return logits * self.cfg.export_logit_scale

    def forward(self, imu_l0: torch.Tensor):
        """Inference composition: softmax routing. Returns (vel, var, weights, logits)."""
        feat, u1, u2, logits = self.encode(imu_l0)
        w = torch.softmax(self.exported_logits(logits), dim=1)
        vel, var, _ = self.head(feat, u1, u2, w)
        return vel, var, w, logits


# ----------------------------------------------------------------------------------------------
# Adapter: a functional network over one flat theta vector


@dataclass(frozen=True)
class AdapterConfig:
    router_hidden: int = 32
    expert_ch: int = 48
    dec_c2: int = 48  # residual decoder channels at Tf
    dec_c1: int = 32  # at T2
    dec_c0: int = 24  # at T1
    groups: int = 4
    beta: float = 1.0
    gate_bias_init: float = -2.0
    dvar_bias_init: float = -5.0
    out_init_std: float = 2e-4

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ThetaLayout:
    """Names, shapes and offsets of every adapter tensor inside the flat theta vector."""

    entries: list[tuple[str, tuple[int, ...], int]] = field(default_factory=list)
    length: int = 0

    def add(self, name: str, shape: tuple[int, ...]) -> None:
        n = 1
        for d in shape:
            n *= d
        self.entries.append((name, tuple(shape), self.length))
        self.length += n

    def sizes(self) -> list[int]:
        out = []
        for _, shape, _ in self.entries:
            n = 1
            for d in shape:
                n *= d
            out.append(n)
        return out

    def unpack(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """name -> view of theta. One split over all entries, so the gradient is a single concat."""
        if isinstance(theta, dict):
            return theta
        parts = torch.split(theta, self.sizes())
        return {name: part.reshape(shape) for (name, shape, _), part in zip(self.entries, parts)}

    def to_list(self) -> list[dict]:
        return [{"name": n, "shape": list(s), "offset": o} for n, s, o in self.entries]


def adapter_layout(cfg: ModelConfig, acfg: AdapterConfig) -> ThetaLayout:
    lay = ThetaLayout()
    k = len(CARRIERS)
    cf, c1, c2 = cfg.cf, cfg.c1, cfg.c2
    # router adapter A(F)
    lay.add("ra.fc1.w", (acfg.router_hidden, 2 * cf))
    lay.add("ra.fc1.b", (acfg.router_hidden,))
    lay.add("ra.fc2.w", (k, acfg.router_hidden))
    lay.add("ra.fc2.b", (k,))
    # new expert G_new(F)
    e = acfg.expert_ch
    lay.add("ne.c1.w", (e, cf, 3))
    lay.add("ne.c1.b", (e,))
    lay.add("ne.gn1.w", (e,))
    lay.add("ne.gn1.b", (e,))
    lay.add("ne.c2.w", (e, e, 3))
    lay.add("ne.c2.b", (e,))
    # residual decoder D_new([F_old, F_new], u1, u2)
    lay.add("rd.c2.w", (acfg.dec_c2, cf + e, 3))
    lay.add("rd.c2.b", (acfg.dec_c2,))
    lay.add("rd.gn2.w", (acfg.dec_c2,))
    lay.add("rd.gn2.b", (acfg.dec_c2,))
    lay.add("rd.c1.w", (acfg.dec_c1, acfg.dec_c2 + c2, 3))
    lay.add("rd.c1.b", (acfg.dec_c1,))
    lay.add("rd.gn1.w", (acfg.dec_c1,))
    lay.add("rd.gn1.b", (acfg.dec_c1,))
    lay.add("rd.c0.w", (acfg.dec_c0, acfg.dec_c1 + c1, 3))
    lay.add("rd.c0.b", (acfg.dec_c0,))
    lay.add("rd.gn0.w", (acfg.dec_c0,))
    lay.add("rd.gn0.b", (acfg.dec_c0,))
    lay.add("rd.out.w", (6, acfg.dec_c0, 3))
    lay.add("rd.out.b", (6,))
    # gate q(F)
    lay.add("gate.w", (1, 2 * cf))
    lay.add("gate.b", (1,))
    return lay


def adapter_init_theta(cfg: ModelConfig, acfg: AdapterConfig, seed: int) -> torch.Tensor:
    """theta_init: the adapted model starts (nearly) as the base model.

    Router-adapter output layer zero (delta = 0), residual output layer tiny, variance-residual bias
    very negative (softplus ~ 0), gate bias negative (alpha small).
    """
    gen = torch.Generator().manual_seed(seed)
    lay = adapter_layout(cfg, acfg)
    theta = torch.zeros(lay.length)
    p = lay.unpack(theta)  # views into theta
    for name, shape, _ in lay.entries:
        t = p[name]
        if name.endswith(".w") and len(shape) >= 2 and not name.startswith(("ra.fc2", "rd.out")):
            fan_in = 1
            for d in shape[1:]:
                fan_in *= d
            t.copy_(torch.randn(shape, generator=gen) * math.sqrt(1.0 / fan_in))
        elif name.startswith(("ne.gn", "rd.gn")) and name.endswith(".w"):
            t.fill_(1.0)
    p["rd.out.w"].copy_(torch.randn(p["rd.out.w"].shape, generator=gen) * acfg.out_init_std)
    p["rd.out.b"][3:6].fill_(acfg.dvar_bias_init)
    p["gate.w"].copy_(torch.randn(p["gate.w"].shape, generator=gen) * 1e-2)
    p["gate.b"].fill_(acfg.gate_bias_init)
    return theta


class Adapter:
    """Functional adapter over theta (no nn.Parameters: theta is an input of every adapter graph)."""

    def __init__(self, cfg: ModelConfig, acfg: AdapterConfig = AdapterConfig()):
        self.cfg = cfg
        self.acfg = acfg
        self.layout = adapter_layout(cfg, acfg)
        t1, t2, tf = cfg.lengths()
        self.up_f2 = interp_matrix(tf, t2)
        self.up_21 = interp_matrix(t2, t1)
        self.up_10 = interp_matrix(t1, cfg.window)

    @property
    def theta_len(self) -> int:
        return self.layout.length

    def router_delta(self, feat: torch.Tensor, theta) -> torch.Tensor:
        """A(F): feat [B, Cf, Tf] -> delta logits [B, 4]. theta: flat [P] or unpacked dict."""
        p = self.layout.unpack(theta)
        h = F.silu(F.linear(pool_mean_std(feat), p["ra.fc1.w"], p["ra.fc1.b"]))
        return F.linear(h, p["ra.fc2.w"], p["ra.fc2.b"])

    def residual(self, feat, feat_mix, skip1, skip2, theta):
        """-> (dvel [B,T,3] m/s, dvar_raw [B,T,3], gate alpha [B,1])."""
        p = self.layout.unpack(theta)
        g = self.acfg.groups

        def cgn(x, cw, cb, gw, gb):
            return F.silu(F.group_norm(F.conv1d(x, p[cw], p[cb], padding=1), g, p[gw], p[gb], GN_EPS))

        fnew = cgn(feat, "ne.c1.w", "ne.c1.b", "ne.gn1.w", "ne.gn1.b")
        fnew = F.conv1d(fnew, p["ne.c2.w"], p["ne.c2.b"], padding=1)
        x = cgn(torch.cat([feat_mix, fnew], dim=1), "rd.c2.w", "rd.c2.b", "rd.gn2.w", "rd.gn2.b")
        x = cgn(torch.cat([x @ self.up_f2, skip2], dim=1), "rd.c1.w", "rd.c1.b", "rd.gn1.w", "rd.gn1.b")
        x = cgn(torch.cat([x @ self.up_21, skip1], dim=1), "rd.c0.w", "rd.c0.b", "rd.gn0.w", "rd.gn0.b")
        raw_v, raw_s = torch.split(F.conv1d(x @ self.up_10, p["rd.out.w"], p["rd.out.b"], padding=1), [3, 3], dim=1)
        dvel = (raw_v * VEL_SCALE_MPS).transpose(1, 2)
        dvar_raw = raw_s.transpose(1, 2)
        gate = torch.sigmoid(F.linear(pool_mean_std(feat), p["gate.w"], p["gate.b"]))
        return dvel, dvar_raw, gate


def adapted_forward(net: MosaicNet, adapter: Adapter, feat, skip1, skip2, logits_exported, theta):
    """Composition as the runtime does it. logits_exported: the encoder graph's router_logits.

    Returns (vel, var, w_adapted, feat_mix). theta: flat tensor or an unpacked dict.
    """
    theta = adapter.layout.unpack(theta)
    delta = adapter.router_delta(feat, theta)
    w = torch.softmax(logits_exported + adapter.acfg.beta * delta, dim=1)
    v_o, s_o, fmix = net.head(feat, skip1, skip2, w)
    dv, ds, alpha = adapter.residual(feat, fmix, skip1, skip2, theta)
    a = alpha.view(-1, 1, 1)
    return v_o + a * dv, s_o + a * F.softplus(ds), w, fmix


# ----------------------------------------------------------------------------------------------
# Losses

CAR_EPS = 1e-6


def carrier_prior(carrier: torch.Tensor, on: float = 0.85) -> torch.Tensor:
    """q_c: `on` on the labelled carrier, the rest spread evenly. carrier [B] int64 -> [B, 4]."""
    k = len(CARRIERS)
    q = torch.full((carrier.shape[0], k), (1.0 - on) / (k - 1), device=carrier.device)
    q[torch.arange(carrier.shape[0], device=carrier.device), carrier] = on
    return q


def nll_vel_terms(vel, var, target, beta: float = 0.0):
    """Per-window (NLL, MSE): diagonal Gaussian NLL (1/T sum_t) and velocity MSE (1/T sum_t ||.||^2).

    `beta` > 0 weighs each NLL element by the predicted variance to the power beta, held constant
    in the gradient (the beta-NLL of Seitzer et al., 2022): the NLL's pull on the mean is r / var,
    so a window predicted as uncertain (a fast flight) moves the mean little; with beta = 1 the
    mean's gradient is half the MSE's, whatever the variance. The variance's optimum (var = r^2)
    is the same for every beta. 0 (the default) is the plain NLL."""
    r = target - vel
    elem = 0.5 * (r * r / var + torch.log(var))
    if beta != 0.0:
        elem = elem * var.detach() ** beta
    nll = elem.sum(dim=2).mean(dim=1)
    mse = (r * r).sum(dim=2).mean(dim=1)
    return nll, mse


def kl_to_prior(w, q):
    """Per-window KL(w || q) = sum_k w_k [log(w_k + eps) - log(q_k + eps)]."""
    return (w * (torch.log(w + CAR_EPS) - torch.log(q + CAR_EPS))).sum(dim=1)


def prototype_orth(protos: torch.Tensor) -> torch.Tensor:
    """Mean |cos| over prototype pairs (2 / (K (K-1)) sum_{i<j} |p_i . p_j|)."""
    k = protos.shape[0]
    pn = protos / torch.sqrt((protos * protos).sum(dim=1, keepdim=True) + COS_EPS)
    c = (pn @ pn.t()).abs()
    iu = torch.triu_indices(k, k, offset=1, device=protos.device)
    return c[iu[0], iu[1]].mean()


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
