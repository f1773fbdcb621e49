"""Study presets: the trials ``softpipe simulate --study NAME`` writes, as :class:`TrialPlan` lists.

- ``paper-sim``: the seed paper's simulation study. 3 Table I trajectories x L0 in {0.15, 0.30,
  1.00} m x 7 start poses in a furnished room; 640x480, 60 calibration + 120 trajectory frames,
  inextensible PCC segment, d scaled with L0 (``motion.delta_radius_for_length``).
- ``paper-lab``: the lab set-up. L0 = 0.11 m, d = 21 mm, extensible, hanging from the top of a
  750 mm cage above printed checkerboards; Pi camera v2 at 1080p; the variable-curvature rod
  with gravity sag; 3 trajectories x 2 runs.
- ``demo``: one small lab-like trial at 640x360 (well under 2 MB), with a ROS2 bag beside the CSV.
- ``multi-segment``: three 0.15 m segments, a camera at each tip, in the room; 3 trajectories.

Scene frame E is z-up (``softpipe.sim.scenes``); the motion-capture world W is Motive's Y-up
frame, ``T_W_E`` below.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import SimulationError
from softpipe.geometry import transform_from_rt
from softpipe.sim.camera import PinholeCamera
from softpipe.sim.deform import MODELS, RodModel
from softpipe.sim.motion import (
    TABLE_I,
    Motion,
    SegmentMotion,
    delta_radius_for_length,
    start_poses,
    trajectory,
)
from softpipe.sim.render import RenderOptions

FloatArray = NDArray[np.float64]

STUDIES = ("paper-sim", "paper-lab", "demo", "multi-segment")
GRAVITY_E = (0.0, 0.0, -9.81)
# The paper's Blender renders have no motion blur (Blender's default); sensor noise, exposure
# drift, vignetting and distortion stay on. The other presets keep every realism effect.
PAPER_SIM_RENDER = RenderOptions(motion_blur=False)

# E (z up) -> W (Motive, y up): x_W = x_E, y_W = z_E, z_W = -y_E, origin 1.2 m off in x_W/z_W.
T_W_E = transform_from_rt(
    np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]), np.array([0.8, 0.0, -1.2])
)


@dataclass(frozen=True)
class SegmentPlan:
    name: str
    length_m: float
    delta_radius_m: float
    extensible: bool


@dataclass(frozen=True)
class CameraPlan:
    """A camera on segment index ``segment`` at ``arc_length_m``; mount T_Sč_C is the identity
    (optical axis along the backbone, as in the paper); ``ring`` is the rigid body near it."""

    name: str
    segment: int
    arc_length_m: float
    ring: str


@dataclass(frozen=True)
class TrialPlan:
    """Everything needed to write one trial; a plain value, picklable for worker processes."""

    name: str
    study: str
    seed: int
    scene: str  # "room" | "cage"
    scene_seed: int
    camera: PinholeCamera
    segments: tuple[SegmentPlan, ...]
    cameras: tuple[CameraPlan, ...]
    motion: Motion
    deformation: str  # one of deform.MODELS
    T_E_S0: FloatArray
    rod: RodModel = field(default_factory=RodModel)
    render: RenderOptions = field(default_factory=RenderOptions)
    dropped_frames: int = 2
    write_bag: bool = False
    crf: int = 20
    tags: tuple[tuple[str, str | int | float], ...] = ()
    # Frames of a scene-mapping video per camera (0: none), from the camera's straight pose at the
    # trajectory start (softpipe.sim.motion.map_sweep); trial.yaml names it as the camera's map_video.
    map_frames: int = 0

    def __post_init__(self) -> None:
        if self.deformation not in MODELS:
            raise SimulationError(
                f"trial {self.name}: deformation {self.deformation!r}; expected one of {MODELS}"
            )
        for s in self.segments:
            if not (math.isfinite(s.length_m) and s.length_m > 0):
                raise SimulationError(
                    f"trial {self.name}: segment {s.name} length_m={s.length_m}; expected > 0 m"
                )
            if not (math.isfinite(s.delta_radius_m) and 0 < s.delta_radius_m < s.length_m):
                raise SimulationError(
                    f"trial {self.name}: segment {s.name} delta_radius_m={s.delta_radius_m}; expected "
                    f"0 < d < L0 = {s.length_m} m"
                )
        for c in self.cameras:
            if not 0 <= c.segment < len(self.segments):
                raise SimulationError(
                    f"trial {self.name}: camera {c.name} on segment {c.segment}; no such segment"
                )
            L0 = self.segments[c.segment].length_m
            if not 0 < c.arc_length_m <= L0:
                raise SimulationError(
                    f"trial {self.name}: camera {c.name} arc_length_m={c.arc_length_m}; "
                    f"expected in (0, {L0}] m"
                )


def _room_nominal() -> FloatArray:
    # Base at 1.3 m height near the room's back half, backbone (S0 z) along +x_E (horizontal),
    # S0 x = -y_E so the calibration move is sideways, S0 y = -z_E so the image is upright.
    R = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return transform_from_rt(R, np.array([-1.5, 0.0, 1.3]))


def _cage_base(rng: np.random.Generator | None) -> FloatArray:
    # Hanging from the cage top (z_E = 0.75): S0 z = -z_E (down), x = x_E, y = -y_E.
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    t = np.array([0.0, 0.0, 0.75])
    if rng is not None:  # remounted for each run: a few mm and a few degrees apart
        yaw = rng.normal(0.0, 0.05)
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        t = t + np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), 0.0])
    return transform_from_rt(R, t)


def _single(
    length_m: float, d: float, extensible: bool
) -> tuple[tuple[SegmentPlan, ...], tuple[CameraPlan, ...]]:
    return (SegmentPlan("seg1", length_m, d, extensible),), (CameraPlan("tip", 0, length_m, "tip_ring"),)


def _sim_camera() -> PinholeCamera:
    # The paper's Blender camera: 30 mm lens on a 36 mm sensor (61.9 degrees); a mild barrel.
    return PinholeCamera.from_fov(
        640, 480, 2 * math.degrees(math.atan(18.0 / 30.0)), (-0.04, 0.01, 0.0, 0.0, 0.0)
    )


def paper_sim(
    seed: int,
    lengths_m: tuple[float, ...] = (0.15, 0.30, 1.00),
    n_poses: int = 7,
    n_t: int = 120,
    trajectories: tuple[str, ...] = tuple(TABLE_I),
) -> list[TrialPlan]:
    """The simulation study (see module doc)."""
    for L0 in lengths_m:
        if not (math.isfinite(L0) and L0 > 0):
            raise SimulationError(f"paper-sim lengths_m: found {L0}; expected lengths > 0 m")
    poses = start_poses(seed, _room_nominal(), n_poses, bounds_E=((-2.5, 0.0), (-1.2, 1.2), (0.7, 2.0)))
    plans = []
    for tname in trajectories:
        for L0 in lengths_m:
            d = delta_radius_for_length(L0)
            segs, cams = _single(L0, d, False)
            motion = Motion(
                (SegmentMotion(trajectory(tname), L0),), n_t=n_t, calib_frames=60, baseline_m=0.5 * L0
            )
            for p in range(n_poses):
                name = f"sim_{tname}_L{round(L0 * 100):03d}_p{p}"
                plans.append(
                    TrialPlan(
                        name,
                        "paper-sim",
                        seed,
                        "room",
                        seed,
                        _sim_camera(),
                        segs,
                        cams,
                        motion,
                        "pcc",
                        poses[p],
                        render=PAPER_SIM_RENDER,
                        tags=(("trajectory", tname), ("length", L0), ("start_pose", p)),
                    )
                )
    return plans


def paper_lab(seed: int, runs: int = 2, n_t: int = 120) -> list[TrialPlan]:
    """The lab study (see module doc)."""
    rng = np.random.default_rng([seed, 404])
    segs, cams = _single(0.11, 0.021, True)
    plans = []
    for tname in TABLE_I:
        motion = Motion(
            (SegmentMotion(trajectory(tname), 0.11, elongation=0.08),),
            n_t=n_t,
            calib_frames=60,
            baseline_m=0.05,
        )
        for run in range(1, runs + 1):
            plans.append(
                TrialPlan(
                    f"lab_{tname}_run{run}",
                    "paper-lab",
                    seed,
                    "cage",
                    seed,
                    PinholeCamera.pi_camera_v2(),
                    segs,
                    cams,
                    motion,
                    "rod-sag",
                    _cage_base(rng),
                    crf=22,
                    tags=(("trajectory", tname), ("run", run), ("length", 0.11), ("start_pose", run)),
                )
            )
    return plans


def demo(seed: int) -> list[TrialPlan]:
    """One small lab-like trial (640x360, 180 frames), with a ROS2 bag."""
    segs, cams = _single(0.11, 0.021, True)
    motion = Motion(
        (SegmentMotion(trajectory("traj2"), 0.11, elongation=0.08),),
        n_t=120,
        calib_frames=60,
        baseline_m=0.05,
    )
    cam = PinholeCamera.pi_camera_v2(640, 360)
    return [
        TrialPlan(
            "demo",
            "demo",
            seed,
            "cage",
            seed,
            cam,
            segs,
            cams,
            motion,
            "rod-sag",
            _cage_base(None),
            write_bag=True,
            crf=24,
            tags=(("trajectory", "traj2"), ("run", 1), ("length", 0.11), ("start_pose", 0)),
        )
    ]


def multi_segment(seed: int, n_t: int = 120) -> list[TrialPlan]:
    """Three 0.15 m segments with a camera at each tip (see module doc)."""
    L0 = 0.15
    d = delta_radius_for_length(L0)
    segs = tuple(SegmentPlan(f"seg{i + 1}", L0, d, False) for i in range(3))
    cams = tuple(CameraPlan(f"cam{i + 1}", i, L0, f"ring{i + 1}") for i in range(3))
    pose = start_poses(seed, _room_nominal(), 1, bounds_E=((-2.5, -1.0), (-1.0, 1.0), (0.9, 1.8)))[0]
    plans = []
    for tname in TABLE_I:
        tr = trajectory(tname)
        motion = Motion(
            tuple(SegmentMotion(tr, L0, angle_rad=2 * math.pi * i / 3, scale=0.6) for i in range(3)),
            n_t=n_t,
            calib_frames=60,
            baseline_m=0.5 * L0,
        )
        plans.append(
            TrialPlan(
                f"multi_{tname}",
                "multi-segment",
                seed,
                "room",
                seed,
                _sim_camera(),
                segs,
                cams,
                motion,
                "pcc",
                pose,
                tags=(("trajectory", tname), ("length", L0), ("segments", 3), ("start_pose", 0)),
            )
        )
    return plans


def study_plans(study: str, seed: int = 0) -> list[TrialPlan]:
    """The trials of preset ``study``; SimulationError for an unknown name."""
    builders: dict[str, Callable[[int], list[TrialPlan]]] = {
        "paper-sim": paper_sim,
        "paper-lab": paper_lab,
        "demo": demo,
        "multi-segment": multi_segment,
    }
    if study not in builders:
        raise SimulationError(f"--study: found {study!r}; expected one of {list(STUDIES)}")
    return builders[study](seed)
