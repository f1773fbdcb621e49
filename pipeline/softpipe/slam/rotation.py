"""Rotation-only visual odometry: camera orientation where monocular SLAM has lost its track.

Monocular SLAM triangulates new map points from the camera's translation. A short robot bends
its tip camera through large angles while moving it only centimetres: the view sweeps onto
unmapped surfaces with too little baseline to triangulate them, and the tracker loses the map
(ORB-SLAM3 skips keyframe pairs whose baseline is below 1 % of the scene depth). The camera's
*rotation* between consecutive frames stays measurable in exactly that regime: with the
translation small against the scene depth, the bearings of the same scene points in two frames
differ by a rotation, ``b_k = R_{C_k C_{k-1}} b_{k-1}``.

:func:`relative_rotations` measures that rotation for every pair of consecutive frames: corners
(``cv2.goodFeaturesToTrack``) followed by pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``)
with a forward-backward check, undistorted to bearings (``cv2.undistortPoints``), outliers
rejected by a RANSAC homography on the normalised points (``cv2.findHomography``, which is the
rotation itself when the translation is negligible), and the rotation fitted to the inlier
bearings in closed form (Kabsch / orthogonal Procrustes, by SVD). With ``pair_model="essential"``
the rotation is then taken from the essential matrix of all the forward-backward-checked tracks
(``cv2.findEssentialMat`` with USAC_ACCURATE, ``cv2.decomposeEssentialMat``), when it lies within
``ESSENTIAL_MAX_RAD`` of the rotation-only fit: the rotation-only model reads the parallax of the
camera's translation as rotation (a bias of ~5-12 mrad a pair on a 1 m robot in the paper-sim
scenes), which the two-view model separates out; a decomposition that falls further from the
rotation-only fit is not used (of E's twisted pair the rotation nearer that fit is taken).

:func:`bridge_rotations` fills the frames SLAM did not pose: each gap is chained from the
anchors on its sides (SLAM-posed frames, or the known straight-robot pose at t0), and a gap
with anchors on both sides has the chain's disagreement at the far anchor spread along it
(geodesically, in proportion to the frame index), so that drift does not pile up at one end.

For a PCC segment the camera's rotation alone fixes the bending (Δx, Δy), which is what the
projection uses these frames for (``softpipe.projection``, rotation-only measurements).

:func:`refine_on_baselines` fits a pair's rotation again once the direction of the camera's
translation over the pair is known, from the PCC model fitted to the bridged rotations: the
essential matrix ``[t]x R`` then has the rotation's three degrees of freedom only, and every point's
parallax along the known baseline is absorbed by its depth instead of leaking into the rotation.
On a short robot the translation's parallax is a steady few percent of each pair's rotation (the
tip moves along the bend), so the rotation-only chain over-turns by tens of mrad over a bend; the
two-view essential matrix cannot separate it at baselines of millimetres, the given direction can.
The rotation-only fit, the direction from the projection, and this fit again: an alternation no
library does, written here (the least squares by ``scipy.optimize.least_squares``).

:func:`fuse_rotations` then weighs the anchors against the odometry instead of passing through
each: the SLAM poses a tracker gives just before it loses the map (few points left) are several
mrad off, and a chain started on the last of them carries that error through the whole gap,
while the odometry from the straight start, through the frames SLAM tracked well, is nearer.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation, Slerp

from softpipe.errors import ArgumentError
from softpipe.geometry import rotation_angle, skew
from softpipe.visual_rate import track_corners

FloatArray = NDArray[np.float64]

__all__ = [
    "RelativeRotations",
    "bridge_rotations",
    "fill_short_gaps",
    "fuse_rotations",
    "kabsch_rotation",
    "refine_on_baselines",
    "relative_rotations",
]

#: Inlier bearings of one frame pair, ``(a, b)`` (m, 3) float32: frame k-1's and frame k's.
PairBearings = tuple[NDArray[np.float32], NDArray[np.float32]]


@dataclass(frozen=True, eq=False)
class RelativeRotations:
    """Rotations between consecutive frames, N frames.

    - ``R`` (N, 3, 3): ``R[k] = R_{C_k C_{k-1}}`` (bearings of frame k-1 to frame k); ``R[0]`` and
      pairs that could not be measured are NaN.
    - ``inliers`` (N,) int: feature pairs the rotation was fitted to (0 where unmeasured).
    - ``residual_rad`` (N,) float: RMS angle between the fitted and the observed bearings.
    - ``predicted`` (N,) bool: pairs measured only on a second try, with the tracker started where
      the last measured rotation carries the corners (a turn faster than the image pyramid reaches).
    - ``essential`` (N,) bool: pairs whose rotation came from the essential matrix
      (``pair_model="essential"``).
    - ``bearings`` (N,): each measured pair's inlier bearings (:data:`PairBearings`, for
      :func:`refine_on_baselines`), None where unmeasured.
    """

    R: FloatArray
    inliers: NDArray[np.int64]
    residual_rad: FloatArray
    predicted: NDArray[np.bool_] | None = None
    essential: NDArray[np.bool_] | None = None
    bearings: list[PairBearings | None] | None = None

    @property
    def measured(self) -> NDArray[np.bool_]:
        return np.asarray(np.isfinite(self.R).all(axis=(1, 2)))


def kabsch_rotation(a: FloatArray, b: FloatArray) -> FloatArray:
    """The rotation R minimising ``sum |b_i - R a_i|^2`` for (m, 3) vectors a, b (m >= 2)."""
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T)


def _bearings(pts: NDArray[Any], K: FloatArray, dist: FloatArray, model: str) -> FloatArray:
    """Unit bearing vectors (m, 3) of pixel points (m, 2)."""
    src = pts.reshape(-1, 1, 2).astype(np.float64)
    if model == "equidistant":
        norm = cv2.fisheye.undistortPoints(src, K, dist[:4])
    else:
        norm = cv2.undistortPoints(src, K, dist)
    xy = norm.reshape(-1, 2)
    b = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    return np.asarray(b / np.linalg.norm(b, axis=1, keepdims=True))


def _predict(
    pts: FloatArray, R: FloatArray, K: FloatArray, dist: FloatArray, model: str
) -> NDArray[np.float32] | None:
    """Pixels (m, 1, 2) where the rotation ``R`` (bearings of one frame to the next) takes ``pts``
    (m, 2); None when a point would leave the half-space in front of the camera."""
    b = _bearings(pts, K, dist, model) @ R.T
    if np.any(b[:, 2] <= 1e-6):
        return None
    obj = b.reshape(-1, 1, 3)
    zero = np.zeros(3)
    if model == "equidistant":
        px, _ = cv2.fisheye.projectPoints(obj, zero, zero, K, dist[:4])
    else:
        px, _ = cv2.projectPoints(obj, zero, zero, K, dist)
    return np.ascontiguousarray(px.reshape(-1, 1, 2), dtype=np.float32)


#: Largest angle between the essential matrix's rotation and the rotation-only fit of a pair for
#: the former to be used (rad): the rotation-only bias stays below ~40 mrad a pair in the studies.
ESSENTIAL_MAX_RAD = 0.05


def _essential_rotation(
    a: FloatArray, b: FloatArray, R: FloatArray, f: float, px: float
) -> FloatArray | None:
    """The rotation of the essential matrix of bearings ``a`` -> ``b`` (m, 3), or None when it
    cannot be fitted or lies more than ESSENTIAL_MAX_RAD from ``R``."""
    xa = np.ascontiguousarray(a[:, :2] / a[:, 2:])
    xb = np.ascontiguousarray(b[:, :2] / b[:, 2:])
    E, mask = cv2.findEssentialMat(
        xa, xb, focal=1.0, pp=(0.0, 0.0), method=cv2.USAC_ACCURATE, prob=0.999, threshold=px / f
    )
    if E is None or E.shape[0] < 3 or mask is None or int(mask.sum()) < 8:
        return None
    # Of E's two rotations (a twisted pair, pi apart about the baseline) the one near the rotation-only
    # fit; recoverPose's cheirality test cannot choose when most points are far (near infinite depth).
    R1, R2, _ = cv2.decomposeEssentialMat(E[:3])
    R_e: FloatArray = min(
        (np.asarray(Rc, dtype=np.float64) for Rc in (R1, R2)), key=lambda Rc: float(rotation_angle(Rc.T @ R))
    )
    if not np.all(np.isfinite(R_e)) or float(rotation_angle(R_e.T @ R)) > ESSENTIAL_MAX_RAD:
        return None
    return R_e


def _pair_rotation(
    prev: NDArray[np.uint8],
    img: NDArray[np.uint8],
    p0: NDArray[np.float32],
    guess: NDArray[np.float32] | None,
    K: FloatArray,
    dist: FloatArray,
    model: str,
    lk: dict[str, object],
    f: float,
    fb_max_px: float,
    ransac_px: float,
    min_inliers: int,
    essential_px: float | None = None,
) -> tuple[FloatArray, int, float, bool, PairBearings | None]:
    """``(R, inliers, residual, from_essential, bearings)`` of one frame pair from corners ``p0``
    of ``prev`` (NaN, 0, NaN, False, None when fewer than ``min_inliers`` consistent tracks), KLT
    started at ``guess`` when given; ``essential_px`` set: the essential matrix's rotation where
    usable. ``bearings``: the homography's inliers in both frames."""
    nan3 = np.full((3, 3), np.nan)
    p1, ok = track_corners(prev, img, p0, fb_max_px, guess, **lk)
    if int(ok.sum()) < min_inliers:
        return nan3, 0, np.nan, False, None
    a = _bearings(p0.reshape(-1, 2)[ok], K, dist, model)
    b = _bearings(p1.reshape(-1, 2)[ok], K, dist, model)
    # The homography of normalised points is the rotation when translation is negligible;
    # RANSAC on it sorts out the mistracked corners and the moving or near-parallax ones.
    _, mask = cv2.findHomography(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:], cv2.RANSAC, ransac_px / f)
    keep = mask.reshape(-1).astype(bool) if mask is not None else np.zeros(len(a), bool)
    if int(keep.sum()) < min_inliers:
        return nan3, 0, np.nan, False, None
    R = kabsch_rotation(a[keep], b[keep])
    R_e = _essential_rotation(a, b, R, f, essential_px) if essential_px is not None else None
    if R_e is not None:
        R = R_e
    err = np.einsum("ij,ij->i", b[keep], a[keep] @ R.T)
    res = float(np.sqrt(np.mean(np.arccos(np.clip(err, -1.0, 1.0)) ** 2)))
    pair = (a[keep].astype(np.float32), b[keep].astype(np.float32))
    return R, int(keep.sum()), res, R_e is not None, pair


def relative_rotations(
    frames: Iterable[NDArray[np.uint8]],
    K: FloatArray,
    dist: FloatArray,
    model: str = "radtan",
    *,
    max_corners: int = 500,
    min_inliers: int = 25,
    fb_max_px: float = 1.0,
    ransac_px: float = 1.5,
    pair_model: str = "rotation",
    essential_px: float = 1.0,
    keep_bearings: bool = False,
) -> RelativeRotations:
    """Measure the rotation between each pair of consecutive grayscale frames (see module doc).

    ``K`` (3, 3) and ``dist`` are the intrinsics at the frames' resolution (``model`` "radtan" or
    "equidistant"). A pair with fewer than ``min_inliers`` consistent feature tracks is left NaN.
    ``pair_model``: "rotation" (the rotation-only fit) or "essential" (the essential matrix's
    rotation where it agrees with it, RANSAC threshold ``essential_px``). ``keep_bearings``: also
    return each pair's inlier bearings (:attr:`RelativeRotations.bearings`).
    """
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if K.shape != (3, 3):
        raise ArgumentError(f"K: expected a 3x3 camera matrix, found shape {K.shape}")
    if model not in ("radtan", "equidistant"):
        raise ArgumentError(f"model: expected 'radtan' or 'equidistant', found {model!r}")
    if pair_model not in ("rotation", "essential"):
        raise ArgumentError(f"pair_model: expected 'rotation' or 'essential', found {pair_model!r}")
    ess_px = essential_px if pair_model == "essential" else None
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    Rs: list[FloatArray] = []
    inliers: list[int] = []
    residuals: list[float] = []
    nan3 = np.full((3, 3), np.nan)
    prev: NDArray[np.uint8] | None = None
    last: FloatArray | None = None  # the last measured rotation
    predicted: list[bool] = []
    from_essential: list[bool] = []
    bearings: list[PairBearings | None] = []
    lk = {
        "winSize": (21, 21),
        "maxLevel": 3,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    }
    for image in frames:
        img = np.ascontiguousarray(image)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ArgumentError(f"frames: expected 2-D uint8 grayscale images, found {img.dtype} {img.shape}")
        if prev is None:
            Rs.append(nan3)
            inliers.append(0)
            residuals.append(np.nan)
            predicted.append(False)
            from_essential.append(False)
            bearings.append(None)
            prev = img
            continue
        R, n_in, res, second, ess, pair = nan3, 0, np.nan, False, False, None
        corners = cv2.goodFeaturesToTrack(prev, maxCorners=max_corners, qualityLevel=0.01, minDistance=8)
        if corners is not None and len(corners) >= min_inliers:
            p0 = np.ascontiguousarray(corners, dtype=np.float32)
            R, n_in, res, ess, pair = _pair_rotation(
                prev, img, p0, None, K, dist, model, lk, f, fb_max_px, ransac_px, min_inliers, ess_px
            )
            if n_in == 0 and last is not None:
                # A fast turn moves the image further than the pyramid reaches (KLT starts from zero
                # motion): start it where the last measured rotation would carry the corners.
                guess = _predict(p0.reshape(-1, 2).astype(np.float64), last, K, dist, model)
                if guess is not None:
                    R, n_in, res, ess, pair = _pair_rotation(
                        prev, img, p0, guess, K, dist, model, lk, f, fb_max_px, ransac_px, min_inliers, ess_px
                    )
                    second = n_in > 0
        if n_in:
            last = R
        predicted.append(second)
        from_essential.append(ess)
        bearings.append(pair if keep_bearings else None)
        Rs.append(R)
        inliers.append(n_in)
        residuals.append(res)
        prev = img
    return RelativeRotations(
        R=np.array(Rs, dtype=np.float64).reshape(-1, 3, 3),
        inliers=np.array(inliers, dtype=np.int64),
        residual_rad=np.array(residuals, dtype=np.float64),
        predicted=np.array(predicted, dtype=bool),
        essential=np.array(from_essential, dtype=bool),
        bearings=bearings if keep_bearings else None,
    )


#: A pair is fitted again on its baseline when the camera moved at least this far over it (m): below,
#: the parallax is far under a pixel at any scene depth the corners are tracked at.
BASELINE_MIN_M = 1e-4


def _sampson(R: FloatArray, t_hat: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Sampson distances (m,) of bearings ``a`` -> ``b`` to the essential matrix ``[t_hat]x R``, in
    normalised image units (both bearings scaled to z = 1)."""
    E = skew(t_hat) @ R
    xa = a / a[:, 2:]
    xb = b / b[:, 2:]
    Ea = xa @ E.T
    Etb = xb @ E
    num = np.einsum("ij,ij->i", xb, Ea)
    return np.asarray(num / np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2 + 1e-30))


def _turned_sampson(
    w: FloatArray, R0: FloatArray, t_hat: FloatArray, a: FloatArray, b: FloatArray
) -> FloatArray:
    """:func:`_sampson` of ``R0`` turned by the rotation vector ``w`` (the least squares' unknowns)."""
    return _sampson(Rotation.from_rotvec(w).as_matrix() @ R0, t_hat, a, b)


def refine_on_baselines(
    relative: FloatArray,
    bearings: list[PairBearings | None],
    baselines: FloatArray,
    f: float,
    *,
    huber_px: float = 1.0,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Each pair's rotation fitted again with the direction of its translation given (module doc).

    ``relative`` (N, 3, 3) as :attr:`RelativeRotations.R`; ``bearings`` (N,) its
    :attr:`RelativeRotations.bearings`; ``baselines`` (N, 3): the translation ``t`` of
    ``T_{C_k C_{k-1}}`` (frame k-1's points in frame k are ``R x + t``), metres, NaN where unknown;
    ``f`` the focal length in pixels (the Huber scale ``huber_px`` is in pixels). A pair is fitted
    where its rotation and bearings exist and ``|t|`` is at least :data:`BASELINE_MIN_M`; the fit
    (Sampson distances to ``[t]x R``, starting from the pair's rotation) is kept when it lies within
    ``ESSENTIAL_MAX_RAD`` of it. Returns the refined copy and the mask of refined pairs.
    """
    R_all = np.array(relative, dtype=np.float64, copy=True)
    t_all = np.asarray(baselines, dtype=np.float64)
    n = R_all.shape[0]
    if R_all.shape != (n, 3, 3) or t_all.shape != (n, 3) or len(bearings) != n:
        raise ArgumentError(
            f"relative, bearings, baselines: expected (N, 3, 3), N and (N, 3), found {R_all.shape}, "
            f"{len(bearings)} and {t_all.shape}"
        )
    refined = np.zeros(n, dtype=bool)
    for k in range(n):
        pair, t = bearings[k], t_all[k]
        if pair is None or not np.all(np.isfinite(R_all[k])) or not np.all(np.isfinite(t)):
            continue
        norm = float(np.linalg.norm(t))
        if norm < BASELINE_MIN_M:
            continue
        a, b = (np.asarray(v, dtype=np.float64) for v in pair)
        R0, t_hat = R_all[k], t / norm

        fit = least_squares(
            _turned_sampson, np.zeros(3), loss="huber", f_scale=huber_px / f, args=(R0, t_hat, a, b)
        )
        R = Rotation.from_rotvec(fit.x).as_matrix() @ R0
        if fit.success and float(rotation_angle(R.T @ R0)) <= ESSENTIAL_MAX_RAD:
            R_all[k] = R
            refined[k] = True
    return R_all, refined


def fill_short_gaps(relative: FloatArray, max_gap: int = 2) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Frame pairs that could not be measured, up to ``max_gap`` in a row between measured ones,
    filled by the geodesic interpolation of the measured rotations on either side (the camera turns
    smoothly over a few frames; a blurred or featureless frame should not cut the chain).

    ``relative`` (N, 3, 3) as :attr:`RelativeRotations.R`; returns the filled copy and the mask of
    filled pairs. Pairs before the first or after the last measured one stay NaN.
    """
    R = np.array(relative, dtype=np.float64, copy=True)
    ok: NDArray[np.bool_] = np.all(np.isfinite(R), axis=(1, 2))
    filled = np.zeros(len(R), dtype=bool)
    at = np.flatnonzero(ok)
    for a, b in zip(at[:-1].tolist(), at[1:].tolist(), strict=True):
        gap = b - a - 1
        if 0 < gap <= max_gap:
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R[a], R[b]])))
            R[a + 1 : b] = slerp(np.arange(1, gap + 1) / (gap + 1)).as_matrix()
            filled[a + 1 : b] = True
    return R, filled


def bridge_rotations(R_anchor: FloatArray, relative: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Orientations for every frame from anchors and frame-to-frame rotations.

    ``R_anchor`` (N, 3, 3): ``R_S0_C`` where known (SLAM-posed frames, the straight-robot pose),
    NaN elsewhere. ``relative`` (N, 3, 3): :attr:`RelativeRotations.R` (``R[k] = R_{C_k C_{k-1}}``).
    Returns ``(R_S0_C (N, 3, 3), bridged (N,))``: anchors unchanged, gap frames chained from the
    nearest anchors (both sides when both are reachable, the disagreement spread along the gap),
    NaN where no anchor is reachable through measured pairs; ``bridged`` marks the filled frames.
    """
    R_anchor = np.asarray(R_anchor, dtype=np.float64)
    relative = np.asarray(relative, dtype=np.float64)
    n = R_anchor.shape[0]
    if R_anchor.shape != (n, 3, 3) or relative.shape != (n, 3, 3):
        raise ArgumentError(
            "R_anchor and relative: expected two (N, 3, 3) arrays, "
            f"found {R_anchor.shape} and {relative.shape}"
        )
    known: NDArray[np.bool_] = np.all(np.isfinite(R_anchor), axis=(1, 2))
    step_ok: NDArray[np.bool_] = np.all(np.isfinite(relative), axis=(1, 2))
    out = R_anchor.copy()
    bridged = np.zeros(n, dtype=bool)
    k = 0
    while k < n:
        if known[k]:
            k += 1
            continue
        lo = k
        while k < n and not known[k]:
            k += 1
        hi = k  # gap frames lo .. hi-1; anchors at lo-1 and hi when they exist
        fwd = np.full((hi - lo, 3, 3), np.nan)
        if lo > 0:
            R = R_anchor[lo - 1]
            for j in range(lo, hi):
                if not step_ok[j]:
                    break
                R = R @ relative[j].T  # R_S0_Cj = R_S0_C(j-1) R_{C(j-1) Cj}
                fwd[j - lo] = R
        bwd = np.full((hi - lo, 3, 3), np.nan)
        if hi < n:
            R = R_anchor[hi]
            for j in range(hi - 1, lo - 1, -1):
                if not step_ok[j + 1]:
                    break
                R = R @ relative[j + 1]  # R_S0_Cj = R_S0_C(j+1) R_{C(j+1) Cj}
                bwd[j - lo] = R
        f_ok: NDArray[np.bool_] = np.all(np.isfinite(fwd), axis=(1, 2))
        b_ok: NDArray[np.bool_] = np.all(np.isfinite(bwd), axis=(1, 2))
        both = f_ok & b_ok
        if np.any(both):
            # Blend the two chains geodesically: weight of the backward chain grows along the gap.
            at = np.flatnonzero(both)
            w = (at + 1.0) / (hi - lo + 1.0)
            for i, wi in zip(at.tolist(), w.tolist(), strict=True):
                pair = Rotation.from_matrix(np.stack([fwd[i], bwd[i]]))
                out[lo + i] = Slerp([0.0, 1.0], pair)([wi]).as_matrix()[0]
        only_f = f_ok & ~b_ok
        only_b = b_ok & ~f_ok
        out[lo + np.flatnonzero(only_f)] = fwd[only_f]
        out[lo + np.flatnonzero(only_b)] = bwd[only_b]
        bridged[lo:hi] = f_ok | b_ok
    return out, bridged


#: :func:`fuse_rotations`: an anchor's rotation error (rad): SLAM's tracked frames (1.6-5 mrad on
#: average against the truth on the paper-sim short robots, up to 15-45 mrad just before a loss;
#: 3 mrad, not reweighted, gave a mean projected e_t of 0.118 % on the 63 trials of
#: docs/results.md, "The bridge refitted on the kinematic baselines ..."; 10, reweighted, 0.105)
FUSE_SLAM_RAD = 0.01
#: ... the exactly known straight start's
FUSE_START_RAD = 0.0003
#: ... and a frame pair's: this much plus FUSE_PAIR_FRACTION of the pair's own rotation (0.2-0.6
#: mrad median, and larger on fast turns, against the truth after :func:`refine_on_baselines`)
FUSE_PAIR_RAD = 0.0003
FUSE_PAIR_FRACTION = 0.01
#: An anchor more than this many sigma from the fused rotation counts as a Huber outlier ...
FUSE_HUBER = 2.0
#: ... reweighted at most this many times.
FUSE_ROUNDS = 5


def _log_rotvec(R: FloatArray) -> FloatArray:
    return np.asarray(Rotation.from_matrix(R).as_rotvec())


def fuse_rotations(
    R_init: FloatArray, R_anchor: FloatArray, anchor_sigma: FloatArray, relative: FloatArray
) -> FloatArray:
    """Orientations that weigh anchors against the frame-to-frame rotations (a rotation pose graph).

    ``R_init`` (N, 3, 3): a starting guess (:func:`bridge_rotations`), NaN for frames left out;
    ``R_anchor`` (N, 3, 3): ``R_S0_C`` measurements, NaN where none; ``anchor_sigma`` (N,): each
    anchor's error (rad); ``relative`` (N, 3, 3): :attr:`RelativeRotations.R`. Minimises, over the
    frames with a guess, the anchors' misfits over their sigma plus each measured pair's misfit over
    FUSE_PAIR_RAD + FUSE_PAIR_FRACTION x its rotation, squared; an anchor further than FUSE_HUBER
    sigma from the others' consensus is weighed down (Huber, by reweighting). A pose graph of
    rotations only: gtsam (an optional extra here) would solve it too; the bridge runs on every
    install, so it is set up here as the banded least-squares problem it is and solved by
    ``scipy.optimize.least_squares`` with its sparsity given (0.1 s for 120 frames).
    Returns the fused (N, 3, 3), NaN where ``R_init`` is.
    """
    R_init = np.asarray(R_init, dtype=np.float64)
    n = R_init.shape[0]
    if (
        R_init.shape != (n, 3, 3)
        or np.shape(R_anchor) != (n, 3, 3)
        or np.shape(relative) != (n, 3, 3)
        or np.shape(anchor_sigma) != (n,)
    ):
        raise ArgumentError(
            "R_init, R_anchor, anchor_sigma, relative: expected (N, 3, 3), (N, 3, 3), (N,), (N, 3, 3), found "
            f"{R_init.shape}, {np.shape(R_anchor)}, {np.shape(anchor_sigma)}, {np.shape(relative)}"
        )
    have = np.all(np.isfinite(R_init), axis=(1, 2))
    out = np.full_like(R_init, np.nan)
    idx = np.flatnonzero(have)
    if idx.size == 0:
        return out
    col = {int(k): i for i, k in enumerate(idx)}
    anchors = [int(k) for k in idx if np.all(np.isfinite(R_anchor[k])) and np.isfinite(anchor_sigma[k])]
    pairs = [int(k) for k in idx if k - 1 in col and np.all(np.isfinite(relative[k]))]
    if not anchors:
        out[have] = R_init[have]
        return out
    A_T = np.asarray(R_anchor)[anchors].transpose(0, 2, 1)
    w_a = 1.0 / np.asarray(anchor_sigma, dtype=np.float64)[anchors]
    rel = np.asarray(relative)[pairs]
    rel_T = rel.transpose(0, 2, 1)
    w_p = 1.0 / (FUSE_PAIR_RAD + FUSE_PAIR_FRACTION * rotation_angle(rel))
    at_a = [col[k] for k in anchors]
    at_k = [col[k] for k in pairs]
    at_k1 = [col[k - 1] for k in pairs]
    base = R_init[idx]

    def residuals(x: FloatArray, w_anchor: FloatArray) -> FloatArray:
        R = base @ Rotation.from_rotvec(x.reshape(-1, 3)).as_matrix()
        r_a = _log_rotvec(A_T @ R[at_a]) * w_anchor[:, None]
        if not pairs:
            return np.asarray(r_a.reshape(-1))
        # relative[k] = R_{C_k C_(k-1)} = R_k^T R_(k-1)
        r_p = _log_rotvec(rel_T @ R[at_k].transpose(0, 2, 1) @ R[at_k1]) * w_p[:, None]
        return np.asarray(np.concatenate([r_a.reshape(-1), r_p.reshape(-1)]))

    sparsity = lil_matrix((3 * (len(anchors) + len(pairs)), 3 * idx.size), dtype=np.int8)
    for i, c in enumerate(at_a):
        sparsity[3 * i : 3 * i + 3, 3 * c : 3 * c + 3] = 1
    off = 3 * len(anchors)
    for i, (c, c1) in enumerate(zip(at_k, at_k1, strict=True)):
        rows = slice(off + 3 * i, off + 3 * i + 3)
        sparsity[rows, 3 * c : 3 * c + 3] = 1
        sparsity[rows, 3 * c1 : 3 * c1 + 3] = 1
    # Iteratively reweighted: plain least squares (a few evaluations; scipy's robust losses took
    # thousands on this stiff problem), then each anchor's Huber weight from its misfit.
    x = np.zeros(3 * idx.size)
    huber = np.ones(len(anchors))
    for _ in range(FUSE_ROUNDS):
        w_anchor = w_a * np.sqrt(huber)
        x = least_squares(residuals, x, jac_sparsity=sparsity, x_scale=1e-3, args=(w_anchor,)).x
        misfit = np.linalg.norm(residuals(x, w_a)[: 3 * len(anchors)].reshape(-1, 3), axis=1)
        again = np.minimum(1.0, FUSE_HUBER / np.maximum(misfit, 1e-12))
        if np.allclose(again, huber, atol=0.01):
            break
        huber = again
    out[idx] = base @ Rotation.from_rotvec(x.reshape(-1, 3)).as_matrix()
    return out
