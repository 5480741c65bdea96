//! The fixed-capacity sample ring and window assembly in the local gravity-aligned frame L0.
//!
//! Each entry holds an IMU sample together with the filter's attitude R_B^W at that sample. Once
//! `window` samples exist, a window is due every `stride` samples. The window is built exactly as
//! the export's training windows (`export/mosaic_export/frames.py::window_l0`):
//!
//! ```text
//! R_L0 = R_z(yaw(R_s))^T          (yaw of the window's first sample removed)
//! x_t  = [R_L0 R_t acc_t ; R_L0 R_t gyro_t]       (f64 arithmetic, rounded once to f32)
//! ```
//! `CAP` is the compile-time capacity; window and stride come from the model manifest and are
//! checked against it at construction.

use heapless::HistoryBuf;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::geometry::{rz, yaw_of};
use crate::imu::ImuSample;

/// One ring entry: a body-frame sample and the filter's attitude at it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RingEntry {
    /// The IMU sample (body frame).
    pub sample: ImuSample,
    /// Filter attitude R_B^W at this sample.
    pub r_wb: UnitQuaternion<f64>,
    /// Running sample index since start (or since the last [`SampleRing::clear`]).
    pub index: u64,
}

/// Errors of the ring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RingError {
    /// Window or stride do not fit the ring's capacity.
    #[error("window {window} / stride {stride} invalid for ring capacity {cap}")]
    BadGeometry { window: usize, stride: usize, cap: usize },
    /// Fewer samples than a window are buffered.
    #[error("window needs {need} samples, ring holds {have}")]
    NotEnoughSamples { need: usize, have: usize },
    /// The output slice has the wrong length.
    #[error("window buffer has {got} floats, needs {need} (window x {IMU_CHANNELS}) or {need_up} (window x {IMU_UP_CHANNELS})")]
    BadOutput { got: usize, need: usize, need_up: usize },
}

/// Channels of a window without the gravity channels: acc m/s^2 (0:3), gyro rad/s (3:6), frame L0.
pub const IMU_CHANNELS: usize = 6;
/// Channels of a window with the gravity channels: the six above, then `up_imu` (6:9), the world
/// z axis (up) expressed in the IMU frame (unitless, R_WB^T e_z, yaw invariant).
pub const IMU_UP_CHANNELS: usize = 9;

/// The sample ring. `CAP` must be at least the model's window length.
#[derive(Debug)]
pub struct SampleRing<const CAP: usize> {
    buf: HistoryBuf<RingEntry, CAP>,
    window: usize,
    stride: usize,
    since_window: usize,
    next_index: u64,
}

impl<const CAP: usize> SampleRing<CAP> {
    /// Creates a ring for windows of `window` samples every `stride` samples.
    pub fn new(window: usize, stride: usize) -> Result<Self, RingError> {
        if window == 0 || stride == 0 || stride > window || window > CAP {
            return Err(RingError::BadGeometry { window, stride, cap: CAP });
        }
        Ok(Self { buf: HistoryBuf::new(), window, stride, since_window: 0, next_index: 0 })
    }

    /// Window length (samples).
    pub fn window(&self) -> usize {
        self.window
    }
    /// Stride (samples).
    pub fn stride(&self) -> usize {
        self.stride
    }
    /// Number of buffered samples.
    pub fn len(&self) -> usize {
        self.buf.len()
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Forgets every sample (e.g. after a gap): the next window needs `window` new samples.
    pub fn clear(&mut self) {
        self.buf.clear();
        self.since_window = 0;
    }

    /// Appends a sample with the filter attitude at it; returns true when a window is due.
    pub fn push(&mut self, sample: ImuSample, r_wb: UnitQuaternion<f64>) -> bool {
        let index = self.next_index;
        self.next_index += 1;
        self.buf.write(RingEntry { sample, r_wb, index });
        self.since_window += 1;
        if self.buf.len() >= self.window && self.since_window >= self.stride {
            self.since_window = 0;
            return true;
        }
        false
    }

    /// The last `window` entries, oldest first.
    pub fn window_entries(&self) -> impl Iterator<Item = &RingEntry> {
        let skip = self.buf.len().saturating_sub(self.window);
        self.buf.oldest_ordered().skip(skip)
    }

    /// The first entry of the current window.
    pub fn window_start(&self) -> Option<&RingEntry> {
        self.window_entries().next()
    }

    /// Yaw psi0 (rad) of the current window's first sample: the window's L0 anchor.
    pub fn window_psi0(&self) -> Option<f64> {
        self.window_start().map(|first| yaw_of(first.r_wb.to_rotation_matrix().matrix()))
    }

    /// Writes the current window in L0 into `out` and returns the yaw psi0 (rad) of the window's
    /// first sample (the L0 anchor). The layout follows the length of `out`: `[window, 6]`
    /// row-major f32 (acc m/s^2, gyro rad/s, both in L0) or `[window, 9]` with `up_imu` (the world
    /// z axis in the IMU frame, from the same attitude) appended, as the model bundle's encoder
    /// input declares it.
    pub fn fill_window_l0(&self, out: &mut [f32]) -> Result<f64, RingError> {
        if self.buf.len() < self.window {
            return Err(RingError::NotEnoughSamples { need: self.window, have: self.buf.len() });
        }
        let channels = match out.len() {
            n if n == self.window * IMU_CHANNELS => IMU_CHANNELS,
            n if n == self.window * IMU_UP_CHANNELS => IMU_UP_CHANNELS,
            got => {
                return Err(RingError::BadOutput {
                    got,
                    need: self.window * IMU_CHANNELS,
                    need_up: self.window * IMU_UP_CHANNELS,
                })
            }
        };
        let mut it = self.window_entries();
        let Some(first) = it.next() else {
            return Err(RingError::NotEnoughSamples { need: self.window, have: 0 });
        };
        let psi0 = yaw_of(first.r_wb.to_rotation_matrix().matrix());
        let r_l0: Matrix3<f64> = rz(psi0).transpose();
        for (row, e) in out.chunks_exact_mut(channels).zip(core::iter::once(first).chain(it)) {
            let r_wb = e.r_wb.to_rotation_matrix();
            let r = r_l0 * r_wb.matrix();
            let a: Vector3<f64> = r * e.sample.acc();
            let w: Vector3<f64> = r * e.sample.gyro();
            row[0] = a.x as f32;
            row[1] = a.y as f32;
            row[2] = a.z as f32;
            row[3] = w.x as f32;
            row[4] = w.y as f32;
            row[5] = w.z as f32;
            if channels == IMU_UP_CHANNELS {
                // R_WB^T e_z is the third row of R_WB.
                let m = r_wb.matrix();
                row[6] = m[(2, 0)] as f32;
                row[7] = m[(2, 1)] as f32;
                row[8] = m[(2, 2)] as f32;
            }
        }
        Ok(psi0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: i64) -> ImuSample {
        ImuSample::new(i * 5_000_000, [0.1 * i as f64, 0.0, 9.81], [0.0, 0.0, 0.01])
    }

    #[test]
    fn windows_every_stride_after_first_full_window() {
        let mut ring = SampleRing::<16>::new(8, 4).expect("geometry");
        let due: Vec<usize> = (0..20).filter(|&i| ring.push(sample(i as i64), UnitQuaternion::identity())).collect();
        assert_eq!(due, vec![7, 11, 15, 19]);
    }

    #[test]
    fn window_removes_first_yaw() {
        let mut ring = SampleRing::<8>::new(4, 2).expect("geometry");
        for i in 0..4 {
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5 + 0.1 * i as f64);
            ring.push(ImuSample::new(i, [1.0, 0.0, 9.81], [0.0, 0.0, 0.0]), q);
        }
        let mut out = [0f32; 24];
        let psi0 = ring.fill_window_l0(&mut out).expect("window");
        assert!((psi0 - 0.5).abs() < 1e-12);
        assert!((out[0] - 1.0).abs() < 1e-6 && out[1].abs() < 1e-6 && (out[2] - 9.81).abs() < 1e-5);
        let last_yaw = (out[19] as f64).atan2(out[18] as f64);
        assert!((last_yaw - 0.3).abs() < 1e-5, "{last_yaw}");
    }

    #[test]
    fn up_channels_are_world_z_in_the_imu_frame_and_yaw_invariant() {
        let fill = |yaw: f64| {
            let mut ring = SampleRing::<8>::new(4, 2).expect("geometry");
            for i in 0..4 {
                let q = UnitQuaternion::from_euler_angles(0.3, -0.2 + 0.05 * i as f64, yaw + 0.1 * i as f64);
                ring.push(ImuSample::new(i, [1.0, 0.5, 9.81], [0.01, 0.0, 0.02]), q);
            }
            let mut out9 = [0f32; 36];
            let mut out6 = [0f32; 24];
            ring.fill_window_l0(&mut out9).expect("9 channels");
            ring.fill_window_l0(&mut out6).expect("6 channels");
            (ring, out9, out6)
        };
        let (ring, a, six) = fill(0.4);
        for (k, e) in ring.window_entries().enumerate() {
            let up = e.r_wb.inverse() * Vector3::z();
            let row = &a[k * 9..k * 9 + 9];
            assert_eq!(&row[..6], &six[k * 6..k * 6 + 6], "the first six channels are the 6-channel window");
            for j in 0..3 {
                assert!((row[6 + j] as f64 - up[j]).abs() < 1e-7, "row {k}: {row:?} vs {up:?}");
            }
        }
        let (_, b, _) = fill(-2.0);
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "a different heading gives the same window");
    }

    #[test]
    fn bad_geometry_and_short_ring_are_errors() {
        assert!(SampleRing::<4>::new(8, 4).is_err());
        assert!(SampleRing::<8>::new(8, 9).is_err());
        let ring = SampleRing::<8>::new(4, 2).expect("geometry");
        assert_eq!(ring.fill_window_l0(&mut [0.0; 24]), Err(RingError::NotEnoughSamples { need: 4, have: 0 }));
        let mut full = SampleRing::<8>::new(4, 2).expect("geometry");
        for i in 0..4 {
            full.push(sample(i), UnitQuaternion::identity());
        }
        assert_eq!(full.fill_window_l0(&mut [0.0; 25]), Err(RingError::BadOutput { got: 25, need: 24, need_up: 36 }));
    }
}
