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
//! buffers are allocated in [`MosaicModel::new`]; [`MosaicModel::infer`] allocates nothing.

use crate::bundle::{Bundle, GraphSpec};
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
}

impl MosaicModel {
    /// Opens the graphs of `bundle` and allocates every buffer.
    pub fn new(rt: &OrtRuntime, bundle: &Bundle, opts: ModelOptions) -> Result<Self, Error> {
        let m = &bundle.manifest;
        let encoder = open_graph(rt, bundle, "encoder")?;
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

    /// Runs the graphs on the current input.
    pub fn infer(&mut self) -> Result<(), Error> {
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
