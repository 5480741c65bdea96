//! The MosaicIMU network as ONNX Runtime sessions, composed in Rust.
//!
//! ```text
//! imu_l0 -> encoder -> feat, skip1, skip2, router_logits l
//!   base:    w  = softmax(l)                         -> head(feat, skip1, skip2, w)  -> v, s
//!   adapted: w' = softmax(l + beta * adapter_router(feat, theta))
//!            head(feat, skip1, skip2, w') -> v_o, s_o, feat_mix
//!            adapter_residual(feat, feat_mix, skip1, skip2, theta) -> dv, ds, alpha
//!            v = v_o + alpha dv,  s = s_o + alpha softplus(ds)
//! ```
//! Velocity `v` is in the window frame L0 (m/s), variance `s` in (m/s)^2. All tensors and
//! buffers are allocated in [`MosaicModel::new`] (those of yaw averaging when it is first turned
//! on); [`MosaicModel::infer`] allocates nothing.
//!
//! With yaw averaging on ([`MosaicModel::set_yaw_average`]), a window whose top routing weight
//! goes to one of the averaged carriers is also run as copies rotated about L0 z, and the
//! outputs rotated back are averaged (see [`YawAverage`]).

use crate::bundle::{Bundle, GraphSpec, YawAverageSpec, CARRIERS};
use crate::onnx::{GraphRunner, OrtRuntime};
use crate::Error;

/// Number of carriers (router prototypes).
pub const K: usize = 4;

/// Options for opening a model.
#[derive(Debug, Clone, Default)]
pub struct ModelOptions {
    /// Open the adapter graphs and apply the adapter (theta from the bundle's `theta_init`
    /// unless [`ModelOptions::theta`] is given).
    pub adapter: bool,
    /// Adapter parameters to start with (length `theta_len`).
    pub theta: Option<Vec<f32>>,
}

/// Yaw averaging: which carriers' windows are averaged over how many rotated copies.
///
/// Copy `k` (0..copies) is the window with acc and gyro rotated about L0 z by
/// `psi_k = 2 pi k / copies` (`R_z(psi_k)`; the up_imu channels are unchanged by a rotation about
/// gravity). Its velocity is rotated back (`R_z(psi_k)^T v`), its x / y variances are the
/// diagonal of `R_z^T diag(s) R_z` (`c^2 s_x + s^2 s_y`, `s^2 s_x + c^2 s_y`), and the result is
/// the mean over the copies. A network trained with yaw rotations over the whole circle for a
/// carrier should answer the same for every copy; the mean removes the part of its error that
/// depends on the yaw. The routing, router logits, gate and encoder outputs the model reports are
/// those of the window as given (copy 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct YawAverage {
    carriers: [bool; K],
    copies: usize,
}

impl YawAverage {
    /// Largest number of copies accepted.
    pub const MAX_COPIES: usize = 64;

    /// Averages windows routed to a carrier with `carriers[c]` over `copies` (2..=64) copies.
    pub fn new(carriers: [bool; K], copies: usize) -> Result<Self, Error> {
        if !(2..=Self::MAX_COPIES).contains(&copies) {
            return Err(Error::Config(format!("yaw averaging needs 2..={} copies, got {copies}", Self::MAX_COPIES)));
        }
        Ok(Self { carriers, copies })
    }

    /// From a manifest's `yaw_average` (carrier names from [`CARRIERS`]).
    pub fn from_spec(spec: &YawAverageSpec) -> Result<Self, Error> {
        let mut carriers = [false; K];
        for name in &spec.carriers {
            let Some(c) = CARRIERS.iter().position(|k| k == name) else {
                return Err(Error::Config(format!("yaw_average: unknown carrier `{name}` (one of {CARRIERS:?})")));
            };
            carriers[c] = true;
        }
        Self::new(carriers, spec.copies)
    }

    /// The bundle's own setting (`None` when its manifest has no `yaw_average`).
    pub fn of_bundle(bundle: &Bundle) -> Result<Option<Self>, Error> {
        bundle.manifest.yaw_average.as_ref().map(Self::from_spec).transpose()
    }

    /// Number of copies, the window itself included.
    pub fn copies(&self) -> usize {
        self.copies
    }

    /// Whether windows routed to carrier `c` are averaged.
    pub fn averages(&self, c: usize) -> bool {
        self.carriers.get(c).copied().unwrap_or(false)
    }
}

/// Index of the largest routing weight (the first on ties).
fn top_carrier(w: &[f32; K]) -> usize {
    let mut best = 0;
    for (i, &x) in w.iter().enumerate() {
        if x > w[best] {
            best = i;
        }
    }
    best
}

/// Numerically stable softmax over K logits.
pub fn softmax(logits: &[f32; K]) -> [f32; K] {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut e = [0f32; K];
    let mut sum = 0f32;
    for (o, &l) in e.iter_mut().zip(logits) {
        *o = (l - m).exp();
        sum += *o;
    }
    for o in &mut e {
        *o /= sum;
    }
    e
}

/// softplus(x) = ln(1 + e^x), computed without overflow.
pub fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else if x < -20.0 {
        x.exp()
    } else {
        x.exp().ln_1p()
    }
}

fn shapes(spec: &[crate::bundle::TensorSpec]) -> Vec<(String, Vec<usize>)> {
    spec.iter().map(|t| (t.name.clone(), t.shape.clone())).collect()
}

/// Opens one graph and checks the session's own signature against the manifest.
pub(crate) fn open_graph(rt: &OrtRuntime, bundle: &Bundle, name: &str) -> Result<GraphRunner, Error> {
    let spec: &GraphSpec = bundle.graph(name)?;
    let path = bundle.path(&spec.file);
    let runner = GraphRunner::new(rt, name, &path, &shapes(&spec.inputs), &shapes(&spec.outputs))?;
    let (ins, outs) = runner.session_signature();
    let check = |kind: &str,
                 got: &[crate::onnx::DeclaredTensor],
                 want: &[crate::bundle::TensorSpec]|
     -> Result<(), Error> {
        if got.len() != want.len() {
            return Err(Error::file(&path, format!("graph has {} {kind}s, manifest lists {}", got.len(), want.len())));
        }
        for ((gname, gshape, gf32), w) in got.iter().zip(want) {
            if *gname != w.name {
                return Err(Error::file(&path, format!("{kind} `{gname}` where manifest says `{}`", w.name)));
            }
            let wshape: Vec<i64> = w.shape.iter().map(|&d| d as i64).collect();
            if *gshape != wshape {
                return Err(Error::file(
                    &path,
                    format!("{kind} `{gname}` has shape {gshape:?}, manifest says {wshape:?}"),
                ));
            }
            if !gf32 {
                return Err(Error::file(&path, format!("{kind} `{gname}` is not float32")));
            }
        }
        Ok(())
    };
    check("input", &ins, &spec.inputs)?;
    check("output", &outs, &spec.outputs)?;
    Ok(runner)
}

/// The composed network with all buffers preallocated.
#[derive(Debug)]
pub struct MosaicModel {
    window: usize,
    beta: f32,
    encoder: GraphRunner,
    head: GraphRunner,
    router: Option<GraphRunner>,
    residual: Option<GraphRunner>,
    adapter_on: bool,
    theta: Vec<f32>,
    // Encoder outputs.
    feat: Vec<f32>,
    skip1: Vec<f32>,
    skip2: Vec<f32>,
    logits: [f32; K],
    // Router.
    delta: [f32; K],
    weights: [f32; K],
    // Head and adapter outputs.
    vel: Vec<f32>,
    var: Vec<f32>,
    feat_mix: Vec<f32>,
    dvel: Vec<f32>,
    dvar: Vec<f32>,
    gate: [f32; 1],
    // Yaw averaging: the setting, the window as given, the sums over copies, the encoder outputs
    // of the window as given while the copies run (swapped, not copied), and how many copies the
    // last window was run as.
    yaw: Option<YawAverage>,
    input_copy: Vec<f32>,
    vel_sum: Vec<f32>,
    var_sum: Vec<f32>,
    held: [Vec<f32>; 3],
    last_copies: usize,
}

impl MosaicModel {
    /// [`MosaicModel::new`] with the bundle's yaw averaging (its manifest's `yaw_average`) unless
    /// `yaw_average` is false: the network as `replay`, `serve` and the C interface run a bundle.
    pub fn for_bundle(rt: &OrtRuntime, bundle: &Bundle, opts: ModelOptions, yaw_average: bool) -> Result<Self, Error> {
        let mut model = Self::new(rt, bundle, opts)?;
        if yaw_average {
            model.set_yaw_average(YawAverage::of_bundle(bundle)?)?;
        }
        Ok(model)
    }

    /// Opens the graphs of `bundle` and allocates every buffer.
    pub fn new(rt: &OrtRuntime, bundle: &Bundle, opts: ModelOptions) -> Result<Self, Error> {
        let m = &bundle.manifest;
        let mut encoder = open_graph(rt, bundle, "encoder")?;
        let head = open_graph(rt, bundle, "head")?;
        let (router, residual) = if opts.adapter {
            if !bundle.has_adapter() {
                return Err(Error::file(
                    bundle.path("manifest.json"),
                    "adapter requested but the bundle has no adapter graphs",
                ));
            }
            (Some(open_graph(rt, bundle, "adapter_router")?), Some(open_graph(rt, bundle, "adapter_residual")?))
        } else {
            (None, None)
        };
        let theta = match (opts.adapter, opts.theta) {
            (false, _) => Vec::new(),
            (true, Some(t)) => {
                if t.len() != m.theta_len {
                    return Err(Error::Config(format!("theta has {} values, bundle expects {}", t.len(), m.theta_len)));
                }
                t
            }
            (true, None) => bundle.theta_init()?,
        };
        let t = m.window;
        let input_len = encoder.input_mut(0)?.len();
        let mut model = Self {
            window: t,
            beta: m.beta,
            feat: vec![0.0; encoder.output_len(0)],
            skip1: vec![0.0; encoder.output_len(1)],
            skip2: vec![0.0; encoder.output_len(2)],
            logits: [0.0; K],
            delta: [0.0; K],
            weights: [0.0; K],
            vel: vec![0.0; head.output_len(0)],
            var: vec![0.0; head.output_len(1)],
            feat_mix: vec![0.0; head.output_len(2)],
            dvel: vec![0.0; residual.as_ref().map_or(0, |r| r.output_len(0))],
            dvar: vec![0.0; residual.as_ref().map_or(0, |r| r.output_len(1))],
            gate: [0.0],
            yaw: None,
            // Allocated when averaging is first turned on (`set_yaw_average`).
            input_copy: Vec::new(),
            vel_sum: Vec::new(),
            var_sum: Vec::new(),
            held: [Vec::new(), Vec::new(), Vec::new()],
            last_copies: 0,
            encoder,
            head,
            router,
            residual,
            adapter_on: opts.adapter,
            theta: Vec::new(),
        };
        if model.encoder.output_len(3) != K || model.vel.len() != t * 3 || model.var.len() != t * 3 {
            return Err(Error::Contract("router_logits must be [1,4], vel_l0/var_l0 [1,T,3]".into()));
        }
        if input_len < 6 * t || input_len % t.max(1) != 0 {
            return Err(Error::Contract(format!(
                "imu_l0 must be [1,T,C] with T = {t} and C >= 6, has {input_len} values"
            )));
        }
        if model.adapter_on {
            model.set_theta(&theta)?;
        }
        model.theta = theta;
        Ok(model)
    }

    /// Window length T (samples).
    pub fn window(&self) -> usize {
        self.window
    }

    /// The encoder input `imu_l0` ([T, C] row-major, f32, C = [`Bundle::imu_channels`]) to fill
    /// before [`MosaicModel::infer`]; `SampleRing::fill_window_l0` writes that layout.
    pub fn input_mut(&mut self) -> Result<&mut [f32], Error> {
        self.encoder.input_mut(0)
    }

    /// Whether the adapter is applied.
    pub fn adapter_enabled(&self) -> bool {
        self.adapter_on
    }

    /// Turns the adapter on or off (it must have been opened).
    pub fn set_adapter_enabled(&mut self, on: bool) -> Result<(), Error> {
        if on && self.router.is_none() {
            return Err(Error::Config("the adapter graphs were not opened".into()));
        }
        self.adapter_on = on;
        Ok(())
    }

    /// Current adapter parameters.
    pub fn theta(&self) -> &[f32] {
        &self.theta
    }

    /// Swaps in new adapter parameters (copied into the graphs' inputs; no allocation).
    pub fn set_theta(&mut self, theta: &[f32]) -> Result<(), Error> {
        let (Some(router), Some(residual)) = (self.router.as_mut(), self.residual.as_mut()) else {
            return Err(Error::Config("the adapter graphs were not opened".into()));
        };
        let dst = router.input_mut(1)?;
        if dst.len() != theta.len() {
            return Err(Error::Config(format!("theta has {} values, adapter expects {}", theta.len(), dst.len())));
        }
        dst.copy_from_slice(theta);
        residual.input_mut(4)?.copy_from_slice(theta);
        if self.theta.len() == theta.len() {
            self.theta.copy_from_slice(theta);
        }
        Ok(())
    }

    /// Turns yaw averaging on (`Some`) or off (`None`, the default of [`MosaicModel::new`]; the
    /// bundle's own setting is [`YawAverage::of_bundle`]).
    ///
    /// The first time it is turned on this allocates the averaging buffers (the window as given,
    /// the sums over copies and the held encoder outputs: 134 kB for mosaic-v1), so call it
    /// at set-up; a model that never averages does not carry them.
    pub fn set_yaw_average(&mut self, yaw: Option<YawAverage>) -> Result<(), Error> {
        if yaw.is_some() && self.vel_sum.is_empty() {
            let input_len = self.encoder.input_mut(0)?.len();
            self.input_copy = vec![0.0; input_len];
            self.vel_sum = vec![0.0; self.vel.len()];
            self.var_sum = vec![0.0; self.var.len()];
            self.held = [vec![0.0; self.feat.len()], vec![0.0; self.skip1.len()], vec![0.0; self.skip2.len()]];
        }
        self.yaw = yaw;
        Ok(())
    }

    /// The yaw-averaging setting in use.
    pub fn yaw_average(&self) -> Option<YawAverage> {
        self.yaw
    }

    /// How many copies the last window was run as (1: not averaged; 0: no window yet).
    pub fn last_copies(&self) -> usize {
        self.last_copies
    }

    /// Runs the network on the current input: once, or with yaw averaging on and a top routing
    /// weight on an averaged carrier, once per copy (see [`YawAverage`]). The input and every
    /// reported output but the velocity and variance are then those of the window as given, as
    /// after a single run.
    pub fn infer(&mut self) -> Result<(), Error> {
        self.last_copies = 0;
        self.run_graphs()?;
        self.last_copies = 1;
        let Some(yaw) = self.yaw else {
            return Ok(());
        };
        if !yaw.averages(top_carrier(&self.weights)) {
            return Ok(());
        }
        self.input_copy.copy_from_slice(self.encoder.input_mut(0)?);
        self.vel_sum.copy_from_slice(&self.vel);
        self.var_sum.copy_from_slice(&self.var);
        let reported = (self.logits, self.delta, self.weights, self.gate);
        self.swap_held();
        let rotated = self.run_rotated_copies(yaw.copies);
        // The window as given and its outputs go back whatever happened.
        self.swap_held();
        (self.logits, self.delta, self.weights, self.gate) = reported;
        self.encoder.input_mut(0)?.copy_from_slice(&self.input_copy);
        rotated?;
        let inv = 1.0 / yaw.copies as f32;
        for (v, s) in self.vel.iter_mut().zip(&self.vel_sum) {
            *v = s * inv;
        }
        for (v, s) in self.var.iter_mut().zip(&self.var_sum) {
            *v = s * inv;
        }
        self.last_copies = yaw.copies;
        Ok(())
    }

    /// Swaps the encoder outputs (feat, skip1, skip2) with the held buffers: no copy.
    fn swap_held(&mut self) {
        let [f, a, b] = &mut self.held;
        std::mem::swap(&mut self.feat, f);
        std::mem::swap(&mut self.skip1, a);
        std::mem::swap(&mut self.skip2, b);
    }

    /// Copies 1..copies: rotates `input_copy` into the encoder input, runs, and adds the outputs
    /// rotated back to `vel_sum` / `var_sum`.
    fn run_rotated_copies(&mut self, copies: usize) -> Result<(), Error> {
        let ch = self.input_copy.len() / self.window;
        for k in 1..copies {
            let psi = std::f64::consts::TAU * k as f64 / copies as f64;
            let (s, c) = (psi.sin() as f32, psi.cos() as f32);
            let input = self.encoder.input_mut(0)?;
            for (dst, src) in input.chunks_exact_mut(ch).zip(self.input_copy.chunks_exact(ch)) {
                dst.copy_from_slice(src);
                for i in [0, 3] {
                    // R_z(psi) on acc (0..3) and gyro (3..6).
                    dst[i] = c * src[i] - s * src[i + 1];
                    dst[i + 1] = s * src[i] + c * src[i + 1];
                }
            }
            self.run_graphs()?;
            let rows = self.vel.chunks_exact(3).zip(self.var.chunks_exact(3));
            let sums = self.vel_sum.chunks_exact_mut(3).zip(self.var_sum.chunks_exact_mut(3));
            for ((v, q), (vs, qs)) in rows.zip(sums) {
                // R_z(psi)^T back to the window's own L0.
                vs[0] += c * v[0] + s * v[1];
                vs[1] += -s * v[0] + c * v[1];
                vs[2] += v[2];
                qs[0] += c * c * q[0] + s * s * q[1];
                qs[1] += s * s * q[0] + c * c * q[1];
                qs[2] += q[2];
            }
        }
        Ok(())
    }

    /// One pass of the graphs (encoder, router correction, head, adapter residual).
    fn run_graphs(&mut self) -> Result<(), Error> {
        let mut logits = [0f32; K];
        self.encoder.run(&mut [&mut self.feat, &mut self.skip1, &mut self.skip2, &mut logits])?;
        self.logits = logits;
        let mut l = logits;
        if let (true, Some(router)) = (self.adapter_on, self.router.as_mut()) {
            router.input_mut(0)?.copy_from_slice(&self.feat);
            let mut delta = [0f32; K];
            router.run(&mut [&mut delta])?;
            self.delta = delta;
            for (li, d) in l.iter_mut().zip(delta) {
                *li += self.beta * d;
            }
        } else {
            self.delta = [0.0; K];
        }
        self.weights = softmax(&l);
        self.head.input_mut(0)?.copy_from_slice(&self.feat);
        self.head.input_mut(1)?.copy_from_slice(&self.skip1);
        self.head.input_mut(2)?.copy_from_slice(&self.skip2);
        self.head.input_mut(3)?.copy_from_slice(&self.weights);
        self.head.run(&mut [&mut self.vel, &mut self.var, &mut self.feat_mix])?;
        if let (true, Some(res)) = (self.adapter_on, self.residual.as_mut()) {
            res.input_mut(0)?.copy_from_slice(&self.feat);
            res.input_mut(1)?.copy_from_slice(&self.feat_mix);
            res.input_mut(2)?.copy_from_slice(&self.skip1);
            res.input_mut(3)?.copy_from_slice(&self.skip2);
            res.run(&mut [&mut self.dvel, &mut self.dvar, &mut self.gate])?;
            let alpha = self.gate[0];
            for ((v, s), (dv, ds)) in self.vel.iter_mut().zip(self.var.iter_mut()).zip(self.dvel.iter().zip(&self.dvar))
            {
                *v += alpha * dv;
                *s += alpha * softplus(*ds);
            }
        }
        Ok(())
    }

    /// Dense velocity of the last window, [T, 3] row-major, m/s, frame L0.
    pub fn vel_l0(&self) -> &[f32] {
        &self.vel
    }
    /// Dense variance of the last window, [T, 3] row-major, (m/s)^2.
    pub fn var_l0(&self) -> &[f32] {
        &self.var
    }
    /// Routing weights used (calibrated w' when the adapter is on).
    pub fn routing_weights(&self) -> [f32; K] {
        self.weights
    }
    /// Base router logits of the last window.
    pub fn router_logits(&self) -> [f32; K] {
        self.logits
    }
    /// Router-adapter logit correction of the last window (zeros without adapter).
    pub fn delta_logits(&self) -> [f32; K] {
        self.delta
    }
    /// Adapter gate alpha of the last window (0 without adapter).
    pub fn gate(&self) -> f32 {
        if self.adapter_on {
            self.gate[0]
        } else {
            0.0
        }
    }
    /// Mismatch score 1 - w_c for the expected carrier `c` (index into [`crate::bundle::CARRIERS`]).
    pub fn mismatch(&self, carrier: usize) -> f32 {
        1.0 - self.weights.get(carrier).copied().unwrap_or(0.0)
    }
    /// Length of one cache row (feat, skip1, skip2, logits).
    pub fn cache_len(&self) -> usize {
        self.feat.len() + self.skip1.len() + self.skip2.len() + K
    }
    /// Writes the last window's encoder outputs as one train-step cache row.
    pub fn write_cache_row(&self, out: &mut [f32]) -> Result<(), Error> {
        if out.len() != self.cache_len() {
            return Err(Error::Contract(format!(
                "cache row has {} values, model needs {}",
                out.len(),
                self.cache_len()
            )));
        }
        let (a, rest) = out.split_at_mut(self.feat.len());
        a.copy_from_slice(&self.feat);
        let (b, rest) = rest.split_at_mut(self.skip1.len());
        b.copy_from_slice(&self.skip1);
        let (c, d) = rest.split_at_mut(self.skip2.len());
        c.copy_from_slice(&self.skip2);
        d.copy_from_slice(&self.logits);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_sums_to_one_and_orders() {
        let w = softmax(&[1.0, 2.0, 3.0, 1000.0]);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(w[3] > 0.999 && w.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn softplus_matches_definition_and_is_stable() {
        for x in [-30.0f32, -3.0, 0.0, 2.5, 50.0] {
            let want = (1.0f64 + (x as f64).exp()).ln() as f32;
            assert!((softplus(x) - want).abs() <= 1e-6 * want.abs().max(1e-6), "{x}");
        }
    }
}
