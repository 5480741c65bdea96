"""Exports a MosaicIMU model as a runtime bundle (docs/contracts.md, "Model bundle").

    python -m mosaic_export.export_onnx --checkpoint <ckpt.pt | none> --out models/<name> [--seed S]

`--checkpoint none` exports seeded, untrained weights. The bundle holds the five graphs (opset 17,
standard ONNX domain only, fixed shapes, batch 1; the train step at batch `--train-batch`),
`theta_init.f32`, `model_config.json`, the fixture, and `manifest.json` with the sha256 of every file.
Every graph is checked with onnx.checker and run once in ONNX Runtime against PyTorch on the fixture
windows before the manifest is written.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mosaic_export import CARRIERS
from mosaic_export.bundle import FORMAT_VERSION, tensor_spec, verify_bundle, write_f32, write_manifest
from mosaic_export.model import (
    Adapter,
    AdapterConfig,
    ModelConfig,
    MosaicNet,
    VAR_FLOOR_MPS2,
    VEL_SCALE_MPS,
    adapter_init_theta,
    count_params,
    norm_offset_scale,
)
from mosaic_export.train_step import AdamConfig, TrainStep, trace_train_step

OPSET = 17
STRIDE = 250
RATE_HZ = 200
TRAIN_BATCH = 8
PARITY_TOL = 1e-4
# units string of the encoder input `imu_l0` per channel count C (frame L0 for acc and gyro)
IMU_UNITS = {
    6: "acc m/s^2 (0:3, specific force), gyro rad/s (3:6)",
    9: "acc m/s^2 (0:3, specific force), gyro rad/s (3:6), up_imu unitless (6:9, world z in the IMU frame)",
}


class ExportError(RuntimeError):
    """An exported graph failed a check (names the graph and the check)."""


# ----------------------------------------------------------------------------------------------
# Graph wrappers: each forward is exactly one bundle graph.


class EncoderGraph(nn.Module):
    def __init__(self, net: MosaicNet):
        super().__init__()
        self.net = net

    def forward(self, imu_l0):
        feat, u1, u2, logits = self.net.encode(imu_l0)
        return feat, u1, u2, self.net.exported_logits(logits)


class HeadGraph(nn.Module):
    def __init__(self, net: MosaicNet):
        super().__init__()
        self.net = net

    def forward(self, feat, skip1, skip2, routing_weights):
        return self.net.head(feat, skip1, skip2, routing_weights)


class AdapterRouterGraph(nn.Module):
    def __init__(self, adapter: Adapter):
        super().__init__()
        self.adapter = adapter

    def forward(self, feat, theta):
        return self.adapter.router_delta(feat, theta)


class AdapterResidualGraph(nn.Module):
    def __init__(self, adapter: Adapter):
        super().__init__()
        self.adapter = adapter

    def forward(self, feat, feat_mix, skip1, skip2, theta):
        return self.adapter.residual(feat, feat_mix, skip1, skip2, theta)


LATENT = ("latent", "none")


def graph_specs(cfg: ModelConfig, theta_len: int, train_batch: int) -> dict:
    """name -> (file, inputs, outputs) tensor specs with units and frames."""
    t = cfg.window
    t1, t2, tf = cfg.lengths()
    cd = cfg.cache_dims()
    feat = tensor_spec("feat", [1, cfg.cf, tf], *LATENT)
    skip1 = tensor_spec("skip1", [1, cfg.c1, t1], *LATENT)
    skip2 = tensor_spec("skip2", [1, cfg.c2, t2], *LATENT)
    theta = tensor_spec("theta", [theta_len], "adapter parameters (flat)", "none")
    return {
        "encoder": ("encoder.onnx",
                    [tensor_spec("imu_l0", [1, t, cfg.in_ch], IMU_UNITS[cfg.in_ch], "L0")],
                    [feat, skip1, skip2, tensor_spec("router_logits", [1, 4], "logit", "none")]),
        "head": ("head.onnx",
                 [feat, skip1, skip2, tensor_spec("routing_weights", [1, 4], "probability", "none")],
                 [tensor_spec("vel_l0", [1, t, 3], "m/s", "L0"),
                  tensor_spec("var_l0", [1, t, 3], "(m/s)^2", "L0"),
                  tensor_spec("feat_mix", [1, cfg.cf, tf], *LATENT)]),
        "adapter_router": ("adapter_router.onnx", [feat, theta],
                           [tensor_spec("delta_logits", [1, 4], "logit", "none")]),
        "adapter_residual": ("adapter_residual.onnx",
                             [feat, tensor_spec("feat_mix", [1, cfg.cf, tf], *LATENT), skip1, skip2, theta],
                             [tensor_spec("dvel", [1, t, 3], "m/s", "L0"),
                              tensor_spec("dvar_raw", [1, t, 3], "raw: softplus(dvar_raw) is (m/s)^2", "L0"),
                              tensor_spec("gate", [1, 1], "fraction (0..1)", "none")]),
        "adapter_train_step": ("adapter_train_step.onnx",
                               [tensor_spec("cache", [train_batch, cd["len"]], "latent rows: feat|skip1|skip2|router_logits", "none"),
                                tensor_spec("target_vel", [train_batch, t, 3], "m/s", "L0"),
                                tensor_spec("carrier_prior", [1, 4], "probability", "none"),
                                theta,
                                tensor_spec("adam_mv", [2, theta_len], "Adam first/second moments", "none"),
                                tensor_spec("step_lr", [2], "[t: 1-based Adam step (count), lr: learning rate]", "none")],
                               [tensor_spec("loss", [1], "loss at input theta (NLL + MSE + KL, dimensionless)", "none"),
                                tensor_spec("theta_out", [theta_len], "adapter parameters (flat)", "none"),
                                tensor_spec("adam_mv_out", [2, theta_len], "Adam first/second moments", "none")]),
    }


def _export(module, args, path: Path, inputs, outputs) -> None:
    """TorchScript-based exporter: fixed shapes from the example args, standard ops only."""
    import warnings

    with warnings.catch_warnings():
        # the exporter's own deprecation notice, and trace warnings about Python-side shape checks
        # (all shapes are fixed by design)
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            module, tuple(args), str(path), dynamo=False, opset_version=OPSET, do_constant_folding=True,
            input_names=[i["name"] for i in inputs], output_names=[o["name"] for o in outputs],
        )


def check_onnx(path: Path) -> list[str]:
    """onnx.checker (full) + standard-domain check; returns the sorted list of op types."""
    import onnx

    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    bad = sorted({n.domain for n in model.graph.node if n.domain not in ("", "ai.onnx")})
    if bad:
        raise ExportError(f"{path.name}: nodes outside the standard domain: {bad}")
    opsets = {o.domain: o.version for o in model.opset_import}
    if opsets.get("", opsets.get("ai.onnx")) != OPSET or set(opsets) - {"", "ai.onnx"}:
        raise ExportError(f"{path.name}: opset imports {opsets}, expected only the standard domain at {OPSET}")
    return sorted({n.op_type for n in model.graph.node})


def count_flops(net: MosaicNet, adapter: Adapter, theta: torch.Tensor) -> dict:
    """FLOPs per window (2 x multiply-accumulates of conv/linear/matmul, via FlopCounterMode)."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, net.cfg.window, net.cfg.in_ch)
    with torch.no_grad():
        with FlopCounterMode(display=False) as fc:
            f, u1, u2, lg = net.encode(x)
            net.head(f, u1, u2, torch.softmax(lg, dim=1))
        base = fc.get_total_flops()
        _, _, fmix = net.head(f, u1, u2, torch.softmax(lg, dim=1))
        with FlopCounterMode(display=False) as fc:
            adapter.router_delta(f, theta)
            adapter.residual(f, fmix, u1, u2, theta)
        ad = fc.get_total_flops()
    return {"base": int(base), "adapter": int(ad)}


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def parity_check(bundle_dir: Path, specs: dict) -> dict:
    """Runs every graph in ONNX Runtime on the fixture inputs; per graph output the max abs diff
    relative to the reference's scale, max |a - b| / max(1, max |b|) (an absolute difference for
    values up to 1; float32 engines agree to ~1e-6 of the magnitude, e.g. on a loss of ~100)."""
    from mosaic_export.fixture import read_fixture
    from mosaic_export.runner import ort_session

    fx = read_fixture(bundle_dir)
    theta = np.fromfile(bundle_dir / "theta_init.f32", dtype="<f4")
    worst: dict[str, float] = {}

    def upd(key, a, b):
        b = np.asarray(b)
        scale = max(1.0, float(np.max(np.abs(b)))) if b.size else 1.0
        worst[key] = max(worst.get(key, 0.0), float(np.max(np.abs(np.asarray(a) - b))) / scale)

    sess = {g: ort_session(bundle_dir / specs[g][0]) for g in specs}
    for i in range(fx["imu_l0"].shape[0]):
        enc = sess["encoder"].run(None, {"imu_l0": fx["imu_l0"][i]})
        for name, val in zip(("feat", "skip1", "skip2", "router_logits"), enc):
            upd(f"encoder.{name}", val, fx[f"encoder/{name}"][i])
        head = sess["head"].run(None, {"feat": fx["encoder/feat"][i], "skip1": fx["encoder/skip1"][i],
                                       "skip2": fx["encoder/skip2"][i], "routing_weights": fx["base/routing_weights"][i]})
        for name, val in zip(("vel_l0", "var_l0", "feat_mix"), head):
            upd(f"head.{name}", val, fx[f"head/{name}"][i])
        for tag, th in (("adapted", theta), ("adapted_alt", fx["theta_alt"])):
            d = sess["adapter_router"].run(None, {"feat": fx["encoder/feat"][i], "theta": th})[0]
            upd("adapter_router.delta_logits", d, fx[f"{tag}/adapter_router/delta_logits"][i])
            r = sess["adapter_residual"].run(None, {"feat": fx["encoder/feat"][i], "feat_mix": fx[f"{tag}/head/feat_mix"][i],
                                                    "skip1": fx["encoder/skip1"][i], "skip2": fx["encoder/skip2"][i], "theta": th})
            for name, val in zip(("dvel", "dvar_raw", "gate"), r):
                upd(f"adapter_residual.{name}", val, fx[f"{tag}/adapter_residual/{name}"][i])
    ts = sess["adapter_train_step"].run(None, {
        "cache": fx["train_step/cache"], "target_vel": fx["train_step/target_vel"],
        "carrier_prior": fx["train_step/carrier_prior"], "theta": theta, "adam_mv": fx["train_step/adam_mv"],
        "step_lr": fx["train_step/step_lr"]})
    for name, val in zip(("loss", "theta_out", "adam_mv_out"), ts):
        upd(f"adapter_train_step.{name}", val, fx[f"train_step/{name}"])
    return worst


def export_bundle(net: MosaicNet, out_dir: Path | str, *, name: str, seed: int, training_data: str,
                  acfg: AdapterConfig = AdapterConfig(), adam: AdamConfig = AdamConfig(),
                  train_batch: int = TRAIN_BATCH, theta_init: torch.Tensor | None = None,
                  extra_files: dict[str, bytes] | None = None, fixture_windows=None,
                  provenance_extra: dict | None = None, log=print) -> dict:
    """Writes the complete bundle to out_dir (replacing it) and returns its manifest."""
    from mosaic_export.fixture import build_fixture, real_windows

    out_dir = Path(out_dir)
    cfg = net.cfg
    net = net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    adapter = Adapter(cfg, acfg)
    if theta_init is None:
        theta_init = adapter_init_theta(cfg, acfg, seed)
    theta_init = theta_init.detach().float().contiguous()
    if theta_init.numel() != adapter.theta_len:
        raise ExportError(f"theta_init has {theta_init.numel()} values, the adapter layout needs {adapter.theta_len}")
    gen = torch.Generator().manual_seed(seed + 1)
    theta_alt = theta_init + 0.05 * torch.randn(theta_init.shape, generator=gen)
    specs = graph_specs(cfg, adapter.theta_len, train_batch)
    step = TrainStep(net, adapter, adam)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    tmp.chmod(0o755)
    try:
        if fixture_windows is None:
            fixture_windows, fixture_desc = real_windows(max(train_batch, 4), cfg.window, STRIDE, channels=cfg.in_ch)
        else:
            fixture_windows, fixture_desc = fixture_windows
            fixture_windows = [_fit_channels(w, cfg) for w in fixture_windows]
        files = build_fixture(net, adapter, theta_init, theta_alt, fixture_windows, 4, train_batch, step,
                              tmp / "fixture", fixture_desc)
        write_f32(tmp / "theta_init.f32", theta_init.numpy())
        files.append("theta_init.f32")

        # example inputs for tracing (shapes only matter)
        t1, t2, tf = cfg.lengths()
        x = torch.from_numpy(fixture_windows[0].imu_l0).unsqueeze(0)
        with torch.no_grad():
            f, u1, u2, lg = EncoderGraph(net)(x)
            w = torch.softmax(lg, dim=1)
            _, _, fmix = net.head(f, u1, u2, w)
        examples = {
            "encoder": (x,),
            "head": (f, u1, u2, w),
            "adapter_router": (f, theta_init),
            "adapter_residual": (f, fmix, u1, u2, theta_init),
        }
        modules = {"encoder": EncoderGraph(net), "head": HeadGraph(net),
                   "adapter_router": AdapterRouterGraph(adapter), "adapter_residual": AdapterResidualGraph(adapter)}
        op_types = {}
        for g, mod in modules.items():
            fname, ins, outs = specs[g]
            with torch.no_grad():
                _export(mod, examples[g], tmp / fname, ins, outs)
            op_types[g] = check_onnx(tmp / fname)
        # train step: trace forward + backward + Adam into plain aten ops, then export
        fname, ins, outs = specs["adapter_train_step"]
        b = train_batch
        d = cfg.cache_dims()["len"]
        ts_args = (torch.zeros(b, d), torch.zeros(b, cfg.window, 3), torch.full((1, 4), 0.25), theta_init.clone(),
                   torch.zeros(2, adapter.theta_len), torch.tensor([1.0, 1e-3]))
        gm = trace_train_step(step, ts_args)
        _export(gm, ts_args, tmp / fname, ins, outs)
        op_types["adapter_train_step"] = check_onnx(tmp / fname)

        model_config = {
            "model": cfg.to_dict(), "adapter": acfg.to_dict(), "theta_layout": adapter.layout.to_list(),
            "normalisation": {"offset": norm_offset_scale(cfg.in_ch)[0], "scale": norm_offset_scale(cfg.in_ch)[1],
                              "formula": "x_norm = (imu_l0 - offset) / scale, per channel"},
            "vel_scale_mps": VEL_SCALE_MPS, "var_floor_mps2": VAR_FLOOR_MPS2,
            "adapter_loss": {"lambda_car": step.lambda_car, "terms": "mean_batch(NLL + MSE + lambda_car * KL(w'||q))"},
            "op_types": op_types,
        }
        (tmp / "model_config.json").write_text(json.dumps(model_config, indent=2) + "\n")
        files.append("model_config.json")
        (tmp / "README.md").write_text(bundle_readme(name, cfg, adapter.theta_len, train_batch, training_data, specs))
        files.append("README.md")
        for rel, data in (extra_files or {}).items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
            files.append(rel)

        prov = {
            "git_commit": git_commit(),
            "training_data": training_data,
            "seed": int(seed),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "fixture_data": fixture_desc,
        }
        prov.update(provenance_extra or {})
        manifest = {
            "format_version": FORMAT_VERSION,
            "name": name,
            "window": cfg.window,
            "stride": STRIDE,
            "rate_hz": RATE_HZ,
            "carriers": list(CARRIERS),
            "beta": acfg.beta,
            "theta_len": adapter.theta_len,
            "theta_init": "theta_init.f32",
            "train_batch": train_batch,
            "adam": adam.to_dict(),
            "opset": OPSET,
            "graphs": {g: {"file": specs[g][0], "sha256": "", "inputs": specs[g][1], "outputs": specs[g][2]} for g in specs},
            "files": {f: "" for f in files},
            "params": {"base": count_params(net), "adapter": adapter.theta_len},
            "flops_per_window": count_flops(net, adapter, theta_init),
            "cache": cfg.cache_dims(),
            "provenance": prov,
        }
        write_manifest(tmp, manifest)
        worst = parity_check(tmp, specs)
        bad = {k: v for k, v in worst.items() if not v <= PARITY_TOL}
        if bad:
            raise ExportError(f"ONNX Runtime disagrees with PyTorch beyond {PARITY_TOL}: {bad}")
        log(f"parity ORT vs torch (max abs / max(1, |ref|)): " + ", ".join(f"{k}={v:.2e}" for k, v in sorted(worst.items())))
        verify_bundle(tmp)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _fit_channels(w, cfg: ModelConfig):
    """A fixture window with the model's input channels: a 9-channel window feeds a 6-channel model
    as its first six channels; anything else is an error."""
    import dataclasses

    shape = tuple(w.imu_l0.shape)
    if shape == (cfg.window, cfg.in_ch):
        return w
    if len(shape) == 2 and shape[0] == cfg.window and shape[1] > cfg.in_ch:
        return dataclasses.replace(w, imu_l0=np.ascontiguousarray(w.imu_l0[:, :cfg.in_ch]))
    raise ExportError(f"fixture window {w.source}: shape {list(shape)}, the model takes [{cfg.window}, {cfg.in_ch}]")


def bundle_readme(name: str, cfg: ModelConfig, theta_len: int, train_batch: int, training_data: str, specs: dict) -> str:
    lines = [
        f"# Model bundle `{name}`",
        "",
        f"MosaicIMU ({cfg.variant}) exported by `python -m mosaic_export.export_onnx`. Weights: {training_data}.",
        "The contract is docs/contracts.md (\"Model bundle\"); `manifest.json` lists every file with its sha256.",
        "",
        "## Graphs (opset 17, standard ONNX domain, fixed shapes)",
        "",
    ]
    for g, (fname, ins, outs) in specs.items():
        sig_in = ", ".join(f"{t['name']} {t['shape']}" for t in ins)
        sig_out = ", ".join(f"{t['name']} {t['shape']}" for t in outs)
        lines.append(f"- `{fname}`: {sig_in} -> {sig_out}")
    imu = specs["encoder"][1][0]
    lines += [
        "",
        f"Encoder input `imu_l0` {imu['shape']} (time-major, frame {imu['frame']}): {imu['units']}.",
        "",
        "## Composition",
        "",
        "- base: `w = softmax(router_logits)`; `(vel_l0, var_l0, _) = head(feat, skip1, skip2, w)`",
        "- adapted: `w' = softmax(router_logits + beta * delta_logits)`; `(v_o, s_o, feat_mix) = head(..., w')`;",
        "  `(dvel, dvar_raw, gate) = adapter_residual(feat, feat_mix, skip1, skip2, theta)`;",
        "  `vel = v_o + gate * dvel`, `var = s_o + gate * softplus(dvar_raw)`",
        f"- train step: batch {train_batch} cache rows `feat|skip1|skip2|router_logits` "
        f"(D = {cfg.cache_dims()['len']}), theta of {theta_len} floats; `step_lr = [t, lr]`, lr = 0 evaluates only",
        "",
        "## Fixture",
        "",
        "`fixture/index.json` lists raw little-endian float32 arrays (name, shape, file). Per-window arrays",
        "have the window as their first axis: `imu_l0`, `encoder/*`, `base/routing_weights`, `head/*` (base model),",
        "`adapted/*` (theta_init) and `adapted_alt/*` (`theta_alt`, a second theta for a swap test),",
        "`train_step/*` (one Adam step from zero moments) and `train_step_eval/*` (lr = 0 at the updated theta).",
        "All expected values are PyTorch outputs; ONNX Runtime reproduces them within 1e-4.",
        "",
    ]
    return "\n".join(lines)


def load_checkpoint(path: Path) -> tuple[MosaicNet, dict]:
    """A training checkpoint (mosaic_export.train) -> (net, its metadata)."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "model_config" not in ck or "model" not in ck:
        raise ExportError(f"{path}: not a MosaicIMU checkpoint (needs model_config and model)")
    cfg = ModelConfig(**ck["model_config"])
    net = MosaicNet(cfg)
    net.load_state_dict(ck["model"])
    return net, ck


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="training checkpoint (.pt) or 'none' for seeded untrained weights")
    ap.add_argument("--out", required=True, type=Path, help="bundle folder, e.g. models/mosaic-v1")
    ap.add_argument("--name", default=None, help="bundle name (default: the folder name)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-batch", type=int, default=TRAIN_BATCH)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    if args.checkpoint.lower() == "none":
        torch.manual_seed(args.seed)
        net = MosaicNet(ModelConfig())
        training = "untrained: seeded random initial weights"
        extra = {}
    else:
        # a training checkpoint: export through the training module so the bundle gets its report
        from mosaic_export.train import TrainError, export_checkpoint

        try:
            m = export_checkpoint(Path(args.checkpoint), args.out, train_batch=args.train_batch)
        except (OSError, TrainError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}: params {m['params']}, flops/window {m['flops_per_window']}, cache D {m['cache']['len']}")
        return 0
    m = export_bundle(net, args.out, name=args.name or args.out.name, seed=args.seed, training_data=training,
                      train_batch=args.train_batch, provenance_extra=extra)
    print(f"wrote {args.out}: params {m['params']}, flops/window {m['flops_per_window']}, cache D {m['cache']['len']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
