#!/usr/bin/env python3
"""PyTorch eager peer of the latency benchmark: the same model a research codebase would deploy,
run with plain `torch` on the CPU, on the same fixture windows as the Rust runtime.

The bundle carries ONNX graphs, not a torch checkpoint, so the network is rebuilt from the bundle's
`model_config.json` with `mosaic_export.model` (MosaicNet, Adapter) and its weights are read back
from the ONNX initializers:
- convolution, linear, prototype and gamma tensors keep their PyTorch names (`net.<module>.<param>`);
- GroupNorm is exported as Reshape -> InstanceNormalization -> Reshape -> Mul(weight) -> Add(bias);
  the Mul and Add nodes carry the module's scope in their names (`/encoder/stem/norm/Mul`), which
  gives the GroupNorm's weight and bias (identical initializers may be shared through Identity).
Every parameter must be found; the rebuilt network is then checked against onnxruntime on the
fixture windows (max |difference| reported) before anything is timed.

Writes JSON: availability (with the reason when `mosaic_export` or a weight is missing), versions,
parity, and every iteration's duration (ns) per thread count and variant (base = encoder + softmax
routing + head; adapted = plus adapter router and residual with theta_init).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import sys
import time
from pathlib import Path


def fail(out: Path, reason: str, versions=None) -> int:
    out.write_text(json.dumps({"available": False, "reason": reason, "versions": versions or {}}))
    print(f"[torch] unavailable: {reason}", file=sys.stderr)
    return 0


def load_onnx_weights(net, bundle: Path, manifest: dict):
    """Fills net's parameters from the encoder and head graphs; returns (loaded, sources)."""
    import numpy as np
    import onnx
    import torch
    from onnx import numpy_helper
    from torch import nn

    sd = net.state_dict()
    found: dict[str, np.ndarray] = {}
    for graph in ("encoder", "head"):
        model = onnx.load(str(bundle / manifest["graphs"][graph]["file"]))
        inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
        for node in model.graph.node:  # shared initializers reach their users through Identity
            if node.op_type == "Identity" and node.input and node.input[0] in inits:
                inits[node.output[0]] = inits[node.input[0]]
        for name, arr in inits.items():
            if name.startswith("net.") and name[4:] in sd:
                found[name[4:]] = arr
        for node in model.graph.node:
            m = re.match(r"^/(.+)/(Mul|Add)(_\d+)?$", node.name)
            if node.op_type not in ("Mul", "Add") or not m:
                continue
            path = m.group(1).replace("/", ".")
            try:
                mod = net.get_submodule(path)
            except AttributeError:
                continue
            if not isinstance(mod, nn.GroupNorm):
                continue
            consts = [i for i in node.input if i in inits]
            if len(consts) != 1:
                raise ValueError(f"{graph}: GroupNorm node {node.name} has {len(consts)} constant inputs")
            key = f"{path}.{'weight' if node.op_type == 'Mul' else 'bias'}"
            found[key] = inits[consts[0]].reshape(-1)
    missing = [k for k in sd if k not in found]
    if missing:
        raise KeyError(f"weights not found in the ONNX graphs: {missing}")
    new = {}
    for k, v in sd.items():
        arr = found[k]
        if tuple(arr.shape) != tuple(v.shape):
            arr = arr.reshape(tuple(v.shape))
        new[k] = torch.from_numpy(np.array(arr, copy=True)).to(v.dtype)
    net.load_state_dict(new, strict=True)
    return len(new)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--export-dir", type=Path, required=True, help="folder that holds the mosaic_export package")
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--warm", type=int, default=20)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--pin-cpu", type=int, default=None, help="CPU for the 1-thread runs")
    ap.add_argument("--out-json", type=Path, required=True)
    args = ap.parse_args(argv)
    out = args.out_json
    try:
        import numpy as np
        import onnxruntime as ort
        import torch
    except ImportError as e:
        return fail(out, f"import failed: {e}")
    torch.set_num_interop_threads(1)
    versions = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__}
    model_py = args.export_dir / "mosaic_export" / "model.py"
    if not model_py.is_file():
        return fail(out, f"{model_py} not found: the PyTorch model (mosaic_export.model) is needed to rebuild the "
                         "network (pass --export-dir or set MOSAIC_EXPORT_DIR)", versions)
    sys.path.insert(0, str(args.export_dir))
    try:
        from mosaic_export.model import Adapter, AdapterConfig, ModelConfig, MosaicNet, adapted_forward
    except Exception as e:  # noqa: BLE001 - any import problem makes the peer unavailable
        return fail(out, f"importing mosaic_export.model from {args.export_dir}: {e}", versions)

    manifest = json.loads((args.bundle / "manifest.json").read_text())
    cfg_path = args.bundle / "model_config.json"
    if not cfg_path.is_file():
        return fail(out, f"{cfg_path} missing: cannot rebuild the network", versions)
    mc = json.loads(cfg_path.read_text())
    cfg = ModelConfig(**mc["model"])
    acfg = AdapterConfig(**mc["adapter"])
    net = MosaicNet(cfg).eval()
    try:
        loaded = load_onnx_weights(net, args.bundle, manifest)
    except (KeyError, ValueError) as e:
        return fail(out, str(e), versions)
    for p in net.parameters():
        p.requires_grad_(False)
    adapter = Adapter(cfg, acfg)
    layout = [{"name": n, "shape": list(s), "offset": o} for n, s, o in adapter.layout.entries]
    if layout != mc.get("theta_layout", layout):
        return fail(out, "the adapter's theta layout differs from the bundle's model_config.json", versions)
    theta = torch.from_numpy(np.fromfile(args.bundle / manifest["theta_init"], dtype="<f4").copy())

    index = json.loads((args.bundle / "fixture" / "index.json").read_text())
    a = next(x for x in index["arrays"] if x["name"] == "imu_l0")
    fx = np.fromfile(args.bundle / "fixture" / a["file"], dtype="<f4").reshape(a["shape"])
    windows = [torch.from_numpy(np.ascontiguousarray(fx[i])) for i in range(fx.shape[0])]
    enc_in = next(t for t in manifest["graphs"]["encoder"]["inputs"] if t["name"] == "imu_l0")["shape"]
    if fx.shape[-1] != enc_in[2] or cfg.in_ch != enc_in[2]:
        return fail(out, f"input channels disagree: fixture imu_l0 {list(fx.shape)}, encoder imu_l0 {enc_in}, "
                         f"model_config in_ch {cfg.in_ch}", versions)

    def base(x):
        vel, var, _, _ = net(x)
        return vel, var

    def adapted(x):
        feat, u1, u2, logits = net.encode(x)
        vel, var, _, _ = adapted_forward(net, adapter, feat, u1, u2, net.exported_logits(logits), theta)
        return vel, var

    # Parity against onnxruntime on the same windows (graphs as the runtime composes them).
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = {g: ort.InferenceSession(str(args.bundle / manifest["graphs"][g]["file"]), so,
                                    providers=["CPUExecutionProvider"]) for g in ("encoder", "head")}
    worst_v = worst_s = 0.0
    with torch.inference_mode():
        for x in windows:
            f, s1, s2, lg = sess["encoder"].run(None, {"imu_l0": x.numpy()})
            e = np.exp(lg - lg.max(axis=1, keepdims=True))
            w = (e / e.sum(axis=1, keepdims=True)).astype(np.float32)
            v_o, s_o, _ = sess["head"].run(None, {"feat": f, "skip1": s1, "skip2": s2, "routing_weights": w})
            v_t, s_t = base(x)
            worst_v = max(worst_v, float(np.abs(v_t.numpy() - v_o).max()))
            worst_s = max(worst_s, float(np.abs(s_t.numpy() - s_o).max()))
    parity = {"windows": len(windows), "max_abs_vel_mps": worst_v, "max_abs_var_mps2": worst_s}
    print(f"[torch] weights from ONNX: {loaded} tensors; parity vs onnxruntime: vel {worst_v:.2e} m/s, "
          f"var {worst_s:.2e} (m/s)^2", file=sys.stderr)
    if not (worst_v < 1e-3 and worst_s < 1e-3):
        return fail(out, f"rebuilt network disagrees with the ONNX graphs (vel {worst_v:.3e}, var {worst_s:.3e})",
                    versions)

    runs = []
    all_cpus = os.sched_getaffinity(0)
    clock = time.perf_counter_ns
    for t in [int(x) for x in args.threads.split(",") if x.strip()]:
        if t == 1 and args.pin_cpu is not None:
            os.sched_setaffinity(0, {args.pin_cpu})
        else:
            os.sched_setaffinity(0, all_cpus)
        torch.set_num_threads(t)
        for name, fn in (("base", base), ("adapted", adapted)):
            print(f"[torch] {name}, {t} thread(s), {args.iters} iterations", file=sys.stderr)
            with torch.inference_mode():
                for i in range(args.warm):
                    fn(windows[i % len(windows)])
                ns = []
                for i in range(args.iters):
                    x = windows[i % len(windows)]
                    t0 = clock()
                    fn(x)
                    ns.append(clock() - t0)
            runs.append({"threads": t, "variant": name, "ns": ns})
    os.sched_setaffinity(0, all_cpus)
    out.write_text(json.dumps({
        "available": True,
        "versions": versions,
        "parity": parity,
        "weights": {"loaded": loaded, "source": "ONNX initializers of encoder.onnx and head.onnx"},
        "runs": runs,
        "peak_rss_kib": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
