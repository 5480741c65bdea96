//! Reference velocities and the window labels made from them.
//!
//! A reference (on a robot: LiDAR-inertial odometry; in replay: ground truth with noise) gives,
//! with timestamps, the velocity of the IMU body in the reference's own world frame (z up) and
//! the yaw of the IMU body in that frame. The training label of a window is its velocity in the
//! window frame L0 (`docs/contracts.md`): for samples t_0..t_{T-1},
//!
//! ```text
//! label_k = R_z(psi0_ref)^T v_ref^W(t_k),   psi0_ref = yaw of the reference at t_0
//! ```
//!
//! The network input of the same window is rotated by the filter's yaw at t_0, so input and label
//! both live in "the body's heading at the window start"; a constant yaw offset between the
//! reference's world frame and the filter's cancels. Velocity is interpolated linearly between
//! reference samples, yaw along the shorter arc.
//!
//! [`ReferenceTrack`] keeps the most recent reference samples in a ring allocated once; labelling
//! a window allocates nothing.

use crate::geometry::{wrap_pi, yaw_of_quat};
use crate::sequence::GtState;

use super::rng::SplitMix;

/// One reference sample: velocity and heading of the IMU body in the reference's world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefSample {
    /// Time of the sample on the IMU's clock, ns.
    pub t_ns: i64,
    /// Velocity of the IMU body, reference world frame (z up), m/s.
    pub v_w_mps: [f64; 3],
    /// Yaw of the IMU body's attitude in the reference world frame (ZYX), rad.
    pub yaw_rad: f64,
}

impl RefSample {
    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        self.v_w_mps.iter().all(|v| v.is_finite()) && self.yaw_rad.is_finite()
    }

    /// One line of a reference stream, `t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad` (the columns of
    /// [`REFERENCE_CSV_HEADER`]; spaces around the values allowed); `None` for anything else (a
    /// header, a comment, a short or garbled line).
    pub fn parse_csv(line: &str) -> Option<Self> {
        let mut f = line.trim().split(',');
        let t_ns = f.next()?.trim().parse().ok()?;
        let mut v = [0f64; 4];
        for x in &mut v {
            *x = f.next()?.trim().parse().ok()?;
        }
        if f.next().is_some() {
            return None;
        }
        Some(Self { t_ns, v_w_mps: [v[0], v[1], v[2]], yaw_rad: v[3] })
    }
}

/// Largest gap between two reference samples that a velocity is interpolated across, s (online
/// and offline labelling, and judging a run by a recorded reference).
pub const MAX_REFERENCE_GAP_S: f64 = 0.25;

/// The header of a reference stream's CSV (`mosaic serve --reference`, a recording's
/// `reference.csv`).
pub const REFERENCE_CSV_HEADER: &str = "t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad";

/// A reference file read whole ([`read_reference_csv`]).
#[derive(Debug, Clone, Default)]
pub struct ReferenceFile {
    /// The samples, in file order.
    pub samples: Vec<RefSample>,
    /// Lines that are not a sample, the header left out (as a live reader skips and counts them).
    pub skipped_lines: usize,
}

/// Reads a reference CSV (a recording's `reference.csv`) whole. Lines that are not samples are
/// skipped and counted; a file without a single sample is an error.
pub fn read_reference_csv(path: &std::path::Path) -> Result<ReferenceFile, crate::Error> {
    let text = std::fs::read_to_string(path).map_err(|e| crate::Error::file(path, e.to_string()))?;
    let mut out = ReferenceFile::default();
    for (k, line) in text.lines().enumerate() {
        match RefSample::parse_csv(line) {
            Some(r) => out.samples.push(r),
            None if k == 0 && line.trim() == REFERENCE_CSV_HEADER => {}
            None => out.skipped_lines += 1,
        }
    }
    if out.samples.is_empty() {
        return Err(crate::Error::file(path, format!("no reference sample (lines `{REFERENCE_CSV_HEADER}`)")));
    }
    Ok(out)
}

/// Why a window could not be labelled (yet).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelError {
    /// The reference does not reach the window's last sample yet: try again later.
    NotYet,
    /// The window starts before the oldest reference sample kept (or before the first one).
    TooOld,
    /// Two consecutive reference samples inside the window are further apart than allowed.
    Gap,
    /// The output buffer does not hold `n * 3` values.
    BadLength,
}

impl core::fmt::Display for LabelError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::NotYet => "reference does not cover the window yet",
            Self::TooOld => "window starts before the oldest reference sample",
            Self::Gap => "reference gap inside the window",
            Self::BadLength => "label buffer has the wrong length",
        })
    }
}

/// Counters of reference samples the track refused.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TrackCounters {
    pub accepted: u64,
    pub rejected_non_finite: u64,
    pub rejected_time_not_advancing: u64,
}

/// The most recent reference samples (time-ordered ring, fixed capacity).
#[derive(Debug, Clone)]
pub struct ReferenceTrack {
    ring: Vec<RefSample>,
    head: usize,
    len: usize,
    max_gap_ns: i64,
    counters: TrackCounters,
}

impl ReferenceTrack {
    /// A track keeping `capacity` samples; consecutive samples further apart than `max_gap_s`
    /// inside a window make it unlabelled ([`LabelError::Gap`]).
    pub fn new(capacity: usize, max_gap_s: f64) -> Self {
        let capacity = capacity.max(2);
        Self {
            ring: vec![RefSample::default(); capacity],
            head: 0,
            len: 0,
            max_gap_ns: (max_gap_s.max(0.0) * 1e9) as i64,
            counters: TrackCounters::default(),
        }
    }

    /// Samples kept.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when no sample is kept.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Counters of accepted and refused samples.
    pub fn counters(&self) -> TrackCounters {
        self.counters
    }
    /// Drops every sample.
    pub fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// The `i`-th oldest sample kept.
    fn at(&self, i: usize) -> RefSample {
        let cap = self.ring.len();
        self.ring[(self.head + cap - self.len + i) % cap]
    }

    /// Time of the newest sample, ns.
    pub fn newest_t_ns(&self) -> Option<i64> {
        (self.len > 0).then(|| self.at(self.len - 1).t_ns)
    }
    /// Time of the oldest sample, ns.
    pub fn oldest_t_ns(&self) -> Option<i64> {
        (self.len > 0).then(|| self.at(0).t_ns)
    }

    /// Adds a sample. Non-finite samples and samples not newer than the newest are refused
    /// (counted); returns whether it was kept.
    pub fn push(&mut self, s: RefSample) -> bool {
        if !s.is_finite() {
            self.counters.rejected_non_finite += 1;
            return false;
        }
        if self.newest_t_ns().is_some_and(|t| s.t_ns <= t) {
            self.counters.rejected_time_not_advancing += 1;
            return false;
        }
        let cap = self.ring.len();
        self.ring[self.head] = s;
        self.head = (self.head + 1) % cap;
        self.len = (self.len + 1).min(cap);
        self.counters.accepted += 1;
        true
    }

    /// Index of the last sample with `t_ns <= t` (binary search), `None` when all are later.
    fn floor_index(&self, t: i64) -> Option<usize> {
        if self.len == 0 || self.at(0).t_ns > t {
            return None;
        }
        let (mut lo, mut hi) = (0usize, self.len - 1);
        while lo < hi {
            let mid = (lo + hi).div_ceil(2);
            if self.at(mid).t_ns <= t {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        Some(lo)
    }

    /// The velocity at `t`, world frame, m/s: interpolated linearly between the samples around
    /// it; `None` before the oldest sample, after the newest, or across a gap over the limit.
    pub fn velocity_at(&self, t: i64) -> Option<[f64; 3]> {
        self.velocity_between(self.floor_index(t)?, t).ok()
    }

    /// The velocity at `t` from sample `i` (the last at or before `t`) and the next.
    fn velocity_between(&self, i: usize, t: i64) -> Result<[f64; 3], LabelError> {
        let a = self.at(i);
        if a.t_ns == t {
            return Ok(a.v_w_mps);
        }
        if i + 1 >= self.len {
            return Err(LabelError::NotYet);
        }
        let b = self.at(i + 1);
        if b.t_ns - a.t_ns > self.max_gap_ns {
            return Err(LabelError::Gap);
        }
        let f = (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        Ok([0, 1, 2].map(|j| a.v_w_mps[j] + f * (b.v_w_mps[j] - a.v_w_mps[j])))
    }

    /// Writes the L0 velocity labels of a window with `n` samples at `t0_ns + k * dt_ns` into
    /// `out` (`[n, 3]` row-major, m/s, frame L0 of the reference) and returns psi0_ref (rad).
    pub fn fill_labels(&self, t0_ns: i64, dt_ns: i64, n: usize, out: &mut [f32]) -> Result<f64, LabelError> {
        if out.len() != n * 3 || n == 0 || dt_ns <= 0 {
            return Err(LabelError::BadLength);
        }
        let t_last = t0_ns + (n as i64 - 1) * dt_ns;
        match self.newest_t_ns() {
            Some(t) if t >= t_last => {}
            _ => return Err(LabelError::NotYet),
        }
        let Some(mut i) = self.floor_index(t0_ns) else { return Err(LabelError::TooOld) };
        // psi0 at t0.
        let psi0 = {
            let a = self.at(i);
            if a.t_ns == t0_ns || i + 1 >= self.len {
                a.yaw_rad
            } else {
                let b = self.at(i + 1);
                if b.t_ns - a.t_ns > self.max_gap_ns {
                    return Err(LabelError::Gap);
                }
                let f = (t0_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
                wrap_pi(a.yaw_rad + f * wrap_pi(b.yaw_rad - a.yaw_rad))
            }
        };
        let (s, c) = psi0.sin_cos();
        for (k, row) in out.chunks_exact_mut(3).enumerate() {
            let t = t0_ns + k as i64 * dt_ns;
            while i + 1 < self.len && self.at(i + 1).t_ns <= t {
                i += 1;
            }
            // Sample i + 1 exists where it is needed: the newest is at or after t_last >= t.
            let v = self.velocity_between(i, t)?;
            // R_z(psi0)^T v.
            row[0] = (c * v[0] + s * v[1]) as f32;
            row[1] = (-s * v[0] + c * v[1]) as f32;
            row[2] = v[2] as f32;
        }
        Ok(psi0)
    }
}

/// Noise of a simulated reference made from ground truth (replay).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceNoise {
    /// White velocity noise per axis, m/s (1 sigma).
    pub velocity_sigma_mps: f64,
    /// White yaw noise, rad (1 sigma).
    pub yaw_sigma_rad: f64,
}

impl Default for ReferenceNoise {
    /// Roughly what LiDAR-inertial odometry gives: 5 cm/s, 0.5 deg.
    fn default() -> Self {
        Self { velocity_sigma_mps: 0.05, yaw_sigma_rad: 0.5f64.to_radians() }
    }
}

/// A reference sample from a ground-truth state plus noise (replay's stand-in for odometry).
pub fn reference_from_gt(gt: &GtState, noise: &ReferenceNoise, rng: &mut SplitMix) -> RefSample {
    let v = gt.v_w_mps;
    RefSample {
        t_ns: gt.t_ns,
        v_w_mps: [
            v.x + noise.velocity_sigma_mps * rng.normal(),
            v.y + noise.velocity_sigma_mps * rng.normal(),
            v.z + noise.velocity_sigma_mps * rng.normal(),
        ],
        yaw_rad: wrap_pi(yaw_of_quat(&gt.q_wb) + noise.yaw_sigma_rad * rng.normal()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_lines_parse_or_are_refused() {
        let r = RefSample::parse_csv("1000, 1.5,-2,0.25, 3.0").unwrap();
        assert_eq!((r.t_ns, r.v_w_mps, r.yaw_rad), (1000, [1.5, -2.0, 0.25], 3.0));
        for bad in [REFERENCE_CSV_HEADER, "1000,1,2,3", "1000,1,2,3,4,5", "", "# comment", "1.5,1,2,3,4"] {
            assert!(RefSample::parse_csv(bad).is_none(), "{bad:?}");
        }
    }

    /// A reference file: the header left out, other non-sample lines counted, the samples in
    /// file order; a file with none, or none at all, is an error naming it.
    #[test]
    fn reference_files_read_whole() {
        let dir = std::env::temp_dir().join(format!("mosaic-reference-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("reference.csv");
        let text = format!("{REFERENCE_CSV_HEADER}\n1000,1,2,3,0.5\ngarbled\n2000,1.5,2,3,nan\n\n3000,0,0,0,-3\n");
        std::fs::write(&path, text).unwrap();
        let f = read_reference_csv(&path).unwrap();
        assert_eq!(f.samples.iter().map(|r| r.t_ns).collect::<Vec<_>>(), [1000, 2000, 3000]);
        assert!(f.samples[1].yaw_rad.is_nan() && f.samples[2].v_w_mps == [0.0; 3]);
        assert_eq!(f.skipped_lines, 2, "the garbled and the empty line");
        std::fs::write(&path, format!("{REFERENCE_CSV_HEADER}\n")).unwrap();
        let e = read_reference_csv(&path).unwrap_err().to_string();
        assert!(e.contains("reference.csv") && e.contains("no reference sample"), "{e}");
        let e = read_reference_csv(&dir.join("missing.csv")).unwrap_err().to_string();
        assert!(e.contains("missing.csv"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    const DT: i64 = 5_000_000;

    fn track_line(every: usize, n: usize, yaw: f64, v: [f64; 3]) -> ReferenceTrack {
        let mut tr = ReferenceTrack::new(4096, 0.2);
        for k in (0..n).step_by(every) {
            assert!(tr.push(RefSample { t_ns: k as i64 * DT, v_w_mps: v, yaw_rad: yaw }));
        }
        tr
    }

    #[test]
    fn labels_rotate_world_velocity_into_the_reference_heading() {
        // Heading 90 deg, moving along world +y: forward in L0 (+x).
        let tr = track_line(10, 1000, core::f64::consts::FRAC_PI_2, [0.0, 2.0, 0.5]);
        let mut out = vec![0f32; 500 * 3];
        let psi0 = tr.fill_labels(100 * DT, DT, 500, &mut out).expect("labels");
        assert!((psi0 - core::f64::consts::FRAC_PI_2).abs() < 1e-12);
        for r in out.chunks_exact(3) {
            assert!((r[0] - 2.0).abs() < 1e-6 && r[1].abs() < 1e-6 && (r[2] - 0.5).abs() < 1e-6, "{r:?}");
        }
    }

    #[test]
    fn velocity_is_interpolated_and_yaw_takes_the_short_arc() {
        let mut tr = ReferenceTrack::new(16, 1.0);
        tr.push(RefSample { t_ns: 0, v_w_mps: [0.0, 0.0, 0.0], yaw_rad: 3.1 });
        tr.push(RefSample { t_ns: 10 * DT, v_w_mps: [1.0, 0.0, -1.0], yaw_rad: -3.1 });
        let mut out = vec![0f32; 3 * 3];
        // Window at t = 5, 6, 7 (x DT): halfway yaw is pi (short arc), not 0.
        let psi0 = tr.fill_labels(5 * DT, DT, 3, &mut out).expect("labels");
        assert!((psi0.abs() - core::f64::consts::PI).abs() < 1e-9, "{psi0}");
        // v = (0.5, 0, -0.5) rotated by -pi: (-0.5, 0, -0.5).
        assert!((out[0] + 0.5).abs() < 1e-6 && out[1].abs() < 1e-6 && (out[2] + 0.5).abs() < 1e-6, "{out:?}");
        assert!((out[6] + 0.7).abs() < 1e-6 && (out[8] + 0.7).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn not_yet_too_old_gap_and_refusals_are_reported() {
        let tr = track_line(10, 400, 0.0, [1.0, 0.0, 0.0]);
        let mut out = vec![0f32; 500 * 3];
        assert_eq!(tr.fill_labels(0, DT, 500, &mut out), Err(LabelError::NotYet));
        let mut small = ReferenceTrack::new(8, 0.2);
        for k in 0..100 {
            small.push(RefSample { t_ns: k * 10 * DT, v_w_mps: [1.0, 0.0, 0.0], yaw_rad: 0.0 });
        }
        let mut o = vec![0f32; 30];
        assert_eq!(small.fill_labels(0, DT, 10, &mut o), Err(LabelError::TooOld));
        let mut gap = ReferenceTrack::new(16, 0.2);
        gap.push(RefSample { t_ns: 0, ..RefSample::default() });
        gap.push(RefSample { t_ns: 100 * DT, ..RefSample::default() });
        assert_eq!(gap.fill_labels(10 * DT, DT, 10, &mut o), Err(LabelError::Gap));
        assert_eq!(gap.fill_labels(10 * DT, DT, 11, &mut o), Err(LabelError::BadLength));
        assert!(!gap.push(RefSample { t_ns: 50 * DT, ..RefSample::default() }));
        assert!(!gap.push(RefSample { t_ns: 200 * DT, yaw_rad: f64::NAN, ..RefSample::default() }));
        let c = gap.counters();
        assert_eq!((c.accepted, c.rejected_time_not_advancing, c.rejected_non_finite), (2, 1, 1));
    }

    #[test]
    fn ring_keeps_the_newest_samples_in_order() {
        let mut tr = ReferenceTrack::new(4, 1.0);
        for k in 0..10 {
            tr.push(RefSample { t_ns: k, v_w_mps: [k as f64, 0.0, 0.0], yaw_rad: 0.0 });
        }
        assert_eq!((tr.len(), tr.oldest_t_ns(), tr.newest_t_ns()), (4, Some(6), Some(9)));
        let mut o = vec![0f32; 6];
        tr.fill_labels(7, 1, 2, &mut o).expect("labels");
        assert_eq!((o[0], o[3]), (7.0, 8.0));
    }
}
