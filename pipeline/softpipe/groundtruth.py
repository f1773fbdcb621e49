"""Ground truth in the robot base frame S0: the fixed base pose and camera poses T_S0_C.

S0 is the base as fixed for the whole trajectory (DESIGN.md section 4): the base rigid body's
pose at t0 (the first frame after the calibration move). A rigid body on the robot's mount
jitters by a fraction of a millimetre between motion-capture samples and is briefly occluded
now and then, so :func:`static_base_pose` estimates one pose robustly from many samples — the
median translation and the chordal-L2 rotation mean of the inliers — and reports how static the
body really was. :func:`groundtruth_camera_poses` then composes
``T_S0_C = T_W_S0^-1 · T_W_B(t) · T_B_C``.

Frames: ``W`` motion-capture world, ``S0`` robot base, ``B`` a camera's rigid body, ``C`` the
camera (OpenCV optical frame). Translations in metres, times in int64 nanoseconds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError
from softpipe.geometry import FloatArray, check_transform, invert_transform, transform_from_rt
from softpipe.interpolate import as_time_ns

# MAD -> standard deviation for a normal distribution.
_MAD_TO_SIGMA = 1.4826
# Inlier thresholds never drop below these: a perfectly still simulated body has MAD 0.
_MIN_TRANSLATION_TOL_M = 1e-4
_MIN_ROTATION_TOL_RAD = 1e-3


@dataclass(frozen=True)
class StaticPoseStats:
    """How static a body was over the samples used (distances from the estimated pose)."""

    samples: int  # valid samples in the window
    inliers: int  # samples kept for the estimate
    window_start_ns: int
    window_end_ns: int
    translation_rms_m: float  # RMS distance of the inliers' positions from the estimate
    translation_max_m: float  # largest distance over all valid samples in the window
    rotation_rms_rad: float  # RMS angle of the inliers' rotations from the estimate
    rotation_max_rad: float  # largest angle over all valid samples in the window

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def static_base_pose(
    t_ns: ArrayLike,
    pose: ArrayLike,
    valid: ArrayLike,
    t0_ns: int,
    window_s: float | None,
    *,
    outlier_sigma: float = 3.0,
) -> tuple[FloatArray, StaticPoseStats]:
    """Robust fixed pose of a rigid body that is meant to stay still.

    Args:
        t_ns: (N,) int64 sample times, ns.
        pose: (N, 7) ``tx, ty, tz, qw, qx, qy, qz`` poses T_W_B (m, unit quaternions), NaN where invalid.
        valid: (N,) bool.
        t0_ns: the time the pose is wanted at (the trajectory's start), ns, same clock as ``t_ns``.
        window_s: use the valid samples with ``t0 <= t <= t0 + window_s``: S0 is the base as fixed for
            the trajectory, which starts at t0 (before it, a calibration move may carry the base);
            None uses every valid sample from t0 on.
        outlier_sigma: samples farther than this many robust standard deviations (MAD) from the
            median position or the first rotation estimate are left out.

    Returns:
        ``(T_W_B (4, 4), stats)``.

    Raises:
        ArgumentError: bad shapes, or no valid sample in the window.
    """
    t = as_time_ns("t_ns", t_ns)
    p = np.asarray(pose, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if p.shape != (t.size, 7) or ok.shape != (t.size,):
        raise ArgumentError(
            f"pose, valid: expected shapes ({t.size}, 7) and ({t.size},) to match t_ns, "
            f"found {p.shape} and {ok.shape}"
        )
    if window_s is not None and not (np.isfinite(window_s) and window_s > 0):
        raise ArgumentError(f"window_s: expected a positive number of seconds or None, found {window_s}")
    ok = ok & np.all(np.isfinite(p), axis=1)
    in_win = ok & (t >= t0_ns)
    if window_s is not None:
        in_win &= t <= t0_ns + round(window_s * 1e9)
    if not np.any(in_win):
        span = "the recording after t0" if window_s is None else f"{window_s} s after t0"
        span += f" = {t0_ns * 1e-9:.3f} s"
        raise ArgumentError(
            f"static_base_pose: no valid sample within {span} ({int(ok.sum())} valid samples in all); "
            "expected the base body to be tracked at the trajectory start"
        )
    tw, pw = t[in_win], p[in_win]
    pos = pw[:, :3]
    rot = Rotation.from_quat(pw[:, [4, 5, 6, 3]])

    center = np.median(pos, axis=0)
    dist = np.linalg.norm(pos - center, axis=1)
    t_tol = max(outlier_sigma * _MAD_TO_SIGMA * float(np.median(dist)), _MIN_TRANSLATION_TOL_M)
    # A first rotation estimate from all samples, then inliers by angle to it (robust to a few flips).
    r0 = rot.mean()
    ang0 = (r0.inv() * rot).magnitude()
    r_tol = max(outlier_sigma * _MAD_TO_SIGMA * float(np.median(ang0)), _MIN_ROTATION_TOL_RAD)
    inl = (dist <= t_tol) & (ang0 <= r_tol)
    if not np.any(inl):  # degenerate spread: keep the closest sample rather than fail
        inl = np.zeros(dist.size, dtype=bool)
        inl[int(np.argmin(dist + ang0))] = True
    # Rotation.mean is the chordal L2 mean (eigenvector of the summed quaternion outer products).
    r_mean = rot[inl].mean()
    t_mean = np.median(pos[inl], axis=0)
    T = transform_from_rt(r_mean.as_matrix(), t_mean)

    d_all = np.linalg.norm(pos - t_mean, axis=1)
    a_all = (r_mean.inv() * rot).magnitude()
    stats = StaticPoseStats(
        samples=int(in_win.sum()),
        inliers=int(inl.sum()),
        window_start_ns=int(tw[0]),
        window_end_ns=int(tw[-1]),
        translation_rms_m=float(np.sqrt(np.mean(d_all[inl] ** 2))),
        translation_max_m=float(d_all.max()),
        rotation_rms_rad=float(np.sqrt(np.mean(a_all[inl] ** 2))),
        rotation_max_rad=float(a_all.max()),
    )
    return T, stats


def groundtruth_camera_poses(T_W_S0: ArrayLike, T_W_B: ArrayLike, T_B_C: ArrayLike) -> FloatArray:
    """Camera poses in the fixed base frame: ``T_S0_C = T_W_S0^-1 · T_W_B · T_B_C``.

    Args:
        T_W_S0: (4, 4) the fixed base S0 in the mocap world W.
        T_W_B: (M, 4, 4) the camera's rigid body in W per frame; rows may be all-NaN (invalid frames).
        T_B_C: (4, 4) the camera in the rigid body's frame.

    Returns:
        (M, 4, 4) T_S0_C, NaN rows where ``T_W_B`` was NaN.
    """
    A = check_transform("T_W_S0", T_W_S0)
    C = check_transform("T_B_C", T_B_C)
    B = np.asarray(T_W_B, dtype=np.float64)
    if B.ndim != 3 or B.shape[1:] != (4, 4):
        raise ArgumentError(f"T_W_B: expected shape (M, 4, 4), found {B.shape}")
    finite = np.all(np.isfinite(B), axis=(1, 2))
    if np.any(finite):
        check_transform("T_W_B", B[finite])
    out: FloatArray = invert_transform(A) @ B @ C
    out[~finite] = np.nan
    return out


__all__ = ["StaticPoseStats", "groundtruth_camera_poses", "static_base_pose"]
