"""Cross-checks mosaic's ATE with evo's APE.

usage: evo_ape_check.py <sequence dir> <replay out dir>
Reads the estimate (trajectory.tum) and the ground truth (gt.csv), applies the documented start
alignment (rotation about z by the yaw difference at the first estimate sample, translation onto
ground truth's first position), and prints evo's APE translation RMSE (no further alignment) on
its last line. Before it, `tilt_rms_deg X` and `heading_rms_deg Y`: the attitude errors as the
README defines them, computed here from scipy's rotation matrices, independently of the runtime's
quaternion code.
"""

import pathlib
import sys

import numpy as np
from evo.core import metrics
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation


def yaw(qw, qx, qy, qz):
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def attitude_rms_deg(q_est_wxyz: np.ndarray, q_gt_wxyz: np.ndarray) -> tuple[float, float]:
    """Tilt RMS: angle between R_est^T z and R_gt^T z. Heading RMS: the rotation about z of
    E = R_gt R_est^T, from E's own axis-angle (the twist of a rotation matrix E about z is
    atan2(E10 - E01, E00 + E11)), relative to the first sample."""
    r_est, r_gt = (Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix() for q in (q_est_wxyz, q_gt_wxyz))
    a, b = r_est[:, 2, :], r_gt[:, 2, :]  # row 2 of R is R^T z
    tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ni,ni->n", a, b)))
    e = r_gt @ np.transpose(r_est, (0, 2, 1))
    twist = np.arctan2(e[:, 1, 0] - e[:, 0, 1], e[:, 0, 0] + e[:, 1, 1])
    head = np.degrees(np.angle(np.exp(1j * (twist - twist[0]))))
    return float(np.sqrt(np.mean(tilt ** 2))), float(np.sqrt(np.mean(head ** 2)))


def main() -> None:
    seq, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    est = np.loadtxt(out / "trajectory.tum", comments="#")
    gt = np.genfromtxt(seq / "gt.csv", delimiter=",", names=True, dtype=None)
    t_gt = np.array([int(x) for x in np.loadtxt(seq / "gt.csv", delimiter=",", skiprows=1, usecols=0, dtype=np.int64)])
    t_est = np.round(est[:, 0] * 1e9).astype(np.int64)
    idx = np.searchsorted(t_gt, t_est)
    idx = np.clip(idx, 0, len(t_gt) - 1)
    # nearest timestamp (estimate times are the IMU times, printed with ns resolution)
    prev = np.clip(idx - 1, 0, len(t_gt) - 1)
    idx = np.where(np.abs(t_gt[prev] - t_est) < np.abs(t_gt[idx] - t_est), prev, idx)
    g = gt[idx]
    p_gt = np.stack([g["p_x_m"], g["p_y_m"], g["p_z_m"]], axis=1)
    q_gt = np.stack([g["q_w"], g["q_x"], g["q_y"], g["q_z"]], axis=1)
    p_est = est[:, 1:4]
    q_est_wxyz = np.stack([est[:, 7], est[:, 4], est[:, 5], est[:, 6]], axis=1)
    dyaw = yaw(*q_gt[0]) - yaw(*q_est_wxyz[0])
    c, s = np.cos(dyaw), np.sin(dyaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    p_al = (p_est - p_est[0]) @ rz.T + p_gt[0]
    traj_est = PoseTrajectory3D(positions_xyz=p_al, orientations_quat_wxyz=q_est_wxyz, timestamps=est[:, 0])
    traj_gt = PoseTrajectory3D(positions_xyz=p_gt, orientations_quat_wxyz=q_gt, timestamps=est[:, 0])
    # The start alignment rotates the estimate's attitude about z as well (heading is relative to the
    # first sample, so it is unaffected either way; tilt is invariant to it).
    tilt, heading = attitude_rms_deg(q_est_wxyz, q_gt)
    print(f"tilt_rms_deg {tilt}")
    print(f"heading_rms_deg {heading}")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_gt, traj_est))
    print(ape.get_statistic(metrics.StatisticsType.rmse))


if __name__ == "__main__":
    main()
