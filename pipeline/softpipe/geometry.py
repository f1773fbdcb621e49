"""SE(3) and SO(3) helpers, vectorised over leading axes.

Conventions (docs/conventions.md): ``T_a_b`` is the pose of frame b in frame a, a 4x4
homogeneous matrix mapping points in b to a. Quaternions are scalar-first ``(w, x, y, z)``,
unit, and canonicalised to ``w >= 0``. Poses in tables are ``(tx, ty, tz, qw, qx, qy, qz)``.
Rotations are delegated to :class:`scipy.spatial.transform.Rotation`; what is here is the
array plumbing, validation and naming.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from softpipe.errors import ArgumentError

FloatArray = NDArray[np.float64]

POSE_COLUMNS: tuple[str, ...] = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")


def _as_float_array(name: str, value: ArrayLike, tail: tuple[int, ...]) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim < len(tail) or arr.shape[arr.ndim - len(tail) :] != tail:
        raise ArgumentError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ArgumentError(f"{name}: found non-finite values (NaN or inf); expected finite numbers")
    return arr


def check_rotation(name: str, R: ArrayLike, atol: float = 1e-6) -> FloatArray:
    """Validate rotation matrices of shape (..., 3, 3): orthonormal with determinant +1."""
    arr = _as_float_array(name, R, (3, 3))
    eye = np.einsum("...ji,...jk->...ik", arr, arr)
    err = np.abs(eye - np.eye(3)).max(initial=0.0)
    det = np.linalg.det(arr) if arr.size else np.ones(0)
    if err > atol or np.any(det < 0):
        raise ArgumentError(
            f"{name}: not a rotation matrix (max |R^T R - I| = {err:.3g}, min det = "
            f"{np.min(det, initial=1.0):.3g}); expected orthonormal with det +1"
        )
    return arr


def check_transform(name: str, T: ArrayLike, atol: float = 1e-6) -> FloatArray:
    """Validate homogeneous transforms of shape (..., 4, 4)."""
    arr = _as_float_array(name, T, (4, 4))
    check_rotation(name + " (rotation block)", arr[..., :3, :3], atol=atol)
    bottom = arr[..., 3, :]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > atol:
        raise ArgumentError(f"{name}: last row must be (0, 0, 0, 1)")
    return arr


def canonical_quat_wxyz(q: ArrayLike) -> FloatArray:
    """Normalise quaternions (..., 4) in (w, x, y, z) order and flip them to w >= 0."""
    arr = _as_float_array("q_wxyz", q, (4,))
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ArgumentError("q_wxyz: found a zero quaternion; expected unit quaternions")
    arr = arr / norm
    sign = np.where(arr[..., :1] < 0, -1.0, 1.0)
    return arr * sign


def matrix_from_quat_wxyz(q: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) in (w, x, y, z) order."""
    arr = canonical_quat_wxyz(q)
    shape = arr.shape[:-1]
    flat = arr.reshape(-1, 4)
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix() if flat.size else np.zeros((0, 3, 3))
    return R.reshape(*shape, 3, 3)


def quat_wxyz_from_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternions (..., 4) in (w, x, y, z) order with w >= 0 from rotations (..., 3, 3)."""
    arr = check_rotation("R", R, atol=1e-5)
    shape = arr.shape[:-2]
    flat = arr.reshape(-1, 3, 3)
    if not flat.size:
        return np.zeros((*shape, 4))
    xyzw = Rotation.from_matrix(flat).as_quat()
    q = xyzw[:, [3, 0, 1, 2]]
    return canonical_quat_wxyz(q).reshape(*shape, 4)


def transform_from_rt(R: ArrayLike, t: ArrayLike) -> FloatArray:
    """Homogeneous transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R_arr = np.asarray(R, dtype=np.float64)
    t_arr = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R_arr.shape[:-2], t_arr.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R_arr
    T[..., :3, 3] = t_arr
    T[..., 3, 3] = 1.0
    return T


def transform_from_pose7(pose: ArrayLike) -> FloatArray:
    """Transforms (..., 4, 4) from poses (..., 7) laid out as (tx, ty, tz, qw, qx, qy, qz)."""
    arr = _as_float_array("pose", pose, (7,))
    return transform_from_rt(matrix_from_quat_wxyz(arr[..., 3:]), arr[..., :3])


def pose7_from_transform(T: ArrayLike) -> FloatArray:
    """Poses (..., 7) as (tx, ty, tz, qw, qx, qy, qz), qw >= 0, from transforms (..., 4, 4)."""
    arr = _as_float_array("T", T, (4, 4))
    out = np.empty((*arr.shape[:-2], 7))
    out[..., :3] = arr[..., :3, 3]
    out[..., 3:] = quat_wxyz_from_matrix(arr[..., :3, :3])
    return out


def pose7_or_nan(T: ArrayLike) -> FloatArray:
    """Poses (N, 7) from transforms (N, 4, 4) that may be NaN (untracked): NaN rows stay NaN."""
    arr = np.asarray(T, dtype=np.float64)
    out = np.full((arr.shape[0], 7), np.nan)
    ok = np.isfinite(arr).all(axis=(1, 2))
    if ok.any():
        out[ok] = pose7_from_transform(arr[ok])
    return out


def invert_transform(T: ArrayLike) -> FloatArray:
    """Inverse of rigid transforms (..., 4, 4) using R^T (exact for rigid motions)."""
    arr = np.asarray(T, dtype=np.float64)
    R_t = np.swapaxes(arr[..., :3, :3], -1, -2)
    t = arr[..., :3, 3]
    return transform_from_rt(R_t, -np.einsum("...ij,...j->...i", R_t, t))


def compose(*transforms: ArrayLike) -> FloatArray:
    """Product T1 @ T2 @ ... of transforms, broadcasting over leading axes."""
    if not transforms:
        return np.eye(4)
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply transforms (..., 4, 4) to points (..., 3)."""
    T_arr = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...j->...i", T_arr[..., :3, :3], p) + T_arr[..., :3, 3]


def rotation_angle(R: ArrayLike) -> FloatArray:
    """Rotation angle in radians (0..pi) of rotation matrices (..., 3, 3), robust near 0 and pi."""
    arr = np.asarray(R, dtype=np.float64)
    # atan2(|sin|, cos) is well conditioned at both ends, unlike arccos((tr - 1) / 2).
    cos = (np.trace(arr, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [arr[..., 2, 1] - arr[..., 1, 2], arr[..., 0, 2] - arr[..., 2, 0], arr[..., 1, 0] - arr[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def skew(v: ArrayLike) -> FloatArray:
    """Skew-symmetric matrices (..., 3, 3) with skew(v) @ w == cross(v, w)."""
    a = np.asarray(v, dtype=np.float64)
    S = np.zeros((*a.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


def transform_from_mount(translation_m: ArrayLike, rotation_wxyz: ArrayLike) -> FloatArray:
    """A 4x4 transform from a trial.yaml-style ``{translation_m, rotation_wxyz}`` pair."""
    t = _as_float_array("translation_m", translation_m, (3,))
    q = _as_float_array("rotation_wxyz", rotation_wxyz, (4,))
    return transform_from_rt(matrix_from_quat_wxyz(q), t)
