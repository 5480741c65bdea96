//! The adapter's train step and update rounds against the bundle: parity of one Adam step with
//! the PyTorch fixture, the calibrated router's mismatch against the composed model, loss and
//! mismatch falling over rounds, the guard restoring theta after a harmful round, and the
//! source-domain anchors (labels from the base model, rehearsal steps, source guard).

mod common;

use common::{fixture, max_abs_diff};
use mosaic_runtime::adapt::{
    carrier_prior, AnchorSet, GuardOutcome, Learner, LearnerConfig, MismatchScorer, TrainStep,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use std::sync::OnceLock;

/// One ONNX Runtime environment per process, shared by the tests of this file.
fn rt() -> &'static OrtRuntime {
    static RT: OnceLock<OrtRuntime> = OnceLock::new();
    RT.get_or_init(|| common::runtime(1))
}

fn bundle() -> Bundle {
    Bundle::load(common::bundle_dir()).expect("bundle")
}

#[test]
fn adapt_train_step_matches_the_pytorch_fixture() {
    let rt = rt();
    let b = bundle();
    let mut ts = TrainStep::new(rt, &b).expect("train step");
    let cache = fixture("train_step/cache");
    let target = fixture("train_step/target_vel");
    let prior = fixture("train_step/carrier_prior");
    assert_eq!(cache.shape, vec![ts.batch(), ts.cache_len()]);
    for k in 0..ts.batch() {
        ts.set_row(k, cache.row(k), target.row(k)).expect("row");
    }
    let q: [f32; 4] = prior.data.clone().try_into().expect("4 values");
    assert!(max_abs_diff(&q, &carrier_prior(0, 0.85)) < 1e-7, "fixture prior {q:?}");
    ts.set_carrier_prior(&q).expect("prior");
    assert_eq!(ts.theta(), b.theta_init().expect("theta").as_slice());
    let loss = ts.train(1e-3).expect("train").expect("finite");
    let want_loss = fixture("train_step/loss").data[0];
    assert!((loss - want_loss).abs() <= 1e-4 * want_loss.abs(), "loss {loss} vs fixture {want_loss}");
    assert_eq!(ts.step(), 1);
    let want_theta = fixture("train_step/theta_out").data;
    let want_mv = fixture("train_step/adam_mv_out").data;
    let p = ts.theta_len();
    // Adam's first step moves every parameter by lr * g / (|g| + eps): about +-lr whatever |g|.
    // Parameters whose gradient is at float32 round-off can flip sign between engines; allow that
    // for a tiny share and bound everything else tightly.
    let d: Vec<f32> = ts.theta().iter().zip(&want_theta).map(|(a, b)| (a - b).abs()).collect();
    let loose = d.iter().filter(|&&x| x > 1e-5).count();
    eprintln!(
        "train step vs fixture: loss {loss} / {want_loss}; {loose} of {p} theta values beyond 1e-5, max {}",
        d.iter().fold(0f32, |a, &b| a.max(b))
    );
    assert!(loose * 1000 <= p, "{loose} of {p} theta values differ by more than 1e-5");
    assert!(d.iter().all(|&x| x <= 2.1e-3), "a theta value moved more than 2 lr from the fixture");
    let m_diff = max_abs_diff(ts.adam_m(), &want_mv[..p]);
    let m_scale = want_mv[..p].iter().fold(1e-12f32, |a, v| a.max(v.abs()));
    assert!(m_diff <= 1e-3 * m_scale, "first moments differ by {m_diff} (scale {m_scale})");
    let v_diff = max_abs_diff(ts.adam_v(), &want_mv[p..]);
    let v_scale = want_mv[p..].iter().fold(1e-12f32, |a, v| a.max(v.abs()));
    assert!(v_diff <= 1e-3 * v_scale, "second moments differ by {v_diff} (scale {v_scale})");
    // lr = 0 evaluates at the new theta and changes nothing.
    let before = ts.theta().to_vec();
    let eval = ts.evaluate().expect("eval");
    let want_eval = fixture("train_step_eval/loss").data[0];
    assert!((eval - want_eval).abs() <= 1e-3 * want_eval.abs(), "eval loss {eval} vs fixture {want_eval}");
    assert_eq!(ts.theta(), before.as_slice());
    assert_eq!(ts.step(), 1);
    assert!(eval < loss, "one step on the batch lowers its loss ({loss} -> {eval})");
}

#[test]
fn adapt_scorer_matches_the_composed_models_routing() {
    let rt = rt();
    let b = bundle();
    let mut model = MosaicModel::new(rt, &b, ModelOptions { adapter: true, theta: None }).expect("model");
    let mut scorer = MismatchScorer::new(rt, &b).expect("scorer");
    let windows = fixture("imu_l0");
    let mut row = vec![0f32; model.cache_len()];
    for w in 0..windows.shape[0] {
        model.input_mut().expect("input").copy_from_slice(windows.row(w));
        model.infer().expect("infer");
        model.write_cache_row(&mut row).expect("row");
        let want = model.routing_weights();
        let got = scorer.weights(&row).expect("score");
        assert!(max_abs_diff(&got, &want) < 1e-5, "window {w}: {got:?} vs {want:?}");
        for c in 0..4 {
            let m = scorer.mismatch(&row, c).expect("mismatch");
            assert!((m - model.mismatch(c)).abs() < 1e-5);
        }
    }
    assert!(scorer.mismatch(&row, 4).is_err());
    assert!(scorer.weights(&row[1..]).is_err());
}

/// A learner whose held-back rows are copies of its train rows (every window ingested twice,
/// every second ingest held back): training on the rows must lower the held-back loss.
fn learner_with_fixture_rows(cfg: LearnerConfig) -> Learner {
    learner_with_rows(cfg, 0.0)
}

/// Like `learner_with_fixture_rows`, but the rows that go to training carry targets 20 m/s off
/// while the held-back copies keep the true ones: any real step on them harms the held-back loss.
fn learner_with_poisoned_training_rows(cfg: LearnerConfig) -> Learner {
    learner_with_rows(cfg, 20.0)
}

/// A learner fed every fixture cache row twice (one copy to training, one held back), the
/// training copy's targets shifted by `train_offset_mps`.
fn learner_with_rows(cfg: LearnerConfig, train_offset_mps: f32) -> Learner {
    let rt = rt();
    let b = bundle();
    let mut l = Learner::new(rt, &b, cfg).expect("learner");
    let cache = fixture("train_step/cache");
    let target = fixture("train_step/target_vel");
    for k in 0..cache.shape[0] {
        let shifted: Vec<f32> = target.row(k).iter().map(|v| v + train_offset_mps).collect();
        for _ in 0..2 {
            // Which buffer the next row joins is fixed by the ingest count (held_back_every).
            let held_before = l.buffer().held_len();
            let to_held = (l.buffer().train_len() + held_before) % 2 == 1;
            let row: &[f32] = if to_held { target.row(k) } else { &shifted };
            l.ingest(cache.row(k), row, k as i64, 0.5).expect("ingest");
            if train_offset_mps != 0.0 {
                assert_eq!(l.buffer().held_len() > held_before, to_held, "row {k} joined the expected buffer");
            }
        }
    }
    assert_eq!((l.buffer().train_len(), l.buffer().held_len()), (8, 8));
    l
}

#[test]
fn adapt_rounds_lower_the_loss_and_the_mismatch() {
    let cfg = LearnerConfig {
        carrier: 3,
        held_back_every: 2,
        held_back: 8,
        capacity: 32,
        top_m: 64,
        lr: 3e-3,
        ..LearnerConfig::default()
    };
    let mut l = learner_with_fixture_rows(cfg);
    let mut reports = Vec::new();
    for _ in 0..6 {
        reports.push(l.round().expect("round"));
    }
    for r in &reports {
        eprintln!(
            "round {}: mismatch {:.4} selected {:.2} train loss {:.3} held {:?} -> {:?} {:?} ({:.2} s)",
            r.round,
            r.mean_mismatch,
            r.selected_ratio,
            r.train_loss,
            r.held_loss_before,
            r.held_loss_after,
            r.guard,
            r.round_time_s
        );
    }
    let first = reports[0];
    let last = reports[reports.len() - 1];
    for r in &reports {
        assert_eq!((r.train_rows, r.held_rows, r.top_m, r.steps), (8, 8, 8, 1), "{r:?}");
        assert!(r.round_time_s > 0.0 && r.round_time_s >= r.train_time_s);
    }
    let (h0, h1) = (first.held_loss_before.expect("held"), last.held_loss_after.expect("held"));
    assert!(h1 < h0, "held-back loss {h0} -> {h1}");
    assert!(last.mean_mismatch < first.mean_mismatch, "mismatch {} -> {}", first.mean_mismatch, last.mean_mismatch);
    assert!(reports.iter().filter(|r| r.guard == GuardOutcome::Accepted).count() >= 4, "{reports:?}");
    assert_eq!(first.new_rows, 8);
    assert_eq!(last.new_rows, 0);
    assert_eq!(last.new_selected_ratio, None);
    assert_eq!(
        l.train_step().step(),
        u64::from(reports.iter().filter(|r| r.guard.kept()).map(|r| r.steps).sum::<u32>())
    );
}

#[test]
fn adapt_guard_restores_theta_after_a_harmful_round() {
    // Training rows with wrong targets and a learning rate of 50 throw theta far from what the
    // held-back rows need: their loss rises (or goes non-finite) and the guard must restore the
    // previous theta, moments and step exactly.
    let cfg = LearnerConfig {
        carrier: 0,
        held_back_every: 2,
        held_back: 8,
        capacity: 32,
        lr: 50.0,
        ..LearnerConfig::default()
    };
    let mut l = learner_with_poisoned_training_rows(cfg);
    let theta0 = l.theta().to_vec();
    let rep = l.round().expect("round");
    assert!(matches!(rep.guard, GuardOutcome::Rejected | GuardOutcome::RejectedNonFinite), "{rep:?}");
    assert_eq!(l.theta(), theta0.as_slice(), "theta restored");
    assert_eq!(l.train_step().step(), 0);
    assert!(l.train_step().adam_m().iter().all(|&v| v == 0.0));
    assert_eq!(l.theta_version(), 0);
    // The next round runs at half the learning rate.
    let rep2 = l.round().expect("round 2");
    assert!((rep2.lr - 25.0).abs() < 1e-6, "{rep2:?}");
}

#[test]
fn adapt_round_needs_rows_and_rejects_bad_settings() {
    let rt = rt();
    let b = bundle();
    let mut l = Learner::new(rt, &b, LearnerConfig::default()).expect("learner");
    assert!(!l.ready());
    assert!(l.round().is_err());
    for bad in [
        LearnerConfig { carrier: 4, ..LearnerConfig::default() },
        LearnerConfig { lr: 0.0, ..LearnerConfig::default() },
        LearnerConfig { prior_on: 1.0, ..LearnerConfig::default() },
        LearnerConfig { epochs_per_round: 0, ..LearnerConfig::default() },
        LearnerConfig { held_back_every: 1, ..LearnerConfig::default() },
    ] {
        assert!(Learner::new(rt, &b, bad.clone()).is_err(), "{bad:?}");
    }
}

#[test]
fn adapt_anchors_are_the_base_models_own_predictions() {
    let rt = rt();
    let b = bundle();
    let windows = b.anchor_windows().expect("anchors readable").expect("the bundle ships anchors");
    let set = AnchorSet::from_bundle(rt, &b).expect("anchor set").expect("anchors");
    assert_eq!(set.len(), windows.carrier.len());
    // Grouped by carrier, contiguous, every carrier of the bundle present.
    let groups = set.groups();
    assert_eq!(groups.iter().map(|g| g.2).sum::<usize>(), set.len());
    assert_eq!(groups.iter().map(|g| g.0).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
    for &(c, first, n) in groups {
        assert!((first..first + n).all(|i| set.carrier(i) == Some(c)));
    }
    // Each row is the frozen base model on that window: the first window of each carrier.
    let mut model = MosaicModel::new(rt, &b, ModelOptions { adapter: false, theta: None }).expect("model");
    let t6 = b.manifest.window * b.imu_channels();
    let mut cache = vec![0f32; model.cache_len()];
    for &(c, first, _) in groups {
        let i = windows.carrier.iter().position(|&x| x == c).expect("window of the carrier");
        model.input_mut().expect("input").copy_from_slice(&windows.imu_l0[i * t6..(i + 1) * t6]);
        model.infer().expect("infer");
        model.write_cache_row(&mut cache).expect("cache");
        let (row_cache, row_label) = set.row(first).expect("row");
        assert_eq!(row_label, model.vel_l0(), "carrier {c}: label = base velocity");
        assert_eq!(row_cache, cache.as_slice(), "carrier {c}: cache row");
    }
    assert!(set.row(set.len()).is_none());
}

fn anchored(cfg: LearnerConfig) -> Learner {
    let mut l = learner_with_fixture_rows(cfg);
    let set = AnchorSet::from_bundle(rt(), &bundle()).expect("anchor set").expect("anchors");
    l.set_anchors(set).expect("set anchors");
    l
}

/// Fixture rows, no rehearsal, a learning rate at which one round of the drone prior moves the
/// anchors' outputs.
fn harmful_round_config() -> LearnerConfig {
    LearnerConfig {
        carrier: 3,
        held_back_every: 2,
        held_back: 8,
        capacity: 32,
        lr: 3e-3,
        anchor_every: 0,
        ..LearnerConfig::default()
    }
}

#[test]
fn adapt_anchor_steps_and_source_guard() {
    // Fixture rows whose labels disagree with the base model pull the adapter away from it; with
    // no rehearsal and no tolerance the anchors' loss rises and the source guard must restore the
    // previous state exactly, while a loose tolerance keeps the same round.
    let base = harmful_round_config();
    let mut strict = anchored(LearnerConfig { anchor_tolerance: 0.0, ..base.clone() });
    assert_eq!(strict.anchor_count(), 32);
    let theta0 = strict.theta().to_vec();
    let ref0 = strict.anchor_loss().expect("anchor loss").expect("anchors");
    let mut loose = anchored(LearnerConfig { anchor_tolerance: 1e6, ..base.clone() });
    let rl = loose.round().expect("round");
    eprintln!("loose: {rl:?}");
    let rs = strict.round().expect("round");
    eprintln!("strict: {rs:?}");
    assert_eq!(rl.anchor_steps, 0);
    assert_eq!(rl.anchor_loss_ref, Some(ref0));
    let after = rl.anchor_loss_after.expect("anchor loss after");
    assert!(after > ref0, "fitting the fixture rows moves the source outputs: {ref0} -> {after}");
    assert_eq!(rl.guard, GuardOutcome::Accepted, "{rl:?}");
    assert_eq!(rs.guard, GuardOutcome::RejectedSource, "{rs:?}");
    assert_eq!(strict.theta(), theta0.as_slice(), "theta restored");
    assert_eq!(strict.train_step().step(), 0);
    // Rehearsal: one anchor step per target step, each counted as an Adam step.
    let mut rehearse = anchored(LearnerConfig { anchor_every: 1, anchor_tolerance: 1e6, ..base });
    let rr = rehearse.round().expect("round");
    assert_eq!((rr.steps, rr.anchor_steps), (1, 1), "{rr:?}");
    assert_eq!(rehearse.train_step().step(), 2);
    assert!(rr.anchor_loss_after.is_some_and(f32::is_finite), "{rr:?}");
}

#[test]
fn adapt_per_carrier_anchor_limit_rejects_a_round_the_mean_lets_through() {
    // The same harmful round as above: find a tolerance between the mean anchor-loss rise and the
    // largest single carrier's rise; the mean-only guard keeps the round, the per-carrier one does not.
    let base = LearnerConfig { anchor_tolerance: 1e6, ..harmful_round_config() };
    let mut probe = anchored(base.clone());
    let mut ref_groups = [f32::NAN; 4];
    let ref_mean = probe.anchor_losses(&mut ref_groups).expect("anchor loss").expect("anchors");
    // 8 anchors per carrier and batch 8: the mean is the mean of the four carriers' losses.
    assert!(
        (ref_groups.iter().sum::<f32>() / 4.0 - ref_mean).abs() < 1e-5 * ref_mean.abs().max(1.0),
        "{ref_groups:?} {ref_mean}"
    );
    assert_eq!(probe.round().expect("round").guard, GuardOutcome::Accepted);
    let mut after_groups = [f32::NAN; 4];
    let after_mean = probe.anchor_losses(&mut after_groups).expect("anchor loss").expect("anchors");
    let mean_rise = after_mean - ref_mean;
    let max_rise = ref_groups.iter().zip(after_groups.iter()).map(|(r, a)| a - r).fold(f32::MIN, f32::max);
    eprintln!("anchor loss {ref_groups:?} -> {after_groups:?}; rise mean {mean_rise}, max {max_rise}");
    assert!(max_rise > mean_rise && mean_rise > 0.0, "one carrier moves more than the mean");
    let tol = 0.5 * (mean_rise + max_rise);
    let mut mean_only = anchored(LearnerConfig { anchor_tolerance: tol, ..base.clone() });
    assert_eq!(mean_only.round().expect("round").guard, GuardOutcome::Accepted);
    let mut per_carrier = anchored(LearnerConfig { anchor_tolerance: tol, anchor_per_carrier: true, ..base });
    let theta0 = per_carrier.theta().to_vec();
    assert_eq!(per_carrier.round().expect("round").guard, GuardOutcome::RejectedSource);
    assert_eq!(per_carrier.theta(), theta0.as_slice(), "theta restored");
}
