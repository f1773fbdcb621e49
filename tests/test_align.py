"""SLAM-to-S0 alignment and scale recovery on synthetic PCC trajectories in a random SLAM frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, SlamError
from softpipe.geometry import transform_from_rt
from softpipe.kinematics import Camera, Robot, Segment, camera_poses
from softpipe.projection import project
from softpipe.slam.align import initial_camera_pose, scale_from_baseline, scale_from_kinematics, slam_to_s0


def mount(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return transform_from_rt(Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix(), rng.normal(0, 0.01, 3))


def robot_1(extensible: bool = True) -> Robot:
    return Robot((Segment("s", 0.11, 0.021, extensible),), (Camera("tip", 0, 0.11, mount(1)),))


def robot_3() -> Robot:
    segs = (Segment("a", 0.11, 0.021), Segment("b", 0.13, 0.019), Segment("c", 0.10, 0.017))
    cams = (Camera("ca", 0, 0.07, mount(2)), Camera("cb", 1, 0.13, mount(3)), Camera("cc", 2, 0.10, mount(4)))
    return Robot(segs, cams)


def trajectory(robot: Robot, n: int) -> np.ndarray:
    """q (n, nS, 3) starting straight at frame 0: sinusoidal bends and elongation."""
    k = np.arange(n) / n
    q = np.zeros((n, robot.n_segments, 3))
    for i, seg in enumerate(robot.segments):
        q[:, i, 0] = 1.0 * seg.delta_radius_m * np.sin(2 * math.pi * (1 + i) * k)
        q[:, i, 1] = 0.7 * seg.delta_radius_m * np.sin(2 * math.pi * (0.5 + i) * k)
        if seg.extensible:
            q[:, i, 2] = 0.08 * seg.length_m * np.sin(math.pi * k) ** 2
    return q


def random_slam_frame(T_S0_C: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """The poses seen by monocular SLAM: an arbitrary world frame, translations divided by ``scale``."""
    rng = np.random.default_rng(seed)
    W = transform_from_rt(Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 2, 3))
    out = W @ T_S0_C
    out[..., :3, 3] /= scale
    return out


def add_noise(T: np.ndarray, sigma_t: float, sigma_r: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T.copy()
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, sigma_r, (len(T), 3))).as_matrix() @ T[:, :3, :3]
    out[:, :3, 3] += rng.normal(0, sigma_t, (len(T), 3))
    return out


def test_initial_camera_pose_is_the_straight_robot() -> None:
    robot = robot_3()
    for k, z in enumerate((0.07, 0.11 + 0.13, 0.11 + 0.13 + 0.10)):
        expected = transform_from_rt(np.eye(3), [0.0, 0.0, z]) @ robot.cameras[k].T_mount
        np.testing.assert_allclose(initial_camera_pose(robot, k), expected, atol=1e-15)


def test_slam_to_s0_recovers_the_poses_in_s0() -> None:
    robot = robot_1()
    q = trajectory(robot, 50)
    T_S0_C = camera_poses(q, robot)[:, 0]
    T_slam = random_slam_frame(T_S0_C, 0.05, seed=3)
    T_slam[[7, 20]] = np.nan
    for t0 in (0, 12):
        out = slam_to_s0(T_slam, T_S0_C[t0], 0.05, t0)
        np.testing.assert_array_equal(out[t0], T_S0_C[t0])
        good = np.isfinite(T_slam).all(axis=(1, 2))
        np.testing.assert_allclose(out[good], T_S0_C[good], atol=1e-13)
        assert np.isnan(out[[7, 20]]).all()


def test_slam_to_s0_with_the_wrong_scale_is_off_by_that_factor() -> None:
    robot = robot_1()
    T_S0_C = camera_poses(trajectory(robot, 20), robot)[:, 0]
    T_slam = random_slam_frame(T_S0_C, 1.0, seed=4)
    out = slam_to_s0(T_slam, T_S0_C[0], 2.0, 0)
    # Displacements from the anchor double; rotations are untouched by the scale.
    np.testing.assert_allclose(
        out[:, :3, 3] - out[0, :3, 3], 2 * (T_S0_C[:, :3, 3] - T_S0_C[0, :3, 3]), atol=1e-13
    )
    np.testing.assert_allclose(out[:, :3, :3], T_S0_C[:, :3, :3], atol=1e-13)


def lateral_move(n: int, baseline: float) -> np.ndarray:
    """Camera poses in S0 of a hand-made calibration move: pure translation along x by ``baseline``."""
    T = np.broadcast_to(initial_camera_pose(robot_1(), 0), (n, 4, 4)).copy()
    T[:, 0, 3] += np.linspace(0.0, baseline, n)
    return T


def test_scale_from_baseline_exact() -> None:
    T_slam = random_slam_frame(lateral_move(90, 0.05), 0.02, seed=5)
    scale, diag = scale_from_baseline(T_slam, 0, 89, 0.05, window=1)
    assert scale == pytest.approx(0.02, rel=1e-12)
    assert diag["straightness"] == pytest.approx(1.0, abs=1e-12)
    assert diag["rotation_change_rad"] < 1e-7
    assert diag["tracked_frames"] == 90 and diag["start_frames"] == [0] and diag["end_frames"] == [89]


def test_scale_from_baseline_is_robust_to_a_bad_end_pose_and_gaps() -> None:
    T = lateral_move(90, 0.05)
    T_slam = random_slam_frame(T, 0.02, seed=6)
    # Five frames at each end hold still (the move starts and ends at rest), one of them is wild.
    T_slam[:5] = T_slam[0]
    T_slam[-5:] = T_slam[-1]
    T_slam[1, :3, 3] += 3.0
    T_slam[[40, 41]] = np.nan
    scale, diag = scale_from_baseline(T_slam, 0, 89, 0.05, window=5)
    assert scale == pytest.approx(0.02, rel=1e-12)
    assert diag["tracked_frames"] == 88
    # Taking the ends literally would be off by the outlier.
    naive, _ = scale_from_baseline(T_slam, 1, 89, 0.05, window=1)
    assert abs(naive / 0.02 - 1) > 0.1


def test_scale_from_baseline_outlier_inside_a_moving_end() -> None:
    # No rest at the ends: the window moves, and one of its poses is wild.
    T_slam = random_slam_frame(lateral_move(90, 0.05), 0.02, seed=13)
    T_slam[87, :3, 3] += 2.0
    scale, diag = scale_from_baseline(T_slam, 0, 89, 0.05, window=6)
    assert scale == pytest.approx(0.02, rel=1e-9)
    assert diag["end_frames"] == [84, 85, 86, 87, 88, 89]


def test_scale_from_baseline_with_noise() -> None:
    T_slam = random_slam_frame(lateral_move(90, 0.05), 0.02, seed=7)
    T_slam = add_noise(T_slam, 0.01, 0.0, seed=8)  # 0.2 mm in metres, on a 50 mm move
    scale, _ = scale_from_baseline(T_slam, 0, 89, 0.05)
    assert scale == pytest.approx(0.02, rel=0.02)


def test_scale_from_kinematics_noise_free() -> None:
    robot = robot_1()
    T_S0_C = camera_poses(trajectory(robot, 120), robot)[:, 0]
    for true_scale, seed in ((0.037, 1), (4.2, 2)):
        T_slam = random_slam_frame(T_S0_C, true_scale, seed=seed)
        scale, diag = scale_from_kinematics(T_slam, robot, 0, 0)
        assert scale == pytest.approx(true_scale, rel=1e-6)
        assert diag["cost_mean"] < 1e-6 and not diag["at_bound"] and diag["converged_fraction"] == 1.0


def test_scale_from_kinematics_inextensible_with_calibration_frames_before_t0() -> None:
    robot = robot_1(extensible=False)
    q = trajectory(robot, 100)
    T_S0_C = camera_poses(q, robot)[:, 0]
    # Ten frames of a calibration move (not PCC: the base moves) precede t0 and must be ignored.
    calib = lateral_move(10, 0.05)
    calib[:, 0, 3] -= 0.05
    T_slam = random_slam_frame(np.concatenate([calib, T_S0_C]), 0.3, seed=9)
    scale, diag = scale_from_kinematics(T_slam, robot, 0, 10)
    assert scale == pytest.approx(0.3, rel=1e-6)
    assert diag["frames_used"] == 100


def test_scale_from_kinematics_with_noise() -> None:
    robot = robot_1()
    true_scale = 0.05
    T_S0_C = camera_poses(trajectory(robot, 150), robot)[:, 0]
    T_slam = random_slam_frame(T_S0_C, true_scale, seed=10)
    # SLAM-like noise: 1 mm (in SLAM units) and 0.01 rad; the t0 pose stays exact (it is the anchor).
    noisy = add_noise(T_slam, 1e-3 / true_scale, 1e-2, seed=11)
    noisy[0] = T_slam[0]
    scale, _ = scale_from_kinematics(noisy, robot, 0, 0)
    assert scale == pytest.approx(true_scale, rel=0.03)


def test_scale_from_kinematics_for_a_distal_camera() -> None:
    robot = robot_3()
    q = trajectory(robot, 80)
    T_S0_C = camera_poses(q, robot)
    T_slam = random_slam_frame(T_S0_C[:, 2], 0.8, seed=12)
    scale, _ = scale_from_kinematics(T_slam, robot, 2, 0, q_proximal=q[:, :2])
    assert scale == pytest.approx(0.8, rel=1e-6)
    # The whole chain then projects back to the truth.
    T_s0 = T_S0_C.copy()
    T_s0[:, 2] = slam_to_s0(T_slam, initial_camera_pose(robot, 2), scale, 0)
    np.testing.assert_allclose(project(T_s0, robot).q, q, atol=1e-6)


# --- bad input -------------------------------------------------------------------------------


def test_slam_to_s0_bad_input() -> None:
    T = np.broadcast_to(np.eye(4), (5, 4, 4)).copy()
    with pytest.raises(ArgumentError, match=r"T_slam_C: expected shape \(N, 4, 4\), found \(5, 4\)"):
        slam_to_s0(np.zeros((5, 4)), np.eye(4), 1.0, 0)
    with pytest.raises(ArgumentError, match="scale: expected a finite number > 0, found -1"):
        slam_to_s0(T, np.eye(4), -1.0, 0)
    with pytest.raises(ArgumentError, match="t0_index: found 5, expected 0 <= t0_index < 5"):
        slam_to_s0(T, np.eye(4), 1.0, 5)
    T[2] = np.nan
    with pytest.raises(ArgumentError, match="t0_index: frame 2 of T_slam_C is untracked"):
        slam_to_s0(T, np.eye(4), 1.0, 2)
    with pytest.raises(ArgumentError, match=r"T_S0_C0 \(rotation block\): not a rotation"):
        slam_to_s0(T, 2 * np.eye(4), 1.0, 0)
    T[2] = np.inf
    with pytest.raises(ArgumentError, match="T_slam_C: found inf values"):
        slam_to_s0(T, np.eye(4), 1.0, 0)


def test_scale_from_baseline_bad_input() -> None:
    T = random_slam_frame(lateral_move(10, 0.05), 1.0, seed=1)
    with pytest.raises(ArgumentError, match="last_frame: found 3, expected > first_frame = 3"):
        scale_from_baseline(T, 3, 3, 0.05)
    with pytest.raises(ArgumentError, match="baseline_m: expected a finite number > 0"):
        scale_from_baseline(T, 0, 9, 0.0)
    with pytest.raises(ArgumentError, match="window: expected an int >= 1"):
        scale_from_baseline(T, 0, 9, 0.05, window=0)
    with pytest.raises(ArgumentError, match="first_frame: found -1"):
        scale_from_baseline(T, -1, 9, 0.05)
    still = np.broadcast_to(T[0], (10, 4, 4)).copy()
    with pytest.raises(SlamError, match=r"calibration move frames 0\.\.9: the SLAM camera did not move"):
        scale_from_baseline(still, 0, 9, 0.05)
    lost = T.copy()
    lost[1:] = np.nan
    with pytest.raises(SlamError, match=r"calibration move frames 0\.\.9: 1 tracked frame\(s\)"):
        scale_from_baseline(lost, 0, 9, 0.05)


def test_scale_from_kinematics_bad_input() -> None:
    robot = robot_3()
    T = np.broadcast_to(np.eye(4), (6, 4, 4)).copy()
    with pytest.raises(ArgumentError, match="q_proximal: camera 'cb' rides on segment 1"):
        scale_from_kinematics(T, robot, 1, 0)
    with pytest.raises(ArgumentError, match=r"q_proximal: expected shape \(6, 1, 3\), found \(6, 2, 3\)"):
        scale_from_kinematics(T, robot, 1, 0, q_proximal=np.zeros((6, 2, 3)))
    with pytest.raises(ArgumentError, match="scale_bounds: expected 0 < low < high"):
        scale_from_kinematics(T, robot, 0, 0, scale_bounds=(1.0, 0.5))
    with pytest.raises(ArgumentError, match="grid_points: expected an int >= 3"):
        scale_from_kinematics(T, robot, 0, 0, grid_points=2)
    with pytest.raises(ArgumentError, match="camera_index: found 3, expected 0 <= camera_index < 3"):
        scale_from_kinematics(T, robot, 3, 0)
    T[0] = np.nan
    with pytest.raises(ArgumentError, match="t0_index: frame 0 of T_slam_C is untracked"):
        scale_from_kinematics(T, robot, 0, 0)
    with pytest.raises(SlamError, match="camera 'cb': no usable frame from t0 = 1 on"):
        scale_from_kinematics(
            np.broadcast_to(np.eye(4), (6, 4, 4)), robot, 1, 1, q_proximal=np.full((6, 1, 3), np.nan)
        )
