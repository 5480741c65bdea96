//! How far consecutive poses step in the world frame and in the odometry frame, for the tests of
//! the odometry frame (the runtime's and the C interface's).

use nalgebra::Vector3;

/// Per pose: its world-frame position (m), its odometry-frame position (m) and its speed (m/s).
pub type OdomPoint = (Vector3<f64>, Vector3<f64>, f64);

/// The largest step between consecutive poses of the world-frame and of the odometry-frame
/// position, m, and the largest odometry step beyond what the sample's own motion explains (the
/// faster of the two poses' speeds times `dt_s`, and 1 mm for the acceleration over it; negative
/// when every step is within that).
pub fn largest_steps(points: &[OdomPoint], dt_s: f64) -> (f64, f64, f64) {
    let (mut world, mut odom, mut unexplained) = (0.0f64, 0.0f64, f64::NEG_INFINITY);
    for w in points.windows(2) {
        let ((a_w, a_o, a_speed), (b_w, b_o, b_speed)) = (w[0], w[1]);
        world = world.max((b_w - a_w).norm());
        let step = (b_o - a_o).norm();
        odom = odom.max(step);
        unexplained = unexplained.max(step - (a_speed.max(b_speed) * dt_s + 1e-3));
    }
    (world, odom, unexplained)
}
