//! Bad input through the whole pipeline: each fault is injected into a simulated stream (a body
//! circling at 1.2 m/s, exact IMU, ground-truth segment velocities as the network), and the
//! counters, the event log and the poses are checked. Policies (see `runtime/src/pipeline.rs`):
//!
//! | fault | policy |
//! |---|---|
//! | NaN / Inf value | sample dropped, counted, event |
//! | reading beyond any IMU's range (> 1000 m/s^2, > 100 rad/s) | sample dropped, counted, event |
//! | duplicate or out-of-order timestamp | sample dropped, counted, event |
//! | clock jumped back (20 samples advancing among themselves, > 1 s behind the last taken) | new time base: filter re-initialised from its own state, window restarted, counted, event |
//! | sample at or before a given initial state | dropped, counted apart (not bad input), no event |
//! | gap <= 50 ms | bridged by propagation over the longer interval |
//! | gap > 50 ms | window restarted (ring cleared); > 100 ms also re-initialises the filter from its own state |
//! | rate jitter | accepted: propagation uses each sample's own interval |
//! | stream not at the model's rate | propagated; windows whose span is off by > 10 % give no update |
//! | saturated reading | propagated, counted; windows containing it give no update |
//! | bias jump | absorbed by the bias states; persistent gate rejections re-initialise the covariance |
//! | stalled stream | on resumption a gap: window restart and filter re-initialisation |
//! | specific force not gravity at start (accelerometer in g) | no initialisation; `init_problem` says why, event |
//! | gyroscope in deg/s | used as it comes; `gyro_units_problem` says why, event once |

use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::pipeline::{EventKind, Pipeline, PipelineConfig, PoseEstimate, CLOCK_JUMP_SAMPLES};
use nalgebra::{UnitQuaternion, Vector3};

const RATE: f64 = 200.0;
const DT_NS: i64 = 5_000_000;
const R_M: f64 = 6.0;
const SPEED: f64 = 1.2;

/// Ground truth at time t (s): position, attitude (yaw along the tangent), world velocity.
fn truth(t: f64) -> (Vector3<f64>, UnitQuaternion<f64>, Vector3<f64>) {
    let w = SPEED / R_M;
    let a = w * t;
    let p = Vector3::new(R_M * a.cos(), R_M * a.sin(), 1.0);
    let v = Vector3::new(-SPEED * a.sin(), SPEED * a.cos(), 0.0);
    let q = UnitQuaternion::from_euler_angles(0.0, 0.0, a + std::f64::consts::FRAC_PI_2);
    (p, q, v)
}

/// Exact body-frame IMU at time t.
fn imu(t: f64) -> ImuSample {
    let w = SPEED / R_M;
    let (p, q, _) = truth(t);
    let acc_w = Vector3::new(-w * w * p.x, -w * w * p.y, 0.0) + Vector3::new(0.0, 0.0, 9.81);
    let f_b = q.inverse() * acc_w;
    ImuSample::new((t * 1e9).round() as i64, [f_b.x, f_b.y, f_b.z], [0.0, 0.0, w])
}

struct Outcome {
    pipeline: Pipeline,
    poses: Vec<PoseEstimate>,
    final_err_m: f64,
}

/// Runs `samples` through a pipeline initialised at the truth, answering every window with the
/// true velocities in its L0 frame.
fn run(samples: &[ImuSample]) -> Outcome {
    run_as(samples, 1)
}

/// As [`run`], for another carrier index.
fn run_as(samples: &[ImuSample], carrier: usize) -> Outcome {
    let cfg = PipelineConfig { carrier, external_velocity: true, ..PipelineConfig::default() };
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    let t0 = samples[0].t_ns as f64 * 1e-9;
    let (p0, q0, v0) = truth(t0);
    p.init_from_state(samples[0].t_ns - DT_NS, q0, v0, p0).expect("init");
    let mut ring_times: Vec<f64> = Vec::new();
    let mut poses = Vec::new();
    let mut vel = vec![0f32; 1500];
    let var = vec![0.01f32; 1500];
    for s in samples {
        if let Some(pose) = p.push(s) {
            ring_times.push(s.t_ns as f64 * 1e-9);
            poses.push(pose);
        }
        if let Some(w) = p.pending_window() {
            let r_l0 = mosaic_runtime::geometry::rz(w.psi0_rad).transpose();
            for k in 0..w.len {
                let t = ring_times[w.start_index as usize + k];
                let v = r_l0 * truth(t).2;
                vel[3 * k..3 * k + 3].copy_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
            }
            p.apply_window(&vel, &var).expect("apply");
        }
    }
    let last = poses.last().expect("poses");
    let final_err_m = (last.p_w_m - truth(last.t_ns as f64 * 1e-9).0).norm();
    for q in &poses {
        assert!(q.p_w_m.iter().chain(q.v_w_mps.iter()).all(|v| v.is_finite()), "non-finite pose at {}", q.t_ns);
        assert!(q.q_wb.coords.iter().all(|v| v.is_finite()));
    }
    Outcome { pipeline: p, poses, final_err_m }
}

fn stream(seconds: f64) -> Vec<ImuSample> {
    (0..(seconds * RATE) as usize).map(|i| imu(1.0 + i as f64 / RATE)).collect()
}

fn has_event(p: &Pipeline, k: EventKind) -> bool {
    p.events().any(|e| e.kind == k)
}

#[test]
fn fault_clean_stream_baseline_tracks() {
    let o = run(&stream(60.0));
    let c = o.pipeline.counters();
    assert!(o.final_err_m < 0.5, "clean final error {} m", o.final_err_m);
    assert!(c.updates_accepted > 80, "{c:?}");
    assert_eq!(c.dropped_non_finite + c.dropped_time_not_advancing + c.gaps + c.filter_restarts, 0, "{c:?}");
}

#[test]
fn fault_nan_and_inf_samples_are_dropped_and_counted() {
    let mut s = stream(40.0);
    for k in [1000usize, 1001, 3000, 5000] {
        s[k].acc_mps2[1] = f64::NAN;
    }
    s[6000].gyro_rps[2] = f64::INFINITY;
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.dropped_non_finite, 5, "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::DroppedNonFinite));
    assert_eq!(o.poses.len(), s.len() - 5);
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
}

/// A reading beyond any IMU's range (a corrupt value) is dropped like a NaN: not integrated, no
/// filter restart, and no window skipped as saturated. (Before, the filter refused it and was
/// restarted, and the sample, past the saturation level, cost its windows their updates.)
#[test]
fn fault_readings_beyond_any_imu_range_are_dropped_and_counted() {
    let mut s = stream(40.0);
    for k in [1000usize, 3000, 5000] {
        s[k].acc_mps2[0] = 5000.0;
    }
    s[6000].gyro_rps[1] = -400.0;
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.dropped_out_of_range, 4, "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::DroppedOutOfRange));
    assert_eq!((c.filter_restarts, c.filter_rejected_samples, c.windows_skipped_saturation), (0, 0, 0), "{c:?}");
    assert_eq!(o.poses.len(), s.len() - 4);
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
    // A saturated reading within the range is still propagated, and counted as saturated.
    let mut s = stream(40.0);
    s[3000].acc_mps2[0] = 200.0;
    let c = run(&s).pipeline.counters();
    assert_eq!((c.dropped_out_of_range, c.saturated_samples), (0, 1), "{c:?}");
}

/// Samples at or before the time of a given initial state (a resampled stream's lagging grid,
/// or a state given at a sample's own time) are dropped without counting as bad input, and
/// without moving the state; after the first later sample, an old one is bad input again.
#[test]
fn samples_before_a_given_initial_state_are_not_bad_input() {
    let s = stream(30.0);
    let t_init = s[3].t_ns;
    let cfg = PipelineConfig { carrier: 1, external_velocity: true, ..PipelineConfig::default() };
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    let (p0, q0, v0) = truth(t_init as f64 * 1e-9);
    p.init_from_state(t_init, q0, v0, p0).expect("init");
    for k in 0..=3 {
        assert!(p.push(&s[k]).is_none(), "sample {k} at or before the state gave a pose");
    }
    let c = p.counters();
    assert_eq!((c.dropped_before_initial_state, c.dropped_time_not_advancing), (4, 0), "{c:?}");
    assert!(!has_event(&p, EventKind::DroppedTimeNotAdvancing));
    let pose = p.push(&s[4]).expect("the first sample after the state gives a pose");
    assert!((pose.p_w_m - truth(s[4].t_ns as f64 * 1e-9).0).norm() < 1e-4, "{:?}", pose.p_w_m);
    assert!(p.push(&s[2]).is_none());
    let c = p.counters();
    assert_eq!((c.dropped_before_initial_state, c.dropped_time_not_advancing), (4, 1), "{c:?}");
    assert!(has_event(&p, EventKind::DroppedTimeNotAdvancing));
}

#[test]
fn fault_duplicate_and_out_of_order_timestamps_are_dropped() {
    let mut s = stream(30.0);
    let dup = s[2000];
    s.insert(2001, dup);
    let mut old = s[3000];
    old.t_ns -= 20 * DT_NS;
    s.insert(3001, old);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.dropped_time_not_advancing, 2, "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::DroppedTimeNotAdvancing));
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
}

/// Period of the simulated circle, s: a clock moved by it leaves the truth where it was.
const PERIOD_S: f64 = 2.0 * std::f64::consts::PI * R_M / SPEED;

#[test]
fn fault_a_sample_stamped_ahead_is_dropped_alone() {
    // One sample stamped 1000 s ahead, one 0.3 s ahead: each is held until the next sample, which
    // comes between the last one taken and it, and is dropped. Nothing restarts: taken, each
    // would have restarted the window and the filter and left the stream behind it.
    let clean = run(&stream(40.0));
    let mut s = stream(40.0);
    s[2000].t_ns += 1_000_000_000_000;
    s[5000].t_ns += 300_000_000;
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.dropped_stamped_ahead, c.dropped_after_gap, c.held_unresolved), (2, 0, 0), "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::DroppedStampedAhead));
    assert_eq!((c.gaps, c.clock_jumps, c.filter_restarts, c.dropped_time_not_advancing), (0, 0, 0, 0), "{c:?}");
    assert_eq!(c.samples_used, s.len() as u64 - 2, "{c:?}");
    // Every window the samples make (one every 250 after the first 500), with both its updates.
    let cc = clean.pipeline.counters();
    assert_eq!(cc.windows, (cc.samples_used - 500) / 250 + 1, "{cc:?}");
    assert_eq!(c.windows, (c.samples_used - 500) / 250 + 1, "no window lost: {c:?}");
    assert_eq!(c.updates_accepted, 2 * c.windows, "{c:?}");
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
    let apart = (o.poses.last().unwrap().p_w_m - clean.poses.last().unwrap().p_w_m).norm();
    assert!(apart < 0.05, "{apart} m from the clean run at the end");
}

#[test]
fn fault_a_stream_ending_with_a_sample_held_counts_it() {
    // The last sample comes 1 s after the one before: held for the next one, which never comes.
    // It is counted as held (in `samples_in`, neither used nor dropped) until a sample tells
    // which it was.
    let mut s = stream(10.0);
    let n = s.len();
    s[n - 1].t_ns += 1_000_000_000;
    let mut o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.held_unresolved, c.dropped_after_gap, c.dropped_stamped_ahead, c.gaps), (1, 0, 0, 0), "{c:?}");
    assert_eq!((c.samples_in, c.samples_used), (n as u64, n as u64 - 1), "{c:?}");
    // A sample after it: it came after a gap, and nothing is held any more.
    assert!(o.pipeline.push(&imu(s[n - 1].t_ns as f64 * 1e-9 + 1.0 / RATE)).is_some());
    let c = o.pipeline.counters();
    assert_eq!((c.held_unresolved, c.dropped_after_gap, c.gaps), (0, 1, 1), "{c:?}");
}

#[test]
fn fault_clock_jumping_back_starts_a_new_time_base() {
    // Two samples in a row stamped 1000 s ahead: the first is held and dropped, the second taken
    // after the gap they make, and every later sample is behind it. Without a new time base the
    // remaining 30 s would all be dropped; with it, 19 are.
    let mut s = stream(40.0);
    s[2000].t_ns += 1_000_000_000_000;
    s[2001].t_ns += 1_000_000_000_000;
    let o = run(&s);
    let c = o.pipeline.counters();
    let dropped = u64::from(CLOCK_JUMP_SAMPLES) - 1;
    assert_eq!((c.clock_jumps, c.dropped_time_not_advancing), (1, dropped), "{c:?}");
    assert_eq!((c.gaps, c.dropped_after_gap, c.dropped_stamped_ahead), (1, 1, 0), "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::ClockJump));
    assert_eq!(c.samples_used, s.len() as u64 - dropped - 1, "{c:?}");
    // 32 windows in 40 s; the two restarts, 0.1 s apart, cost the three that would span them.
    assert!(c.windows >= 28 && c.updates_accepted >= 2 * c.windows - 2, "windows go on after the jump: {c:?}");
    assert!(o.final_err_m < 1.0, "final error {} m", o.final_err_m);

    // A device whose clock restarts 30 s in, one circle's period back (so the truth is the same
    // at the new stamps): the stream goes on from the new time base.
    let mut s = stream(60.0);
    let back_ns = (PERIOD_S * 1e9).round() as i64;
    s[6000..].iter_mut().for_each(|x| x.t_ns -= back_ns);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.clock_jumps, c.dropped_time_not_advancing), (1, dropped), "{c:?}");
    let last = o.poses.last().unwrap();
    assert_eq!(last.t_ns, s.last().unwrap().t_ns, "poses go on to the end of the stream");
    assert!(c.updates_accepted > 80, "{c:?}");
    assert!(o.final_err_m < 1.0, "final error {} m", o.final_err_m);
    // Across the jump the position is continuous (the filter restarts from its own state).
    let i = o.poses.iter().position(|p| p.t_ns == s[6000 + dropped as usize].t_ns).unwrap();
    let step = (o.poses[i].p_w_m - o.poses[i - 1].p_w_m).norm();
    assert!(step < 0.5, "the position jumped by {step} m at the new time base");

    // Samples re-sent after a reconnect, 0.5 s behind: not a new time base. They are dropped
    // until the stream catches up (none is integrated twice).
    let mut s = stream(30.0);
    let resent: Vec<ImuSample> = s[3000..3100].to_vec();
    s.splice(3100..3100, resent);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.clock_jumps, c.dropped_time_not_advancing), (0, 100), "{c:?}");
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
    // Nor is a run of 19 samples far behind (1000 s): the 20th behind makes it.
    let mut s = stream(30.0);
    for x in &mut s[3000..3019] {
        x.t_ns -= 1_000_000_000_000;
    }
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.clock_jumps, c.dropped_time_not_advancing), (0, 19), "{c:?}");
    assert!(o.final_err_m < 0.5, "final error {} m", o.final_err_m);
}

#[test]
fn fault_gaps_short_bridged_long_restart_window_and_filter() {
    // 10 ms gap (one sample missing): bridged, nothing restarted.
    let mut s = stream(30.0);
    s.remove(1500);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.gaps, c.filter_restarts), (0, 0), "{c:?}");
    assert!(o.final_err_m < 0.5);

    // 200 ms and 2 s gaps: the window restarts and the filter re-initialises from its own state.
    let mut s = stream(40.0);
    s.drain(6000..6400); // 2 s
    s.drain(2000..2040); // 200 ms
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.gaps, 2, "{c:?}");
    assert!(c.filter_restarts >= 2, "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::GapWindowRestart) && has_event(&o.pipeline, EventKind::FilterRestart));
    assert!(c.updates_accepted > 20, "updates resume after the gaps: {c:?}");
    // Across a 2 s gap the filter coasts on its last velocity: error stays bounded.
    assert!(o.final_err_m < 3.0, "final error {} m", o.final_err_m);
    // A restart learns nothing about the position: its sigma after each gap keeps the size it had
    // (without that it falls back to the initial 1 mm, a hundredth of it). The last pose before
    // the gap is taken before that window's update, which `run` applies after the push and which
    // can shrink the covariance, hence half of it as the bound.
    let mut restarts_seen = 0;
    for w in o.poses.windows(2) {
        if w[1].t_ns - w[0].t_ns > 100_000_000 {
            restarts_seen += 1;
            let (before, after) = (w[0].p_sigma_m, w[1].p_sigma_m);
            assert!(before.norm() > 0.1, "the position sigma had grown before the gap: {before:?}");
            assert!(after.norm() >= 0.5 * before.norm(), "position sigma {before:?} -> {after:?} across a gap");
            let cov_diag = w[1].p_cov_m2.diagonal().map(f64::sqrt);
            assert!((cov_diag - after).amax() < 1e-12, "p_cov_m2 {cov_diag:?} against p_sigma_m {after:?}");
        }
    }
    assert_eq!(restarts_seen, 2, "both gaps seen in the poses");
}

#[test]
fn fault_rate_jitter_is_accepted() {
    let mut s = stream(40.0);
    for (i, x) in s.iter_mut().enumerate() {
        let j = ((i * 7919) % 11) as i64 - 5; // -5..5 x 100 us
        x.t_ns += j * 100_000;
    }
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.dropped_time_not_advancing + c.gaps + c.windows_skipped_rate, 0, "{c:?}");
    assert!(o.final_err_m < 1.0, "final error {} m", o.final_err_m);
}

/// `seconds` of the circle sampled at `rate_hz` from t = 1 s.
fn stream_at(seconds: f64, rate_hz: f64) -> Vec<ImuSample> {
    (0..(seconds * rate_hz) as usize).map(|i| imu(1.0 + i as f64 / rate_hz)).collect()
}

#[test]
fn fault_stream_at_another_rate_gives_no_window_updates() {
    // A 400 Hz IMU fills a 500-sample window in 1.25 s, a 100 Hz one in 5 s: the network would
    // read time-warped motion, so those windows are skipped while the filter integrates every
    // sample at its own interval. 150 / 300 Hz are outside the 10 % tolerance too.
    for rate_hz in [100.0, 150.0, 300.0, 400.0] {
        let o = run(&stream_at(40.0, rate_hz));
        let c = o.pipeline.counters();
        assert!(c.windows_skipped_rate >= 10, "{rate_hz} Hz: {c:?}");
        assert_eq!(c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid, 0, "{rate_hz} Hz: {c:?}");
        assert_eq!(c.samples_used as usize, o.poses.len(), "{rate_hz} Hz: every sample propagated");
        let logged = o.pipeline.events().filter(|e| e.kind == EventKind::RateMismatch).count();
        assert_eq!(logged, 1, "{rate_hz} Hz: one event for the run of mismatched windows");
    }
    // Within the tolerance (a crystal 5 % off) the windows are used.
    let o = run(&stream_at(40.0, 210.0));
    let c = o.pipeline.counters();
    assert_eq!(c.windows_skipped_rate, 0, "{c:?}");
    assert!(c.updates_accepted > 50, "{c:?}");
}

#[test]
fn fault_rate_change_mid_stream_skips_only_the_mismatched_windows() {
    // 30 s at 200 Hz, then the IMU is switched to 400 Hz for 20 s, then back to 200 Hz.
    let mut s = stream(30.0);
    let t1 = 1.0 + 30.0;
    s.extend((0..8000).map(|i| imu(t1 + i as f64 / 400.0)));
    let t2 = t1 + 20.0;
    s.extend((0..6000).map(|i| imu(t2 + i as f64 / 200.0)));
    let o = run(&s);
    let c = o.pipeline.counters();
    // 20,000 samples make (20,000 - 500) / 250 + 1 = 79 due windows. 8,000 samples at 400 Hz hold
    // 31 window strides; the windows straddling the switches are partly warped and skipped as
    // well when their span is off by more than 10 %.
    assert_eq!(c.windows + c.windows_skipped_rate, 79, "{c:?}");
    assert!((31..=35).contains(&c.windows_skipped_rate), "{c:?}");
    assert!(c.updates_accepted >= 80, "updates before and after the fast part: {c:?}");
    let logged = o.pipeline.events().filter(|e| e.kind == EventKind::RateMismatch).count();
    assert_eq!(logged, 1, "{c:?}");
    assert!(o.final_err_m < 1.0, "final error {} m", o.final_err_m);
}

#[test]
fn fault_saturated_readings_skip_their_windows() {
    let mut s = stream(40.0);
    for x in &mut s[3000..3010] {
        x.acc_mps2[0] = 160.0;
    }
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!(c.saturated_samples, 10, "{c:?}");
    assert!(c.windows_skipped_saturation >= 1, "{c:?}");
    assert!(has_event(&o.pipeline, EventKind::Saturated));
}

#[test]
fn fault_gyro_bias_jump_keeps_poses_finite_and_bounded() {
    let mut s = stream(90.0);
    for x in &mut s[6000..] {
        x.gyro_rps[2] += 0.03; // 1.7 deg/s step
        x.acc_mps2[0] += 0.2;
    }
    let o = run(&s);
    let c = o.pipeline.counters();
    assert!(c.updates_accepted > 60, "{c:?}");
    assert!(o.final_err_m < 3.0, "final error {} m after a bias jump ({c:?})", o.final_err_m);
}

#[test]
fn fault_stalled_stream_resumes() {
    let mut s = stream(40.0);
    // 5 s without samples, then the stream resumes where real time is.
    s.drain(3000..4000);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.gaps, c.dropped_after_gap), (1, 1), "{c:?}");
    assert!(c.filter_restarts >= 1, "{c:?}");
    assert_eq!(o.poses.len(), s.len() - 1, "every sample after the stall but the first gives a pose");
    assert!(o.final_err_m < 8.0, "final error {} m", o.final_err_m);

    // An Xbus device restarted after 70 h reads 49.3 h forward (`wire::xbus`): a gap like any
    // other. (Shifted by whole circle periods, so the truth is the same at the new stamps.)
    let mut s = stream(40.0);
    let periods = (49.3 * 3600.0 / PERIOD_S).round();
    let forward_ns = (periods * PERIOD_S * 1e9).round() as i64;
    s[4000..].iter_mut().for_each(|x| x.t_ns += forward_ns);
    let o = run(&s);
    let c = o.pipeline.counters();
    assert_eq!((c.gaps, c.dropped_after_gap, c.clock_jumps), (1, 1, 0), "{c:?}");
    assert!(c.filter_restarts >= 1, "{c:?}");
    assert_eq!(o.poses.last().unwrap().t_ns, s.last().unwrap().t_ns, "poses go on to the end");
    assert!(c.updates_accepted >= 2 * 12, "windows go on after the gap: {c:?}");
    assert!(o.final_err_m < 1.0, "final error {} m", o.final_err_m);
}

#[test]
fn fault_rate_settings_out_of_range_are_refused() {
    for (rate, tol) in [(0.0, 0.1), (f64::NAN, 0.1), (-200.0, 0.1), (200.0, 0.0), (200.0, 1.0), (200.0, f64::NAN)] {
        let cfg = PipelineConfig { model_rate_hz: rate, window_span_tolerance: tol, ..PipelineConfig::default() };
        let err = Pipeline::<4>::new(None, cfg).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            err.contains("model_rate_hz") || err.contains("window_span_tolerance"),
            "rate {rate} Hz, tolerance {tol}: {err:?}"
        );
    }
    assert!(Pipeline::<4>::new(None, PipelineConfig::default()).is_ok());
}

#[test]
fn fault_accelerometer_in_g_is_diagnosed_at_initialisation() {
    use mosaic_runtime::ekf::StaticInitProblem;
    use mosaic_runtime::pipeline::Phase;
    // A still, level IMU whose accelerometer reports in g: it never initialises (a 1 m/s^2
    // "gravity" would tilt and then accelerate the filter), and says why.
    let still = |scale: f64| -> Vec<ImuSample> {
        (0..1200)
            .map(|i| ImuSample::new(1_000_000_000 + i * DT_NS, [0.0, 0.0, 9.81 * scale], [0.0, 0.0, 0.0]))
            .collect()
    };
    let mut p: Pipeline = Pipeline::new(None, PipelineConfig::default()).expect("pipeline");
    let poses = still(1.0 / 9.81).iter().filter_map(|s| p.push(s)).count();
    assert_eq!(poses, 0);
    assert_eq!(p.phase(), Phase::Initialising);
    match p.init_problem() {
        Some(StaticInitProblem::GravityMismatch { measured_mps2, expected_mps2 }) => {
            assert!((measured_mps2 - 1.0).abs() < 1e-9, "{measured_mps2}");
            assert!((expected_mps2 - 9.81).abs() < 1e-9, "{expected_mps2}");
        }
        other => panic!("expected a gravity mismatch, got {other:?}"),
    }
    let logged = p.events().filter(|e| e.kind == EventKind::StaticInitGravityMismatch).count();
    assert_eq!(logged, 1, "logged once for the whole wait");
    // Before the relaxed start's timeout (3 s) the strict attempt's reason is reported.
    let mut q: Pipeline = Pipeline::new(None, PipelineConfig::default()).expect("pipeline");
    let early = still(1.0 / 9.81);
    early[..150].iter().for_each(|s| {
        q.push(s);
    });
    assert!(matches!(q.init_problem(), Some(StaticInitProblem::GravityMismatch { .. })), "{:?}", q.init_problem());
    let mut r: Pipeline = Pipeline::new(None, PipelineConfig::default()).expect("pipeline");
    early[..50].iter().for_each(|s| {
        r.push(s);
    });
    assert_eq!(r.init_problem(), Some(StaticInitProblem::NotEnoughSamples { have: 50, need: 100 }));
    // The same stream in m/s^2 initialises after half a second and has no problem to report.
    let mut m: Pipeline = Pipeline::new(None, PipelineConfig::default()).expect("pipeline");
    let poses = still(1.0).iter().filter_map(|s| m.push(s)).count();
    assert_eq!(poses, 1200 - 100);
    assert_eq!(m.init_problem(), None);
    assert!(!m.events().any(|e| e.kind == EventKind::StaticInitGravityMismatch));
}

/// The circling body rolling by +-0.2 rad with a 3 s period from level at the first sample (rates
/// up to 0.47 rad/s), its
/// gyroscope scaled by `gyro_scale` (57.3: deg/s).
fn rolling(seconds: f64, gyro_scale: f64) -> Vec<ImuSample> {
    let (amp, w_roll, w) = (0.2, 2.0 * std::f64::consts::PI / 3.0, SPEED / R_M);
    (0..(seconds * RATE) as usize)
        .map(|i| {
            let t = 1.0 + i as f64 / RATE;
            let (p, q_yaw, _) = truth(t);
            let roll = amp * (w_roll * (t - 1.0)).sin();
            let q = q_yaw * UnitQuaternion::from_euler_angles(roll, 0.0, 0.0);
            let acc_w = Vector3::new(-w * w * p.x, -w * w * p.y, 0.0) + Vector3::new(0.0, 0.0, 9.81);
            let f_b = q.inverse() * acc_w;
            // Body rates of R = Rz(yaw) Rx(roll): the roll rate about x plus the yaw rate seen
            // through the roll.
            let g_b = UnitQuaternion::from_euler_angles(roll, 0.0, 0.0).inverse() * Vector3::new(0.0, 0.0, w)
                + Vector3::new(amp * w_roll * (w_roll * (t - 1.0)).cos(), 0.0, 0.0);
            let g_b = g_b * gyro_scale;
            ImuSample::new((t * 1e9).round() as i64, [f_b.x, f_b.y, f_b.z], [g_b.x, g_b.y, g_b.z])
        })
        .collect()
}

#[test]
fn fault_gyroscope_in_degrees_per_second_is_reported() {
    use mosaic_runtime::units::GyroUnitsEvidence;
    // In rad/s the rolling stream tracks and raises nothing. (As a vehicle: the pedestrian's
    // stillness detector takes this constant-speed, gently rolling body for a still one.)
    let o = run_as(&rolling(60.0, 1.0), 0);
    assert!(o.final_err_m < 0.5, "rolling final error {} m", o.final_err_m);
    assert_eq!(o.pipeline.gyro_units_problem(), None);
    assert!(!has_event(&o.pipeline, EventKind::GyroUnitsSuspect));
    // In deg/s (never over 36 "rad/s"), as a pedestrian: the tilt test reports it once, with its
    // evidence.
    let deg = 180.0 / std::f64::consts::PI;
    let o = run_as(&rolling(60.0, deg), 1);
    match o.pipeline.gyro_units_problem() {
        Some(GyroUnitsEvidence::TiltMismatch { median_ratio, .. }) => assert!(median_ratio < 0.05, "{median_ratio}"),
        other => panic!("expected the tilt evidence, got {other:?}"),
    }
    let events = o.pipeline.events().filter(|e| e.kind == EventKind::GyroUnitsSuspect).count();
    assert_eq!(events, 1);
    // As a vehicle, the sustained-rate test is first: the circle's 0.2 rad/s of yaw reads 11.5
    // "rad/s", which no car turns at for a second.
    let o = run_as(&rolling(60.0, deg), 0);
    match o.pipeline.gyro_units_problem() {
        Some(GyroUnitsEvidence::SustainedRate { seconds, min_rps, .. }) => {
            assert!(seconds >= 1.0 && (min_rps - 0.2 * deg).abs() < 0.5, "{seconds} s, {min_rps} rad/s")
        }
        other => panic!("expected the sustained-rate evidence, got {other:?}"),
    }
    // A turn about the vertical alone: the plain circle in deg/s is caught as a vehicle (the
    // sustained rate); as a drone nothing can tell the units apart below the over-range limit (a
    // limit of the check: the drone has neither the tilt nor the sustained-rate test).
    let circle: Vec<ImuSample> =
        stream(60.0).into_iter().map(|s| ImuSample::new(s.t_ns, s.acc_mps2, s.gyro_rps.map(|g| g * deg))).collect();
    for (carrier, caught) in [(0, true), (3, false)] {
        let cfg = PipelineConfig { carrier, ..PipelineConfig::default() };
        let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
        circle.iter().for_each(|s| {
            p.push(s);
        });
        assert_eq!(p.gyro_units_problem().is_some(), caught, "carrier {carrier}: {:?}", p.gyro_units_problem());
    }
}

/// Every counter of bad input or of what it restarts is in the README's "Bad input policy", so
/// that a new one is documented where a reader looks for it.
#[test]
fn every_bad_input_counter_is_in_the_readme_policy() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md")).expect("README.md");
    let start = readme.find("\n## Bad input policy").expect("the policy section");
    let section = &readme[start..];
    let section = &section[..section[1..].find("\n## ").map_or(section.len(), |e| e + 1)];
    let counters = serde_json::to_value(mosaic_runtime::pipeline::PipelineCounters::default()).expect("counters");
    let restarts = ["gaps", "clock_jumps", "filter_restarts", "filter_faults", "rejection_resets"];
    let mut checked = 0;
    for name in counters.as_object().expect("an object").keys() {
        let about_bad_input = name.starts_with("dropped_")
            || name.starts_with("windows_skipped_")
            || name == "saturated_samples"
            || restarts.contains(&name.as_str());
        if about_bad_input {
            checked += 1;
            assert!(section.contains(&format!("`{name}`")), "`{name}` is not in the README's bad-input policy");
        }
    }
    assert!(checked >= 14, "{checked} counters checked");
}
