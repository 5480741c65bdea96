//! Yaw averaging (`MosaicModel::set_yaw_average`): the average over copies rotated about L0 z in
//! steps of 360 deg / N turns with the input (rotating the window by one step rotates the
//! velocity by it and permutes the copies), it leaves the routing, logits, encoder outputs and
//! input as a single run leaves them, and it runs only for windows routed to an averaged carrier.

mod common;

use common::*;
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel, YawAverage};

const ALL: [bool; 4] = [true; 4];

fn model(bundle: &Bundle, yaw: Option<YawAverage>) -> MosaicModel {
    let mut m = MosaicModel::new(&runtime(1), bundle, ModelOptions::default()).expect("model");
    m.set_yaw_average(yaw).expect("yaw buffers");
    m
}

/// The window with acc and gyro rotated by `psi` about z (as the runtime rotates its copies).
fn rotated(x: &[f32], channels: usize, psi: f64) -> Vec<f32> {
    let (s, c) = (psi.sin() as f32, psi.cos() as f32);
    let mut out = x.to_vec();
    for (dst, src) in out.chunks_exact_mut(channels).zip(x.chunks_exact(channels)) {
        for i in [0, 3] {
            dst[i] = c * src[i] - s * src[i + 1];
            dst[i + 1] = s * src[i] + c * src[i + 1];
        }
    }
    out
}

fn run(m: &mut MosaicModel, x: &[f32]) -> (Vec<f32>, Vec<f32>) {
    m.input_mut().expect("input").copy_from_slice(x);
    m.infer().expect("infer");
    (m.vel_l0().to_vec(), m.var_l0().to_vec())
}

#[test]
fn yaw_average_turns_with_the_input() {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let ch = bundle.imu_channels();
    let imu = fixture("imu_l0");
    for copies in [4usize, 8] {
        let mut m = model(&bundle, Some(YawAverage::new(ALL, copies).expect("setting")));
        let step = std::f64::consts::TAU / copies as f64;
        let (s, c) = (step.sin() as f32, step.cos() as f32);
        for i in 0..imu.shape[0].min(3) {
            let x = imu.row(i);
            let (v, q) = run(&mut m, x);
            assert_eq!(m.last_copies(), copies);
            let (vr, qr) = run(&mut m, &rotated(x, ch, step));
            // R_z(step) v, and (for a quarter turn) the x / y variances swapped.
            let want: Vec<f32> =
                v.chunks_exact(3).flat_map(|r| [c * r[0] - s * r[1], s * r[0] + c * r[1], r[2]]).collect();
            let d = max_scaled_diff(&vr, &want);
            assert!(d < 1e-4, "{copies} copies, window {i}: velocity of the turned window off by {d} of its scale");
            if copies == 4 {
                let swapped: Vec<f32> = q.chunks_exact(3).flat_map(|r| [r[1], r[0], r[2]]).collect();
                let d = max_scaled_diff(&qr, &swapped);
                assert!(d < 1e-4, "window {i}: variances of the quarter-turned window off by {d}");
            }
        }
    }
}

#[test]
fn yaw_average_keeps_the_single_run_state_and_follows_the_routing() {
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let imu = fixture("imu_l0");
    let mut plain = model(&bundle, None);
    let mut avg = model(&bundle, Some(YawAverage::new(ALL, 8).expect("setting")));
    let mut none = model(&bundle, Some(YawAverage::new([false; 4], 8).expect("setting")));
    let (mut row_p, mut row_a) = (vec![0f32; plain.cache_len()], vec![0f32; avg.cache_len()]);
    let mut changed = 0;
    for i in 0..imu.shape[0] {
        let x = imu.row(i);
        let (vp, qp) = run(&mut plain, x);
        let (va, qa) = run(&mut avg, x);
        assert_eq!((plain.last_copies(), avg.last_copies()), (1, 8));
        assert_eq!(avg.input_mut().expect("input"), x, "window {i}: the input is left as given");
        assert_eq!(avg.routing_weights(), plain.routing_weights(), "window {i}");
        assert_eq!(avg.router_logits(), plain.router_logits(), "window {i}");
        plain.write_cache_row(&mut row_p).expect("row");
        avg.write_cache_row(&mut row_a).expect("row");
        assert_eq!(row_a, row_p, "window {i}: encoder outputs are those of the window as given");
        assert!(va.iter().chain(&qa).all(|v| v.is_finite()) && qa.iter().all(|&v| v > 0.0));
        if max_abs_diff(&va, &vp) > 1e-3 {
            changed += 1;
        }
        // No averaged carrier: a single run, bit for bit.
        let (vn, qn) = run(&mut none, x);
        assert_eq!(none.last_copies(), 1);
        assert_eq!((vn, qn), (vp, qp), "window {i}");
    }
    assert!(changed > 0, "averaging changed no window's velocity");
    // Only the top-routed carrier decides.
    let x = imu.row(0);
    let top = {
        run(&mut plain, x);
        let w = plain.routing_weights();
        (0..4).fold(0, |b, k| if w[k] > w[b] { k } else { b })
    };
    let mut only_top = [false; 4];
    only_top[top] = true;
    avg.set_yaw_average(Some(YawAverage::new(only_top, 8).expect("setting"))).expect("yaw buffers");
    run(&mut avg, x);
    assert_eq!(avg.last_copies(), 8);
    let mut others = [true; 4];
    others[top] = false;
    avg.set_yaw_average(Some(YawAverage::new(others, 8).expect("setting"))).expect("yaw buffers");
    run(&mut avg, x);
    assert_eq!(avg.last_copies(), 1);
}

#[test]
fn yaw_average_settings_are_checked() {
    for bad in [0usize, 1, YawAverage::MAX_COPIES + 1] {
        let e = YawAverage::new(ALL, bad).expect_err("must be rejected").to_string();
        assert!(e.contains(&format!("got {bad}")), "{e}");
    }
    let spec = mosaic_runtime::bundle::YawAverageSpec { carriers: vec!["drone".into(), "cat".into()], copies: 8 };
    let e = YawAverage::from_spec(&spec).expect_err("unknown carrier").to_string();
    assert!(e.contains("unknown carrier `cat`"), "{e}");
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    assert!(YawAverage::of_bundle(&bundle).expect("setting").is_none(), "the shipped bundle runs windows as given");
}

#[test]
fn yaw_average_matches_the_python_runner_that_calibrates_with_it() {
    let out = std::env::temp_dir().join(format!("mosaic-yaw-{}", std::process::id()));
    run_python_reference("yaw_reference.py", &out, &["8"]);
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let imu = fixture("imu_l0");
    let (n, k) = (imu.shape[0], bundle.manifest.window * 3);
    let read = |name: &str| mosaic_runtime::bundle::read_f32_file(&out.join(name), Some(n * k)).expect(name);
    let (pv, ps) = (read("yaw_vel.f32"), read("yaw_var.f32"));
    let _ = std::fs::remove_dir_all(&out);
    let mut m = model(&bundle, Some(YawAverage::new(ALL, 8).expect("setting")));
    for i in 0..n {
        let (v, q) = run(&mut m, imu.row(i));
        let dv = max_scaled_diff(&v, &pv[i * k..(i + 1) * k]);
        let dq = max_scaled_diff(&q, &ps[i * k..(i + 1) * k]);
        assert!(dv <= 1e-5 && dq <= 1e-5, "window {i}: Rust vs Python yaw average differ by {dv} / {dq} of scale");
    }
}
