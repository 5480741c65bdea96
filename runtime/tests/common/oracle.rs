//! The reference's velocities as a pipeline's window velocities ("oracle"), for the tests that
//! feed the filter through `Pipeline::pending_window` / `apply_window` instead of the network.

use mosaic_runtime::geometry::rz;
use mosaic_runtime::metrics;
use mosaic_runtime::pipeline::{Pipeline, PoseEstimate};
use mosaic_runtime::sequence::GtState;

/// Feeds windows the reference's world velocities, in each window's L0 frame, times `scale`.
pub struct OracleFeed {
    /// IMU sample index of each pose (the pipeline emits one pose per sample it rings).
    imu_index_of_ring: Vec<usize>,
    /// The filter's world frame against the reference's: a yaw (static initialisation starts at
    /// yaw 0), found at the first pose.
    r_fw_gw: Option<nalgebra::Matrix3<f64>>,
    vel: Vec<f32>,
    var: Vec<f32>,
    scale: f64,
}

impl OracleFeed {
    /// For `p`'s windows, at a per-sample variance of 0.01 (m/s)^2.
    pub fn new(p: &Pipeline, scale: f64) -> Self {
        let n = p.window_len() * 3;
        Self { imu_index_of_ring: Vec::new(), r_fw_gw: None, vel: vec![0.0; n], var: vec![0.01; n], scale }
    }

    /// The pose `p.push` gave for IMU sample `i`.
    pub fn pose(&mut self, i: usize, pose: &PoseEstimate, gt: &[GtState]) {
        if self.r_fw_gw.is_none() {
            self.r_fw_gw = Some(rz(metrics::yaw(&pose.q_wb) - metrics::yaw(&gt[i].q_wb)));
        }
        self.imu_index_of_ring.push(i);
    }

    /// Applies the pending window, if any, with the reference's velocities.
    pub fn apply_pending(&mut self, p: &mut Pipeline, gt: &[GtState]) {
        let Some(w) = p.pending_window() else { return };
        let r_l0 = rz(w.psi0_rad).transpose() * self.r_fw_gw.unwrap_or_else(|| rz(0.0));
        for k in 0..w.len {
            let v = r_l0 * gt[self.imu_index_of_ring[(w.start_index as usize) + k]].v_w_mps * self.scale;
            self.vel[3 * k..3 * k + 3].copy_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
        }
        p.apply_window(&self.vel, &self.var).expect("apply");
    }
}
