"""Model bundle manifest: writing, reading and verification (docs/contracts.md, "Model bundle").

A bundle is a folder `models/<name>/` with `manifest.json`, the ONNX graphs, the raw little-endian
float32 `theta_init` file, the fixture (`fixture/index.json` + raw f32 files) and other listed files.
`verify_bundle` rejects a bundle whose files, hashes, tensor names, shapes or dtypes disagree with
its manifest, with a `BundleError` that names the file and what disagrees. The encoder input
`imu_l0 [1, T, C]` has C = 9 (acc, gyro, up_imu) or C = 6 (acc, gyro: the paper's input, older
bundles); model_config.json, the fixture's input windows and the anchor windows must agree with C.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from mosaic_export import CARRIERS
from mosaic_export.frames import INPUT_CHANNELS

FORMAT_VERSION = 1
GRAPH_NAMES = ("encoder", "head", "adapter_router", "adapter_residual", "adapter_train_step")
MANIFEST_KEYS = (
    "format_version", "name", "window", "stride", "rate_hz", "carriers", "beta", "theta_len",
    "theta_init", "train_batch", "adam", "opset", "graphs", "files", "params", "flops_per_window",
    "cache", "provenance",
)
MAX_INPUTS = 6
MAX_OUTPUTS = 4
_ONNX_DTYPES = {1: "float32", 7: "int64", 6: "int32", 11: "float64"}


class BundleError(ValueError):
    """A bundle disagrees with its manifest (the message names the file and the disagreement)."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_f32(path: Path, arr: np.ndarray) -> None:
    """Raw little-endian float32, row-major."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(arr, dtype="<f4").tofile(path)


def read_f32(path: Path, shape: list[int] | tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape)) if len(shape) else 1
    size = path.stat().st_size if path.exists() else -1
    if size != 4 * n:
        raise BundleError(f"{path.name}: {size} bytes on disk, shape {list(shape)} needs {4 * n}")
    return np.fromfile(path, dtype="<f4").reshape(shape)


def tensor_spec(name: str, shape, units: str, frame: str, dtype: str = "float32") -> dict:
    return {"name": name, "shape": [int(d) for d in shape], "dtype": dtype, "units": units, "frame": frame}


def write_manifest(bundle_dir: Path, manifest: dict) -> Path:
    """Fills in the sha256 of every graph and listed file, checks the keys, writes manifest.json."""
    bundle_dir = Path(bundle_dir)
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise BundleError(f"manifest.json: missing keys {missing}")
    for gname, g in manifest["graphs"].items():
        g["sha256"] = sha256_file(bundle_dir / g["file"])
    manifest["files"] = {f: sha256_file(bundle_dir / f) for f in sorted(manifest["files"])}
    path = bundle_dir / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def read_manifest(bundle_dir: Path) -> dict:
    path = Path(bundle_dir) / "manifest.json"
    try:
        m = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise BundleError(f"manifest.json: not found in {bundle_dir}") from e
    except json.JSONDecodeError as e:
        raise BundleError(f"manifest.json: not valid JSON ({e})") from e
    if not isinstance(m, dict):
        raise BundleError("manifest.json: top level is not an object")
    return m


def _value_info_specs(values) -> list[dict]:
    out = []
    for v in values:
        tt = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in tt.shape.dim]
        out.append({"name": v.name, "shape": dims, "dtype": _ONNX_DTYPES.get(tt.elem_type, str(tt.elem_type))})
    return out


def _check_graph(bundle_dir: Path, gname: str, g: dict, opset: int) -> None:
    import onnx

    fname = g.get("file")
    if not isinstance(fname, str):
        raise BundleError(f"manifest.json: graph {gname} has no file name")
    path = bundle_dir / fname
    if not path.is_file():
        raise BundleError(f"{fname}: missing (graph {gname})")
    digest = sha256_file(path)
    if digest != g.get("sha256"):
        raise BundleError(f"{fname}: sha256 {digest} does not match the manifest's {g.get('sha256')}")
    try:
        model = onnx.load(str(path))
    except Exception as e:  # a corrupt protobuf can raise several error types
        raise BundleError(f"{fname}: not a readable ONNX model ({e})") from e
    std = [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")]
    if std != [opset]:
        raise BundleError(f"{fname}: opset {std} but the manifest says {opset}")
    domains = sorted({n.domain for n in model.graph.node} - {"", "ai.onnx"})
    if domains:
        raise BundleError(f"{fname}: nodes outside the standard ONNX domain: {domains}")
    for kind, limit in (("inputs", MAX_INPUTS), ("outputs", MAX_OUTPUTS)):
        init_names = {i.name for i in model.graph.initializer}
        actual = _value_info_specs(
            [v for v in getattr(model.graph, "input" if kind == "inputs" else "output") if v.name not in init_names]
        )
        declared = g.get(kind)
        if not isinstance(declared, list):
            raise BundleError(f"manifest.json: graph {gname} has no {kind} list")
        if len(actual) > limit:
            raise BundleError(f"{fname}: {len(actual)} {kind}, at most {limit} allowed")
        if [a["name"] for a in actual] != [d.get("name") for d in declared]:
            raise BundleError(
                f"{fname}: {kind} names {[a['name'] for a in actual]} != manifest "
                f"{[d.get('name') for d in declared]}"
            )
        for a, d in zip(actual, declared):
            if a["shape"] != d.get("shape"):
                raise BundleError(
                    f"{fname}: {kind[:-1]} {a['name']} has shape {a['shape']}, manifest says {d.get('shape')}"
                )
            if a["dtype"] != d.get("dtype"):
                raise BundleError(
                    f"{fname}: {kind[:-1]} {a['name']} has dtype {a['dtype']}, manifest says {d.get('dtype')}"
                )
            for key in ("units", "frame"):
                if not isinstance(d.get(key), str) or not d[key]:
                    raise BundleError(f"manifest.json: {gname} {kind[:-1]} {a['name']} lacks {key}")


def bundle_channels(manifest: dict) -> int:
    """C of the bundle's encoder input `imu_l0 [1, T, C]`."""
    spec = next(t for t in manifest["graphs"]["encoder"]["inputs"] if t["name"] == "imu_l0")
    return int(spec["shape"][2])


def _listed_json(bundle_dir: Path, files: dict, name: str) -> dict | None:
    """The parsed JSON file `name` of the bundle, None when the manifest does not list it."""
    if name not in files:
        return None
    try:
        return json.loads((bundle_dir / name).read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{name}: not valid JSON ({e})") from e


def _check_fixture(bundle_dir: Path, files: dict, channels: int) -> None:
    index_name = "fixture/index.json"
    index = _listed_json(bundle_dir, files, index_name)
    if index is None:
        return
    for a in index.get("arrays", []):
        if a.get("name") == "imu_l0" and (not a["shape"] or a["shape"][-1] != channels):
            raise BundleError(f"{index_name}: imu_l0 shape {a['shape']} does not end in the encoder's "
                              f"{channels} channels")
        rel = f"fixture/{a['file']}"
        if rel not in files:
            raise BundleError(f"{rel}: listed in {index_name} but not in the manifest's files")
        n = int(np.prod(a["shape"])) if a["shape"] else 1
        size = (bundle_dir / rel).stat().st_size
        if size != 4 * n:
            raise BundleError(f"{rel}: {size} bytes, but {index_name} gives shape {a['shape']} ({4 * n} bytes)")


def verify_bundle(bundle_dir: Path | str) -> dict:
    """Checks a bundle against its manifest; returns the manifest or raises BundleError."""
    bundle_dir = Path(bundle_dir)
    m = read_manifest(bundle_dir)
    try:
        return _verify(bundle_dir, m)
    except BundleError:
        raise
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as e:
        raise BundleError(f"manifest.json: malformed entry ({type(e).__name__}: {e})") from e


MAX_YAW_COPIES = 64  # as the runtime's YawAverage::MAX_COPIES


def yaw_average_of(manifest: dict) -> tuple[frozenset[int], int] | None:
    """The manifest's `yaw_average` as (carrier indices, copies), or None when it has none.
    Raises ValueError on unknown carriers, keys or a number of copies outside 2..64."""
    spec = manifest.get("yaw_average")
    if spec is None:
        return None
    if not isinstance(spec, dict) or set(spec) != {"carriers", "copies"}:
        raise ValueError(f"yaw_average must have exactly the keys carriers and copies, got {spec!r}")
    unknown = [c for c in spec["carriers"] if c not in CARRIERS]
    if unknown:
        raise ValueError(f"yaw_average: unknown carrier {unknown[0]!r} (one of {', '.join(CARRIERS)})")
    copies = spec["copies"]
    if not isinstance(copies, int) or not 2 <= copies <= MAX_YAW_COPIES:
        raise ValueError(f"yaw_average needs 2..{MAX_YAW_COPIES} copies, got {copies!r}")
    return frozenset(CARRIERS.index(c) for c in spec["carriers"]), copies


def _verify(bundle_dir: Path, m: dict) -> dict:
    missing = [k for k in MANIFEST_KEYS if k not in m]
    if missing:
        raise BundleError(f"manifest.json: missing keys {missing}")
    if m["format_version"] != FORMAT_VERSION:
        raise BundleError(f"manifest.json: format_version {m['format_version']}, expected {FORMAT_VERSION}")
    if list(m["carriers"]) != list(CARRIERS):
        raise BundleError(f"manifest.json: carriers {m['carriers']} != {list(CARRIERS)}")
    graphs = m["graphs"]
    if not isinstance(graphs, dict) or sorted(graphs) != sorted(GRAPH_NAMES):
        raise BundleError(f"manifest.json: graphs {sorted(graphs) if isinstance(graphs, dict) else graphs} != {sorted(GRAPH_NAMES)}")
    for gname in GRAPH_NAMES:
        _check_graph(bundle_dir, gname, graphs[gname], int(m["opset"]))
    files = m["files"]
    if not isinstance(files, dict):
        raise BundleError("manifest.json: files is not an object")
    for rel, digest in files.items():
        path = bundle_dir / rel
        if not path.is_file():
            raise BundleError(f"{rel}: missing (listed in the manifest's files)")
        actual = sha256_file(path)
        if actual != digest:
            raise BundleError(f"{rel}: sha256 {actual} does not match the manifest's {digest}")
    if m["theta_init"] not in files:
        raise BundleError(f"{m['theta_init']}: theta_init is not listed in the manifest's files")
    size = (bundle_dir / m["theta_init"]).stat().st_size
    if size != 4 * int(m["theta_len"]):
        raise BundleError(f"{m['theta_init']}: {size} bytes, theta_len {m['theta_len']} needs {4 * int(m['theta_len'])}")
    # cross-checks between the manifest's numbers and the graphs' declared shapes
    p = int(m["theta_len"])
    c = m["cache"]
    d = c["feat"][0] * c["feat"][1] + c["skip1"][0] * c["skip1"][1] + c["skip2"][0] * c["skip2"][1] + len(CARRIERS)
    if d != c["len"]:
        raise BundleError(f"manifest.json: cache len {c['len']} != {d} from feat/skip1/skip2 dims")
    ts = {t["name"]: t["shape"] for t in graphs["adapter_train_step"]["inputs"]}
    if ts.get("cache") != [m["train_batch"], c["len"]]:
        raise BundleError(
            f"{graphs['adapter_train_step']['file']}: cache shape {ts.get('cache')} != [train_batch, cache len] "
            f"[{m['train_batch']}, {c['len']}]"
        )
    if ts.get("theta") != [p] or ts.get("adam_mv") != [2, p]:
        raise BundleError(f"{graphs['adapter_train_step']['file']}: theta/adam_mv shapes disagree with theta_len {p}")
    enc = {t["name"]: t["shape"] for t in graphs["encoder"]["outputs"]}
    for key in ("feat", "skip1", "skip2"):
        if enc.get(key) != [1] + list(c[key]):
            raise BundleError(f"{graphs['encoder']['file']}: {key} shape {enc.get(key)} != [1] + cache {c[key]}")
    imu = {t["name"]: t["shape"] for t in graphs["encoder"]["inputs"]}.get("imu_l0")
    if not (isinstance(imu, list) and len(imu) == 3 and imu[:2] == [1, m["window"]] and imu[2] in INPUT_CHANNELS):
        raise BundleError(f"{graphs['encoder']['file']}: imu_l0 shape {imu} != [1, window {m['window']}, C] "
                          f"with C in {list(INPUT_CHANNELS)}")
    channels = int(imu[2])
    try:
        yaw_average_of(m)
    except ValueError as e:
        raise BundleError(f"manifest.json: {e}") from None
    _check_model_config(bundle_dir, files, channels)
    _check_fixture(bundle_dir, files, channels)
    _check_anchors(bundle_dir, m, channels)
    return m


def _check_model_config(bundle_dir: Path, files: dict, channels: int) -> None:
    """model_config.json (when listed) agrees with the encoder's input channel count."""
    name = "model_config.json"
    mc = _listed_json(bundle_dir, files, name)
    if mc is None:
        return
    in_ch = mc["model"]["in_ch"]
    if in_ch != channels:
        raise BundleError(f"{name}: model in_ch {in_ch} != the encoder input's {channels} channels")
    norm = mc.get("normalisation", {})
    for key in ("offset", "scale"):
        if key in norm and len(norm[key]) != channels:
            raise BundleError(f"{name}: normalisation {key} has {len(norm[key])} entries, "
                              f"the input has {channels} channels")


def _check_anchors(bundle_dir: Path, m: dict, channels: int) -> None:
    """The anchor windows (when the manifest has an `anchors` entry) hold [N, T, C] floats."""
    a = m.get("anchors")
    if a is None:
        return
    if a.get("channels", channels) != channels:
        raise BundleError(f"manifest.json: anchors channels {a['channels']} != the encoder input's {channels}")
    path = bundle_dir / a["file"]
    need = 4 * int(a["windows"]) * int(m["window"]) * channels
    size = path.stat().st_size if path.is_file() else -1
    if size != need:
        raise BundleError(f"{a['file']}: {size} bytes, {a['windows']} anchor windows of "
                          f"[{m['window']}, {channels}] need {need}")
