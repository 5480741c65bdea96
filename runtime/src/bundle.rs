//! Model bundles: `models/<name>/manifest.json` plus ONNX graphs, checked before use.
//!
//! [`Bundle::load`] reads the manifest, checks its format version and every file's sha256, and
//! checks that the graphs the runtime needs have the tensor names the contract fixes
//! (`docs/contracts.md`). [`crate::model`] then checks each graph's own signature (names,
//! shapes, dtypes) against the manifest when it opens the sessions. Every failure names the file
//! and what disagrees.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::ring::{IMU_CHANNELS, IMU_UP_CHANNELS};
use crate::Error;

/// Manifest format this runtime reads.
pub const FORMAT_VERSION: u32 = 1;

/// Carrier order of the router (index = carrier id everywhere in the runtime).
pub const CARRIERS: [&str; 4] = ["vehicle", "pedestrian", "quadruped", "drone"];

/// One tensor of a graph as the manifest declares it.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct TensorSpec {
    /// Tensor name in the graph.
    pub name: String,
    /// Fixed shape (no dynamic dimensions).
    pub shape: Vec<usize>,
    /// Element type; the runtime accepts `float32`.
    pub dtype: String,
    /// Physical units (e.g. `m/s`), free text.
    #[serde(default)]
    pub units: Option<String>,
    /// Frame the values are expressed in (e.g. `L0`), free text.
    #[serde(default)]
    pub frame: Option<String>,
}

impl TensorSpec {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// True for a zero-sized tensor.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One graph file of the bundle.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    /// File name inside the bundle folder.
    pub file: String,
    /// Hex sha256 of the file.
    pub sha256: String,
    /// Inputs in graph order.
    pub inputs: Vec<TensorSpec>,
    /// Outputs in graph order.
    pub outputs: Vec<TensorSpec>,
}

/// Adam hyper-parameters baked into the train-step graph.
#[derive(Debug, Clone, Copy, Deserialize)]
pub struct AdamSpec {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

/// Dimensions of one cached encoder output row (train-step `cache` input).
#[derive(Debug, Clone, Deserialize)]
pub struct CacheSpec {
    /// [channels, time] of `feat`.
    pub feat: [usize; 2],
    /// [channels, time] of `skip1`.
    pub skip1: [usize; 2],
    /// [channels, time] of `skip2`.
    pub skip2: [usize; 2],
    /// Row length: feat + skip1 + skip2 + 4 router logits.
    pub len: usize,
}

/// The parsed `manifest.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub name: String,
    /// Window length, samples.
    pub window: usize,
    /// Window stride, samples.
    pub stride: usize,
    /// IMU rate the model expects, Hz.
    pub rate_hz: f64,
    pub carriers: Vec<String>,
    /// Router-adapter correction strength.
    pub beta: f32,
    /// Length of the flat adapter parameter vector.
    pub theta_len: usize,
    /// File (raw little-endian f32) with the adapter's initial theta.
    pub theta_init: String,
    /// Fixed batch size of `adapter_train_step`.
    pub train_batch: usize,
    pub adam: AdamSpec,
    pub opset: i64,
    pub graphs: BTreeMap<String, GraphSpec>,
    /// sha256 of every non-graph file (theta_init, fixture files).
    #[serde(default)]
    pub files: BTreeMap<String, String>,
    pub cache: CacheSpec,
    #[serde(default)]
    pub params: serde_json::Value,
    #[serde(default)]
    pub flops_per_window: serde_json::Value,
    #[serde(default)]
    pub provenance: serde_json::Value,
    #[serde(default)]
    pub ekf: serde_json::Value,
    /// Source-domain anchor windows for adaptation (`python -m mosaic_export.anchors`): `file`
    /// (raw f32 `[N, T, C]`, the encoder input layout), `windows` N, `carrier` (N carrier indices), provenance.
    #[serde(default)]
    pub anchors: serde_json::Value,
    /// Yaw averaging at inference, when the bundle asks for it (absent: off); see
    /// [`YawAverageSpec`].
    #[serde(default)]
    pub yaw_average: Option<YawAverageSpec>,
}

/// The manifest's `yaw_average`: windows that the router gives to one of `carriers` are run as
/// `copies` copies rotated about L0 z (gravity) in steps of 360 deg / `copies`, and the network's
/// velocities (rotated back) and variances are averaged
/// ([`crate::model::MosaicModel::set_yaw_average`]). For carriers the network was trained on
/// with yaw rotations over the whole circle, so that its answer should not depend on the yaw.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct YawAverageSpec {
    /// Carrier names (from `carriers`) whose windows are averaged.
    pub carriers: Vec<String>,
    /// Number of rotated copies, the window itself included (2..=64).
    pub copies: usize,
}

/// Source-domain windows shipped with a bundle (see [`Manifest::anchors`]).
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorWindows {
    /// `[N, T, C]` row-major in the encoder input layout (C = [`Bundle::imu_channels`]): acc
    /// m/s^2, gyro rad/s in the L0 frame of each window, then `up_imu` when C = 9.
    pub imu_l0: Vec<f32>,
    /// Carrier index of each window.
    pub carrier: Vec<usize>,
}

/// Tensor names each graph must have, in order (the contract).
pub const CONTRACT: &[(&str, &[&str], &[&str])] = &[
    ("encoder", &["imu_l0"], &["feat", "skip1", "skip2", "router_logits"]),
    ("head", &["feat", "skip1", "skip2", "routing_weights"], &["vel_l0", "var_l0", "feat_mix"]),
    ("adapter_router", &["feat", "theta"], &["delta_logits"]),
    ("adapter_residual", &["feat", "feat_mix", "skip1", "skip2", "theta"], &["dvel", "dvar_raw", "gate"]),
    (
        "adapter_train_step",
        &["cache", "target_vel", "carrier_prior", "theta", "adam_mv", "step_lr"],
        &["loss", "theta_out", "adam_mv_out"],
    ),
];

/// Graphs without which the bundle is unusable.
pub const REQUIRED_GRAPHS: &[&str] = &["encoder", "head"];

/// A verified bundle on disk.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

/// Hex sha256 of a file.
pub fn sha256_file(path: &Path) -> Result<String, Error> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    let digest = Sha256::digest(&bytes);
    Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
}

impl Bundle {
    /// Reads and verifies the bundle in `dir`.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, Error> {
        let dir = dir.as_ref().to_path_buf();
        let mpath = dir.join("manifest.json");
        let text =
            std::fs::read_to_string(&mpath).map_err(|e| Error::file(&mpath, format!("cannot read manifest: {e}")))?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|e| Error::file(&mpath, format!("invalid manifest: {e}")))?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(Error::file(
                &mpath,
                format!(
                    "format_version {} not supported (this runtime reads {FORMAT_VERSION})",
                    manifest.format_version
                ),
            ));
        }
        let b = Self { dir, manifest };
        b.check_contract(&mpath)?;
        b.check_hashes()?;
        Ok(b)
    }

    fn check_contract(&self, mpath: &Path) -> Result<(), Error> {
        let m = &self.manifest;
        let carriers: Vec<&str> = m.carriers.iter().map(String::as_str).collect();
        if carriers != CARRIERS {
            return Err(Error::file(mpath, format!("carriers {carriers:?}, runtime expects {CARRIERS:?}")));
        }
        if m.window == 0 || m.stride == 0 || m.stride > m.window {
            return Err(Error::file(mpath, format!("window {} / stride {} invalid", m.window, m.stride)));
        }
        if let Some(y) = &m.yaw_average {
            crate::model::YawAverage::from_spec(y).map_err(|e| Error::file(mpath, e.to_string()))?;
        }
        for g in REQUIRED_GRAPHS {
            if !m.graphs.contains_key(*g) {
                return Err(Error::file(mpath, format!("required graph `{g}` missing")));
            }
        }
        for (g, ins, outs) in CONTRACT {
            let Some(spec) = m.graphs.get(*g) else { continue };
            let names = |v: &[TensorSpec]| v.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
            let (gi, go) = (names(&spec.inputs), names(&spec.outputs));
            if gi != *ins || go != *outs {
                return Err(Error::file(
                    self.dir.join(&spec.file),
                    format!("graph `{g}` declares inputs {gi:?} outputs {go:?}; contract is {ins:?} -> {outs:?}"),
                ));
            }
            for t in spec.inputs.iter().chain(spec.outputs.iter()) {
                if t.dtype != "float32" {
                    return Err(Error::file(
                        self.dir.join(&spec.file),
                        format!("tensor `{}` of `{g}` has dtype {}, runtime needs float32", t.name, t.dtype),
                    ));
                }
            }
        }
        let enc = self.graph("encoder")?;
        let shape = &enc.inputs[0].shape;
        let channels_ok = matches!(shape.get(2).copied(), Some(IMU_CHANNELS) | Some(IMU_UP_CHANNELS));
        if shape.len() != 3 || shape[0] != 1 || shape[1] != m.window || !channels_ok {
            return Err(Error::file(
                self.dir.join(&enc.file),
                format!(
                    "imu_l0 shape {shape:?}, manifest window says [1, {}, {IMU_CHANNELS} or {IMU_UP_CHANNELS}]",
                    m.window
                ),
            ));
        }
        let c = &m.cache;
        let len = c.feat[0] * c.feat[1] + c.skip1[0] * c.skip1[1] + c.skip2[0] * c.skip2[1] + 4;
        if len != c.len {
            return Err(Error::file(mpath, format!("cache.len {} but its parts add up to {len}", c.len)));
        }
        Ok(())
    }

    fn check_hashes(&self) -> Result<(), Error> {
        let mut all: Vec<(&str, &str)> =
            self.manifest.graphs.values().map(|g| (g.file.as_str(), g.sha256.as_str())).collect();
        all.extend(self.manifest.files.iter().map(|(f, h)| (f.as_str(), h.as_str())));
        for (file, want) in all {
            let path = self.dir.join(file);
            if !path.is_file() {
                return Err(Error::file(&path, "listed in manifest.json but missing"));
            }
            let got = sha256_file(&path)?;
            if !got.eq_ignore_ascii_case(want) {
                return Err(Error::file(&path, format!("sha256 mismatch: manifest says {want}, file is {got}")));
            }
        }
        Ok(())
    }

    /// The manifest entry of graph `name`.
    pub fn graph(&self, name: &str) -> Result<&GraphSpec, Error> {
        self.manifest
            .graphs
            .get(name)
            .ok_or_else(|| Error::file(self.dir.join("manifest.json"), format!("graph `{name}` missing")))
    }

    /// Channels per sample of the network input `imu_l0` (checked when the bundle was opened):
    /// [`IMU_CHANNELS`] (acc and gyro in L0) or [`IMU_UP_CHANNELS`] (plus `up_imu`).
    pub fn imu_channels(&self) -> usize {
        self.manifest
            .graphs
            .get("encoder")
            .and_then(|g| g.inputs.first())
            .and_then(|t| t.shape.get(2).copied())
            .unwrap_or(IMU_CHANNELS)
    }

    /// True when the adapter graphs (router and residual) are present.
    pub fn has_adapter(&self) -> bool {
        self.manifest.graphs.contains_key("adapter_router") && self.manifest.graphs.contains_key("adapter_residual")
    }

    /// Path of a file inside the bundle.
    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// The filter's per-carrier scaling Lambda_c calibrated for this network (`ekf.lambda` in the
    /// manifest, rows in carrier order, one factor per axis of L_i), when present and valid.
    pub fn ekf_lambda(&self) -> Option<[[f64; 3]; 4]> {
        let rows = self.manifest.ekf.get("lambda")?.as_array()?;
        if rows.len() != 4 {
            return None;
        }
        let mut out = [[1.0; 3]; 4];
        for (o, r) in out.iter_mut().zip(rows) {
            let r = r.as_array()?;
            if r.len() != 3 {
                return None;
            }
            for (v, x) in o.iter_mut().zip(r) {
                let x = x.as_f64()?;
                if !(x.is_finite() && x > 0.0) {
                    return None;
                }
                *v = x;
            }
        }
        Some(out)
    }

    /// The bundle's anchor windows, `None` when the manifest has none. A manifest entry that does
    /// not match its file (count, carriers) is an error naming the file.
    pub fn anchor_windows(&self) -> Result<Option<AnchorWindows>, Error> {
        let a = &self.manifest.anchors;
        if a.is_null() {
            return Ok(None);
        }
        let mpath = self.path("manifest.json");
        let bad = |what: &str| Error::file(&mpath, format!("anchors: {what}"));
        let file = a.get("file").and_then(|v| v.as_str()).ok_or_else(|| bad("no `file`"))?;
        let n = a.get("windows").and_then(|v| v.as_u64()).ok_or_else(|| bad("no `windows` count"))? as usize;
        let carrier: Vec<usize> = a
            .get("carrier")
            .and_then(|v| v.as_array())
            .ok_or_else(|| bad("no `carrier` list"))?
            .iter()
            .map(|c| c.as_u64().map(|c| c as usize).filter(|&c| c < CARRIERS.len()))
            .collect::<Option<_>>()
            .ok_or_else(|| bad("carrier indices must be 0..4"))?;
        if carrier.len() != n || n == 0 {
            return Err(bad(&format!("{} carrier entries for {n} windows", carrier.len())));
        }
        let imu_l0 = read_f32_file(&self.path(file), Some(n * self.manifest.window * self.imu_channels()))?;
        if imu_l0.iter().any(|v| !v.is_finite()) {
            return Err(Error::file(self.path(file), "non-finite values"));
        }
        Ok(Some(AnchorWindows { imu_l0, carrier }))
    }

    /// Reads the initial adapter theta (raw little-endian f32, `theta_len` values).
    pub fn theta_init(&self) -> Result<Vec<f32>, Error> {
        read_f32_file(&self.path(&self.manifest.theta_init), Some(self.manifest.theta_len))
    }
}

/// Reads a raw little-endian f32 file; with `expect`, its length must match.
pub fn read_f32_file(path: &Path, expect: Option<usize>) -> Result<Vec<f32>, Error> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    if bytes.len() % 4 != 0 {
        return Err(Error::file(path, format!("{} bytes is not a whole number of f32 values", bytes.len())));
    }
    let n = bytes.len() / 4;
    if let Some(want) = expect {
        if n != want {
            return Err(Error::file(path, format!("holds {n} f32 values, expected {want}")));
        }
    }
    Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}
