"""Robot motion for the simulator: Table I trajectories, the calibration move, start poses.

Time: a trial runs on the *motion clock* ``tau`` (s), 0 at the first video frame. The lateral
calibration move fills ``[0, t0)``; the Table I trajectory starts at ``t0`` with the robot
straight. Before 0 and after the end the robot holds still, so motion capture can run longer
than the video.

Trajectories (seed paper eqs. 8-9, DESIGN.md section 5), frame k = 1..n_t at ``t0 + (k-1)/fps``::

    Δx = L0 A_x sin(2π F_x (k-1) / n_t)      Δy = L0 A_y sin(2π F_y (k-1) / n_t)

evaluated here for continuous k so that poses exist at every motion-capture sample. Lengths
are metres, angles radians. Configurations are ``q`` (..., nS, 3) = (Δx, Δy, δL) per segment.

The Δ radius d of a study (docs/simulation.md): the paper's robot is 20 mm thick, d = 10 mm.
Table I at A_x = 0.1 would bend a 1.00 m segment by θ = Δ / d = 10 rad, so the study scales d
with L0 (``delta_radius_for_length``): d = 10 mm x L0 / 0.15 m, which keeps the 15 cm case as
the paper states it and gives every length the same bending angles (θ_max = 1.5 rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from softpipe.errors import SimulationError
from softpipe.geometry import transform_from_rt

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Trajectory:
    """One row of Table I: amplitudes A (fractions of L0) and frequencies F (cycles per n_t)."""

    name: str
    ax: float
    ay: float
    fx: float
    fy: float


TABLE_I: dict[str, Trajectory] = {
    "traj1": Trajectory("traj1", 0.10, 0.00, 0.5, 0.0),  # planar side bending
    "traj2": Trajectory("traj2", 0.05, 0.05, 1.0, 0.5),  # an "8" with the tip
    "traj3": Trajectory("traj3", 0.05, 0.05, 2.0, 1.0),  # one lobe of the "8", twice
}

PAPER_DIAMETER_M = 0.020
PAPER_LENGTH_M = 0.15
START_POSITION_STD_M = (0.5, 0.2, 0.4)
CALIB_MOVE_START, CALIB_MOVE_END = 0.1, 0.6  # fractions of t0 between which the base moves
START_EULER_XYZ_STD_RAD = (0.05, 0.13, 1.17)


def delta_radius_for_length(length_m: float) -> float:
    """d (m) of the simulation study for a segment of rest length ``length_m`` (see module doc)."""
    if not (math.isfinite(length_m) and length_m > 0):
        raise SimulationError(f"segment length_m: found {length_m}; expected a length > 0 m")
    return PAPER_DIAMETER_M / 2 * length_m / PAPER_LENGTH_M


def trajectory(name: str) -> Trajectory:
    """The Table I trajectory called ``name`` (traj1, traj2, traj3)."""
    if name not in TABLE_I:
        raise SimulationError(f"trajectory: found {name!r}; expected one of {sorted(TABLE_I)}")
    return TABLE_I[name]


def delta_xy(traj: Trajectory, length_m: float, k: ArrayLike, n_t: int = 120) -> FloatArray:
    """(Δx, Δy) (..., 2) in m at (continuous) frame numbers ``k`` (1-based, eq. 8-9)."""
    if not (math.isfinite(length_m) and length_m > 0):
        raise SimulationError(f"segment length_m: found {length_m}; expected a length > 0 m")
    if n_t < 2:
        raise SimulationError(f"n_t: found {n_t}; expected at least 2 trajectory frames")
    kk = np.asarray(k, dtype=np.float64)
    phase = 2 * np.pi * (kk - 1.0) / n_t
    return np.stack(
        [length_m * traj.ax * np.sin(traj.fx * phase), length_m * traj.ay * np.sin(traj.fy * phase)], axis=-1
    )


def min_jerk(s: ArrayLike) -> FloatArray:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1], clamped outside."""
    x = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return np.asarray(x**3 * (10 - 15 * x + 6 * x**2), dtype=np.float64)


@dataclass(frozen=True)
class SegmentMotion:
    """What one segment does: a Table I trajectory, rotated by ``angle_rad`` about the segment's z
    and scaled by ``scale``, with an elongation δL = ``elongation`` x L0 x (Δ / Δ_amp)^2, Δ_amp
    the trajectory's amplitude (pressurising the chambers lengthens the segment as it bends;
    quadratic so that δL is smooth where the tip passes the straight pose; 0 for inextensible
    segments)."""

    trajectory: Trajectory
    length_m: float
    angle_rad: float = 0.0
    scale: float = 1.0
    elongation: float = 0.0


@dataclass(frozen=True)
class Motion:
    """A whole trial's motion on the motion clock ``tau`` (s).

    ``calib_frames`` frames of lateral move (base translating by ``baseline_m`` along the base x,
    straight robot, min-jerk between 10 % and 60 % of t0, resting at S0 from there to ``t0``),
    then ``n_t`` trajectory frames at ``fps``.
    """

    segments: tuple[SegmentMotion, ...]
    fps: float = 30.0
    n_t: int = 120
    calib_frames: int = 60
    baseline_m: float = 0.05

    def __post_init__(self) -> None:
        if not self.segments:
            raise SimulationError("motion segments: found none; expected at least one segment")
        for i, s in enumerate(self.segments):
            if not (math.isfinite(s.length_m) and s.length_m > 0):
                raise SimulationError(f"motion segments[{i}].length_m: found {s.length_m}; expected > 0 m")
        if self.calib_frames < 0 or self.n_t < 2 or not self.fps > 0:
            raise SimulationError(
                f"motion: found calib_frames={self.calib_frames}, n_t={self.n_t}, fps={self.fps}; "
                "expected calib_frames >= 0, n_t >= 2, fps > 0"
            )
        if self.calib_frames > 0 and not self.baseline_m > 0:
            raise SimulationError(f"motion baseline_m: found {self.baseline_m}; expected > 0 m")

    @property
    def t0(self) -> float:
        """Motion-clock time (s) of the first trajectory frame, after the calibration move."""
        return self.calib_frames / self.fps

    @property
    def n_frames(self) -> int:
        return self.calib_frames + self.n_t

    @property
    def duration(self) -> float:
        """Time (s) of the last frame."""
        return (self.n_frames - 1) / self.fps

    def frame_times(self) -> FloatArray:
        """Motion-clock times (n_frames,) of the video frames."""
        return np.arange(self.n_frames) / self.fps

    def q(self, tau: ArrayLike) -> FloatArray:
        """Commanded configurations (..., nS, 3) = (Δx, Δy, δL) in m at motion-clock times ``tau``."""
        t = np.asarray(tau, dtype=np.float64)
        k = np.clip((t - self.t0) * self.fps + 1.0, 1.0, float(self.n_t))
        out = np.zeros((*t.shape, len(self.segments), 3))
        for i, s in enumerate(self.segments):
            dxy = s.scale * delta_xy(s.trajectory, s.length_m, k, self.n_t)
            c, sn = math.cos(s.angle_rad), math.sin(s.angle_rad)
            out[..., i, 0] = c * dxy[..., 0] - sn * dxy[..., 1]
            out[..., i, 1] = sn * dxy[..., 0] + c * dxy[..., 1]
            if s.elongation:
                amp = s.scale * s.length_m * math.hypot(s.trajectory.ax, s.trajectory.ay)
                out[..., i, 2] = s.elongation * s.length_m * (dxy[..., 0] ** 2 + dxy[..., 1] ** 2) / amp**2
        return out

    def base_offset(self, tau: ArrayLike) -> FloatArray:
        """Base translation (..., 3) in S0 (m) at ``tau``: from -baseline along x to 0 at t0."""
        t = np.asarray(tau, dtype=np.float64)
        out = np.zeros((*t.shape, 3))
        if self.calib_frames > 0:
            # Still for the first tenth, moving until 60 % of the way to t0, then still: the base
            # must rest for a while before t0, where S0 is read off its motion-capture body
            # (and a real robot is fixed to its mount before the trajectory starts).
            s = (t / self.t0 - CALIB_MOVE_START) / (CALIB_MOVE_END - CALIB_MOVE_START)
            out[..., 0] = -self.baseline_m * (1.0 - min_jerk(s))
        return out

    def theta_max(self, delta_radii_m: ArrayLike) -> FloatArray:
        """Largest bending angle (nS,) in rad of each segment over the trajectory frames."""
        d = np.asarray(delta_radii_m, dtype=np.float64)
        tau = self.t0 + np.linspace(0.0, (self.n_t - 1) / self.fps, 20 * self.n_t)
        q = self.q(tau)
        return np.asarray(np.hypot(q[..., 0], q[..., 1]).max(axis=0) / d, dtype=np.float64)


def start_poses(
    seed: int,
    nominal_T_E_S0: FloatArray,
    count: int = 7,
    position_std_m: tuple[float, float, float] = START_POSITION_STD_M,
    euler_xyz_std_rad: tuple[float, float, float] = START_EULER_XYZ_STD_RAD,
    bounds_E: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None,
) -> FloatArray:
    """``count`` start poses T_E_S0 (count, 4, 4) of the robot base in the scene, seeded.

    Positions: the nominal one plus normal offsets of std ``position_std_m`` along E's x, y, z
    (clipped to ``bounds_E``, ((xmin, xmax), (ymin, ymax), (zmin, zmax)), when given).
    Orientations: extrinsic XYZ Euler angles of std ``euler_xyz_std_rad`` about E's axes, applied
    to the nominal orientation (the paper's 1.17 rad is about the vertical: where the robot looks).
    """
    if count < 1:
        raise SimulationError(f"start pose count: found {count}; expected >= 1")
    rng = np.random.default_rng([seed, 303])
    out = np.empty((count, 4, 4))
    for i in range(count):
        dp = rng.normal(0.0, position_std_m)
        ang = rng.normal(0.0, euler_xyz_std_rad)
        p = nominal_T_E_S0[:3, 3] + dp
        if bounds_E is not None:
            p = np.clip(p, [b[0] for b in bounds_E], [b[1] for b in bounds_E])
        R = Rotation.from_euler("xyz", ang).as_matrix() @ nominal_T_E_S0[:3, :3]
        out[i] = transform_from_rt(R, p)
    return out


def map_sweep(
    n_frames: int,
    span_m: float = 0.25,
    lift_m: float = 0.12,
    yaw_deg: float = 55.0,
    pitch_deg: float = 40.0,
    move_frames: int = 40,
    cycles: int = 2,
    ramp: float = 0.6,
) -> NDArray[np.float64]:
    """Camera poses of a scene-mapping video, relative to its first pose: (n_frames, 4, 4) T_C0_C.

    What a user records before the trials to give monocular SLAM a map of the scene: first a
    sideways move of ``span_m`` along the camera's x axis (``move_frames`` frames, at rest at both
    ends; SLAM initialises on it), then a sweep in which the camera keeps moving sideways
    (``span_m`` either way, ``cycles`` times) and up and down (``lift_m``, ``cycles + 1`` times)
    while it turns left and right (up to ``yaw_deg``, ``cycles`` times) and up and down (up to
    ``pitch_deg``, ``cycles + 1`` times). The turn grows from nothing to its full size over the
    first ``ramp`` of the sweep, so that each new view borders what is mapped already: a sweep
    at full size from its start (a 1:2 Lissajous figure) lost ORB-SLAM3 within 25 frames on 2 of
    5 paper-sim rooms, this one tracked 97-98 % of 400 frames on 4 of 4. Every direction the
    view turns to is seen from places ``span_m`` apart, which gives the parallax to triangulate it.
    """
    if n_frames < move_frames + 10 or move_frames < 2 or cycles < 1 or not 0.0 < ramp <= 1.0:
        raise SimulationError(
            f"map_sweep: n_frames={n_frames}, move_frames={move_frames}, cycles={cycles}, ramp={ramp}; "
            "expected move_frames >= 2, n_frames >= move_frames + 10, cycles >= 1, 0 < ramp <= 1"
        )
    poses = np.empty((n_frames, 4, 4))
    for k in range(move_frames):
        u = k / (move_frames - 1)  # smoothstep: at rest at both ends
        poses[k] = transform_from_rt(np.eye(3), [span_m * u * u * (3.0 - 2.0 * u), 0.0, 0.0])
    n = n_frames - move_frames
    for k in range(n):
        s = (k + 1) / n
        grow = min(1.0, s / ramp)
        a, b = 2 * math.pi * cycles * s, 2 * math.pi * (cycles + 1) * s
        R = Rotation.from_euler(
            "yx", [yaw_deg * grow * math.sin(a), pitch_deg * grow * math.sin(b)], degrees=True
        ).as_matrix()
        poses[move_frames + k] = transform_from_rt(R, [span_m * math.cos(a), -lift_m * math.sin(b), 0.0])
    return poses
