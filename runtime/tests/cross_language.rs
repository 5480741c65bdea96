//! The same graphs run from Rust and from Python onnxruntime on the same input agree to 1e-6.
//! (Python side: `tests/python/ort_reference.py`, run with the project's `.venv`.)

mod common;

use common::*;
use mosaic_runtime::bundle::{read_f32_file, Bundle};
use mosaic_runtime::model::{ModelOptions, MosaicModel};

#[test]
fn cross_language_rust_and_python_onnxruntime_agree() {
    let out = std::env::temp_dir().join(format!("mosaic-xlang-{}", std::process::id()));
    run_python_reference("ort_reference.py", &out, &[]);

    let rt = runtime(1);
    let bundle = Bundle::load(bundle_dir()).expect("bundle");
    let imu = fixture("imu_l0");
    let n = imu.shape[0];
    let t = bundle.manifest.window;
    let read = |name: &str, per: usize| read_f32_file(&out.join(format!("{name}.f32")), Some(n * per)).expect(name);
    let c = &bundle.manifest.cache;
    let nf = c.feat[0] * c.feat[1];
    let (feat, logits) = (read("enc_feat", nf), read("enc_logits", 4));
    let (bv, bs, av, as_) =
        (read("base_vel", t * 3), read("base_var", t * 3), read("adapted_vel", t * 3), read("adapted_var", t * 3));
    let mut base = MosaicModel::new(&rt, &bundle, ModelOptions::default()).expect("base");
    let mut ad = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None }).expect("adapted");
    let mut row = vec![0f32; base.cache_len()];
    let k = t * 3;
    let (mut worst_graph, mut worst_composed) = (0f32, 0f32);
    for i in 0..n {
        for m in [&mut base, &mut ad] {
            m.input_mut().expect("input").copy_from_slice(imu.row(i));
            m.infer().expect("infer");
        }
        // One graph (the encoder), same input, two languages.
        base.write_cache_row(&mut row).expect("cache row");
        worst_graph = worst_graph.max(max_abs_diff(&row[..nf], &feat[i * nf..(i + 1) * nf]));
        worst_graph = worst_graph.max(max_abs_diff(&base.router_logits(), &logits[i * 4..(i + 1) * 4]));
        // The composed model: softmax/gate/softplus in Rust vs numpy; relative to the output scale.
        for (got, want) in [(base.vel_l0(), &bv), (base.var_l0(), &bs), (ad.vel_l0(), &av), (ad.var_l0(), &as_)] {
            let w = &want[i * k..(i + 1) * k];
            let scale = w.iter().fold(1f32, |a, v| a.max(v.abs()));
            worst_composed = worst_composed.max(max_abs_diff(got, w) / scale);
        }
    }
    let _ = std::fs::remove_dir_all(&out);
    assert!(worst_graph <= 1e-6, "encoder graph, Rust vs Python onnxruntime: max abs difference {worst_graph}");
    // The composition (softmax, gate, softplus) is float32 arithmetic written twice (Rust, numpy):
    // rounding of the routing weights propagates through the head to ~1e-6 of the output scale.
    assert!(
        worst_composed <= 1e-5,
        "composed model, Rust vs Python: max difference relative to output scale {worst_composed}"
    );
    eprintln!("encoder max abs diff {worst_graph:e}; composed relative diff {worst_composed:e}");
}
