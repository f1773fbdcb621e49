"""Clock offset from rotation rates: recovered within 5 ms on simulated 30 fps / 120 Hz signals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError, SyncError
from softpipe.timesync import estimate_offset, rotation_rate_from_poses


def orientation(t_s: np.ndarray, seed: int) -> np.ndarray:
    """A smooth, non-periodic bending motion: rotation vector from a few random sinusoids (rad)."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.1, 0.9, (3, 4))
    a = rng.uniform(0.05, 0.25, (3, 4))
    ph = rng.uniform(0, 2 * np.pi, (3, 4))
    rv = np.stack([(a[k] * np.sin(2 * np.pi * f[k] * t_s[:, None] + ph[k])).sum(axis=1) for k in range(3)], 1)
    return Rotation.from_rotvec(rv).as_matrix()


def simulate(offset_s: float, seed: int, noise: float = 0.02, duration_s: float = 20.0):
    """Camera at 30 fps on its own clock, mocap at 120 Hz; t_mocap = t_camera + offset_s."""
    rng = np.random.default_rng(seed + 100)
    t_ref = (np.arange(int(duration_s * 120) + 240) * 1e9 / 120).astype(np.int64) - 10**9  # -1 s .. +1 s
    t_cam_true = (np.arange(int(duration_s * 30)) * 1e9 / 30).astype(np.int64)
    t_cam_true += rng.integers(-500_000, 500_000, t_cam_true.size)  # 0.5 ms timestamp jitter
    t_cam = t_cam_true - round(offset_s * 1e9) + 7_000_000_000_000  # the Pi clock is far from Motive's
    _, rate_ref = rotation_rate_from_poses(t_ref, orientation(t_ref * 1e-9, seed))
    # the camera sees the orientation at its frames' true (mocap-clock) instants
    tm_cam, rate_cam = rotation_rate_from_poses(t_cam, orientation(t_cam_true * 1e-9, seed))
    rate_cam = rate_cam + rng.normal(0, noise, rate_cam.size)
    rate_cam[50:53] = np.nan  # a few frames where image motion failed
    tm_ref = t_ref[:-1] + np.diff(t_ref) // 2
    return tm_cam, rate_cam, tm_ref, rate_ref


def test_rotation_rate_known_answer() -> None:
    t = (np.arange(50) * 1e9 / 100).astype(np.int64)
    R = Rotation.from_rotvec(np.outer(t * 1e-9, [0, 0, 2.0])).as_matrix()  # 2 rad/s about z
    tm, rate = rotation_rate_from_poses(t, R)
    np.testing.assert_allclose(rate, 2.0, rtol=1e-9)
    assert tm[0] == 5_000_000
    R[10] = np.nan
    _, rate = rotation_rate_from_poses(t, R)
    assert np.isnan(rate[[9, 10]]).all() and np.isfinite(rate[11])


@pytest.mark.parametrize(("offset_s", "seed"), [(0.3217, 1), (-1.4081, 2), (6.9993e3, 3), (0.0, 4)])
def test_recovers_offset_within_5ms(offset_s: float, seed: int) -> None:
    tc, xc, tr, xr = simulate(offset_s, seed)
    # the camera clock reads ~7000 s: centre the search on aligning the recordings' starts
    center = (tr[0] - tc[0]) * 1e-9
    res = estimate_offset(tc, xc, tr, xr, max_offset_s=8.0, center_s=center)
    true = offset_s - 7000.0
    assert abs(res.offset_s - true) <= 0.005, (res.offset_s, true)
    assert res.confidence > 0.1
    assert res.peak_correlation > 0.9
    assert res.lags_s.shape == res.correlation.shape
    assert abs(res.lags_s[np.argmax(res.correlation)] - true) < 0.01


def test_unbounded_search_finds_offset() -> None:
    tc, xc, tr, xr = simulate(0.75, 5)
    res = estimate_offset(tc, xc, tr, xr)
    assert abs(res.offset_s - (0.75 - 7000.0)) <= 0.005


def test_too_little_rotation_is_refused() -> None:
    tc, xc, tr, xr = simulate(0.2, 6)
    with pytest.raises(
        SyncError, match=r"camera rotation rate varies by .* set sync\.offset_s in trial\.yaml"
    ):
        estimate_offset(tc, xc * 0.0 + 0.01, tr, xr)


def test_uncorrelated_signals_are_refused() -> None:
    tc, xc, _, _ = simulate(0.2, 7)
    _, _, tr, xr = simulate(0.2, 8)  # a different motion
    rng = np.random.default_rng(0)
    with pytest.raises(SyncError, match=r"set sync\.offset_s"):
        estimate_offset(tc, rng.permutation(xc), tr, xr, max_offset_s=10.0, center_s=(tr[0] - tc[0]) * 1e-9)


def test_periodic_motion_is_ambiguous() -> None:
    t_ref = (np.arange(2400) * 1e9 / 120).astype(np.int64)
    rate = lambda t: 1.0 + np.sin(2 * np.pi * 0.5 * t * 1e-9)  # noqa: E731 - period 2 s
    t_cam = t_ref[::4]
    with pytest.raises(SyncError, match="ambiguous offset"):
        estimate_offset(t_cam, rate(t_cam + 3 * 10**8), t_ref, rate(t_ref), max_offset_s=3.0)


def test_no_overlap_is_refused() -> None:
    tc, xc, tr, xr = simulate(0.2, 9)
    with pytest.raises(SyncError, match="do not overlap"):
        estimate_offset(tc, xc, tr, xr, max_offset_s=1.0, center_s=0.0)


def test_bad_arguments() -> None:
    tc, xc, tr, xr = simulate(0.2, 10, duration_s=2.0)
    with pytest.raises(ArgumentError, match="rate_cam / rate_ref: expected shapes"):
        estimate_offset(tc, xc[:-1], tr, xr)
    with pytest.raises(ArgumentError, match="t_cam_ns: expected at least 3 strictly increasing"):
        estimate_offset(tc[::-1], xc, tr, xr)
    with pytest.raises(ArgumentError, match="grid_s: expected a positive"):
        estimate_offset(tc, xc, tr, xr, grid_s=0.0)
    with pytest.raises(ArgumentError, match="max_offset_s: expected a non-negative"):
        estimate_offset(tc, xc, tr, xr, max_offset_s=-1.0)
    with pytest.raises(ArgumentError, match=r"R: expected shape \(3, 3, 3\)"):
        rotation_rate_from_poses(tc[:3], np.eye(3)[None])


# ----------------------------------------------------------------------------- visual rate


def rotating_view(n: int, w: int = 320, h: int = 240, f: float = 260.0, seed: int = 0):
    """Frames of a textured far scene seen by a camera that only rotates: H_i = K R_i^T K_big^-1."""
    import cv2

    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 256, (3 * h, 3 * w)).astype(np.uint8), (0, 0), 2.0)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    K_big = np.array([[f, 0, 1.5 * w], [0, f, 1.5 * h], [0, 0, 1.0]])
    t = (np.arange(n) * 1e9 / 30).astype(np.int64)
    rv = np.stack(
        [
            0.1 * np.sin(2 * np.pi * 0.7 * t * 1e-9),
            0.08 * np.sin(2 * np.pi * 0.4 * t * 1e-9 + 1),
            0.05 * t * 1e-9,
        ],
        axis=1,
    )
    R = Rotation.from_rotvec(rv).as_matrix()  # R_W_Ci
    frames = [cv2.warpPerspective(big, K @ Ri.T @ np.linalg.inv(K_big), (w, h)) for Ri in R]
    return frames, t, K, R


def test_visual_rate_known_answer() -> None:
    from softpipe.visual_rate import rotation_rate_from_frames

    frames, t, K, R = rotating_view(12)
    tm, rate = rotation_rate_from_frames(frames, t, K, np.zeros(5))
    _, truth = rotation_rate_from_poses(t, R)
    assert tm.tolist() == (t[:-1] + np.diff(t) // 2).tolist()
    assert np.all(np.isfinite(rate))
    np.testing.assert_allclose(rate, truth, atol=0.03)  # rad/s, ~1e-3 rad per frame
    assert truth.max() > 0.4


def test_visual_rate_downscales_and_flags_blank_frames() -> None:
    from softpipe.visual_rate import rotation_rate_from_frames

    frames, t, K, R = rotating_view(6, w=640, h=480, f=520.0)
    frames[3] = np.zeros_like(frames[3])  # nothing to track
    _, rate = rotation_rate_from_frames(frames, t, K, np.zeros(4), max_width=320)
    _, truth = rotation_rate_from_poses(t, R)
    assert np.isnan(rate[[2, 3]]).all()
    np.testing.assert_allclose(rate[[0, 1, 4]], truth[[0, 1, 4]], atol=0.05)


def test_visual_rate_bad_inputs() -> None:
    from softpipe.visual_rate import rotation_rate_from_frames

    frames, t, K, _ = rotating_view(3)
    with pytest.raises(ArgumentError, match=r"frames: found 3 frames, expected 4"):
        rotation_rate_from_frames(frames, np.append(t, t[-1] + 1), K, [])
    with pytest.raises(ArgumentError, match=r"frames\[1\]: expected a grayscale uint8 image"):
        rotation_rate_from_frames([frames[0], frames[1].astype(float)], t[:2], K, [])
    with pytest.raises(ArgumentError, match=r"K: expected a \(3, 3\) camera matrix"):
        rotation_rate_from_frames(frames, t, np.eye(2), [])
    with pytest.raises(ArgumentError, match="dist: expected 0, 4, 5"):
        rotation_rate_from_frames(frames, t, K, [0.1, 0.2])
    with pytest.raises(ArgumentError, match="t_camera_ns: expected strictly increasing"):
        rotation_rate_from_frames(frames, t[::-1], K, [])


def test_rate_over_longer_step_known_answer() -> None:
    t = (np.arange(20) * 1e9 / 120).astype(np.int64)
    R = Rotation.from_rotvec(np.outer((t * 1e-9) ** 2, [1.0, 0, 0])).as_matrix()  # angle = t^2
    tm, rate = rotation_rate_from_poses(t, R, step=4)
    assert tm.size == 16 and tm[0] == t[2]
    ts = t * 1e-9
    np.testing.assert_allclose(rate, (ts[4:] ** 2 - ts[:-4] ** 2) / (ts[4:] - ts[:-4]), rtol=1e-9)
    with pytest.raises(ArgumentError, match="step: expected an integer >= 1"):
        rotation_rate_from_poses(t, R, step=0)


def test_chained_rate_composes_pair_rotations() -> None:
    from softpipe.visual_rate import chained_rate

    t = (np.arange(8) * 1e9 / 30).astype(np.int64)
    # pairs alternate 0.01 rad about z and 0.02 rad about z: over 2 pairs always 0.03 rad
    pairs = Rotation.from_rotvec([[0, 0, 0.01 if i % 2 == 0 else 0.02] for i in range(7)]).as_matrix()
    pairs[5] = np.nan
    tm, rate = chained_rate(t, pairs, baseline=2)
    assert tm.tolist() == (t[:6] + (t[2:] - t[:6]) // 2).tolist()
    np.testing.assert_allclose(rate[:4], 0.03 / ((t[2:6] - t[:4]) * 1e-9), rtol=1e-9)
    assert np.isnan(rate[4:]).all()
    with pytest.raises(ArgumentError, match=r"pair_R: expected shape \(7, 3, 3\)"):
        chained_rate(t, pairs[:3], 2)
    with pytest.raises(ArgumentError, match="baseline: expected an integer >= 1"):
        chained_rate(t, pairs, 0)
