"""SE(3) interpolation of sampled poses at query times, never extrapolating.

Poses are ``(tx, ty, tz, qw, qx, qy, qz)`` rows (metres, scalar-first unit quaternions) of one
frame pair ``T_a_b``, sampled at ``int64`` nanosecond times. Rotation is interpolated by
spherical linear interpolation (:class:`scipy.spatial.transform.Slerp`, which follows the
shorter arc whatever the quaternion signs), translation linearly, both between the two valid
samples that bracket a query. A query is invalid (NaN pose, ``valid=False``) when it lies
outside the span of valid samples or inside a gap between valid samples longer than
``max_gap_s``; a query that falls exactly on a valid sample is valid whatever the gaps beside it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from softpipe.errors import ArgumentError
from softpipe.geometry import FloatArray, canonical_quat_wxyz

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


def as_time_ns(name: str, t: ArrayLike) -> IntArray:
    """Validate a 1-D integer nanosecond time array and return it as int64."""
    arr = np.asarray(t)
    if arr.ndim != 1:
        raise ArgumentError(f"{name}: expected a 1-D array of int64 nanoseconds, found shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ArgumentError(f"{name}: expected integer nanoseconds, found dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


def interpolate_poses(
    t_src_ns: ArrayLike,
    pose_src: ArrayLike,
    valid: ArrayLike,
    t_query_ns: ArrayLike,
    max_gap_s: float,
) -> tuple[FloatArray, BoolArray]:
    """Interpolate poses at query times.

    Args:
        t_src_ns: (N,) int64 sample times, ns, strictly increasing.
        pose_src: (N, 7) poses ``tx, ty, tz, qw, qx, qy, qz`` (m, unit quaternion); rows may be NaN
            where ``valid`` is False.
        valid: (N,) bool, False for missing / occluded samples (also forced False for non-finite rows).
        t_query_ns: (M,) int64 query times, ns, any order, on the same clock as ``t_src_ns``.
        max_gap_s: longest time between two valid samples that may be bridged, s (> 0).

    Returns:
        ``(pose (M, 7), valid (M,))``: interpolated poses with ``qw >= 0``, NaN rows where invalid.
    """
    t_src = as_time_ns("t_src_ns", t_src_ns)
    t_q = as_time_ns("t_query_ns", t_query_ns)
    pose = np.asarray(pose_src, dtype=np.float64)
    ok = np.asarray(valid)
    n = t_src.shape[0]
    if pose.shape != (n, 7):
        raise ArgumentError(f"pose_src: expected shape ({n}, 7) to match t_src_ns, found {pose.shape}")
    if ok.shape != (n,) or ok.dtype != np.bool_:
        raise ArgumentError(f"valid: expected a bool array of shape ({n},), found {ok.dtype} {ok.shape}")
    if not (np.isfinite(max_gap_s) and max_gap_s > 0):
        raise ArgumentError(f"max_gap_s: expected a positive number of seconds, found {max_gap_s}")
    if n > 1 and np.any(np.diff(t_src) <= 0):
        i = int(np.argmax(np.diff(t_src) <= 0))
        raise ArgumentError(
            f"t_src_ns: expected strictly increasing times, found t[{i + 1}] = {t_src[i + 1]} <= "
            f"t[{i}] = {t_src[i]}"
        )
    ok = ok & np.all(np.isfinite(pose), axis=1)
    tv, pv = t_src[ok], pose[ok]
    m = t_q.shape[0]
    out = np.full((m, 7), np.nan)
    out_valid = np.zeros(m, dtype=bool)
    if tv.size == 0 or m == 0:
        return out, out_valid
    norms = np.linalg.norm(pv[:, 3:], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        i = int(np.flatnonzero(ok)[np.argmax(np.abs(norms - 1.0))])
        raise ArgumentError(
            f"pose_src[{i}]: quaternion norm {np.linalg.norm(pose[i, 3:]):.6g}, expected a unit quaternion"
        )

    exact = np.zeros(m, dtype=bool)
    j = np.searchsorted(tv, t_q, side="left")
    hit = j < tv.size
    exact[hit] = tv[j[hit]] == t_q[hit]
    inside = (t_q >= tv[0]) & (t_q <= tv[-1])
    # Bracketing pair (lo, lo+1) for the queries strictly between samples.
    lo = np.clip(np.searchsorted(tv, t_q, side="right") - 1, 0, max(tv.size - 2, 0))
    max_gap_ns = max_gap_s * 1e9
    if tv.size >= 2:
        gap_ok = (tv[lo + 1] - tv[lo]).astype(np.float64) <= max_gap_ns
    else:
        gap_ok = np.zeros(m, dtype=bool)
    use = exact | (inside & gap_ok)
    if not np.any(use):
        return out, out_valid

    # Relative float seconds keep sub-ns precision for recordings of days.
    t0 = tv[0]
    ts = (tv - t0).astype(np.float64) * 1e-9
    tq = (t_q[use] - t0).astype(np.float64) * 1e-9
    quat = canonical_quat_wxyz(pv[:, 3:])
    if tv.size == 1:
        out[use] = pv[0]
    else:
        rot = Rotation.from_quat(quat[:, [1, 2, 3, 0]])
        xyzw = Slerp(ts, rot)(tq).as_quat()
        out[use, 3:] = canonical_quat_wxyz(xyzw[:, [3, 0, 1, 2]])
        for k in range(3):
            out[use, k] = np.interp(tq, ts, pv[:, k])
    # Exact hits take the sample itself (no round-off from the interpolant).
    ex = np.flatnonzero(exact)
    if ex.size:
        out[ex, :3] = pv[j[ex], :3]
        out[ex, 3:] = quat[j[ex]]
    out_valid[use] = True
    return out, out_valid


__all__ = ["as_time_ns", "interpolate_poses"]
