//! Live resampling of an IMU stream at another rate onto the model's sample grid.
//!
//! The network was trained on windows at the bundle's `rate_hz` (200 Hz): the data pipeline
//! (`export/mosaic_export/data/resample.py`) low-passes a faster recording at 90 Hz with a
//! fourth-order Butterworth filter and interpolates linearly onto a 5 ms grid, and interpolates a
//! slower one without filtering. A stream at another rate fed to the pipeline as it comes would
//! give windows of the wrong duration, which the pipeline refuses
//! ([`crate::pipeline::PipelineConfig::window_span_tolerance`]). [`Resampler`] does the same
//! conversion sample by sample:
//!
//! - faster than the grid (more than 1 % above): the same Butterworth low-pass (two biquads,
//!   bilinear transform with the corner pre-warped, the coefficients `scipy.signal.butter` gives).
//!   The offline conversion runs it forwards and backwards (`sosfiltfilt`): no delay, and the
//!   magnitude response squared (-6 dB at 90 Hz). Here it runs forwards twice, which gives the
//!   same magnitude and twice the filter's group delay (at 0 Hz: 4.9 ms for a 250 Hz input,
//!   7.6 ms at 400 Hz, 9.0 ms at 1 kHz), so the filtered sample at `t` is placed at `t - delay`
//!   (at 20 Hz the delay is longer by under 0.4 ms);
//! - then linear interpolation onto the grid `t0 + k / rate_hz`, `t0` the first sample's placed
//!   time.
//!
//! Bad input is handled before the filter so that it cannot poison its state: non-finite samples,
//! samples beyond any IMU's range and timestamps that do not advance are dropped and counted. A
//! sample more than `max_gap_s` after the last one is held until the next one
//! ([`crate::imu::GapHold`]) and dropped: stamped ahead if the next one comes between the two, else
//! the first after a gap, which restarts the filter and the grid at the next sample. A clock that
//! jumped back ([`crate::imu::ClockJumpDetector`]) restarts them at the sample that shows it. The
//! output then has the gap or the jump too, and the pipeline handles it as its own.
//! Allocation-free: the output of one input sample is at most `max_gap_s * rate_hz + 1` grid
//! samples, returned in a fixed-capacity vector.

use crate::geometry::fm;
use crate::imu::{ClockJumpDetector, GapHold, HeldSample, ImuSample, MAX_ABS_ACC_MPS2, MAX_ABS_GYRO_RPS};

/// The fastest input taken, Hz. IMUs output at most 32 kHz; a faster "rate" is timestamps in
/// another unit than ns (a 200 Hz IMU stamped in microseconds reads as 200 kHz).
pub const MAX_INPUT_HZ: f64 = 40_000.0;

/// Most grid samples one input sample can give (an interval of `max_gap_s` at the grid rate).
pub const MAX_OUT_PER_INPUT: usize = 16;

/// Corner of the anti-alias low-pass, Hz (the training data's, `ANTI_ALIAS_HZ` in the export).
pub const ANTI_ALIAS_HZ: f64 = 90.0;

/// Input rates up to this factor above the grid's are interpolated without the low-pass (as the
/// training conversion does: a 200 Hz recording is not filtered).
const FILTER_ABOVE: f64 = 1.01;

/// An input within this fraction of the grid's rate is taken to be at it and not resampled
/// ([`Resampler::unless_at`]): the training data were not resampled either.
pub const SAME_RATE_TOLERANCE: f64 = 0.01;

/// Errors of the resampler's configuration.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ResampleError {
    /// A rate that is not positive and finite, an input slower than a quarter of the grid, or
    /// one faster than [`MAX_INPUT_HZ`].
    #[error("input rate {input_hz} Hz / grid rate {output_hz} Hz: both must be positive, and the input at least a quarter of the grid and at most {MAX_INPUT_HZ} Hz (faster is no IMU: timestamps in microseconds read as ns give 1000 times the rate)")]
    BadRate { input_hz: f64, output_hz: f64 },
    /// The longest bridged interval would give more grid samples than one push can return.
    #[error("max_gap_s {max_gap_s} s at {output_hz} Hz gives more than {MAX_OUT_PER_INPUT} samples per input")]
    GapTooLong { max_gap_s: f64, output_hz: f64 },
}

/// What the resampler dropped or restarted on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ResampleCounters {
    /// Input samples taken.
    pub samples_in: u64,
    /// Grid samples given out.
    pub samples_out: u64,
    /// Input samples with a NaN or infinite value (dropped).
    pub dropped_non_finite: u64,
    /// Input samples beyond any IMU's range ([`crate::imu::MAX_ABS_ACC_MPS2`],
    /// [`crate::imu::MAX_ABS_GYRO_RPS`]: a corrupt reading), dropped before the low-pass, which
    /// would spread one over the grid samples around it.
    pub dropped_out_of_range: u64,
    /// Input samples whose timestamp did not advance (dropped).
    pub dropped_time_not_advancing: u64,
    /// Input samples more than `max_gap_s` after the last one whose next sample came between the
    /// two (a glitched timestamp, [`crate::imu::GapHold`]): dropped.
    pub dropped_stamped_ahead: u64,
    /// The first input sample after each gap, held as those are and dropped: the filter and the
    /// grid restart at the one after it.
    pub dropped_after_gap: u64,
    /// 1 while an input sample is held for the next one to tell which of the two it is, else 0:
    /// at the end of a stream, counted in `samples_in` and neither used nor dropped.
    pub held_unresolved: u64,
    /// Times the input's clock jumped back ([`crate::imu::ClockJumpDetector`]): the filter and
    /// the grid restarted on the new time base (the run's earlier samples are in
    /// `dropped_time_not_advancing`).
    pub clock_jumps: u64,
    /// Intervals longer than `max_gap_s`: the filter and the grid restarted.
    pub gaps: u64,
    /// Input intervals more than 10 % off the configured input rate (the IMU is not at the rate
    /// it was said to be, so the filter's corner is off too).
    pub intervals_off_rate: u64,
}

impl ResampleCounters {
    /// Adds `other`'s counts to these: the totals of a run whose input changed rate, and with it
    /// its resampler (`mosaic serve --imu-rate-hz auto` after a reconnect).
    pub fn add(&mut self, other: &ResampleCounters) {
        // Destructured, so that a counter added to the struct cannot be left out here.
        let ResampleCounters {
            samples_in,
            samples_out,
            dropped_non_finite,
            dropped_out_of_range,
            dropped_time_not_advancing,
            dropped_stamped_ahead,
            dropped_after_gap,
            held_unresolved,
            clock_jumps,
            gaps,
            intervals_off_rate,
        } = *other;
        self.samples_in += samples_in;
        self.samples_out += samples_out;
        self.dropped_non_finite += dropped_non_finite;
        self.dropped_out_of_range += dropped_out_of_range;
        self.dropped_time_not_advancing += dropped_time_not_advancing;
        self.dropped_stamped_ahead += dropped_stamped_ahead;
        self.dropped_after_gap += dropped_after_gap;
        self.held_unresolved += held_unresolved;
        self.clock_jumps += clock_jumps;
        self.gaps += gaps;
        self.intervals_off_rate += intervals_off_rate;
    }
}

/// One second-order section, transposed direct form II, `a0 = 1`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

impl Biquad {
    /// Low-pass section `1 / (s^2 + q s + 1)` (corner-normalised) through the bilinear transform
    /// with `k = tan(pi fc / fs)`.
    fn low_pass(q: f64, k: f64) -> Self {
        let k2 = k * k;
        let a0 = 1.0 + q * k + k2;
        Self { b: [k2 / a0, 2.0 * k2 / a0, k2 / a0], a: [2.0 * (k2 - 1.0) / a0, (1.0 - q * k + k2) / a0] }
    }

    /// Group delay at 0 Hz, samples.
    fn dc_delay(&self) -> f64 {
        let [b0, b1, b2] = self.b;
        let [a1, a2] = self.a;
        (b1 + 2.0 * b2) / (b0 + b1 + b2) - (a1 + 2.0 * a2) / (1.0 + a1 + a2)
    }

    /// The state that a constant input `x` holds (unit gain at 0 Hz, so the output is `x`).
    fn steady(&self, x: f64) -> [f64; 2] {
        let [_, b1, b2] = self.b;
        let [a1, a2] = self.a;
        let z2 = (b2 - a2) * x;
        [(b1 - a1) * x + z2, z2]
    }

    fn step(&self, z: &mut [f64; 2], x: f64) -> f64 {
        let y = self.b[0] * x + z[0];
        z[0] = self.b[1] * x - self.a[0] * y + z[1];
        z[1] = self.b[2] * x - self.a[1] * y;
        y
    }
}

/// Sections of the low-pass: the fourth-order Butterworth's two, run twice.
const SECTIONS: usize = 4;

/// The fourth-order Butterworth low-pass run twice in a row on the six IMU channels: the magnitude
/// response of the export's forward-backward pass, |H|^2.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LowPass {
    sections: [Biquad; SECTIONS],
    /// Per channel, per section.
    state: [[[f64; 2]; SECTIONS]; 6],
    /// Group delay at 0 Hz, ns.
    delay_ns: i64,
}

impl LowPass {
    fn butterworth4(corner_hz: f64, rate_hz: f64) -> Self {
        let k = fm::tan(core::f64::consts::PI * corner_hz / rate_hz);
        // s^2 + 2 sin((2i - 1) pi / 8) s + 1, i = 1, 2: the fourth-order Butterworth polynomial.
        let q = |i: f64| 2.0 * fm::sin((2.0 * i - 1.0) * core::f64::consts::PI / 8.0);
        let (s1, s2) = (Biquad::low_pass(q(1.0), k), Biquad::low_pass(q(2.0), k));
        let sections = [s1, s2, s1, s2];
        let delay_samples: f64 = sections.iter().map(Biquad::dc_delay).sum();
        Self { sections, state: [[[0.0; 2]; SECTIONS]; 6], delay_ns: fm::round(delay_samples * 1e9 / rate_hz) as i64 }
    }

    fn reset_to(&mut self, x: &[f64; 6]) {
        for (ch, v) in self.state.iter_mut().zip(x) {
            for (z, s) in ch.iter_mut().zip(&self.sections) {
                *z = s.steady(*v);
            }
        }
    }

    fn filter(&mut self, x: &[f64; 6]) -> [f64; 6] {
        let mut y = *x;
        for (ch, v) in self.state.iter_mut().zip(y.iter_mut()) {
            for (z, s) in ch.iter_mut().zip(&self.sections) {
                *v = s.step(z, *v);
            }
        }
        y
    }
}

/// Advancing intervals a [`RateProbe`] measures before it answers.
pub const PROBE_INTERVALS: usize = 128;

/// Measures an IMU's output rate from its timestamps: the median of the first
/// [`PROBE_INTERVALS`] intervals that advance (a dropped sample or a late one moves the median
/// little). For a stream whose rate is not known in advance (`serve --imu-rate-hz auto`): hold the
/// samples until [`RateProbe::push`] answers, then feed them, and the rest, to a [`Resampler`] at
/// that rate (or straight on, when it is the grid's). Allocation-free.
#[derive(Debug, Clone, Default)]
pub struct RateProbe {
    intervals_ns: heapless::Vec<i64, PROBE_INTERVALS>,
    last_t_ns: Option<i64>,
    rate_hz: Option<f64>,
}

impl RateProbe {
    /// An empty probe.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes one timestamp (ns). Returns the rate (Hz, rounded to 0.01 Hz) at the timestamp that
    /// completes the measurement, and `None` before and after it ([`RateProbe::rate_hz`] keeps it).
    pub fn push(&mut self, t_ns: i64) -> Option<f64> {
        if self.rate_hz.is_some() {
            return None;
        }
        match self.last_t_ns.replace(t_ns) {
            Some(last) if t_ns > last => {
                // Never full here: the probe answers, and closes, when it fills.
                let _ = self.intervals_ns.push(t_ns - last);
            }
            // The first sample, or one that does not advance: no interval to take.
            _ => return None,
        }
        if !self.intervals_ns.is_full() {
            return None;
        }
        let mut sorted = [0_i64; PROBE_INTERVALS];
        sorted.copy_from_slice(&self.intervals_ns);
        sorted.sort_unstable();
        let median_ns = (sorted[PROBE_INTERVALS / 2 - 1] + sorted[PROBE_INTERVALS / 2]) as f64 / 2.0;
        let rate = fm::round(1e11 / median_ns) / 100.0;
        self.rate_hz = Some(rate);
        Some(rate)
    }

    /// The measured rate, Hz, once [`PROBE_INTERVALS`] intervals were seen.
    pub fn rate_hz(&self) -> Option<f64> {
        self.rate_hz
    }

    /// Advancing intervals taken so far.
    pub fn intervals(&self) -> usize {
        self.intervals_ns.len()
    }
}

/// Resamples a stream at `input_rate_hz` onto the model's grid (module docs).
#[derive(Debug, Clone)]
pub struct Resampler {
    grid_dt_ns: i64,
    input_dt_ns: f64,
    max_gap_ns: i64,
    low_pass: Option<LowPass>,
    /// The last input sample's time, as received.
    last_in_t_ns: Option<i64>,
    /// Input samples behind `last_in_t_ns`: a clock that jumped back?
    clock_jump: ClockJumpDetector,
    /// An input sample more than `max_gap_s` after `last_in_t_ns`, held until the next one tells
    /// a gap from a stamp ahead.
    gap_hold: GapHold,
    /// The last filtered sample: its placed time (received minus the filter delay) and values.
    prev: Option<(i64, [f64; 6])>,
    /// Time of the next grid sample to give out, ns.
    next_grid_ns: i64,
    counters: ResampleCounters,
}

impl Resampler {
    /// A resampler from an IMU at `input_rate_hz` onto a grid at `output_rate_hz` (the bundle's
    /// `rate_hz`). Intervals up to `max_gap_s` are interpolated across; a longer one restarts.
    pub fn new(input_rate_hz: f64, output_rate_hz: f64, max_gap_s: f64) -> Result<Self, ResampleError> {
        let rates_ok = input_rate_hz.is_finite()
            && output_rate_hz.is_finite()
            && output_rate_hz > 0.0
            && input_rate_hz >= 0.25 * output_rate_hz
            && input_rate_hz <= MAX_INPUT_HZ;
        if !rates_ok {
            return Err(ResampleError::BadRate { input_hz: input_rate_hz, output_hz: output_rate_hz });
        }
        if !(max_gap_s > 0.0 && max_gap_s * output_rate_hz + 1.0 <= MAX_OUT_PER_INPUT as f64) {
            return Err(ResampleError::GapTooLong { max_gap_s, output_hz: output_rate_hz });
        }
        let low_pass = (input_rate_hz > FILTER_ABOVE * output_rate_hz)
            .then(|| LowPass::butterworth4(ANTI_ALIAS_HZ.min(0.45 * output_rate_hz), input_rate_hz));
        Ok(Self {
            grid_dt_ns: fm::round(1e9 / output_rate_hz) as i64,
            input_dt_ns: 1e9 / input_rate_hz,
            max_gap_ns: fm::round(max_gap_s * 1e9) as i64,
            low_pass,
            last_in_t_ns: None,
            clock_jump: ClockJumpDetector::default(),
            gap_hold: GapHold::default(),
            prev: None,
            next_grid_ns: 0,
            counters: ResampleCounters::default(),
        })
    }

    /// [`Resampler::new`], or `None` when `input_rate_hz` is within [`SAME_RATE_TOLERANCE`] of
    /// `output_rate_hz` (the samples then go on as they come). The rule `serve --imu-rate-hz`,
    /// replay's resampling of a recording and the C interface share.
    pub fn unless_at(input_rate_hz: f64, output_rate_hz: f64, max_gap_s: f64) -> Result<Option<Self>, ResampleError> {
        if (input_rate_hz / output_rate_hz - 1.0).abs() <= SAME_RATE_TOLERANCE {
            return Ok(None);
        }
        Self::new(input_rate_hz, output_rate_hz, max_gap_s).map(Some)
    }

    /// The input rate the resampler was made for, Hz.
    pub fn input_rate_hz(&self) -> f64 {
        1e9 / self.input_dt_ns
    }

    /// Whether the anti-alias low-pass runs (the input is faster than the grid).
    pub fn filters(&self) -> bool {
        self.low_pass.is_some()
    }

    /// The low-pass's group delay at 0 Hz (both passes) that the output times are corrected by, ns (0 without
    /// the low-pass).
    pub fn delay_ns(&self) -> i64 {
        self.low_pass.map_or(0, |l| l.delay_ns)
    }

    /// Counters so far.
    pub fn counters(&self) -> ResampleCounters {
        ResampleCounters { held_unresolved: u64::from(self.gap_hold.is_holding()), ..self.counters }
    }

    /// Takes one input sample and returns the grid samples it completes (none, one or more).
    pub fn push(&mut self, s: &ImuSample) -> heapless::Vec<ImuSample, MAX_OUT_PER_INPUT> {
        let mut out = heapless::Vec::new();
        self.counters.samples_in += 1;
        if !s.is_finite() {
            self.counters.dropped_non_finite += 1;
            return out;
        }
        if !s.within(MAX_ABS_ACC_MPS2, MAX_ABS_GYRO_RPS) {
            self.counters.dropped_out_of_range += 1;
            return out;
        }
        let mut restart = self.prev.is_none();
        let mut after_gap = false;
        if let Some(last) = self.last_in_t_ns {
            match self.gap_hold.resolve(s.t_ns, last) {
                HeldSample::None => {}
                HeldSample::StampedAhead(_) => self.counters.dropped_stamped_ahead += 1,
                HeldSample::AfterGap(_) => {
                    self.counters.dropped_after_gap += 1;
                    after_gap = true;
                }
            }
        }
        if let Some(last) = self.last_in_t_ns {
            if s.t_ns <= last {
                if !self.clock_jump.behind(s.t_ns, last, self.max_gap_ns) {
                    self.counters.dropped_time_not_advancing += 1;
                    return out;
                }
                // The new time base starts at this sample.
                self.counters.clock_jumps += 1;
                restart = true;
            } else {
                if s.t_ns - last > self.max_gap_ns {
                    if !after_gap {
                        // A gap, or a sample stamped ahead: the next sample tells.
                        self.gap_hold.hold(*s);
                        return out;
                    }
                    self.counters.gaps += 1;
                    restart = true;
                }
                let dt = (s.t_ns - last) as f64;
                if (dt / self.input_dt_ns - 1.0).abs() > 0.1 {
                    self.counters.intervals_off_rate += 1;
                }
            }
        }
        self.last_in_t_ns = Some(s.t_ns);
        self.clock_jump.reset();
        let raw = [s.acc_mps2[0], s.acc_mps2[1], s.acc_mps2[2], s.gyro_rps[0], s.gyro_rps[1], s.gyro_rps[2]];
        let (x, delay_ns) = match self.low_pass.as_mut() {
            Some(lp) => {
                if restart {
                    lp.reset_to(&raw);
                }
                (lp.filter(&raw), lp.delay_ns)
            }
            None => (raw, 0),
        };
        let t = s.t_ns - delay_ns;
        match self.prev {
            Some((tp, xp)) if !restart => {
                let span = (t - tp) as f64;
                while self.next_grid_ns <= t && !out.is_full() {
                    let w = (self.next_grid_ns - tp) as f64 / span;
                    let v: [f64; 6] = core::array::from_fn(|k| xp[k] + w * (x[k] - xp[k]));
                    let _ = out.push(ImuSample::new(self.next_grid_ns, [v[0], v[1], v[2]], [v[3], v[4], v[5]]));
                    self.next_grid_ns += self.grid_dt_ns;
                }
            }
            _ => {
                let _ = out.push(ImuSample::new(t, [x[0], x[1], x[2]], [x[3], x[4], x[5]]));
                self.next_grid_ns = t + self.grid_dt_ns;
            }
        }
        self.prev = Some((t, x));
        self.counters.samples_out += out.len() as u64;
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_probe_takes_the_median_interval() {
        // 400 Hz with up to +-100 us of jitter, a sample dropped every tenth, two repeated stamps.
        let mut p = RateProbe::new();
        let mut t = 1_000_000_000_i64;
        let mut answer = None;
        let mut pushed = 0;
        for i in 0..200 {
            let jitter_ns = ((i * 7919) % 201 - 100) * 1_000;
            t += 2_500_000 * if i % 10 == 9 { 2 } else { 1 } + jitter_ns;
            let stamps: &[i64] = if i == 50 || i == 51 { &[t, t] } else { &[t] };
            for &t in stamps {
                pushed += 1;
                if let Some(r) = p.push(t) {
                    assert!(answer.is_none(), "answered twice");
                    answer = Some((r, pushed));
                }
            }
        }
        let (rate, at) = answer.expect("a rate");
        // Intervals of 2.4-2.6 ms, a tenth twice as long: the median stays within 1 % of 2.5 ms
        // (the long tenth moves it to the 56th percentile of the short ones, 2.51 ms).
        assert!((rate - 400.0).abs() < 4.0, "{rate}");
        assert_eq!(p.rate_hz(), Some(rate));
        assert_eq!(p.intervals(), PROBE_INTERVALS);
        // The first stamp and the two repeats give no interval.
        assert_eq!(at, PROBE_INTERVALS + 1 + 2);
        // A slow rate: 104 Hz.
        let mut q = RateProbe::new();
        let r = (0..=PROBE_INTERVALS as i64).filter_map(|k| q.push(k * 9_615_385)).next();
        assert_eq!(r, Some(104.0));
    }

    /// |H(e^{j 2 pi f / fs})| of the low-pass.
    fn gain(lp: &LowPass, f: f64, fs: f64) -> f64 {
        let w = 2.0 * core::f64::consts::PI * f / fs;
        let (c1, s1, c2, s2) = (w.cos(), w.sin(), (2.0 * w).cos(), (2.0 * w).sin());
        lp.sections.iter().fold(1.0, |g, s| {
            let (nr, ni) = (s.b[0] + s.b[1] * c1 + s.b[2] * c2, -(s.b[1] * s1 + s.b[2] * s2));
            let (dr, di) = (1.0 + s.a[0] * c1 + s.a[1] * c2, -(s.a[0] * s1 + s.a[1] * s2));
            g * ((nr * nr + ni * ni) / (dr * dr + di * di)).sqrt()
        })
    }

    #[test]
    fn low_pass_is_the_fourth_order_butterworth_twice() {
        for fs in [250.0, 400.0, 1000.0] {
            let lp = LowPass::butterworth4(90.0, fs);
            assert!((gain(&lp, 0.0, fs) - 1.0).abs() < 1e-12, "{fs}: DC gain");
            assert!((gain(&lp, 90.0, fs) - 0.5).abs() < 1e-9, "{fs}: -6 dB at the corner, as forward-backward");
            // Below the corner flat, above it falling with the bilinear transform's warping: the
            // Butterworth's |H| = 1 / sqrt(1 + (tan(pi f / fs) / tan(pi fc / fs))^8), squared.
            for f in [20.0, 60.0, 110.0] {
                let r = (core::f64::consts::PI * f / fs).tan() / (core::f64::consts::PI * 90.0 / fs).tan();
                let want = 1.0 / (1.0 + r.powi(8));
                assert!(
                    (gain(&lp, f, fs) - want).abs() < 1e-9,
                    "{fs} Hz input, {f} Hz: {} vs {want}",
                    gain(&lp, f, fs)
                );
            }
        }
        // scipy.signal.butter(4, 90 / 200, output="sos"), the training conversion's filter at
        // 400 Hz: overall gain (the product of the sections' b0) and each section's (a1, a2).
        let lp = LowPass::butterworth4(90.0, 400.0);
        let b0 = lp.sections[0].b[0] * lp.sections[1].b[0];
        assert!((b0 - 0.067_504_806).abs() < 1e-8, "overall b0 {b0}");
        let scipy = [(-0.227_050_29, 0.451_408_34), (-0.163_591_17, 0.045_748_88)];
        for (s, (a1, a2)) in lp.sections.iter().zip(scipy.iter().chain(&scipy)) {
            assert!((s.a[0] - a1).abs() < 1e-8 && (s.a[1] - a2).abs() < 1e-8, "{:?} against ({a1}, {a2})", s.a);
        }
    }

    fn sine(t_s: f64) -> f64 {
        (2.0 * core::f64::consts::PI * 3.0 * t_s).sin() + 0.5 * (2.0 * core::f64::consts::PI * 11.0 * t_s).cos()
    }

    fn run(rate_hz: f64, seconds: f64, f: impl Fn(f64) -> f64) -> (Resampler, Vec<ImuSample>) {
        let mut r = Resampler::new(rate_hz, 200.0, 0.05).unwrap();
        let mut out = Vec::new();
        for i in 0..(seconds * rate_hz) as i64 {
            let t_ns = 1_000_000_000 + (i as f64 * 1e9 / rate_hz).round() as i64;
            let v = f(t_ns as f64 * 1e-9);
            out.extend(r.push(&ImuSample::new(t_ns, [v, 0.0, 9.81], [0.0, -v, 0.1])));
        }
        (r, out)
    }

    #[test]
    fn a_slow_signal_comes_out_on_the_grid_in_time() {
        for rate in [250.0, 400.0, 1000.0, 120.0, 104.0] {
            let (r, out) = run(rate, 10.0, sine);
            assert_eq!(r.filters(), rate > 202.0, "{rate}");
            // 200 Hz, every 5 ms exactly.
            assert!(out.windows(2).all(|w| w[1].t_ns - w[0].t_ns == 5_000_000), "{rate} Hz: grid");
            let expected = (10.0 * 200.0) as usize;
            assert!(out.len().abs_diff(expected) <= 2, "{rate} Hz: {} samples", out.len());
            // After the filter settles, the samples are the signal at their time: the delay is
            // compensated (uncompensated, the 4.9 ms at 250 Hz leave an error of about 0.25).
            let err = out[200..].iter().map(|s| (s.acc_mps2[0] - sine(s.t_ns as f64 * 1e-9)).abs()).fold(0.0, f64::max);
            let bound = if rate < 200.0 { 0.03 } else { 0.01 };
            assert!(err < bound, "{rate} Hz: max error {err}");
            assert!(out.iter().all(|s| (s.acc_mps2[2] - 9.81).abs() < 1e-9 && (s.gyro_rps[2] - 0.1).abs() < 1e-9));
            assert!(out.iter().all(|s| (s.gyro_rps[1] + s.acc_mps2[0]).abs() < 1e-12), "{rate} Hz: channels alike");
            let c = r.counters();
            assert_eq!(c.samples_out, out.len() as u64);
            assert_eq!(c.dropped_non_finite + c.dropped_time_not_advancing + c.gaps + c.intervals_off_rate, 0, "{c:?}");
        }
    }

    #[test]
    fn content_above_the_grids_nyquist_is_removed() {
        // A 140 Hz vibration in a 1 kHz stream would alias to 60 Hz at 200 Hz without the low-pass.
        let tone = |t: f64| (2.0 * core::f64::consts::PI * 140.0 * t).sin();
        let (_, out) = run(1000.0, 5.0, tone);
        let rms = (out[100..].iter().map(|s| s.acc_mps2[0].powi(2)).sum::<f64>() / (out.len() - 100) as f64).sqrt();
        let want = 0.5f64.sqrt() / (1.0 + (140.0f64 / 90.0).powi(8));
        assert!(rms < 1.3 * want, "rms {rms}, the Butterworth twice leaves {want}");
        let (_, out) = run(1000.0, 5.0, |t| (2.0 * core::f64::consts::PI * 20.0 * t).sin());
        let rms = (out[100..].iter().map(|s| s.acc_mps2[0].powi(2)).sum::<f64>() / (out.len() - 100) as f64).sqrt();
        assert!((rms - 0.5f64.sqrt()).abs() < 0.01, "20 Hz passes: rms {rms}");
    }

    #[test]
    fn counters_add_field_by_field() {
        let counts = |k: u64| ResampleCounters {
            samples_in: k,
            samples_out: 2 * k,
            dropped_non_finite: 3 * k,
            dropped_out_of_range: 4 * k,
            dropped_time_not_advancing: 5 * k,
            dropped_stamped_ahead: 6 * k,
            dropped_after_gap: 7 * k,
            held_unresolved: 11 * k,
            clock_jumps: 8 * k,
            gaps: 9 * k,
            intervals_off_rate: 10 * k,
        };
        let mut sum = counts(1);
        sum.add(&counts(100));
        assert_eq!(sum, counts(101));
    }

    /// Sample `i` of a still IMU at 400 Hz.
    fn still_400_hz(i: i64) -> ImuSample {
        ImuSample::new(i * 2_500_000, [0.0, 0.0, 9.81], [0.0, 0.0, 0.0])
    }

    #[test]
    fn bad_samples_are_dropped_and_a_gap_restarts() {
        let mut r = Resampler::new(400.0, 200.0, 0.05).unwrap();
        let s = still_400_hz;
        let mut n = 0;
        for i in 0..400 {
            n += r.push(&s(i)).len();
        }
        let mut nan = s(400);
        nan.acc_mps2[0] = f64::NAN;
        assert!(r.push(&nan).is_empty());
        assert!(r.push(&s(399)).is_empty(), "not advancing");
        n += r.push(&s(401)).len();
        // 200 ms without samples: the first sample after it is held (it might be stamped ahead),
        // and the one after that shows the gap real and restarts the grid at its own time.
        assert!(r.push(&s(481)).is_empty(), "held");
        let after = r.push(&s(482));
        assert_eq!(after.len(), 1);
        assert_eq!(after[0].t_ns, 482 * 2_500_000 - r.delay_ns());
        assert!(after.iter().all(|x| (x.acc_mps2[2] - 9.81).abs() < 1e-9), "the filter restarted at the sample");
        let c = r.counters();
        assert_eq!((c.dropped_non_finite, c.dropped_time_not_advancing, c.gaps), (1, 1, 1), "{c:?}");
        assert_eq!((c.dropped_after_gap, c.dropped_stamped_ahead), (1, 0), "{c:?}");
        assert_eq!(c.intervals_off_rate, 2, "the 5 ms and the 202.5 ms interval: {c:?}");
        assert!(n.abs_diff(201) <= 1, "{n} grid samples from 1 s at 400 Hz");
    }

    #[test]
    fn a_reading_beyond_any_imu_range_is_dropped_before_the_low_pass() {
        let mut r = Resampler::new(400.0, 200.0, 0.05).unwrap();
        let s = still_400_hz;
        let mut out = Vec::new();
        for i in 0..800 {
            let mut x = s(i);
            if i == 400 {
                x.acc_mps2[0] = 5000.0;
            }
            out.extend(r.push(&x));
        }
        assert_eq!(r.counters().dropped_out_of_range, 1, "{:?}", r.counters());
        // Filtered, the spike would have spread over the grid samples after it.
        let worst = out.iter().map(|x| x.acc_mps2[0].abs()).fold(0.0, f64::max);
        assert!(worst < 1e-9, "x specific force up to {worst} m/s^2 after the spike");
        assert!(out.len().abs_diff(400) <= 1, "{} grid samples", out.len());
    }

    #[test]
    fn a_clock_that_jumps_back_restarts_on_the_new_time_base() {
        use crate::imu::CLOCK_JUMP_SAMPLES;
        let mut r = Resampler::new(400.0, 200.0, 0.05).unwrap();
        let s = still_400_hz;
        for i in 0..400 {
            r.push(&s(i));
        }
        // Two samples stamped 1000 s ahead, then the stream as it was. (One alone is dropped as
        // stamped ahead: `a_sample_stamped_ahead_is_dropped_alone`.) The first is held and
        // dropped, the second taken after the gap they make; the samples behind it are dropped
        // until the run of them makes a new time base, which restarts the grid.
        r.push(&ImuSample::new(1_000_000_000_000, [0.0, 0.0, 9.81], [0.0; 3]));
        assert_eq!(r.push(&ImuSample::new(1_000_002_500_000, [0.0, 0.0, 9.81], [0.0; 3])).len(), 1);
        let runs = i64::from(CLOCK_JUMP_SAMPLES);
        for i in 400..400 + runs - 1 {
            assert!(r.push(&s(i)).is_empty(), "sample {i} behind the one stamped ahead");
        }
        let first = r.push(&s(400 + runs - 1));
        assert_eq!(first.len(), 1);
        assert_eq!(first[0].t_ns, (400 + runs - 1) * 2_500_000 - r.delay_ns(), "the grid restarts at the sample");
        let mut n = 0;
        for i in 400 + runs..800 {
            n += r.push(&s(i)).len();
        }
        let c = r.counters();
        assert_eq!(
            (c.clock_jumps, c.dropped_time_not_advancing, c.gaps),
            (1, u64::from(CLOCK_JUMP_SAMPLES) - 1, 1),
            "{c:?}"
        );
        assert!(n.abs_diff(190) <= 1, "{n} grid samples after the new time base");
        assert_eq!((c.dropped_after_gap, c.dropped_stamped_ahead), (1, 0), "{c:?}");
    }

    #[test]
    fn a_sample_stamped_ahead_is_dropped_alone() {
        let mut r = Resampler::new(400.0, 200.0, 0.05).unwrap();
        let s = still_400_hz;
        let mut out = Vec::new();
        for i in 0..800 {
            // Samples 300 and 500 stamped ahead, by 1000 s and by 0.3 s.
            let x = match i {
                300 => ImuSample::new(1_000_000_000_000, [0.0, 0.0, 9.81], [0.0; 3]),
                500 => s(620),
                _ => s(i),
            };
            out.extend(r.push(&x));
        }
        let c = r.counters();
        assert_eq!((c.dropped_stamped_ahead, c.dropped_after_gap), (2, 0), "{c:?}");
        assert_eq!((c.gaps, c.clock_jumps, c.dropped_time_not_advancing), (0, 0, 0), "{c:?}");
        // One grid with no restart: 2 s at 200 Hz, 5 ms apart throughout.
        assert!(out.len().abs_diff(400) <= 1, "{} grid samples", out.len());
        assert!(out.windows(2).all(|w| w[1].t_ns - w[0].t_ns == 5_000_000), "the grid is unbroken");
        // A last sample 1 s on is held for a next one that does not come: counted as held.
        assert_eq!(r.counters().held_unresolved, 0);
        assert!(r.push(&s(800 + 400)).is_empty());
        assert_eq!((r.counters().held_unresolved, r.counters().samples_in), (1, 801));
    }

    #[test]
    fn settings_out_of_range_are_refused() {
        assert!(matches!(Resampler::new(0.0, 200.0, 0.05), Err(ResampleError::BadRate { .. })));
        assert!(matches!(Resampler::new(f64::NAN, 200.0, 0.05), Err(ResampleError::BadRate { .. })));
        assert!(matches!(Resampler::new(40.0, 200.0, 0.05), Err(ResampleError::BadRate { .. })));
        assert!(Resampler::new(MAX_INPUT_HZ, 200.0, 0.05).is_ok());
        // Within 1 % of the grid the samples go on as they come; further off they are resampled.
        assert!(Resampler::unless_at(201.9, 200.0, 0.05).expect("rate").is_none());
        assert!(Resampler::unless_at(198.1, 200.0, 0.05).expect("rate").is_none());
        assert!(Resampler::unless_at(202.1, 200.0, 0.05).expect("rate").is_some());
        assert!(Resampler::unless_at(200_000.0, 200.0, 0.05).is_err());
        let e = Resampler::new(200_000.0, 200.0, 0.05).expect_err("a rate no IMU has");
        assert!(matches!(e, ResampleError::BadRate { .. }));
        assert!(e.to_string().contains("timestamps in microseconds"), "{e}");
        assert!(matches!(Resampler::new(400.0, 200.0, 0.2), Err(ResampleError::GapTooLong { .. })));
        assert!(matches!(Resampler::new(400.0, 200.0, 0.0), Err(ResampleError::GapTooLong { .. })));
        assert!(Resampler::new(50.0, 200.0, 0.05).is_ok());
    }
}
