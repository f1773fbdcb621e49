"""SE(3) interpolation: known answers on constant-velocity motion, gaps, span limits, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError
from softpipe.interpolate import interpolate_poses

AXIS = np.array([1.0, 2.0, 2.0]) / 3.0
OMEGA = 1.3  # rad/s about AXIS
VEL = np.array([0.1, -0.05, 0.02])  # m/s


def truth(t_ns: np.ndarray) -> np.ndarray:
    """Constant screw motion: slerp + linear translation reproduce it exactly between samples."""
    t = t_ns * 1e-9
    q = Rotation.from_rotvec(np.outer(t, AXIS) * OMEGA).as_quat()[:, [3, 0, 1, 2]]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return np.hstack([np.outer(t, VEL) + np.array([0.3, 0.1, 1.0]), q])


def samples(n: int = 121, rate_hz: float = 120.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64) + 5_000_000_000
    pose = truth(t)
    # Flip every other quaternion's sign: the same rotation, and interpolation must not care.
    pose[1::2, 3:] *= -1
    return t, pose, np.ones(n, dtype=bool)


def test_constant_motion_known_answer() -> None:
    t, pose, valid = samples()
    tq = np.linspace(t[0], t[-1], 257).astype(np.int64)
    out, ok = interpolate_poses(t, pose, valid, tq, max_gap_s=0.05)
    assert ok.all()
    np.testing.assert_allclose(out, truth(tq), atol=1e-9)
    assert np.all(out[:, 3] >= 0)


def test_exact_sample_times_return_the_samples() -> None:
    t, pose, valid = samples()
    out, ok = interpolate_poses(t, pose, valid, t[[0, 7, -1]], max_gap_s=0.05)
    assert ok.all()
    np.testing.assert_allclose(out, truth(t[[0, 7, -1]]), atol=1e-12)


def test_outside_span_is_invalid_never_extrapolated() -> None:
    t, pose, valid = samples()
    tq = np.array([t[0] - 1, t[-1] + 1, t[0] - 10**9], dtype=np.int64)
    out, ok = interpolate_poses(t, pose, valid, tq, max_gap_s=10.0)
    assert not ok.any()
    assert np.isnan(out).all()


def test_gaps_longer_than_max_are_invalid() -> None:
    t, pose, valid = samples()
    valid[40:52] = False  # a 13-sample gap: 108 ms between valid neighbours 39 and 52
    pose[40:52] = np.nan
    valid[80] = False  # one missing sample: 16.7 ms
    tq = np.array([(t[45] + t[46]) // 2, t[80], (t[79] + t[80]) // 2, t[39], t[52]], dtype=np.int64)
    out, ok = interpolate_poses(t, pose, valid, tq, max_gap_s=0.05)
    assert ok.tolist() == [False, True, True, True, True]
    np.testing.assert_allclose(out[1:], truth(tq[1:]), atol=1e-9)
    # with a longer allowance the big gap is bridged, exactly for constant motion
    out2, ok2 = interpolate_poses(t, pose, valid, tq, max_gap_s=0.2)
    assert ok2.all()
    np.testing.assert_allclose(out2, truth(tq), atol=1e-9)


def test_invalid_leading_samples_shrink_the_span() -> None:
    t, pose, valid = samples()
    valid[:10] = False
    _, ok = interpolate_poses(t, pose, valid, t[[5, 10]], max_gap_s=1.0)
    assert ok.tolist() == [False, True]


def test_no_valid_samples_gives_all_invalid() -> None:
    t, pose, _ = samples(5)
    out, ok = interpolate_poses(t, pose, np.zeros(5, dtype=bool), t, max_gap_s=1.0)
    assert not ok.any() and np.isnan(out).all()


def test_single_valid_sample_only_matches_itself() -> None:
    t, pose, valid = samples(5)
    valid[:] = False
    valid[2] = True
    _, ok = interpolate_poses(t, pose, valid, t, max_gap_s=1.0)
    assert ok.tolist() == [False, False, True, False, False]


def test_bad_inputs() -> None:
    t, pose, valid = samples(10)
    with pytest.raises(ArgumentError, match=r"pose_src: expected shape \(10, 7\)"):
        interpolate_poses(t, pose[:, :6], valid, t, 0.1)
    with pytest.raises(ArgumentError, match=r"valid: expected a bool array of shape \(10,\)"):
        interpolate_poses(t, pose, valid.astype(int), t, 0.1)
    with pytest.raises(ArgumentError, match="t_src_ns: expected strictly increasing"):
        interpolate_poses(t[::-1], pose, valid, t, 0.1)
    with pytest.raises(ArgumentError, match="t_query_ns: expected integer nanoseconds"):
        interpolate_poses(t, pose, valid, t * 1e-9, 0.1)
    with pytest.raises(ArgumentError, match="t_src_ns: expected a 1-D array"):
        interpolate_poses(t[:, None], pose, valid, t, 0.1)
    with pytest.raises(ArgumentError, match="max_gap_s: expected a positive"):
        interpolate_poses(t, pose, valid, t, 0.0)
    bad = pose.copy()
    bad[3, 3:] = [2.0, 0, 0, 0]
    with pytest.raises(ArgumentError, match=r"pose_src\[3\]: quaternion norm 2"):
        interpolate_poses(t, bad, valid, t, 0.1)
