//! Zero-velocity updates (ZUPT): a stillness detector on the raw IMU and its settings.
//!
//! An IMU that turns at less than `gyro_tol_rps` and measures a specific force within
//! `acc_tol_mps2` of gravity for `window_samples` consecutive samples is *not accelerating*. That
//! is the same as being still only where the carrier cannot hold a constant non-zero velocity
//! without shaking: a foot in its stance phase, a walker or a legged robot that stops. A car on a
//! smooth road or a drone in steady flight reads the same as a parked one (the IMU cannot tell
//! constant velocity from rest), so the pipeline applies these updates only for the carriers
//! listed in [`ZuptConfig::carriers`] (pedestrian and quadruped by default).
//!
//! Even a walker can glide: standing on an escalator, a moving walkway or a train. So the
//! detector only takes still periods shaped like a stance or a stop:
//! - a still run counts only after motion was seen (not a run that starts with the stream or
//!   right after a restart, which may be a ride at constant speed from the start);
//! - updates stop `max_run_samples` into a run (1 s by default; a foot's stance lasts 0.1-0.6 s
//!   when walking). A longer still period is left to the network, which sees the whole window.
//!   A walker who steps onto an escalator is pulled towards rest for at most that second, and
//!   the network's segment updates over it (two or three segments,
//!   [`ZuptConfig::skip_segments_with_stance`]) are left out.
//!
//! The detector is a run-length counter: "the last `W` samples all passed" is "the current run
//! of passing samples is at least `W` long", so it needs no buffer and costs two norms per sample.
//! A sample passes when its specific-force norm is within `acc_tol_mps2` of gravity and its rate
//! norm below `gyro_tol_rps`. The norm does not see a horizontal acceleration of up to
//! `sqrt(2 g tol)` (2.4 m/s^2 at 0.3) without rotation; a foot or a leg does not move like that
//! for 0.1 s, which is another reason the updates are for legged carriers only. (Also requiring
//! the specific-force vector to stay within the tolerance of the run's first sample was tried, in
//! a first version without the run-shape rules above: a foot in stance still rolls a few degrees,
//! which moves the vector by more than 0.3 m/s^2, and on the foot-mounted evaluation walks it cut
//! the stance updates from 275 to 167 and the dead-reckoning ATE of the right foot went from 2.3
//! to 6.3 m.)

use nalgebra::Vector3;

use super::config::CARRIERS;
use super::EkfError;

/// Settings of the zero-velocity updates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZuptConfig {
    /// Carriers (index as [`super::Carrier`]: vehicle, pedestrian, quadruped, drone) whose
    /// expected-carrier runs use zero-velocity updates.
    pub carriers: [bool; CARRIERS],
    /// Consecutive still samples before the first update (20 = 0.1 s at 200 Hz).
    pub window_samples: u32,
    /// No update beyond this many samples into a still run (200 = 1 s at 200 Hz): a stance or a
    /// stop is short, a long still period may be a ride at constant speed.
    pub max_run_samples: u32,
    /// A sample is still when `| |acc| - g |` is below this, m/s^2.
    pub acc_tol_mps2: f64,
    /// ... and `|gyro|` (raw, bias included) below this, rad/s.
    pub gyro_tol_rps: f64,
    /// While still, one update every this many samples (the updates' noise is not independent
    /// from sample to sample, so applying one per sample would make the filter overconfident).
    pub every_samples: u32,
    /// Measurement sigma of the zero velocity, m/s per world axis. A foot in stance still rolls
    /// with the sensor off the pivot (a few cm/s), and still readings also come with slow
    /// motion. Chosen on the filter-tuning suite (`convert_eval --set tune`: hand-held trials,
    /// simulated walker and quadruped; summed ATE 29.5 m without these updates) with the first
    /// version of the detector, which also took the still start of a stream: there the simulated
    /// walkers read still while setting off at up to 0.3 m/s, and 0.05 gave 34.1 m, 0.1 to 0.3
    /// gave 29.5 m; 0.1 is the smallest that cost nothing. With the run-shape rules: 0.05 and
    /// 0.1 give 29.24 m, 0.2 gives 29.37 m; the simulated foot-mounted walker added to the suite
    /// since (`sim_pedestrian_foot_tune`, 0.89 m without the updates) gives 0.57 m at 0.05 and
    /// 0.1, 0.65 m at 0.2. With `skip_segments_with_stance` the suite gives 29.69 / 29.70 /
    /// 30.46 m at 0.05 / 0.1 / 0.2.
    pub sigma_mps: f64,
    /// Chi-square gate on the update's NIS (3 dof; e.g. 16.27 = 99.9 %); above it the update is
    /// rejected, never inflated. `f64::INFINITY` (the default) applies every update. On a legged
    /// carrier a still reading is rest, while the filter's velocity after a foot's swing is
    /// further off than its covariance says: on the foot-mounted evaluation walk (left foot,
    /// measurement sigma 0.05, first version of the detector) a 16.27 gate rejected 63 of 147
    /// stance updates (filter 0.3-1.8 m/s off at sigma 0.05-0.2 m/s, NIS 24-190), which are the
    /// ones that matter. On the simulated foot-mounted walker of the filter-tuning suite, dead
    /// reckoning with the updates is 0.57 m over 62 m without a gate and 135.7 m with a 16.27
    /// gate (131 m without the updates). A finite gate is for carriers where stillness may be
    /// constant motion.
    pub chi2_gate: f64,
    /// A network segment update (the velocity between two clones) is not applied when a
    /// zero-velocity update was applied within that segment: there the filter's velocity is tied
    /// to rest during the stance of a foot or a stop, and between two stances the IMU integrates
    /// a single stride, as in a foot-mounted INS. Prompted by the recorded foot-mounted walks
    /// (read at 0.40 of their speed by the network, whose updates pulled them off). Chosen on the
    /// filter-tuning suite (`convert_eval --set tune`): its walkers, trials and robot sum to
    /// 29.70 m against 29.82 m with the segment updates kept (the simulated foot-mounted walker
    /// 0.46 against 0.57 m; hand-held trials 1.38 / 1.83 / 15.54 m against 1.45 / 1.83 /
    /// 15.48 m), and to 29.86 m when the rule takes the whole window instead of the segment.
    /// The pipeline counts the segments left out in `segments_skipped_still`.
    pub skip_segments_with_stance: bool,
}

impl Default for ZuptConfig {
    /// Pedestrian and quadruped; still for 0.1 s within 0.3 m/s^2 and 0.3 rad/s, after motion,
    /// for at most 1 s; an update at 20 Hz with sigma 0.1 m/s; no gate; no network segment
    /// update over a segment that had one.
    fn default() -> Self {
        Self {
            carriers: [false, true, true, false],
            window_samples: 20,
            max_run_samples: 200,
            acc_tol_mps2: 0.3,
            gyro_tol_rps: 0.3,
            every_samples: 10,
            sigma_mps: 0.1,
            chi2_gate: f64::INFINITY,
            skip_segments_with_stance: true,
        }
    }
}

impl ZuptConfig {
    /// No zero-velocity updates for any carrier (the other settings as the default).
    pub fn off() -> Self {
        Self { carriers: [false; CARRIERS], ..Self::default() }
    }

    /// Whether runs with expected carrier `carrier` use zero-velocity updates.
    pub fn enabled_for(&self, carrier: usize) -> bool {
        self.carriers.get(carrier).copied().unwrap_or(false)
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), EkfError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(bool, &'static str); 6] = [
            (self.window_samples >= 1, "zupt window_samples must be >= 1"),
            (self.max_run_samples >= self.window_samples, "zupt max_run_samples must be >= window_samples"),
            (self.every_samples >= 1, "zupt every_samples must be >= 1"),
            (pos(self.acc_tol_mps2) && pos(self.gyro_tol_rps), "zupt acc_tol_mps2 and gyro_tol_rps must be > 0"),
            (pos(self.sigma_mps), "zupt sigma_mps must be > 0"),
            (self.chi2_gate > 0.0, "zupt chi2_gate must be > 0 (may be infinite)"),
        ];
        for (ok, what) in checks {
            if !ok {
                return Err(EkfError::InvalidConfig(what));
            }
        }
        Ok(())
    }
}

/// Run-length stillness detector (see the [module documentation](self)).
#[derive(Debug, Clone, Copy)]
pub struct StillnessDetector {
    cfg: ZuptConfig,
    gravity_mps2: f64,
    run: u32,
    /// A non-still sample was seen since the last reset.
    moved: bool,
}

impl StillnessDetector {
    /// A detector with `cfg`'s thresholds, for gravity of `gravity_mps2`.
    pub fn new(cfg: ZuptConfig, gravity_mps2: f64) -> Self {
        Self { cfg, gravity_mps2, run: 0, moved: false }
    }

    /// Feeds one sample (body frame: specific force m/s^2, rate rad/s) and returns whether a
    /// zero-velocity update is due at it: the IMU has been still for at least `window_samples`
    /// and at most `max_run_samples` samples, after motion, and the run is at a multiple of
    /// `every_samples` from its first update. A non-finite sample ends the run.
    pub fn push(&mut self, acc_mps2: &Vector3<f64>, gyro_rps: &Vector3<f64>) -> bool {
        let tol = self.cfg.acc_tol_mps2;
        let quiet = (acc_mps2.norm() - self.gravity_mps2).abs() < tol && gyro_rps.norm() < self.cfg.gyro_tol_rps;
        if !quiet {
            self.run = 0;
            self.moved = true;
            return false;
        }
        self.run = self.run.saturating_add(1);
        let (w, max) = (self.cfg.window_samples, self.cfg.max_run_samples);
        self.moved && self.run >= w && self.run <= max && (self.run - w).is_multiple_of(self.cfg.every_samples)
    }

    /// Consecutive still samples so far.
    pub fn run_samples(&self) -> u32 {
        self.run
    }

    /// Forgets the current run and the motion seen (after a gap or a restart).
    pub fn reset(&mut self) {
        self.run = 0;
        self.moved = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    fn still() -> (Vector3<f64>, Vector3<f64>) {
        (Vector3::new(0.1, -0.05, G + 0.1), Vector3::new(0.01, 0.0, -0.02))
    }

    fn moving() -> (Vector3<f64>, Vector3<f64>) {
        (Vector3::new(2.0, 0.0, G + 1.0), Vector3::new(0.0, 1.0, 0.0))
    }

    /// A detector that has seen one moving sample.
    fn after_motion(cfg: ZuptConfig) -> StillnessDetector {
        let mut d = StillnessDetector::new(cfg, G);
        let (am, wm) = moving();
        assert!(!d.push(&am, &wm));
        d
    }

    #[test]
    fn fires_after_the_window_then_every_n_samples() {
        let cfg = ZuptConfig { window_samples: 5, every_samples: 3, ..ZuptConfig::default() };
        let mut d = after_motion(cfg);
        let (a, w) = still();
        let due: heapless::Vec<bool, 12> = (0..12).map(|_| d.push(&a, &w)).collect();
        // Samples 1..=12 of the run: due at 5, 8, 11.
        let expect = [false, false, false, false, true, false, false, true, false, false, true, false];
        assert_eq!(due.as_slice(), &expect);
        assert_eq!(d.run_samples(), 12);
    }

    #[test]
    fn motion_rotation_or_nan_ends_the_run() {
        let cfg = ZuptConfig { window_samples: 3, every_samples: 1, ..ZuptConfig::default() };
        let (a, w) = still();
        let breakers = [
            (Vector3::new(0.0, 0.0, G + 0.5), w), // accelerating upward
            (Vector3::new(0.0, 0.0, G - 0.5), w), // falling
            (Vector3::new(3.0, 0.0, G), w),       // sideways push (norm 0.45 above g)
            (a, Vector3::new(0.0, 0.0, 0.5)),     // turning
            (Vector3::new(f64::NAN, 0.0, G), w),  // corrupt
        ];
        for (ab, wb) in breakers {
            let mut d = after_motion(cfg);
            assert!(!d.push(&a, &w));
            assert!(!d.push(&a, &w));
            assert!(d.push(&a, &w), "still for the window");
            assert!(!d.push(&ab, &wb), "{ab:?} {wb:?} must end the run");
            assert_eq!(d.run_samples(), 0);
            assert!(!d.push(&a, &w) && !d.push(&a, &w), "the window starts again");
            assert!(d.push(&a, &w));
        }
    }

    #[test]
    fn a_tilted_still_imu_counts_as_still() {
        // Gravity along a body diagonal: only the norm matters.
        let mut d = after_motion(ZuptConfig { window_samples: 2, ..ZuptConfig::default() });
        let a = Vector3::new(1.0, 1.0, 1.0).normalize() * G;
        assert!(!d.push(&a, &Vector3::zeros()));
        assert!(d.push(&a, &Vector3::zeros()));
    }

    #[test]
    fn only_stance_shaped_runs_count_after_motion_and_up_to_the_maximum() {
        let cfg = ZuptConfig { window_samples: 3, every_samples: 2, max_run_samples: 8, ..ZuptConfig::default() };
        let (a, w) = still();
        let (am, wm) = moving();
        // Still from the start (a ride at constant speed looks the same): never.
        let mut d = StillnessDetector::new(cfg, G);
        assert!((0..20).all(|_| !d.push(&a, &w)));
        // After motion: due at run samples 3, 5, 7, and not past 8.
        assert!(!d.push(&am, &wm));
        let due: heapless::Vec<bool, 12> = (0..12).map(|_| d.push(&a, &w)).collect();
        let expect = [false, false, true, false, true, false, true, false, false, false, false, false];
        assert_eq!(due.as_slice(), &expect);
        // The next stance after motion counts again.
        assert!(!d.push(&am, &wm));
        assert!(!d.push(&a, &w) && !d.push(&a, &w) && d.push(&a, &w));
        // A reset (gap, restart) forgets the motion.
        d.reset();
        assert!((0..10).all(|_| !d.push(&a, &w)));
    }

    #[test]
    fn config_checks_and_carrier_selection() {
        let c = ZuptConfig::default();
        assert!(c.validate().is_ok());
        assert!(!c.enabled_for(0) && c.enabled_for(1) && c.enabled_for(2) && !c.enabled_for(3));
        assert!(!c.enabled_for(7), "out-of-range carrier is never enabled");
        assert!((0..CARRIERS).all(|k| !ZuptConfig::off().enabled_for(k)));
        for bad in [
            ZuptConfig { window_samples: 0, ..c },
            ZuptConfig { every_samples: 0, ..c },
            ZuptConfig { max_run_samples: 19, ..c },
            ZuptConfig { acc_tol_mps2: f64::NAN, ..c },
            ZuptConfig { gyro_tol_rps: 0.0, ..c },
            ZuptConfig { sigma_mps: -1.0, ..c },
            ZuptConfig { chi2_gate: f64::NAN, ..c },
            ZuptConfig { chi2_gate: 0.0, ..c },
        ] {
            assert!(matches!(bad.validate(), Err(EkfError::InvalidConfig(_))), "{bad:?}");
        }
    }
}
