"""Trajectory metrics: the seed paper's eqs. (10)-(13) and APE/RPE as the ``evo`` package computes them.

Pure computation on arrays; no files. Poses are homogeneous transforms ``T`` of shape (N, 4, 4),
``T_W_C`` (pose of the tracked frame C in the trajectory's world frame W), translations in metres,
angles in radians. The estimate is always compared against the reference pose by pose: ``T_ref[i]``
and ``T_est[i]`` belong to the same instant (see :func:`associate` for pairing by timestamps).

What matches ``evo`` (1.38, ``evo.core``), and how:

- :func:`umeyama_alignment` is ``evo.core.geometry.umeyama_alignment`` (same formulas and the same
  rank test), with points laid out (N, 3) instead of (3, N).
- :func:`align_poses` is ``PosePath3D.align`` / ``align_origin``: Sim(3) scales the estimate's
  translations, then left-multiplies by the SE(3) part; rotations are never scaled.
- :func:`ape` / :func:`rpe` are ``main_ape.ape`` / ``main_rpe.rpe`` for the pose relations listed in
  :data:`RELATION_UNITS`; the APE error pose is ``inv(T_est) @ T_ref``, the RPE error pose
  ``inv(inv(Q_i) Q_j) @ inv(P_i) P_j`` over consecutive index pairs ``(i, i + delta)``.
- :func:`associate` is ``evo.core.sync.associate_trajectories`` (nearest-time rule, the shorter
  trajectory's poses searched in the longer one, ties to the earlier stamp), but on integer
  nanoseconds: a pair exactly ``max_dt`` apart is kept here, where evo's float seconds may drop it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import ArgumentError, EvaluationError
from softpipe.geometry import check_rotation, check_transform, invert_transform, rotation_angle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

AlignMethod = Literal["none", "se3", "sim3", "scale", "origin"]
ALIGN_METHODS: tuple[str, ...] = get_args(AlignMethod)

PoseRelation = Literal[
    "translation_part",
    "rotation_angle_rad",
    "rotation_angle_deg",
    "rotation_part",
    "full_transformation",
    "point_distance",
]
#: Unit of each pose relation's error values ("" = dimensionless), as evo labels them.
RELATION_UNITS: dict[str, str] = {
    "translation_part": "m",
    "rotation_angle_rad": "rad",
    "rotation_angle_deg": "deg",
    "rotation_part": "",
    "full_transformation": "",
    "point_distance": "m",
}


class TimedPoses(Protocol):
    """Anything with timestamps and poses, e.g. :class:`softpipe.sources.trajectory.Trajectory`.

    ``t_ns``: int64 (N,), strictly increasing nanoseconds; ``T``: float64 (N, 4, 4).
    """

    @property
    def t_ns(self) -> IntArray: ...

    @property
    def T(self) -> FloatArray: ...


# ----------------------------------------------------------------------------- input checks


def _points(name: str, value: ArrayLike, min_len: int = 1) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ArgumentError(f"{name}: expected shape (N, 3), found {arr.shape}")
    if len(arr) < min_len:
        raise ArgumentError(f"{name}: expected at least {min_len} points, found {len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise ArgumentError(f"{name}: found non-finite values (NaN or inf); expected finite numbers")
    return arr


def _rotations(name: str, value: ArrayLike, min_len: int = 1) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        raise ArgumentError(f"{name}: expected shape (N, 3, 3), found {arr.shape}")
    if len(arr) < min_len:
        raise ArgumentError(f"{name}: expected at least {min_len} rotations, found {len(arr)}")
    return check_rotation(name, arr)


def _transforms(name: str, value: ArrayLike, min_len: int = 2) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ArgumentError(f"{name}: expected shape (N, 4, 4), found {arr.shape}")
    if len(arr) < min_len:
        raise ArgumentError(f"{name}: expected at least {min_len} poses, found {len(arr)}")
    return check_transform(name, arr)


def _same_length(name_a: str, a: np.ndarray, name_b: str, b: np.ndarray) -> None:
    if len(a) != len(b):
        raise ArgumentError(f"{name_b}: expected {len(a)} entries like {name_a}, found {len(b)}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ArgumentError(f"{name}: expected one of {', '.join(choices)}, found {value!r}")


# ----------------------------------------------------------------------------- paper metrics (10-13)


def path_length(t: ArrayLike) -> float:
    """Length in metres of the polyline through positions ``t`` (N, 3), N >= 1 (0 for one point)."""
    p = _points("t", t)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def e_t_percent(t_est: ArrayLike, t_gt: ArrayLike, path_length_m: float | None = None) -> float:
    """Translation error of eq. (10), in percent of the ground-truth path length.

    ``100 * sqrt(mean ||t_est - t_gt||^2) / l_traj`` with ``t_est``, ``t_gt`` (N, 3) in metres in
    the same frame; ``l_traj`` is ``path_length_m`` or, when None, :func:`path_length` of ``t_gt``.
    """
    est = _points("t_est", t_est, min_len=2)
    gt = _points("t_gt", t_gt, min_len=2)
    _same_length("t_gt", gt, "t_est", est)
    length = path_length(gt) if path_length_m is None else float(path_length_m)
    if not np.isfinite(length) or length <= 0.0:
        raise EvaluationError(
            f"path_length_m: the ground-truth path length is {length} m; expected a positive length "
            "(e_t is relative to it: a motionless reference has no e_t)"
        )
    rmse = float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))))
    return 100.0 * rmse / length


def e_R(R_est: ArrayLike, R_gt: ArrayLike) -> float:
    """Rotation error of eq. (11): ``sqrt(mean ||R_est - R_gt||_F^2)``, dimensionless, R (N, 3, 3)."""
    est = _rotations("R_est", R_est)
    gt = _rotations("R_gt", R_gt)
    _same_length("R_gt", gt, "R_est", est)
    return float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=(1, 2)))))


def e_theta_z_rad(R_est: ArrayLike, R_gt: ArrayLike) -> float:
    """Tip-axis error of eq. (12), radians: ``sqrt(mean arccos(clip(z_est . z_gt, -1, 1))^2)``.

    ``z`` is the third column of each rotation (N, 3, 3): the tracked frame's z axis in the world.
    """
    est = _rotations("R_est", R_est)
    gt = _rotations("R_gt", R_gt)
    _same_length("R_gt", gt, "R_est", est)
    return float(np.sqrt(np.mean(_z_axis_angles(est, gt) ** 2)))


def _z_axis_angles(R_est: FloatArray, R_gt: FloatArray) -> FloatArray:
    """Angles (N,) between the third columns of R_est and R_gt (N, 3, 3), radians.

    Equal to ``arccos(clip(z_est . z_gt, -1, 1))`` for unit axes; atan2(|cross|, dot) is used because
    arccos near 1 loses half the digits (identical axes would give ~1e-8 instead of 0).
    """
    z_est, z_gt = R_est[:, :, 2], R_gt[:, :, 2]
    return np.arctan2(np.linalg.norm(np.cross(z_est, z_gt), axis=1), np.einsum("ni,ni->n", z_est, z_gt))


# ----------------------------------------------------------------------------- alignment


def umeyama_alignment(
    src: ArrayLike, dst: ArrayLike, with_scale: bool = False
) -> tuple[FloatArray, FloatArray, float]:
    """Least-squares ``(R, t, s)`` with ``dst ~ s R src + t`` (Umeyama 1991), as evo computes it.

    ``src``, ``dst``: (N, 3) corresponding points. Returns R (3, 3), t (3,), s (1.0 unless
    ``with_scale``). Raises :class:`EvaluationError` when the cross-covariance has rank < 2 (evo's
    test: fewer than 2 singular values above machine epsilon), e.g. fewer than 3 distinct points.
    """
    x = _points("src", src)
    y = _points("dst", dst)
    if x.shape != y.shape:
        raise ArgumentError(f"dst: expected shape {x.shape} like src, found {y.shape}")
    n, m = x.shape
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    sigma_x = float(np.linalg.norm(x - mean_x) ** 2) / n
    cov_xy = (y - mean_y).T @ (x - mean_x) / n
    u, d, v = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise EvaluationError(
            f"src/dst: degenerate point sets (cross-covariance singular values {d.tolist()}); "
            "Umeyama alignment needs at least 3 non-collinear positions"
        )
    S = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        S[m - 1, m - 1] = -1.0  # keep a right-handed rotation (Kabsch)
    R = u @ S @ v
    s = float(np.trace(np.diag(d) @ S) / sigma_x) if with_scale else 1.0
    t = mean_y - s * (R @ mean_x)
    return R, t, s


@dataclass(frozen=True, eq=False)
class Alignment:
    """A similarity applied to an estimate: ``T' = [R R_i, s R p_i + t]`` for each pose ``[R_i, p_i]``.

    ``method`` is one of :data:`ALIGN_METHODS`; ``rotation`` (3, 3), ``translation`` (3,) metres,
    ``scale`` dimensionless (1 unless ``sim3`` or ``scale``). The identity for ``none``.
    """

    method: str
    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    @property
    def matrix(self) -> FloatArray:
        """The 4x4 Sim(3) matrix ``[s R, t; 0, 1]`` (evo's ``alignment_transformation_sim3``)."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def apply(self, T: ArrayLike) -> FloatArray:
        """Aligned copies of poses T (N, 4, 4); rotations stay orthonormal."""
        arr = np.asarray(T, dtype=np.float64)
        out = arr.copy()
        out[:, :3, :3] = self.rotation @ arr[:, :3, :3]
        out[:, :3, 3] = self.scale * (arr[:, :3, 3] @ self.rotation.T) + self.translation
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "rotation": self.rotation.tolist(),
            "translation_m": self.translation.tolist(),
            "scale": float(self.scale),
        }


def align_poses(T_ref: ArrayLike, T_est: ArrayLike, method: str = "none") -> Alignment:
    """The alignment of the estimate onto the reference that evo's ``--align/--correct_scale`` options make.

    ``none``: identity. ``se3``: Umeyama rigid fit of the positions (``--align``). ``sim3``: with scale
    (``--align --correct_scale``). ``scale``: the Umeyama scale alone (``--correct_scale``).
    ``origin``: ``T_ref[0] inv(T_est[0])`` (``--align_origin``). Poses (N, 4, 4), paired by index.
    """
    _check_choice("align", method, ALIGN_METHODS)
    ref = _transforms("T_ref", T_ref, min_len=1)
    est = _transforms("T_est", T_est, min_len=1)
    _same_length("T_ref", ref, "T_est", est)
    if method == "none":
        return Alignment("none")
    if method == "origin":
        M = ref[0] @ invert_transform(est[0])
        return Alignment("origin", M[:3, :3].copy(), M[:3, 3].copy(), 1.0)
    R, t, s = umeyama_alignment(est[:, :3, 3], ref[:, :3, 3], with_scale=method in ("sim3", "scale"))
    if method == "scale":
        return Alignment("scale", np.eye(3), np.zeros(3), s)
    return Alignment(method, R, t, s)


# ----------------------------------------------------------------------------- APE / RPE


@dataclass(frozen=True)
class ErrorStatistics:
    """evo's statistics of an error array: rmse, mean, median, std (population), min, max, sse."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @classmethod
    def from_errors(cls, errors: ArrayLike) -> ErrorStatistics:
        e = np.asarray(errors, dtype=np.float64)
        if e.ndim != 1 or e.size == 0:
            raise ArgumentError(f"errors: expected a non-empty 1-D array, found shape {e.shape}")
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=float(np.sum(e**2)),
        )

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in ("rmse", "mean", "median", "std", "min", "max", "sse")}


@dataclass(frozen=True, eq=False)
class PoseError:
    """Per-pair errors of one metric and relation, with evo's statistics.

    ``kind``: "ape" or "rpe"; ``relation``: a key of :data:`RELATION_UNITS`; ``unit``; ``errors`` (M,);
    ``pairs`` (M, 2) int: the pose indices (i, j) compared (j == i for APE, j = i + delta for RPE);
    ``alignment``: what was applied to the estimate first; ``stats``.
    """

    kind: str
    relation: str
    unit: str
    errors: FloatArray
    pairs: IntArray
    alignment: Alignment
    stats: ErrorStatistics


def _relation_errors(E: FloatArray, relation: str) -> FloatArray:
    """Error values of error poses E (M, 4, 4) for one relation (evo's definitions)."""
    if relation == "translation_part":
        return np.linalg.norm(E[:, :3, 3], axis=1)
    if relation == "rotation_angle_rad":
        return rotation_angle(E[:, :3, :3])
    if relation == "rotation_angle_deg":
        return np.rad2deg(rotation_angle(E[:, :3, :3]))
    if relation == "rotation_part":
        return np.linalg.norm(E[:, :3, :3] - np.eye(3), axis=(1, 2))
    if relation == "full_transformation":
        return np.linalg.norm(E - np.eye(4), axis=(1, 2))
    raise ArgumentError(f"relation: expected one of {', '.join(RELATION_UNITS)}, found {relation!r}")


def ape(
    T_ref: ArrayLike, T_est: ArrayLike, relation: str = "translation_part", align: str = "none"
) -> PoseError:
    """Absolute pose error, as ``evo_ape`` (``main_ape.ape``) computes it.

    ``T_ref``, ``T_est``: (N, 4, 4) poses paired by index, N >= 2. The estimate is aligned first
    (:func:`align_poses`); then for each pose ``E_i = inv(T_est_i) T_ref_i``, and the error is
    ``||p_est - p_ref||`` (translation_part, point_distance, metres), the angle of E's rotation
    (rotation_angle_rad / _deg), ``||R_E - I||_F`` (rotation_part) or ``||E - I||_F``
    (full_transformation).
    """
    _check_choice("relation", relation, tuple(RELATION_UNITS))
    ref = _transforms("T_ref", T_ref)
    est = _transforms("T_est", T_est)
    _same_length("T_ref", ref, "T_est", est)
    alignment = align_poses(ref, est, align)
    est_a = alignment.apply(est)
    if relation in ("translation_part", "point_distance"):
        errors = np.linalg.norm(est_a[:, :3, 3] - ref[:, :3, 3], axis=1)
    else:
        errors = _relation_errors(invert_transform(est_a) @ ref, relation)
    idx = np.arange(len(ref), dtype=np.int64)
    return PoseError(
        "ape",
        relation,
        RELATION_UNITS[relation],
        errors,
        np.stack([idx, idx], axis=1),
        alignment,
        ErrorStatistics.from_errors(errors),
    )


def rpe_pairs(n_poses: int, delta: int = 1, all_pairs: bool = False) -> IntArray:
    """Index pairs (M, 2) of evo's RPE, delta in frames: ``(0, d), (d, 2d), ...``, or all ``(i, i + d)``."""
    if isinstance(delta, bool) or not isinstance(delta, int | np.integer) or delta < 1:
        raise ArgumentError(f"delta: expected a positive whole number of frames, found {delta!r}")
    if all_pairs:
        i = np.arange(0, n_poses - delta, dtype=np.int64)
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n_poses, delta, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def rpe(
    T_ref: ArrayLike,
    T_est: ArrayLike,
    relation: str = "translation_part",
    delta: int = 1,
    all_pairs: bool = False,
    align: str = "none",
) -> PoseError:
    """Relative pose error over ``delta`` frames, as ``evo_rpe`` (``main_rpe.rpe``) computes it.

    ``T_ref``, ``T_est``: (N, 4, 4) paired by index. After alignment, for each pair (i, j) of
    :func:`rpe_pairs`: ``E = inv(inv(Q_i) Q_j) inv(P_i) P_j`` with Q the reference and P the estimate;
    errors as in :func:`ape`; point_distance is ``| ||q_j - q_i|| - ||p_j - p_i|| |``.
    """
    _check_choice("relation", relation, tuple(RELATION_UNITS))
    ref = _transforms("T_ref", T_ref)
    est = _transforms("T_est", T_est)
    _same_length("T_ref", ref, "T_est", est)
    pairs = rpe_pairs(len(ref), delta, all_pairs)
    if len(pairs) == 0:
        raise EvaluationError(f"delta: {delta} frames leaves no pose pair among {len(ref)} poses")
    alignment = align_poses(ref, est, align)
    est_a = alignment.apply(est)
    i, j = pairs[:, 0], pairs[:, 1]
    if relation == "point_distance":
        d_ref = np.linalg.norm(ref[j, :3, 3] - ref[i, :3, 3], axis=1)
        d_est = np.linalg.norm(est_a[j, :3, 3] - est_a[i, :3, 3], axis=1)
        errors = np.abs(d_ref - d_est)
    else:
        Q_rel = invert_transform(ref[i]) @ ref[j]
        P_rel = invert_transform(est_a[i]) @ est_a[j]
        errors = _relation_errors(invert_transform(Q_rel) @ P_rel, relation)
    return PoseError(
        "rpe",
        relation,
        RELATION_UNITS[relation],
        errors,
        pairs,
        alignment,
        ErrorStatistics.from_errors(errors),
    )


# ----------------------------------------------------------------------------- association


def associate(t_ref_ns: ArrayLike, t_est_ns: ArrayLike, max_dt_ns: int) -> tuple[IntArray, IntArray]:
    """Pair poses by nearest timestamp, with the rule of ``evo.core.sync.associate_trajectories``.

    ``t_ref_ns``, ``t_est_ns``: int64 (N,), (M,) strictly increasing nanoseconds. The shorter list
    (the estimate when lengths are equal) is walked in order; each stamp takes the nearest stamp of
    the other list within ``max_dt_ns`` (inclusive; on a tie the earlier one). Returns index arrays
    ``(i_ref, i_est)`` of equal length, ordered by the walked list; an index of the longer list can
    repeat, as in evo.
    """
    ref = _stamps("t_ref_ns", t_ref_ns)
    est = _stamps("t_est_ns", t_est_ns)
    if isinstance(max_dt_ns, bool) or not isinstance(max_dt_ns, int | np.integer) or max_dt_ns < 0:
        raise ArgumentError(f"max_dt_ns: expected a non-negative whole number of ns, found {max_dt_ns!r}")
    est_longer = len(est) > len(ref)
    short, long_ = (ref, est) if est_longer else (est, ref)
    idx_short, idx_long = _match_nearest(short, long_, int(max_dt_ns))
    return (idx_short, idx_long) if est_longer else (idx_long, idx_short)


def _stamps(name: str, value: ArrayLike) -> IntArray:
    arr = np.asarray(value)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ArgumentError(
            f"{name}: expected a non-empty 1-D integer array of ns, found {arr.dtype} {arr.shape}"
        )
    arr = arr.astype(np.int64)
    if np.any(np.diff(arr) <= 0):
        k = int(np.argmax(np.diff(arr) <= 0)) + 1
        raise ArgumentError(
            f"{name}: timestamps must increase strictly; entry {k} is {arr[k]} after {arr[k - 1]}"
        )
    return arr


def _match_nearest(s1: IntArray, s2: IntArray, max_diff: int) -> tuple[IntArray, IntArray]:
    """Vectorised copy of evo's ``matching_time_indices`` (sorted branch) on integer stamps."""
    inside = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    idx = np.minimum(np.searchsorted(s2, s1, side="right"), len(s2) - 1)
    diff_ub = s2[idx] - s1
    has_lb = idx > 0
    # Python ints would overflow nothing here; int64 differences of real stamps stay far from the limits.
    diff_lb = np.where(has_lb, s1 - s2[np.maximum(idx - 1, 0)], np.iinfo(np.int64).max)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = inside & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(keep).astype(np.int64), best[keep].astype(np.int64)


# ----------------------------------------------------------------------------- one comparison


@dataclass(frozen=True, eq=False)
class Comparison:
    """Every metric of one estimate against one reference, on poses already paired by index.

    Paper metrics (``e_t_percent``, ``e_R``, ``e_theta_z_rad``) and APE are computed after the same
    ``alignment``; ``path_length_m`` is the reference's path length over the paired poses. The
    per-pose arrays (``ape_translation.errors`` ...) serve plots.
    """

    alignment: Alignment
    path_length_m: float
    e_t_percent: float
    e_R: float
    e_theta_z_rad: float
    ape_translation: PoseError
    ape_rotation: PoseError
    rpe_translation: PoseError
    rpe_rotation: PoseError
    theta_z_errors_rad: FloatArray

    def summary(self) -> dict[str, Any]:
        """A JSON-ready dict: the headline numbers plus evo's full statistics of each APE/RPE."""
        return {
            "pairs": len(self.ape_translation.errors),
            "align": self.alignment.method,
            "alignment": self.alignment.as_dict(),
            "sim3_scale": float(self.alignment.scale) if self.alignment.method == "sim3" else None,
            "path_length_m": self.path_length_m,
            "e_t_percent": self.e_t_percent,
            "e_R": self.e_R,
            "e_theta_z_rad": self.e_theta_z_rad,
            "ape_translation_rmse_m": self.ape_translation.stats.rmse,
            "ape_rotation_rmse_rad": self.ape_rotation.stats.rmse,
            "rpe_translation_rmse_m": self.rpe_translation.stats.rmse,
            "rpe_rotation_rmse_rad": self.rpe_rotation.stats.rmse,
            "rpe_delta_frames": int(self.rpe_translation.pairs[0, 1] - self.rpe_translation.pairs[0, 0]),
            "ape_translation_m": self.ape_translation.stats.as_dict(),
            "ape_rotation_rad": self.ape_rotation.stats.as_dict(),
            "rpe_translation_m": self.rpe_translation.stats.as_dict(),
            "rpe_rotation_rad": self.rpe_rotation.stats.as_dict(),
        }


def compare_poses(T_ref: ArrayLike, T_est: ArrayLike, align: str = "none", delta: int = 1) -> Comparison:
    """All metrics of ``T_est`` against ``T_ref`` (both (N, 4, 4), paired by index, N >= 2)."""
    ref = _transforms("T_ref", T_ref)
    est = _transforms("T_est", T_est)
    _same_length("T_ref", ref, "T_est", est)
    alignment = align_poses(ref, est, align)
    est_a = alignment.apply(est)
    length = path_length(ref[:, :3, 3])
    # APE/RPE are computed on the already aligned estimate, so they run with align="none" and
    # the alignment is recorded once; the result equals evo's align-then-measure.
    ape_t = ape(ref, est_a, "translation_part")
    ape_r = ape(ref, est_a, "rotation_angle_rad")
    rpe_t = rpe(ref, est_a, "translation_part", delta=delta)
    rpe_r = rpe(ref, est_a, "rotation_angle_rad", delta=delta)
    return Comparison(
        alignment=alignment,
        path_length_m=length,
        e_t_percent=e_t_percent(est_a[:, :3, 3], ref[:, :3, 3], length),
        e_R=e_R(est_a[:, :3, :3], ref[:, :3, :3]),
        e_theta_z_rad=e_theta_z_rad(est_a[:, :3, :3], ref[:, :3, :3]),
        ape_translation=_with_alignment(ape_t, alignment),
        ape_rotation=_with_alignment(ape_r, alignment),
        rpe_translation=_with_alignment(rpe_t, alignment),
        rpe_rotation=_with_alignment(rpe_r, alignment),
        theta_z_errors_rad=_z_axis_angles(est_a[:, :3, :3], ref[:, :3, :3]),
    )


def _with_alignment(err: PoseError, alignment: Alignment) -> PoseError:
    return PoseError(err.kind, err.relation, err.unit, err.errors, err.pairs, alignment, err.stats)


def compare_trajectories(
    ref: TimedPoses,
    est: TimedPoses,
    align: str = "none",
    max_dt_s: float = 0.01,
    delta: int = 1,
    ref_name: str = "reference",
    est_name: str = "estimate",
) -> dict[str, Any]:
    """Associate two timed trajectories (:func:`associate`) and return :meth:`Comparison.summary`.

    ``max_dt_s``: largest timestamp difference of a pair, seconds (rounded to whole ns). Extra keys:
    ``ref_poses``, ``est_poses`` (before association), ``max_dt_s``. Raises :class:`EvaluationError`
    (naming ``ref_name`` / ``est_name``) when fewer than 2 pairs are found.
    """
    if not np.isfinite(max_dt_s) or max_dt_s < 0:
        raise ArgumentError(f"max_dt_s: expected a finite non-negative number of seconds, found {max_dt_s!r}")
    _check_choice("align", align, ALIGN_METHODS)
    i_ref, i_est = associate(ref.t_ns, est.t_ns, round(max_dt_s * 1e9))
    if len(i_ref) < 2:
        raise EvaluationError(
            f"{est_name} vs {ref_name}: {len(i_ref)} pose pairs within {max_dt_s} s of each other; "
            "expected at least 2 (check the timestamps' units and clocks, or raise --max-dt)"
        )
    result = compare_poses(
        np.asarray(ref.T)[i_ref], np.asarray(est.T)[i_est], align=align, delta=delta
    ).summary()
    result.update({"ref_poses": len(ref.t_ns), "est_poses": len(est.t_ns), "max_dt_s": float(max_dt_s)})
    return result
