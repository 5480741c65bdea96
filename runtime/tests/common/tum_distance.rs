//! Distances between two trajectories given as `mosaic replay`'s TUM lines
//! (`t x y z qx qy qz qw`), for tests that compare a run with another one pose by pose (the
//! inference worker against the inline pipeline, serve against replay, the C interface's thread
//! against its inline run). Included with `#[path]` by the crates that use it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, dead_code)]

/// The position distances (m) between `a` and `b` pose by pose, asserting that they have the same
/// poses at the same times: (median, last, max).
pub fn position_distances(a: &[String], b: &[String]) -> (f64, f64, f64) {
    assert_eq!(a.len(), b.len(), "pose count");
    assert!(!a.is_empty(), "no poses");
    let pos = |row: &str| -> (String, [f64; 3]) {
        let f: Vec<&str> = row.split(' ').collect();
        (f[0].to_string(), [f[1].parse().unwrap(), f[2].parse().unwrap(), f[3].parse().unwrap()])
    };
    let mut d: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            let ((tx, px), (ty, py)) = (pos(x), pos(y));
            assert_eq!(tx, ty, "pose times");
            (0..3).map(|i| (px[i] - py[i]).powi(2)).sum::<f64>().sqrt()
        })
        .collect();
    let last = *d.last().unwrap();
    d.sort_by(f64::total_cmp);
    (d[d.len() / 2], last, d[d.len() - 1])
}
