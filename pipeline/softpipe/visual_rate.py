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


def _bearings(pts: FloatArray, K: FloatArray, dist: FloatArray) -> FloatArray:
    xy = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
    b = np.hstack([xy, np.ones((xy.shape[0], 1))])
    out: FloatArray = b / np.linalg.norm(b, axis=1, keepdims=True)
    return out


def rotation_rate_from_frames(
    frames: Iterable[NDArray[np.uint8]],
    t_camera_ns: ArrayLike,
    K: ArrayLike,
    dist: ArrayLike,
    *,
    max_width: int = 480,
    max_corners: int = 300,
    ransac_thresh_px: float = 1.5,
    min_inliers: int = 15,
) -> tuple[IntArray, FloatArray]:
    """Rotation-rate magnitude of the camera between consecutive frames.

    Args:
        frames: N grayscale uint8 images (H, W), in order, all of the size K belongs to.
        t_camera_ns: (N,) int64 frame times on the camera clock, ns, strictly increasing.
        K: (3, 3) camera matrix for the frames' size, px.
        dist: OpenCV distortion coefficients (4, 5, 8, ... values) or empty.
        max_width: frames wider than this are downscaled to it first (K scaled alike).
        max_corners: corners tracked per frame pair.
        ransac_thresh_px: inlier threshold of the rotation fit, px at the downscaled size.
        min_inliers: pairs with fewer inliers get NaN (textureless view, blur, occlusion).

    Returns:
        ``(t_mid_ns (N-1,), rate_rad_s (N-1,))`` on the camera clock; NaN where a pair failed.
    """
    t = as_time_ns("t_camera_ns", t_camera_ns)
    if t.size > 1 and np.any(np.diff(t) <= 0):
        raise ArgumentError("t_camera_ns: expected strictly increasing frame times")
    K0 = np.asarray(K, dtype=np.float64)
    if K0.shape != (3, 3) or not np.all(np.isfinite(K0)) or K0[0, 0] <= 0 or K0[1, 1] <= 0:
        raise ArgumentError(
            f"K: expected a (3, 3) camera matrix with positive focal lengths, found {K0.tolist()}"
        )
    D = np.asarray(dist, dtype=np.float64).ravel()
    if D.size not in (0, 4, 5, 8, 12, 14):
        raise ArgumentError(f"dist: expected 0, 4, 5, 8, 12 or 14 OpenCV coefficients, found {D.size}")

    rates: list[float] = []
    prev: NDArray[np.uint8] | None = None
    Ks = K0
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
            rates.append(_pair_angle(prev, img, Ks, D, max_corners, ransac_thresh_px, min_inliers))
        prev = img
        count += 1
    if count != t.size:
        raise ArgumentError(f"frames: found {count} frames, expected {t.size} to match t_camera_ns")
    dt = np.diff(t)
    rate = np.asarray(rates, dtype=np.float64) / (dt * 1e-9)
    return t[:-1] + dt // 2, rate


def _pair_angle(
    a: NDArray[np.uint8],
    b: NDArray[np.uint8],
    K: FloatArray,
    D: FloatArray,
    max_corners: int,
    thresh_px: float,
    min_inliers: int,
) -> float:
    p0 = cv2.goodFeaturesToTrack(a, maxCorners=max_corners, qualityLevel=0.01, minDistance=7, blockSize=7)
    if p0 is None or len(p0) < min_inliers:
        return float("nan")
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    # Forward-backward check: a track that does not come back to where it started is wrong.
    fb = np.linalg.norm((p0 - p0b).reshape(-1, 2), axis=1)
    good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)
    if good.sum() < min_inliers:
        return float("nan")
    b1 = _bearings(p0.reshape(-1, 2)[good], K, D)
    b2 = _bearings(p1.reshape(-1, 2)[good], K, D)
    thresh = thresh_px / float(0.5 * (K[0, 0] + K[1, 1]))
    R, inl = rotation_between(b1, b2, thresh)
    if inl.sum() < min_inliers:
        return float("nan")
    return float(rotation_angle(R))


__all__ = ["rotation_between", "rotation_rate_from_frames"]
