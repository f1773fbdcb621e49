"""Non-constant-curvature robot shapes: a variable-curvature rod that sags under gravity.

The PCC model (``softpipe.kinematics``) bends every segment with one constant curvature. Real
silicone segments do not: the chambers bend the base and the tip differently, and the
segment's own weight and the camera's pull the backbone towards the vertical. This module
computes such a shape from the same commanded configuration ``q = (Δx, Δy, δL)``:

- Actuation: the curvature PCC would give, κ0 = (-Δy, Δx) / (d L) (components about the local
  x and y axes, 1/m; L = L0 + δL), tapered linearly along the arc, κ_act(s) = κ0 (1 + β (1 - 2 s
  / L)). The taper keeps the mean curvature, so without gravity the tip *orientation* is the PCC
  one and only the positions differ.
- Gravity: an inextensible Kirchhoff rod without shear or torsion (the torsional part of the
  load moment is neglected), linear weight ``w = ρ π r² g`` and a point mass at each camera. The
  bending moment of the load beyond arc position s, taken in the local frame and divided by the
  bending stiffness EI = E π r⁴ / 4, adds to the curvature. The shape depends on the load and
  the load on the shape, so the static equilibrium is found by damped fixed-point iteration.

The backbone is integrated in ``steps`` constant-curvature pieces per segment, each the exact
PCC arc of its own curvature (so with β = 0 and no gravity this reproduces PCC to rounding).
Frames follow docs/conventions.md; lengths m, forces N, moments N m, gravity m/s² in S0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from softpipe.errors import SimulationError
from softpipe.kinematics import Robot, camera_poses, segment_transform

FloatArray = NDArray[np.float64]

MODELS = ("pcc", "rod-sag")


@dataclass(frozen=True)
class RodModel:
    """Material and load of the variable-curvature rod (one set for every segment).

    ``youngs_modulus_pa`` E, ``radius_m`` outer radius r of the solid cylinder, ``density_kg_m3``
    ρ, ``camera_mass_kg`` point mass at each camera, ``taper`` β of the actuation curvature,
    ``steps`` pieces per segment, ``iterations`` most fixed-point iterations.
    """

    youngs_modulus_pa: float = 1.0e5
    radius_m: float = 0.025
    density_kg_m3: float = 1070.0
    camera_mass_kg: float = 0.02
    taper: float = 0.3
    steps: int = 32
    iterations: int = 60

    def __post_init__(self) -> None:
        for name in ("youngs_modulus_pa", "radius_m", "density_kg_m3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise SimulationError(f"rod model {name}: found {v}; expected a finite value > 0")
        if not (
            self.camera_mass_kg >= 0 and abs(self.taper) < 1 and self.steps >= 2 and self.iterations >= 1
        ):
            raise SimulationError(
                f"rod model: found camera_mass_kg={self.camera_mass_kg}, taper={self.taper}, "
                f"steps={self.steps}, iterations={self.iterations}; expected mass >= 0, |taper| < 1, "
                "steps >= 2, iterations >= 1"
            )

    @property
    def bending_stiffness(self) -> float:
        """EI in N m²."""
        return self.youngs_modulus_pa * math.pi * self.radius_m**4 / 4.0

    def linear_weight(self, g: float) -> float:
        """Weight per metre of backbone (N/m) under gravity of magnitude g (m/s²)."""
        return self.density_kg_m3 * math.pi * self.radius_m**2 * g


def _pieces(q: FloatArray, h: FloatArray, d: float) -> FloatArray:
    """Transforms (..., 4, 4) of constant-curvature pieces of arc length h (...,).

    ``q`` (..., 3) holds each piece's (Δx, Δy, 0) with Δ = d θ (θ its bending angle). The
    rotation of a PCC arc depends on θ alone and its translation is proportional to its length,
    so each piece is the unit-length arc with the same θ, translation scaled by h.
    """
    T = np.array(segment_transform(q, 1.0, d), dtype=np.float64)
    T[..., :3, 3] *= np.asarray(h, dtype=np.float64)[..., None]
    return T


def _piece_q(kx: FloatArray, ky: FloatArray, length: FloatArray, d: float) -> FloatArray:
    # Bending about the local axis (kx, ky) by θ = length |k| is the PCC arc with Δ = d θ along
    # u = (ky, -kx) / |k| (the PCC rotation axis is (-u_y, u_x)).
    return np.stack([d * ky * length, -d * kx * length, np.zeros_like(length)], axis=-1)


def rod_camera_poses(
    q: ArrayLike, robot: Robot, model: RodModel, gravity_S0: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Camera poses T_S0_C (N, nC, 4, 4) and backbone points (N, nS * steps + 1, 3) in S0.

    ``q`` (N, nS, 3) commanded configurations; ``gravity_S0`` (3,) gravity in S0 (m/s²), which is
    fixed during a trial (the base only translates).
    """
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim != 3 or qa.shape[1:] != (robot.n_segments, 3) or not np.all(np.isfinite(qa)):
        raise SimulationError(f"q: found shape {qa.shape}; expected finite (N, {robot.n_segments}, 3)")
    g_vec = np.asarray(gravity_S0, dtype=np.float64).reshape(3)
    g = float(np.linalg.norm(g_vec))
    N, nS = qa.shape[0], robot.n_segments
    n = model.steps
    EI = model.bending_stiffness
    L = np.stack([seg.length_m + qa[:, i, 2] for i, seg in enumerate(robot.segments)], axis=1)  # (N, nS)
    if np.any(L <= 0):
        raise SimulationError(f"q: elongation makes a segment length <= 0 (min {L.min():.4g} m)")
    d = np.array([seg.delta_radius_m for seg in robot.segments])
    h = L / n  # (N, nS)
    s_mid = (np.arange(n) + 0.5) / n  # fraction of the arc at each piece's middle
    k0 = np.stack([-qa[:, :, 1], qa[:, :, 0]], axis=-1) / (d[None, :, None] * L[..., None])  # (N, nS, 2)
    k_act = k0[:, :, None, :] * (1.0 + model.taper * (1.0 - 2.0 * s_mid))[None, None, :, None]
    # Point loads: camera masses at their arc positions, lumped onto the piece that holds them.
    point = np.zeros((nS, n))
    for cam in robot.cameras:
        frac = cam.arc_length_m / robot.segments[cam.segment].length_m
        point[cam.segment, min(n - 1, int(frac * n))] += model.camera_mass_kg * g
    w = model.linear_weight(g)
    g_dir = g_vec / g if g > 0 else np.zeros(3)
    k = k_act.copy()
    for _ in range(model.iterations):
        frames, centers = _integrate(k, h, d)
        if g == 0:
            break
        # Load of each piece (N, nS*n, 3): its weight at its centre plus any point mass.
        weight = (w * h[:, :, None] + point[None]).reshape(N, nS * n)[:, :, None] * g_dir
        c = centers.reshape(N, nS * n, 3)
        # M_j = sum_{k>j} (c_k - c_j) x F_k  =  sum_{k>j} c_k x F_k - c_j x sum_{k>j} F_k
        cf = np.cross(c, weight)
        tail_cf = np.cumsum(cf[:, ::-1], axis=1)[:, ::-1] - cf
        tail_f = np.cumsum(weight[:, ::-1], axis=1)[:, ::-1] - weight
        M = tail_cf - np.cross(c, tail_f)
        R = frames.reshape(N, nS * n, 4, 4)[..., :3, :3]
        M_local = np.einsum("nkji,nkj->nki", R, M)[..., :2] / EI
        k_new = k_act + M_local.reshape(N, nS, n, 2)
        change = float(np.abs(k_new - k).max())
        k = 0.5 * k + 0.5 * k_new
        if change < 1e-10:
            break
    else:
        raise SimulationError(
            f"rod model: the gravity sag did not converge in {model.iterations} iterations (last change "
            f"{change:.3g} 1/m); expected a stiffer rod (youngs_modulus_pa={model.youngs_modulus_pa})"
        )
    frames, _ = _integrate(k, h, d)
    # Cameras: the partial piece from the start of the piece that holds the camera.
    out = np.empty((N, robot.n_cameras, 4, 4))
    for ci, cam in enumerate(robot.cameras):
        i = cam.segment
        x = cam.arc_length_m / robot.segments[i].length_m * n
        j = min(n - 1, math.floor(x))
        rest = x - j
        if j > 0:
            start = frames[:, i, j - 1]
        elif i > 0:
            start = frames[:, i - 1, n - 1]
        else:
            start = np.broadcast_to(np.eye(4), (N, 4, 4))
        part_len = h[:, i] * rest
        part = _pieces(_piece_q(k[:, i, j, 0], k[:, i, j, 1], part_len, float(d[i])), part_len, float(d[i]))
        out[:, ci] = start @ part @ cam.T_mount
    pts = np.concatenate([np.zeros((N, 1, 3)), frames.reshape(N, nS * n, 4, 4)[..., :3, 3]], axis=1)
    return out, pts


def _integrate(k: FloatArray, h: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Frames at the end of every piece (N, nS, n, 4, 4) and piece centres (N, nS, n, 3) in S0."""
    N, nS, n, _ = k.shape
    frames = np.empty((N, nS, n, 4, 4))
    centers = np.empty((N, nS, n, 3))
    acc = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
    for i in range(nS):
        for j in range(n):
            half_len = h[:, i] / 2
            half = _pieces(
                _piece_q(k[:, i, j, 0], k[:, i, j, 1], half_len, float(d[i])), half_len, float(d[i])
            )
            full = half @ half  # two halves of one constant-curvature piece
            centers[:, i, j] = (acc @ half)[:, :3, 3]
            acc = acc @ full
            frames[:, i, j] = acc
    return frames, centers


def camera_poses_for(
    model: str,
    q: ArrayLike,
    robot: Robot,
    rod: RodModel | None = None,
    gravity_S0: ArrayLike = (0.0, 0.0, 0.0),
) -> FloatArray:
    """T_S0_C (N, nC, 4, 4) of every camera under deformation ``model`` ('pcc' or 'rod-sag')."""
    if model == "pcc":
        return np.asarray(camera_poses(np.asarray(q, dtype=np.float64), robot), dtype=np.float64)
    if model == "rod-sag":
        return rod_camera_poses(q, robot, rod or RodModel(), gravity_S0)[0]
    raise SimulationError(f"deformation model: found {model!r}; expected one of {list(MODELS)}")
