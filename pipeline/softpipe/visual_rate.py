"""Camera rotation rate from image motion between consecutive frames (for clock synchronisation).

For each pair of consecutive frames: corners (``cv2.goodFeaturesToTrack``) in the first are
tracked into the second with pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``), checked by
tracking back, undistorted to normalised coordinates (``cv2.undistortPoints``) and turned into
unit bearing vectors; a rotation-only model ``b2 = R b1`` is fitted with RANSAC (two-point Kabsch
hypotheses, inliers by angular error) and refined on the inliers. The rate is ``angle(R) / dt``.

Why rotation-only rather than an essential matrix: a tip camera on a soft robot mostly rotates
while it bends and translates by millimetres per frame against a scene metres away, where the
essential matrix is degenerate (zero baseline) and its rotation unstable; the rotation-only fit
is well posed there, and the small parallax it ignores barely changes the rate's shape, which is
all the cross-correlation in :mod:`softpipe.timesync` needs. OpenCV has no robust rotation-only
estimator, hence the short RANSAC here.

Frames are downscaled (``max_width``) for speed; K is scaled with them (distortion coefficients
act on normalised coordinates and do not change).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import ArgumentError
from softpipe.geometry import FloatArray, rotation_angle
from softpipe.interpolate import IntArray, as_time_ns


def _kabsch(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotations (..., 3, 3) minimising sum ||b - R a||² over point sets a, b of shape (..., n, 3)."""
    H = np.einsum("...ni,...nj->...ij", a, b)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros((*d.shape, 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R: FloatArray = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    return R


def rotation_between(
    b1: FloatArray, b2: FloatArray, thresh_rad: float, iterations: int = 200, seed: int = 0
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Robust rotation R with ``b2 ≈ R b1`` from unit bearings (n, 3); returns (R, inlier mask)."""
    n = b1.shape[0]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, (iterations, 2))
    idx = idx[idx[:, 0] != idx[:, 1]]
    Rs = _kabsch(b1[idx], b2[idx])  # (H, 3, 3)
    pred = np.einsum("hij,nj->hni", Rs, b1)
    err = np.arccos(np.clip(np.einsum("hni,ni->hn", pred, b2), -1.0, 1.0))
    inl = err < thresh_rad
    best = inl[int(np.argmax(inl.sum(axis=1)))]
    R = _kabsch(b1[best], b2[best])
    err = np.arccos(np.clip(np.einsum("ij,nj,ni->n", R, b1, b2), -1.0, 1.0))
    inliers = err < thresh_rad
    if inliers.sum() >= 3:
        R = _kabsch(b1[inliers], b2[inliers])
    return R, inliers


def _bearings(pts: NDArray[Any], K: FloatArray, dist: FloatArray) -> FloatArray:
    xy = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
    b = np.hstack([xy, np.ones((xy.shape[0], 1))])
    out: FloatArray = b / np.linalg.norm(b, axis=1, keepdims=True)
    return out


def pair_rotations_from_frames(
    frames: Iterable[NDArray[np.uint8]],
    n_frames: int,
    K: ArrayLike,
    dist: ArrayLike,
    *,
    max_width: int = 480,
    max_corners: int = 300,
    ransac_thresh_px: float = 1.5,
    min_inliers: int = 15,
) -> FloatArray:
    """Rotation between each pair of consecutive frames, from image motion.

    Args:
        frames: ``n_frames`` grayscale uint8 images (H, W), in order, all of the size K belongs to.
        n_frames: how many frames ``frames`` must yield.
        K: (3, 3) camera matrix for the frames' size, px.
        dist: OpenCV distortion coefficients (4, 5, 8, 12 or 14 values) or empty.
        max_width: frames wider than this are downscaled to it first (K scaled alike).
        max_corners: corners tracked per frame pair.
        ransac_thresh_px: inlier threshold of the rotation fit, px at the downscaled size.
        min_inliers: pairs with fewer inliers get NaN (textureless view, blur, occlusion).

    Returns:
        (n_frames - 1, 3, 3) rotations ``R_{C(i+1) C(i)}`` (bearings of frame i to frame i+1); NaN
        where a pair failed.
    """
    K0 = np.asarray(K, dtype=np.float64)
    if K0.shape != (3, 3) or not np.all(np.isfinite(K0)) or K0[0, 0] <= 0 or K0[1, 1] <= 0:
        raise ArgumentError(
            f"K: expected a (3, 3) camera matrix with positive focal lengths, found {K0.tolist()}"
        )
    D = np.asarray(dist, dtype=np.float64).ravel()
    if D.size not in (0, 4, 5, 8, 12, 14):
        raise ArgumentError(f"dist: expected 0, 4, 5, 8, 12 or 14 OpenCV coefficients, found {D.size}")

    rots: list[FloatArray] = []
    prev: NDArray[np.uint8] | None = None
    count = 0
    for i, frame in enumerate(frames):
        img: NDArray[np.uint8] = np.asarray(frame)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ArgumentError(
                f"frames[{i}]: expected a grayscale uint8 image (H, W), found {img.dtype} {img.shape}"
            )
        scale = min(1.0, max_width / img.shape[1])
        if scale < 1.0:
            img = np.asarray(
                cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), np.uint8
            )
        Ks = np.diag([scale, scale, 1.0]) @ K0
        if prev is not None:
            if prev.shape != img.shape:
                raise ArgumentError(
                    f"frames[{i}]: size {img.shape} differs from the previous frame's {prev.shape}"
                )
            rots.append(_pair_rotation(prev, img, Ks, D, max_corners, ransac_thresh_px, min_inliers))
        prev = img
        count += 1
    if count != n_frames:
        raise ArgumentError(f"frames: found {count} frames, expected {n_frames} to match t_camera_ns")
    return np.asarray(rots, dtype=np.float64).reshape(-1, 3, 3)


def chained_rate(t_camera_ns: ArrayLike, pair_R: ArrayLike, baseline: int = 1) -> tuple[IntArray, FloatArray]:
    """Rotation-rate magnitude over ``baseline`` frame intervals from consecutive pair rotations.

    The rotation from frame i to frame i+baseline is the product of the pair rotations in between;
    its angle over the span's duration is the mean rate there. A longer baseline averages more
    (less noise, as on the motion-capture side, see :func:`softpipe.timesync.rotation_rate_from_poses`).

    Args:
        t_camera_ns: (N,) int64 frame times, ns, strictly increasing.
        pair_R: (N-1, 3, 3) from :func:`pair_rotations_from_frames` (NaN for failed pairs).
        baseline: frame intervals per rate sample (>= 1).

    Returns:
        ``(t_mid_ns (N-baseline,), rate_rad_s (N-baseline,))``; NaN where any pair in the span failed.
    """
    t = as_time_ns("t_camera_ns", t_camera_ns)
    R = np.asarray(pair_R, dtype=np.float64)
    if R.shape != (max(t.size - 1, 0), 3, 3):
        raise ArgumentError(
            f"pair_R: expected shape ({t.size - 1}, 3, 3) to match t_camera_ns, found {R.shape}"
        )
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ArgumentError("t_camera_ns: expected strictly increasing frame times")
    if not isinstance(baseline, int | np.integer) or baseline < 1:
        raise ArgumentError(f"baseline: expected an integer >= 1, found {baseline!r}")
    n = t.size - baseline
    if n <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    M = R[:n].copy()
    for j in range(1, baseline):
        M = R[j : j + n] @ M  # NaN anywhere in the span propagates
    dt = t[baseline:] - t[:n]
    return t[:n] + dt // 2, rotation_angle(M) / (dt * 1e-9)


def rotation_rate_from_frames(
    frames: Iterable[NDArray[np.uint8]],
    t_camera_ns: ArrayLike,
    K: ArrayLike,
    dist: ArrayLike,
    *,
    baseline: int = 1,
    max_width: int = 480,
    max_corners: int = 300,
    ransac_thresh_px: float = 1.5,
    min_inliers: int = 15,
) -> tuple[IntArray, FloatArray]:
    """Rotation-rate magnitude of the camera from image motion, over ``baseline`` frame intervals.

    Args: as :func:`pair_rotations_from_frames`, with ``t_camera_ns`` (N,) int64 frame times on the
    camera clock (ns, strictly increasing) and ``baseline`` as in :func:`chained_rate`.

    Returns:
        ``(t_mid_ns (N-baseline,), rate_rad_s (N-baseline,))`` on the camera clock; NaN where a pair failed.
    """
    t = as_time_ns("t_camera_ns", t_camera_ns)
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ArgumentError("t_camera_ns: expected strictly increasing frame times")
    R = pair_rotations_from_frames(
        frames,
        t.size,
        K,
        dist,
        max_width=max_width,
        max_corners=max_corners,
        ransac_thresh_px=ransac_thresh_px,
        min_inliers=min_inliers,
    )
    return chained_rate(t, R, baseline)


def track_corners(
    prev: NDArray[np.uint8],
    img: NDArray[np.uint8],
    p0: NDArray[Any],
    fb_max_px: float,
    guess: NDArray[Any] | None = None,
    **lk: object,
) -> tuple[NDArray[Any], NDArray[np.bool_]]:
    """Pyramidal Lucas-Kanade tracks (``cv2.calcOpticalFlowPyrLK``, options ``lk``) of the corners
    ``p0`` (M, 1, 2) of ``prev`` into ``img``, checked backward: ``(p1, ok)``, ``ok`` (M,) where both
    directions converged and the backward track returns within ``fb_max_px`` of its start (a track
    that does not come back to where it started is wrong). ``guess``: where to start in ``img``."""
    if guess is None:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0, None, **lk)  # type: ignore[call-overload]
        pb, st_b, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, **lk)  # type: ignore[call-overload]
    else:
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0, guess.copy(), flags=flags, **lk)  # type: ignore[call-overload]
        pb, st_b, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, p0.copy(), flags=flags, **lk)  # type: ignore[call-overload]
    ok = (st.reshape(-1) == 1) & (st_b.reshape(-1) == 1)
    ok &= np.linalg.norm((pb - p0).reshape(-1, 2), axis=1) < fb_max_px
    return p1, ok


def _pair_rotation(
    a: NDArray[np.uint8],
    b: NDArray[np.uint8],
    K: FloatArray,
    D: FloatArray,
    max_corners: int,
    thresh_px: float,
    min_inliers: int,
) -> FloatArray:
    failed = np.full((3, 3), np.nan)
    p0 = cv2.goodFeaturesToTrack(a, maxCorners=max_corners, qualityLevel=0.01, minDistance=7, blockSize=7)
    if p0 is None or len(p0) < min_inliers:
        return failed
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, good = track_corners(a, b, p0, 1.0, winSize=(21, 21), maxLevel=3, criteria=crit)
    if good.sum() < min_inliers:
        return failed
    b1 = _bearings(p0.reshape(-1, 2)[good], K, D)
    b2 = _bearings(p1.reshape(-1, 2)[good], K, D)
    thresh = thresh_px / float(0.5 * (K[0, 0] + K[1, 1]))
    R, inl = rotation_between(b1, b2, thresh)
    if inl.sum() < min_inliers:
        return failed
    return R


__all__ = [
    "chained_rate",
    "pair_rotations_from_frames",
    "rotation_between",
    "rotation_rate_from_frames",
    "track_corners",
]
