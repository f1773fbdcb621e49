"""Piecewise Constant Curvature (PCC) kinematics in the Delta parametrisation, with elongation.

Segment i has the configuration ``q_i = (Δx, Δy, δL)`` in metres: Δx, Δy are the differences of
the arc lengths at radial distance ``d`` from the centerline along the base's x and y axes, δL
is the elongation. With ``θ = Δ / d`` (bending angle, rad), ``Δ = hypot(Δx, Δy)`` and the arc
length ``L = L0 + δL``, the pose of the segment tip ``Si`` in its base ``S(i-1)`` is
(DESIGN.md section 5, docs/method.md)::

    a = Δx / d,  b = Δy / d,  u = θ² = a² + b²
    f1(u) = (1 - cos θ) / θ²      f2(u) = sin θ / θ
    R = I - f1 · [[a², ab, 0], [ab, b², 0], [0, 0, u]] + f2 · [[0, 0, a], [0, 0, b], [-a, -b, 0]]
    t = L · (a f1, b f1, f2)

which is the paper's eq. (1) with the 0/0 at Δ = 0 removed: f1 and f2 (and their derivatives
g1 = f1', g2 = f2' with respect to u) are entire functions of u = θ², evaluated with a Taylor
series for u < 2.25 and the closed forms above it, so pose and Jacobian are smooth in (Δx, Δy)
through the straight configuration. Bends up to θ = 2π and beyond are valid.

A frame at arc length ``l`` along a segment of rest length ``L0`` (the camera's ``Sč`` frame,
eq. 2) is the same formula with ``q_č = (l / L0) q`` and ``L0`` replaced by ``l``: constant
curvature makes it the point at fraction ``l / L0`` of the bent arc.

Every function is vectorised over leading axes of ``q``; all arrays are float64, lengths in
metres, angles in radians. Frames follow docs/conventions.md (``T_a_b`` maps points in b to a).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import ArgumentError
from softpipe.geometry import check_transform

FloatArray = NDArray[np.float64]

__all__ = [
    "Camera",
    "Robot",
    "Segment",
    "backbone",
    "camera_poses",
    "camera_transform",
    "camera_transform_jacobian",
    "chain_transforms",
    "pcc_functions",
    "segment_transform",
    "segment_transform_jacobian",
]

# Below this value of u = θ² (θ < 1.5 rad) the Taylor series is used. There the 11-term series
# is exact to ~1e-19 (first omitted term of f2: 2.25^11 / 23! ≈ 3e-19) and above it the closed
# forms lose at most a few ulp to cancellation (the numerator of g1 is ~0.18 against terms of
# ~0.9), so both branches agree to ~1e-15 relative at the switch (tests/test_kinematics.py).
_SERIES_U_MAX = 2.25
_N_TERMS = 11


def _series_coefficients() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    k = np.arange(_N_TERMS)
    sign = (-1.0) ** k
    fact = np.array([math.factorial(n) for n in range(2 * _N_TERMS + 6)], dtype=np.float64)
    c_f1 = sign / fact[2 * k + 2]  # (1 - cos θ)/θ² = Σ (-u)^k / (2k+2)!
    c_f2 = sign / fact[2 * k + 1]  # sin θ / θ     = Σ (-u)^k / (2k+1)!
    c_g1 = -sign * (k + 1) / fact[2 * k + 4]  # d f1 / du
    c_g2 = -sign * (k + 1) / fact[2 * k + 3]  # d f2 / du
    # Horner evaluation wants the highest power first.
    return c_f1[::-1].copy(), c_f2[::-1].copy(), c_g1[::-1].copy(), c_g2[::-1].copy()


_C_F1, _C_F2, _C_G1, _C_G2 = _series_coefficients()


def _horner(coeffs: FloatArray, u: FloatArray) -> FloatArray:
    out = np.full_like(u, coeffs[0])
    for c in coeffs[1:]:
        out *= u
        out += c
    return out


def _series(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    return _horner(_C_F1, u), _horner(_C_F2, u), _horner(_C_G1, u), _horner(_C_G2, u)


def _closed(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    th = np.sqrt(u)
    s, c = np.sin(th), np.cos(th)
    one_minus_c = 2.0 * np.sin(0.5 * th) ** 2  # no cancellation, unlike 1 - cos
    return one_minus_c / u, s / th, (0.5 * th * s - one_minus_c) / (u * u), (th * c - s) / (2.0 * th * u)


def pcc_functions(u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The four scalar functions of u = θ² (rad²) that the PCC transform is built from.

    Returns ``(f1, f2, g1, g2)`` with ``f1 = (1 - cos θ)/θ²``, ``f2 = sin θ / θ``, ``g1 = df1/du``
    and ``g2 = df2/du``, each of the shape of ``u`` (u >= 0). Smooth at u = 0 (f1 = 1/2, f2 = 1,
    g1 = -1/24, g2 = -1/6).
    """
    u = np.asarray(u, dtype=np.float64)
    small = u < _SERIES_U_MAX
    # Each element takes one branch; a batch that lies wholly in one branch skips the other.
    if np.all(small):
        return _series(u)
    if not np.any(small):
        return _closed(u)
    lo = _series(np.where(small, u, 0.0))
    hi = _closed(np.where(small, _SERIES_U_MAX, u))  # dummy argument: never divides by zero
    f1, f2, g1, g2 = (np.where(small, x, y) for x, y in zip(lo, hi, strict=True))
    return f1, f2, g1, g2


def _pcc_soa(
    a: FloatArray, b: FloatArray, L: FloatArray, jacobian: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Rotation and translation entries with the sample axes last ("structure of arrays").

    ``a = Δx/d``, ``b = Δy/d`` (rad) and the arc length ``L`` (m) share a shape S. Returns
    ``R`` (3, 3, *S), ``t`` (3, *S) and, with ``jacobian``, ``dR`` (2, 3, 3, *S) (d/da, d/db) and
    ``dt`` (3, 3, *S) (d/da, d/db, d/dL); otherwise two empty arrays. This layout keeps every
    operation on contiguous per-sample arrays, which the batched projection relies on for speed.
    """
    u = a * a + b * b
    f1, f2, g1, g2 = pcc_functions(u)
    shape = a.shape
    # R = I - f1 M + f2 K with M = [[a², ab, 0], [ab, b², 0], [0, 0, u]] and
    # K = [[0, 0, a], [0, 0, b], [-a, -b, 0]]; t = L (a f1, b f1, f2).
    R = np.empty((3, 3, *shape))
    f1a, f1b, f2a, f2b = f1 * a, f1 * b, f2 * a, f2 * b
    R[0, 0] = 1.0 - f1a * a
    R[0, 1] = -f1a * b
    R[1, 0] = R[0, 1]
    R[1, 1] = 1.0 - f1b * b
    R[2, 2] = 1.0 - f1 * u
    R[0, 2] = f2a
    R[1, 2] = f2b
    R[2, 0] = -f2a
    R[2, 1] = -f2b
    t = np.empty((3, *shape))
    t[0] = L * f1a
    t[1] = L * f1b
    t[2] = L * f2
    if not jacobian:
        return R, t, np.empty(0), np.empty(0)
    dR = np.empty((2, 3, 3, *shape))
    dt = np.empty((3, 3, *shape))
    ab, aa, bb = a * b, a * a, b * b
    # d f(u)/da = 2 a g(u); dM/da = [[2a, b, 0], [b, 0, 0], [0, 0, 2a]], dK/da = e1 e3ᵀ - e3 e1ᵀ,
    # and the same with a <-> b, e1 <-> e2 for d/db.
    h1, h2 = 2.0 * a * g1, 2.0 * a * g2
    D = dR[0]
    D[0, 0] = -h1 * aa - 2.0 * f1a
    D[0, 1] = -h1 * ab - f1b
    D[1, 0] = D[0, 1]
    D[1, 1] = -h1 * bb
    D[2, 2] = -h1 * u - 2.0 * f1a
    D[0, 2] = h2 * a + f2
    D[1, 2] = h2 * b
    D[2, 0] = -D[0, 2]
    D[2, 1] = -D[1, 2]
    dt[0, 0] = L * (a * h1 + f1)
    dt[0, 1] = L * (b * h1)
    dt[0, 2] = L * h2
    h1, h2 = 2.0 * b * g1, 2.0 * b * g2
    D = dR[1]
    D[0, 0] = -h1 * aa
    D[0, 1] = -h1 * ab - f1a
    D[1, 0] = D[0, 1]
    D[1, 1] = -h1 * bb - 2.0 * f1b
    D[2, 2] = -h1 * u - 2.0 * f1b
    D[0, 2] = h2 * a
    D[1, 2] = h2 * b + f2
    D[2, 0] = -D[0, 2]
    D[2, 1] = -D[1, 2]
    dt[1, 0] = L * (a * h1)
    dt[1, 1] = L * (b * h1 + f1)
    dt[1, 2] = L * h2
    dt[2, 0] = f1a
    dt[2, 1] = f1b
    dt[2, 2] = f2
    return R, t, dR, dt


def _pcc_core(a: FloatArray, b: FloatArray, L: FloatArray, jacobian: bool) -> tuple[FloatArray, FloatArray]:
    """Transform (..., 4, 4) from a = Δx/d, b = Δy/d (rad) and arc length L (m).

    With ``jacobian`` also returns d T / d(a, b, L) as (..., 3, 4, 4); otherwise an empty array.
    """
    R, t, dR, dt = _pcc_soa(a, b, L, jacobian)
    nd = a.ndim
    T = np.zeros((*a.shape, 4, 4))
    T[..., :3, :3] = np.moveaxis(R, (0, 1), (nd, nd + 1))
    T[..., :3, 3] = np.moveaxis(t, 0, nd)
    T[..., 3, 3] = 1.0
    if not jacobian:
        return T, np.empty(0)
    dT = np.zeros((*a.shape, 3, 4, 4))
    dT[..., :2, :3, :3] = np.moveaxis(dR, (0, 1, 2), (nd, nd + 1, nd + 2))
    dT[..., :3, :3, 3] = np.moveaxis(dt, (0, 1), (nd, nd + 1))
    return T, dT


def _check_q(name: str, q: ArrayLike) -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise ArgumentError(f"{name}: expected shape (..., 3) holding (Δx, Δy, δL) in m, found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ArgumentError(f"{name}: found non-finite values (NaN or inf); expected finite numbers")
    return arr


def _check_positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ArgumentError(f"{name}: expected a positive number, found {value!r}") from err
    if not math.isfinite(v) or v <= 0.0:
        raise ArgumentError(f"{name}: expected a finite number > 0, found {value!r}")
    return v


def _check_arc_length(q: FloatArray, rest_length_m: float) -> None:
    if q.size and np.min(q[..., 2]) <= -rest_length_m:
        raise ArgumentError(
            f"q[..., 2] (δL): found {float(np.min(q[..., 2]))!r}, expected δL > -L0 = {-rest_length_m!r} "
            "(the arc length L0 + δL must be > 0)"
        )


def _arc_transform(
    q: FloatArray, rest_length_m: float, delta_radius_m: float, fraction: float, jacobian: bool
) -> tuple[FloatArray, FloatArray]:
    """Pose of the centerline frame at fraction ``fraction`` of the arc, and d T / d q (..., 3, 4, 4)."""
    # eq. (2): q_č = ρ q and L0 -> ρ L0, so the arc length is ρ (L0 + δL).
    scale = fraction / delta_radius_m
    a = q[..., 0] * scale
    b = q[..., 1] * scale
    L = fraction * (rest_length_m + q[..., 2])
    T, dT = _pcc_core(a, b, L, jacobian)
    if jacobian:
        dT[..., 0:2, :, :] *= scale
        dT[..., 2, :, :] *= fraction
    return T, dT


def segment_transform(q: ArrayLike, length_m: float, delta_radius_m: float) -> FloatArray:
    """Pose ``T_S(i-1)_Si`` (..., 4, 4) of a segment's tip in its base frame.

    ``q`` (..., 3) is ``(Δx, Δy, δL)`` in m; ``length_m`` is the rest length L0 (m) and
    ``delta_radius_m`` the radial distance d of the Δ arcs from the centerline (m).
    """
    arr = _check_q("q", q)
    L0 = _check_positive("length_m", length_m)
    d = _check_positive("delta_radius_m", delta_radius_m)
    _check_arc_length(arr, L0)
    return _arc_transform(arr, L0, d, 1.0, jacobian=False)[0]


def segment_transform_jacobian(
    q: ArrayLike, length_m: float, delta_radius_m: float
) -> tuple[FloatArray, FloatArray]:
    """``T_S(i-1)_Si`` (..., 4, 4) and its analytic derivative ``dT/dq`` (..., 3, 4, 4).

    ``dT[..., j, :, :]`` is the derivative with respect to ``q[..., j]`` (Δx, Δy, δL; per metre).
    """
    arr = _check_q("q", q)
    L0 = _check_positive("length_m", length_m)
    d = _check_positive("delta_radius_m", delta_radius_m)
    _check_arc_length(arr, L0)
    return _arc_transform(arr, L0, d, 1.0, jacobian=True)


def _readonly(a: ArrayLike) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Segment:
    """One PCC segment: ``name``, rest length ``length_m`` (L0, m), ``delta_radius_m`` (d, m).

    ``extensible=False`` pins the elongation δL to 0 in the projection.
    """

    name: str
    length_m: float
    delta_radius_m: float
    extensible: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "length_m", _check_positive(f"segment {self.name!r} length_m", self.length_m)
        )
        object.__setattr__(
            self,
            "delta_radius_m",
            _check_positive(f"segment {self.name!r} delta_radius_m", self.delta_radius_m),
        )


@dataclass(frozen=True, eq=False)
class Camera:
    """A camera on segment ``segment`` (0-based index, base to tip) at ``arc_length_m`` (l_c, m).

    ``T_mount`` (4, 4) is ``T_Sč_C``: the camera's OpenCV optical frame in the centerline frame
    at the camera's arc length. Stored read-only.
    """

    name: str
    segment: int
    arc_length_m: float
    T_mount: FloatArray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        if (
            isinstance(self.segment, bool)
            or not isinstance(self.segment, int | np.integer)
            or self.segment < 0
        ):
            raise ArgumentError(
                f"camera {self.name!r} segment: expected a segment index >= 0, found {self.segment!r}"
            )
        object.__setattr__(self, "segment", int(self.segment))
        object.__setattr__(
            self, "arc_length_m", _check_positive(f"camera {self.name!r} arc_length_m", self.arc_length_m)
        )
        T = np.asarray(self.T_mount, dtype=np.float64)
        if T.shape != (4, 4):
            raise ArgumentError(f"camera {self.name!r} T_mount: expected shape (4, 4), found {T.shape}")
        check_transform(f"camera {self.name!r} T_mount", T)
        object.__setattr__(self, "T_mount", _readonly(T))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            (self.name, self.segment, self.arc_length_m) == (other.name, other.segment, other.arc_length_m)
        ) and bool(np.array_equal(self.T_mount, other.T_mount))

    def __hash__(self) -> int:
        return hash((self.name, self.segment, self.arc_length_m, self.T_mount.tobytes()))


@dataclass(frozen=True)
class Robot:
    """A chain of PCC segments (base to tip) and the cameras riding on them.

    Validated on construction: at least one segment, unique names, every camera on an existing
    segment with ``0 < arc_length_m <= length_m`` of that segment.
    """

    segments: tuple[Segment, ...]
    cameras: tuple[Camera, ...] = ()

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        cams = tuple(self.cameras)
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "cameras", cams)
        if not segs:
            raise ArgumentError("robot segments: expected at least one segment, found none")
        for i, s in enumerate(segs):
            if not isinstance(s, Segment):
                raise ArgumentError(f"robot segments[{i}]: expected a Segment, found {type(s).__name__}")
        for i, c in enumerate(cams):
            if not isinstance(c, Camera):
                raise ArgumentError(f"robot cameras[{i}]: expected a Camera, found {type(c).__name__}")
        for kind, names in (("segment", [s.name for s in segs]), ("camera", [c.name for c in cams])):
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise ArgumentError(f"robot {kind} names: expected unique names, found duplicates {dup}")
        for c in cams:
            if c.segment >= len(segs):
                raise ArgumentError(
                    f"camera {c.name!r} segment: index {c.segment} out of range; the robot has "
                    f"{len(segs)} segment(s)"
                )
            L0 = segs[c.segment].length_m
            if c.arc_length_m > L0 * (1.0 + 1e-12):
                raise ArgumentError(
                    f"camera {c.name!r} arc_length_m: found {c.arc_length_m}, expected 0 < arc_length_m <= "
                    f"{L0} (length_m of segment {segs[c.segment].name!r})"
                )

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def n_cameras(self) -> int:
        return len(self.cameras)

    def segment_index(self, name: str) -> int:
        """0-based index of the segment called ``name``."""
        for i, s in enumerate(self.segments):
            if s.name == name:
                return i
        raise ArgumentError(
            f"segment name: found {name!r}, expected one of {[s.name for s in self.segments]}"
        )

    def camera_index(self, name: str) -> int:
        """0-based index of the camera called ``name``."""
        for i, c in enumerate(self.cameras):
            if c.name == name:
                return i
        raise ArgumentError(f"camera name: found {name!r}, expected one of {[c.name for c in self.cameras]}")


def _check_robot(robot: Any) -> Robot:
    if not isinstance(robot, Robot):
        raise ArgumentError(f"robot: expected a softpipe.kinematics.Robot, found {type(robot).__name__}")
    return robot


def _check_camera_index(robot: Robot, camera_index: int) -> Camera:
    if isinstance(camera_index, bool) or not isinstance(camera_index, int | np.integer):
        raise ArgumentError(f"camera_index: expected an int, found {camera_index!r}")
    if not 0 <= camera_index < robot.n_cameras:
        raise ArgumentError(
            f"camera_index: found {camera_index}, expected 0 <= camera_index < {robot.n_cameras}"
        )
    return robot.cameras[int(camera_index)]


def camera_transform_jacobian(q: ArrayLike, robot: Robot, camera_index: int) -> tuple[FloatArray, FloatArray]:
    """``T_S(i-1)_C`` (..., 4, 4) of camera ``camera_index`` in its segment's base, and d/dq_i.

    ``q`` (..., 3) is the configuration of the camera's segment i. The derivative has shape
    (..., 3, 4, 4), ``[..., j]`` with respect to ``q[..., j]``. Eq. (2) then the mount (eq. 4).
    """
    robot = _check_robot(robot)
    cam = _check_camera_index(robot, camera_index)
    arr = _check_q("q", q)
    seg = robot.segments[cam.segment]
    _check_arc_length(arr, seg.length_m)
    T, dT = _arc_transform(arr, seg.length_m, seg.delta_radius_m, cam.arc_length_m / seg.length_m, True)
    return T @ cam.T_mount, dT @ cam.T_mount


def camera_transform(q: ArrayLike, robot: Robot, camera_index: int) -> FloatArray:
    """``T_S(i-1)_C`` (..., 4, 4): camera ``camera_index`` in the base of its segment, q (..., 3)."""
    robot = _check_robot(robot)
    cam = _check_camera_index(robot, camera_index)
    arr = _check_q("q", q)
    seg = robot.segments[cam.segment]
    _check_arc_length(arr, seg.length_m)
    T = _arc_transform(arr, seg.length_m, seg.delta_radius_m, cam.arc_length_m / seg.length_m, False)[0]
    return T @ cam.T_mount


def _check_chain_q(q: ArrayLike, robot: Robot) -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (robot.n_segments, 3):
        raise ArgumentError(
            f"q: expected shape (..., {robot.n_segments}, 3) (frames, segments, (Δx, Δy, δL)), "
            f"found {arr.shape}"
        )
    arr = _check_q("q", arr)
    for i, seg in enumerate(robot.segments):
        _check_arc_length(arr[..., i, :], seg.length_m)
    return arr


def _chain(q: FloatArray, robot: Robot) -> FloatArray:
    T = np.empty((*q.shape[:-1], 4, 4))
    acc = np.broadcast_to(np.eye(4), (*q.shape[:-2], 4, 4))
    for i, seg in enumerate(robot.segments):
        acc = acc @ _arc_transform(q[..., i, :], seg.length_m, seg.delta_radius_m, 1.0, False)[0]
        T[..., i, :, :] = acc
    return T


def chain_transforms(q: ArrayLike, robot: Robot) -> FloatArray:
    """``T_S0_Si`` (..., nS, 4, 4) for every segment tip, from q (..., nS, 3)."""
    robot = _check_robot(robot)
    return _chain(_check_chain_q(q, robot), robot)


def _base_frames(T_tips: FloatArray) -> FloatArray:
    """``T_S0_S(i-1)`` (..., nS, 4, 4) from the tips ``T_S0_Si``: identity for segment 1."""
    base = np.empty_like(T_tips)
    base[..., 0, :, :] = np.eye(4)
    base[..., 1:, :, :] = T_tips[..., :-1, :, :]
    return base


def camera_poses(q: ArrayLike, robot: Robot) -> FloatArray:
    """``T_S0_C`` (..., nC, 4, 4) of every camera, from q (..., nS, 3)."""
    robot = _check_robot(robot)
    arr = _check_chain_q(q, robot)
    base = _base_frames(_chain(arr, robot))
    out = np.empty((*arr.shape[:-2], robot.n_cameras, 4, 4))
    for k, cam in enumerate(robot.cameras):
        seg = robot.segments[cam.segment]
        T = _arc_transform(
            arr[..., cam.segment, :], seg.length_m, seg.delta_radius_m, cam.arc_length_m / seg.length_m, False
        )[0]
        out[..., k, :, :] = base[..., cam.segment, :, :] @ T @ cam.T_mount
    return out


def backbone(
    q: ArrayLike, robot: Robot, samples_per_segment: int = 20
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The whole centerline in S0.

    Returns ``(s, points, frames)``: ``s`` (M,) the rest-length coordinate along the robot (m,
    0 at the base, ``sum(L0)`` at the tip; the deformed arc length of a sample is ``s`` scaled by
    ``(L0 + δL) / L0`` within its segment), ``points`` (..., M, 3) and ``frames`` (..., M, 4, 4)
    the centerline positions and frames ``T_S0_S(s)``; ``M = nS * samples_per_segment + 1``
    (the base, then ``samples_per_segment`` evenly spaced samples per segment ending at its tip).
    """
    robot = _check_robot(robot)
    arr = _check_chain_q(q, robot)
    if isinstance(samples_per_segment, bool) or not isinstance(samples_per_segment, int | np.integer):
        raise ArgumentError(f"samples_per_segment: expected an int >= 1, found {samples_per_segment!r}")
    n = int(samples_per_segment)
    if n < 1:
        raise ArgumentError(f"samples_per_segment: expected an int >= 1, found {n}")
    lead = arr.shape[:-2]
    base = _base_frames(_chain(arr, robot))
    frac = np.arange(1, n + 1) / n  # (n,)
    s_parts = [np.zeros(1)]
    frame_parts = [np.broadcast_to(np.eye(4), (*lead, 1, 4, 4))]
    s0 = 0.0
    for i, seg in enumerate(robot.segments):
        qi = arr[..., i, :]
        # One arc transform per sample fraction, broadcast over the leading axes.
        a = qi[..., None, 0] * frac / seg.delta_radius_m
        b = qi[..., None, 1] * frac / seg.delta_radius_m
        L = frac * (seg.length_m + qi[..., None, 2])
        T_local = _pcc_core(a, b, L, False)[0]  # (..., n, 4, 4)
        frame_parts.append(base[..., i, None, :, :] @ T_local)
        s_parts.append(s0 + frac * seg.length_m)
        s0 += seg.length_m
    frames = np.concatenate(frame_parts, axis=-3)
    return np.concatenate(s_parts), frames[..., :3, 3].copy(), frames
