"""Fixed base pose (robust to jitter and outliers) and T_S0_C composition."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError
from softpipe.geometry import invert_transform, pose7_from_transform, transform_from_rt
from softpipe.groundtruth import groundtruth_camera_poses, static_base_pose

RNG = np.random.default_rng(7)
T_TRUE = transform_from_rt(Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix(), [0.5, 1.2, -0.3])


def jittered(n: int, sigma_t: float = 2e-4, sigma_r: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """n samples of T_TRUE with Gaussian jitter (m, rad), 120 Hz."""
    t = (np.arange(n) * 1e9 / 120).astype(np.int64)
    dR = Rotation.from_rotvec(RNG.normal(0, sigma_r, (n, 3))).as_matrix()
    T = np.repeat(T_TRUE[None], n, axis=0)
    T[:, :3, :3] = T_TRUE[:3, :3] @ dR
    T[:, :3, 3] += RNG.normal(0, sigma_t, (n, 3))
    return t, pose7_from_transform(T)


def test_static_pose_recovers_truth_despite_outliers_and_gaps() -> None:
    t, pose = jittered(600)
    valid = np.ones(600, dtype=bool)
    pose[100:110, :3] += [0.05, 0, 0]  # a marker swap: 5 cm jumps
    pose[200:205, 3:] = Rotation.from_euler("x", 0.5).as_quat()[[3, 0, 1, 2]]  # flipped body
    valid[300:320] = False
    pose[300:320] = np.nan
    T, stats = static_base_pose(t, pose, valid, t0_ns=int(t[0]), window_s=None)
    assert np.linalg.norm(T[:3, 3] - T_TRUE[:3, 3]) < 5e-5
    angle = Rotation.from_matrix(T[:3, :3].T @ T_TRUE[:3, :3]).magnitude()
    assert angle < 3e-4
    assert stats.samples == 580
    assert stats.inliers <= 580 - 15
    # reported spread: RMS of a 3-D Gaussian of sigma 0.2 mm is sqrt(3) * 0.2 mm
    assert stats.translation_rms_m == pytest.approx(np.sqrt(3) * 2e-4, rel=0.15)
    assert stats.rotation_rms_rad == pytest.approx(np.sqrt(3) * 1e-3, rel=0.15)
    assert stats.translation_max_m == pytest.approx(0.05, abs=2e-3)
    assert stats.rotation_max_rad > 0.4


def test_window_starts_at_t0() -> None:
    t, pose = jittered(600, 0, 0)
    pose[:300, 0] += 0.1  # the base moved before t0 (a calibration move); only samples from t0 count
    T, stats = static_base_pose(t, pose, np.ones(600, dtype=bool), t0_ns=int(t[300]), window_s=2.0)
    np.testing.assert_allclose(T, T_TRUE, atol=1e-9)
    assert stats.samples == 241  # t0 .. t0 + 2 s at 120 Hz
    assert stats.window_start_ns == t[300] and stats.window_end_ns == t[540]
    _, stats = static_base_pose(t, pose, np.ones(600, dtype=bool), t0_ns=int(t[300]), window_s=None)
    assert stats.samples == 300 and stats.translation_max_m == pytest.approx(0.0, abs=1e-12)
    assert stats.translation_rms_m == pytest.approx(0.0, abs=1e-12)


def test_static_pose_errors() -> None:
    t, pose = jittered(50)
    valid = np.ones(50, dtype=bool)
    with pytest.raises(ArgumentError, match=r"no valid sample within 0\.1 s after t0"):
        static_base_pose(t, pose, valid, t0_ns=10**10, window_s=0.1)
    with pytest.raises(ArgumentError, match="no valid sample within the recording after t0"):
        static_base_pose(t, pose, np.zeros(50, dtype=bool), t0_ns=0, window_s=None)
    with pytest.raises(ArgumentError, match=r"expected shapes \(50, 7\)"):
        static_base_pose(t, pose[:, :3], valid, t0_ns=0, window_s=None)
    with pytest.raises(ArgumentError, match="window_s: expected a positive"):
        static_base_pose(t, pose, valid, t0_ns=0, window_s=-1.0)


def test_camera_poses_composition_known_answer() -> None:
    T_W_S0 = T_TRUE
    R = Rotation.from_rotvec(RNG.normal(0, 0.5, (5, 3))).as_matrix()
    T_W_B = transform_from_rt(R, RNG.normal(0, 1, (5, 3)))
    T_B_C = transform_from_rt(Rotation.from_euler("z", 0.7).as_matrix(), [0.0, 0.01, 0.02])
    T_W_B[2] = np.nan
    out = groundtruth_camera_poses(T_W_S0, T_W_B, T_B_C)
    assert np.isnan(out[2]).all()
    for i in (0, 1, 3, 4):
        # the camera's origin in S0, computed by mapping points one frame at a time
        p_W = T_W_B[i] @ T_B_C @ np.array([0, 0, 0, 1.0])
        p_S0 = np.linalg.solve(T_W_S0, p_W)
        np.testing.assert_allclose(out[i][:, 3], p_S0, atol=1e-12)
        np.testing.assert_allclose(out[i][:3, :3], T_W_S0[:3, :3].T @ R[i] @ T_B_C[:3, :3], atol=1e-12)
    # identity body at the base: the camera sits at T_B_C in S0
    np.testing.assert_allclose(groundtruth_camera_poses(T_W_S0, T_W_S0[None], T_B_C)[0], T_B_C, atol=1e-12)
    np.testing.assert_allclose(invert_transform(T_W_S0) @ T_W_S0, np.eye(4), atol=1e-12)


def test_camera_poses_bad_inputs() -> None:
    with pytest.raises(ArgumentError, match=r"T_W_B: expected shape \(M, 4, 4\)"):
        groundtruth_camera_poses(np.eye(4), np.eye(4), np.eye(4))
    with pytest.raises(ArgumentError, match="T_W_S0"):
        groundtruth_camera_poses(2 * np.eye(4), np.eye(4)[None], np.eye(4))
