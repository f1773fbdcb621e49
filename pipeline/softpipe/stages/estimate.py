"""The estimate stage: SLAM per camera, alignment into S0, PCC projection (Algorithm 1).

``run_estimate(interim_dir, params, out_dir)`` reads an ingested trial (``ingest.json`` names
the raw trial folder, whose ``trial.yaml`` gives the robot, the cameras and their videos), runs
the chosen SLAM backend on every camera's video, ties each SLAM frame to S0 at the start of the
trajectory t0 (the robot is straight there, so T_S0_C(t0) follows from the kinematics and the
mount, eq. 3), fixes the monocular scale (from the calibration move's baseline when trial.yaml
gives one, else from the kinematics), bridges the trajectory frames SLAM did not track with
rotation-only visual odometry (``bridge_lost``; ``softpipe.slam.rotation``: the camera's
orientation there, anchored on SLAM's odometry-consistent frames and the straight start),
projects the poses onto the PCC model segment by segment (bridged frames on their rotation
alone), and writes, atomically (a temporary folder renamed at the end):

- ``slam.parquet``: per camera and frame, state, tracked points, pose in the SLAM frame and in S0,
  and the bridged orientation where SLAM gave none;
- ``shape.parquet``: per trajectory frame and segment, q = (Δx, Δy, δL), cost, convergence and
  the projected camera pose;
- ``backbone.parquet``: backbone points of the estimated shape, in S0;
- ``estimate.json``: backend, versions, runs, tracked / bridged / covered fractions, the
  odometry's figures, maps, scale and its source, timings, warnings.

Ground truth is never read here.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from softpipe import __version__
from softpipe.errors import ProjectionError, SlamError, TrialError
from softpipe.geometry import pose7_or_nan
from softpipe.sources import tables
from softpipe.sources.tables import atomic_path, json_safe, write_json, write_table
from softpipe.stages import workers

FloatArray = NDArray[np.float64]
POSE = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")


class EstimateParams(BaseModel):
    """The ``estimate`` group of params.yaml."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["orbslam3", "colmap", "replay"] = "orbslam3"
    lambda_R: Annotated[float, Field(gt=0)] | Literal["auto"] = Field(
        "auto",
        description="weight of the rotation term of the projection cost, m per unit of the rotation "
        "residual: one number for every segment (the paper: 0.4), or auto: lambda_R_1m x sqrt(L / 1 m) "
        "for a segment of length L",
    )
    lambda_R_1m: float = Field(1.0, gt=0, description="auto lambda_R: the weight for a 1 m segment")
    scale: Literal["auto", "calibration", "kinematics"] = Field(
        "auto",
        description="auto: the calibration baseline when trial.yaml gives one, else the kinematics",
    )
    calibration_slack_frames: int = Field(
        2,
        ge=0,
        description="auto scale: use the calibration baseline only when SLAM tracks the move from at most "
        "this many frames after its first frame",
    )
    calibration_window: int = Field(
        1,
        ge=1,
        le=30,
        description="tracked frames fitted at each end of the calibration move (1: the end poses themselves; "
        "more: a robust line through them, for a move that is still moving at its ends)",
    )
    map_video_scale_check: float | None = Field(
        1.25,
        gt=1.0,
        description="auto scale with a map video: where the calibration move's scale and the kinematic "
        "scale differ by more than this factor and the kinematic one puts the points tracked during the "
        "move nearer the scene depth their image motion shows, the kinematic one is used, with a warning "
        "(a short move tracked in a map built elsewhere can be mostly SLAM jitter); null: never",
    )
    recently_lost_max_frames: int = Field(
        10,
        ge=0,
        description="motion-model poses (ORB-SLAM3 RECENTLY_LOST) kept for at most this many frames "
        "after tracking was lost; later ones are treated as untracked",
    )
    reject_translation_glitches: bool = Field(
        True,
        description="a tracked frame whose SLAM position jumps away from both neighbours and whose "
        "translation the PCC model fits far worse than the trial's others (a one-frame tracking glitch) "
        "is fitted on the pose halfway between its neighbours'; false: every tracked pose is used as is",
    )
    reject_jumps: bool = Field(
        True,
        description="a camera whose SLAM position jumps between two tracked frames (far beyond what its "
        "motion on either side extrapolates to) and stays off: the frames after the jump are not used "
        "as SLAM poses (bridged by the rotation odometry where bridge_lost), unless they agree with the "
        "PCC fit made without them (SLAM correcting its own drift); false: used as tracked",
    )
    fit_jump_steps: float = Field(
        20.0,
        ge=0,
        description="with reject_jumps, a jump is also where a camera's tracked SLAM positions move away "
        "from the PCC fit by more than this many times the usual frame-to-frame change of their distance "
        "from it (a jump the camera's own fast motion hides); 0: only jumps seen in the track itself",
    )
    use_map_video: bool = Field(
        True,
        description="orbslam3: feed a camera's map_video (trial.yaml) before its trial video, so that the "
        "trial is tracked in the map built from it (false: the trial video alone)",
    )
    slam_max_width: int = Field(
        960, ge=0, description="videos wider than this are shrunk for SLAM (0: never); intrinsics follow"
    )
    projection_method: Literal["batched", "scipy"] = "batched"
    max_bend_deg: float | None = Field(
        180.0,
        gt=0,
        le=360,
        description="the projection bends no segment further than this (deg; null: no bound). A tip "
        "rotation is also reached by looping the other way round; a drifted SLAM translation can make "
        "that loop the better fit",
    )
    isolate_backend: bool = Field(
        True, description="run each camera's SLAM in a child process so a native crash fails only that trial"
    )
    crash_retries: int = Field(1, ge=0, le=5, description="new attempts after a backend crash or time-out")
    slam_stall_s: float = Field(
        60.0,
        ge=0,
        description="a camera's SLAM child that tracked frames and then tracks none for this long is "
        "stopped as hung (0: never)",
    )
    slam_timeout_s: float = Field(
        0.0,
        ge=0,
        description="a camera's SLAM run is stopped after this long (0: 300 s + 2 s a frame, 30 for COLMAP)",
    )
    bridge_lost: bool = Field(
        True,
        description="where SLAM gives no pose, bridge the camera's orientation with rotation-only visual "
        "odometry from the nearest SLAM poses (or the straight start) and fit those frames on rotation",
    )
    bridge_alongside: bool = Field(
        True,
        description="start the rotation odometry beside SLAM at the lowest CPU priority, so that it is "
        "ready when SLAM lost frames (and dropped when SLAM tracked every frame); false: only after SLAM",
    )
    bridge_max_corners: int = Field(
        400, ge=50, le=5000, description="rotation odometry: corners tracked between consecutive frames"
    )
    bridge_min_inliers: int = Field(
        25, ge=8, description="rotation odometry: consistent tracks needed to measure a frame pair"
    )
    bridge_kinematic: bool = Field(
        True,
        description="rotation odometry: fit each bridged frame pair's rotation again on the direction of "
        "the translation the PCC fit gives it, then bridge and project again (removes the parallax "
        "the rotation-only fit reads as rotation)",
    )
    bridge_fuse: bool = Field(
        True,
        description="rotation odometry: weigh every SLAM anchor against the odometry (a rotation pose "
        "graph) for the bridged frames, instead of chaining each gap from the anchors at its ends",
    )
    bridge_pair_model: Literal["rotation", "essential"] = Field(
        "essential",
        description="rotation odometry: a frame pair's rotation from the rotation-only fit, or from the "
        "essential matrix where it agrees with it (separates the translation's parallax)",
    )
    kinematic_retry_cost: float = Field(
        0.08,
        ge=0,
        description="orbslam3: a camera whose poses the PCC model fits with a mean projection cost above "
        "this (f_t + 0.4 f_R, m) is tracked once more with another feature count; the better fit is kept "
        "(0: never)",
    )
    scale_retry: bool = Field(
        True,
        description="orbslam3: a camera whose calibration scale is off the scene depth its move shows by "
        "more than a factor 2 (a badly initialised map) is tracked once more with another feature count; "
        "the run whose scale is nearer the scene depth is kept",
    )
    backbone_samples: int = Field(20, ge=2, le=200, description="backbone points per segment")
    orbslam3: dict[str, Any] = Field(default_factory=dict, description="ORB-SLAM3 backend parameters")
    colmap: dict[str, Any] = Field(default_factory=dict, description="COLMAP backend parameters")
    replay: dict[str, str] = Field(
        default_factory=dict, description="replay backend: camera name -> trajectory file (TUM / EuRoC)"
    )


@dataclass(frozen=True)
class EstimateResult:
    out_dir: Path
    cameras: dict[str, dict[str, Any]]
    frames: int
    seconds: float
    warnings: list[str] = field(default_factory=list)


def _read_ingest(interim_dir: Path) -> tuple[dict[str, Any], Path]:
    path = interim_dir / "ingest.json"
    if not path.is_file():
        raise TrialError(f"{interim_dir}: not an ingested trial (no ingest.json); run softpipe ingest first")
    doc = json.loads(path.read_text(encoding="utf-8"))
    raw = doc.get("trial_dir")
    if not raw:
        raise TrialError(f"{path}: field 'trial_dir' is missing; expected the raw trial folder")
    trial_dir = Path(raw)
    if not trial_dir.is_absolute():
        trial_dir = (interim_dir / trial_dir).resolve()
    return doc, trial_dir


def _backend_params(
    params: EstimateParams,
    camera: str,
    t_camera_ns: NDArray[np.int64],
    t0_frame: int,
    fps: float,
    baseline_m: float | None = None,
    map_video: Path | None = None,
) -> dict[str, Any]:
    """The backend's parameter group, completed with what the trial knows.

    ORB-SLAM3 and COLMAP keep the map holding the trajectory start (``trajectory_start`` = t0)
    and ORB-SLAM3 spaces keyframes by the camera rate (``fps``, from the video's timestamps),
    starts its map across the calibration move of ``calibration_baseline_m`` in near scenes and
    knows the video's length (``frames_total``, to stop a run that can no longer reach its retry
    threshold); all are filled in unless params.yaml sets them. A replayed trajectory file is
    stamped on the camera clock (video PTS or the timestamps file), as an external SLAM run on the
    same video writes it.
    """
    if params.backend == "replay":
        if camera not in params.replay:
            raise SlamError(
                f"backend 'replay': no trajectory file for camera {camera!r}; "
                f"give --replay {camera}=<file> (TUM or EuRoC)"
            )
        path = Path(params.replay[camera])
        return {
            "trajectory": str(path if path.is_absolute() else Path.cwd() / path),
            "frame_t_ns": [int(t) for t in t_camera_ns],
        }
    group = dict(getattr(params, params.backend))
    group.setdefault("trajectory_start", int(t0_frame))
    if params.backend == "orbslam3":
        group.setdefault("fps", float(fps))
        group.setdefault("calibration_baseline_m", baseline_m)
        group.setdefault("frames_total", len(t_camera_ns))
        if params.use_map_video and map_video is not None:
            group.setdefault("map_video", str(map_video))
    return group


def _run_backend(
    backend: str,
    video: Path,
    intrinsics: Any,
    backend_params: dict[str, Any],
    isolate: bool,
    retries: int,
    size: tuple[int, int] | None = None,
    timeout_s: float | None = None,
    child_main: Any = None,
    stall_s: float = 0.0,
) -> Any:
    """One camera's CameraTrack from ``backend``.

    ORB-SLAM3 and COLMAP are native libraries that can abort the whole process (a segmentation
    fault in ORB-SLAM3's trajectory export has been seen) or hang, so by default each camera runs
    in a child process: a crash, a run longer than ``timeout_s``, or one that has tracked frames and
    then tracks none for ``stall_s`` (> 0; ORB-SLAM3's relocalisation can loop forever inside one
    frame), becomes a SlamError for this trial (after ``retries`` new attempts) instead of stopping
    the pipeline and every other trial.
    """
    if not isolate or backend == "replay":
        return workers.track(backend, str(video), intrinsics, backend_params, size)
    failures: list[str] = []
    while True:
        # The frame count the child's heartbeat raises (softpipe.slam.base.heartbeat).
        beats = workers.counter()
        args = (backend, str(video), intrinsics, backend_params, size, beats)
        # no state shared with this process (softpipe.stages.workers)
        child, receive = workers.start_child(child_main or workers.slam_child, args)
        try:
            outcome = _wait_for_child(receive, beats, timeout_s, stall_s)
            if outcome is None:
                kind, payload = receive.recv()
                child.join()
                if kind == "error":
                    raise payload
                return payload
            failures.append(outcome)
        except EOFError:  # the child ended without sending: the native library killed it
            child.join(10.0)  # the pipe closes before the process is reaped: wait for its exit code
            failures.append(f"crashed (exit code {child.exitcode})")
        finally:
            receive.close()
            if child.is_alive():
                child.kill()
            child.join()
        if len(failures) > retries:
            raise SlamError(
                f"backend {backend!r} failed on {video.name} {len(failures)} time(s): {'; '.join(failures)}; "
                "rerun the trial, or try another backend"
            )


def _wait_for_child(receive: Any, beats: Any, timeout_s: float | None, stall_s: float) -> str | None:
    """Wait for a SLAM child's answer on ``receive``: None once it is there (or the pipe closed),
    else why it was given up (``timeout_s`` passed, or no heartbeat for ``stall_s`` after the first)."""
    start = time.monotonic()
    last, since = 0, start
    while True:
        now = time.monotonic()
        left = None if timeout_s is None else timeout_s - (now - start)
        if left is not None and left <= 0:
            return f"no result after {timeout_s:.0f} s"
        if receive.poll(1.0 if left is None else min(1.0, left)):
            return None
        now, count = time.monotonic(), int(beats.value)
        if count != last:
            last, since = count, now
        elif stall_s > 0 and count > 0 and now - since > stall_s:
            return f"stalled: no frame tracked for {stall_s:.0f} s after {count} frames (a native hang)"


#: Below this tracked fraction of its trajectory an ORB-SLAM3 camera without a map video gets a hint
#: to record one (on paper-sim a map video raised the mean tracked fraction from 0.74 to 0.99).
_MAP_VIDEO_HINT_BELOW = 0.9
#: ... and the hint says the trial's geometry explains the loss where fewer than this share of its
#: frames had the baseline monocular SLAM needs (softpipe.slam.parallax; docs/results.md, "The
#: baseline a path gives monocular SLAM").
_PARALLAX_EXPLAINS_BELOW = 0.9


def _scene_depth(info: dict[str, Any]) -> tuple[float | None, str]:
    """Metric depth of the scene a camera saw at the start, and where it came from: the image motion
    of the calibration move (``fx * baseline / displacement``, ORB-SLAM3's wide_start step), else the
    median depth of the map points it tracked before the trajectory start, times its scale."""
    backend = dict(info.get("backend_info") or {})
    moved = (backend.get("wide_start") or {}).get("scene_depth_m")
    if moved is not None and math.isfinite(moved) and moved > 0:
        return float(moved), "calibration move's image motion"
    medians = np.asarray((backend.get("tracked_depth") or {}).get("median", []), np.float64)
    medians = medians[np.isfinite(medians) & (medians > 0)]
    if medians.size and math.isfinite(info["scale"]):
        return float(np.median(medians)) * float(info["scale"]), "map points tracked before t0, scaled"
    return None, "none"


def _parallax(
    info: dict[str, Any],
    s0: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]],
    projected: NDArray[np.float64],
    window_deg: float,
) -> dict[str, Any]:
    """softpipe.slam.parallax.parallax_budget of one camera: its S0 poses before the trajectory start
    (the calibration move), then its PCC-projected poses, at the scene depth of :func:`_scene_depth`."""
    from softpipe.slam.parallax import parallax_budget

    frames, _, T_meas = s0
    before = T_meas[frames < info["trajectory_start_frame"]]
    depth, source = _scene_depth(info)
    budget = parallax_budget(
        np.concatenate([before, projected]), len(before), math.nan if depth is None else depth, window_deg
    )
    budget["scene_depth_source"] = source
    budget["poses"] = "S0 poses before t0, PCC-projected poses from t0 on"
    return budget


def _map_video_hint(name: str, info: dict[str, Any], budget: dict[str, Any]) -> str | None:
    """The warning that suggests a map video for an ORB-SLAM3 camera tracked below
    :data:`_MAP_VIDEO_HINT_BELOW` without one, with what its path's baseline says of the loss."""
    tracked = info["tracked_fraction"]
    mapped = bool(((info.get("backend_info") or {}).get("map_video") or {}).get("used"))
    if mapped or tracked >= _MAP_VIDEO_HINT_BELOW:
        return None
    text = f"camera {name}: ORB-SLAM3 tracked {tracked:.0%} of the trajectory frames"
    share = budget.get("fraction")
    if share is not None:
        text += (
            f"; {share:.0%} of all its trajectory frames had an earlier view within "
            f"{budget['window_deg']:.0f} deg seen from at least {budget['min_baseline_to_depth']:.0%} of "
            f"the scene depth ({budget['scene_depth_m']:.1f} m) away, the baseline at which ORB-SLAM3 "
            "maps what the camera newly sees (1.15 deg of parallax)"
        )
    if share is None or share < _PARALLAX_EXPLAINS_BELOW:
        text += "; a tip camera that turns far but moves little sees what its map cannot hold"
    else:
        text += (
            "; the path gave that baseline, so the track was lost for another reason (texture, blur, "
            "ORB-SLAM3's randomness: estimate.orbslam3.runs repeats the run)"
        )
    return (
        text + ": a map video of the scene (trial.yaml cameras[].map_video, docs/trial-folder.md) lets "
        "it track the trial in a map made beforehand"
    )


#: A calibration scale more than this factor from the scene depth of the move is warned about. On
#: 88 camera runs scaled by their move (paper-sim, paper-lab x 3, multi-segment) the ratio had
#: median 1.08 and 5-95 % range 0.90-2.3; 6 were above 2, among them the worst of each study
#: (projected e_t 13.8 % multi-segment, 3.7 % paper-lab, 1.8 and 1.6 % paper-sim), the other two 0.35
#: and 0.72 %.
SCALE_DEPTH_WARN = 2.0


def _implausible_move(diag: dict[str, Any]) -> str | None:
    """Why the SLAM view of a lateral calibration move cannot be trusted for the scale, or None.

    The move is a sideways translation: its SLAM displacement must be a real part of its SLAM path
    (a standstill whose path is all jitter gives a scale of noise; per-frame jitter while the robot
    rests at the ends brings real moves down to straightness 0.2-0.3, so the bound is loose) and
    it should turn the camera little.
    """
    straight = diag.get("straightness")
    if straight is None or not np.isfinite(straight) or straight < 0.1:
        return f"barely moves (straightness {straight}, expected >= 0.1)"
    turn = diag.get("rotation_change_rad")
    if turn is not None and np.isfinite(turn) and turn > 0.35:
        return f"turns the camera by {turn:.2f} rad (expected a lateral move, < 0.35 rad)"
    return None


def _slam_timeout(params: EstimateParams, n_frames: int) -> float:
    """Seconds a camera's SLAM may take before it is stopped (params, or a generous default)."""
    if params.slam_timeout_s > 0:
        return params.slam_timeout_s
    per_frame = 30.0 if params.backend == "colmap" else 2.0  # COLMAP needs seconds a frame here
    return 300.0 + per_frame * n_frames


def _stale_guesses(state: NDArray[np.str_], max_frames: int) -> NDArray[np.bool_]:
    """bool (N,): ``recently_lost`` frames more than ``max_frames`` after the last ``ok`` frame."""
    stale = np.zeros(len(state), dtype=bool)
    run = 0
    for i, st in enumerate(state):
        run = run + 1 if st == "recently_lost" else 0
        stale[i] = run > max_frames
    return stale


def _fps(vindex: Any) -> float:
    """The camera rate (Hz) from the median frame period of the video's timestamps."""
    period = float(getattr(vindex, "frame_period_ns", 0.0) or 0.0)
    if period > 0:
        return 1e9 / period
    return float(getattr(vindex, "nominal_fps", None) or 30.0)


def segment_lambdas(params: EstimateParams, robot: Any) -> tuple[float, ...]:
    """The projection's λ_R for each segment of ``robot`` (base to tip).

    ``lambda_R: auto`` weighs a segment of length L with ``lambda_R_1m · sqrt(L / 1 m)``. Replaying
    the ORB-SLAM3 poses of the 63 paper-sim trials through the projection with fixed weights
    (docs/method.md, "Choice of λ_R") found the best weight growing with the length: 0.3-0.4 at
    0.15 m, 0.4-0.6 at 0.30 m, about 1 at 1.00 m. A camera's SLAM translation error grows with the
    distance it travels, which scales with L, while its rotation error does not, so translation is
    the less reliable half on a long segment; below 0.3 m the best weight falls more slowly than
    L would say, and the square root follows both.
    """
    if params.lambda_R != "auto":
        return (float(params.lambda_R),) * len(robot.segments)
    return tuple(params.lambda_R_1m * math.sqrt(seg.length_m) for seg in robot.segments)


def _kinematic_scale(
    T_slam: FloatArray,
    robot: Any,
    camera_index: int,
    tie: int,
    s0_poses: dict[str, tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]],
    frames: NDArray[np.int64],
    lambda_R: tuple[float, ...],
    max_bend_rad: float | None,
) -> tuple[float, dict[str, Any]]:
    """:func:`softpipe.slam.align.scale_from_kinematics` of camera ``camera_index``'s SLAM poses,
    the segments proximal to its own fitted to the proximal cameras' S0 poses (:func:`_proximal_q`)."""
    from softpipe.slam import align

    q_prox = _proximal_q(robot, camera_index, s0_poses, frames, lambda_R, max_bend_rad)
    return align.scale_from_kinematics(
        T_slam,
        robot,
        camera_index,
        tie,
        q_proximal=q_prox,
        lambda_R=lambda_R[robot.cameras[camera_index].segment],
        max_bend_rad=max_bend_rad,
    )


def _proximal_q(
    robot: Any,
    camera_index: int,
    s0_poses: dict[str, tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]],
    frames: NDArray[np.int64],
    lambda_R: tuple[float, ...],
    max_bend_rad: float | None,
) -> FloatArray | None:
    """q (N, i, 3) of the segments proximal to camera ``camera_index``'s segment i, fitted to
    the proximal cameras' S0 poses at the same frames (None for a camera on the first segment)."""
    from softpipe.kinematics import Robot
    from softpipe.projection import project

    seg = robot.cameras[camera_index].segment
    if seg == 0:
        return None
    prox = [k for k, c in enumerate(robot.cameras) if c.segment < seg]
    T = np.full((len(frames), len(prox), 4, 4), np.nan)
    for j, k in enumerate(prox):
        f_k, _, T_k = s0_poses[robot.cameras[k].name]
        pos = {int(f): r for r, f in enumerate(f_k)}
        rows = [pos.get(int(f), -1) for f in frames]
        have = np.array([r >= 0 for r in rows])
        T[have, j] = T_k[[r for r in rows if r >= 0]]
    sub = Robot(segments=tuple(robot.segments[:seg]), cameras=tuple(robot.cameras[k] for k in prox))
    return project(T, sub, lambda_R=lambda_R[:seg], max_bend_rad=max_bend_rad).q


def _slam_size(width: int, height: int, max_width: int) -> tuple[int, int] | None:
    """The (even) size SLAM runs at: the video's, or shrunk to ``max_width`` keeping the aspect."""
    if max_width <= 0 or width <= max_width:
        return None
    w = max_width - max_width % 2
    h = round(height * w / width)
    return w, h - h % 2


# Rotation odometry's check of SLAM's tracked frames (see _bridge). Loose on purpose: the
# odometry's pure-rotation model absorbs the camera's translation, which biases it by up to ~5 mrad
# a frame on a 1 m robot (a chain 0.25 rad off after 60 frames on paper-sim traj1), while the SLAM
# failures this catches (relocalisations into a wrong pose) are a radian or more off.
_ANCHOR_TOL_RAD = 0.3
_ANCHOR_DRIFT_RAD = 0.005


def _rotation_only(R: FloatArray) -> FloatArray:
    """(N, 4, 4) rotation-only measurements (softpipe.projection): rotation ``R`` (N, 3, 3), NaN
    translation, last row (0, 0, 0, 1)."""
    T = np.full((R.shape[0], 4, 4), np.nan)
    T[:, :3, :3] = R
    T[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return T


def _bridged_quaternions(R: FloatArray, bridged: NDArray[np.bool_]) -> dict[str, FloatArray]:
    """slam.parquet's ``bridged_q*`` columns: (w, x, y, z) of ``R`` where bridged, NaN elsewhere."""
    from softpipe.geometry import quat_wxyz_from_matrix

    q = np.full((R.shape[0], 4), np.nan)
    if bridged.any():
        q[bridged] = quat_wxyz_from_matrix(R[bridged])
    return {f"bridged_{name}": q[:, j] for j, name in enumerate(("qw", "qx", "qy", "qz"))}


def _bridge_settings(params: EstimateParams) -> dict[str, Any]:
    """The rotation odometry's settings (softpipe.stages.workers.odometry) from the stage's params."""
    return {
        "max_corners": params.bridge_max_corners,
        "min_inliers": params.bridge_min_inliers,
        "pair_model": params.bridge_pair_model,
    }


class _AlongsideOdometry:
    """:func:`_odometry` run in a child process at nice 19 while the camera's SLAM runs.

    Paced SLAM leaves a core mostly idle; a nice-19 process gets that time and little else. An
    unprivileged process cannot raise its priority again, and on a machine busy with other work a
    nice-19 process hardly runs: ``result(wait_s)`` gives None when it is not done within
    ``wait_s`` after SLAM (the caller then measures in-process, at normal priority) and raises the
    child's error; ``cancel()`` (also on leaving the ``with`` block) stops it.
    """

    def __init__(self, args: tuple[Any, ...]) -> None:
        self._child, self._receive = workers.start_child(workers.odometry_child, args)
        self._video = args[0]

    def result(self, wait_s: float = 1.0) -> tuple[FloatArray, dict[str, Any], list[Any]] | None:
        try:
            if not self._receive.poll(wait_s):
                return None
            kind, payload = self._receive.recv()
        except EOFError:  # the child ended without sending
            self._child.join(10.0)
            raise SlamError(
                f"{self._video}: the rotation odometry's process ended without a result "
                f"(exit code {self._child.exitcode})"
            ) from None
        finally:
            self.cancel()
        if kind == "error":
            raise payload
        relative, info, bearings = payload
        return relative, info, bearings

    def cancel(self) -> None:
        if self._child.is_alive():
            self._child.kill()
        self._child.join()
        self._receive.close()

    def __enter__(self) -> _AlongsideOdometry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()


def _late_tie_pose(robot: Any, ci: int, relative: FloatArray, t0: int, tie: int) -> FloatArray | None:
    """T_S0_C at ``tie`` > t0 from the odometry chained from the straight start, or None.

    Only for a camera on the first segment, whose pose follows from its own rotation (a rotation-only
    fit of that segment); the robot may already be bending when SLAM first tracks.
    """
    from softpipe.kinematics import Robot
    from softpipe.projection import project
    from softpipe.slam import align

    if robot.cameras[ci].segment != 0 or not np.isfinite(relative[t0 + 1 : tie + 1]).all():
        return None
    R = align.initial_camera_pose(robot, ci)[:3, :3]
    for k in range(t0 + 1, tie + 1):
        R = R @ relative[k].T
    sub = Robot(segments=(robot.segments[0],), cameras=(robot.cameras[ci],))
    pose = project(_rotation_only(R[None])[:, None], sub).T_S0_C_projected[0, 0]
    return pose if np.isfinite(pose).all() else None


def _bridge(
    relative: FloatArray,
    T_S0: FloatArray,
    state: NDArray[np.str_],
    posed: NDArray[np.bool_],
    t0: int,
    T_S0_C0: FloatArray,
    fuse: bool = True,
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
    """Orientations of the trajectory frames SLAM did not track, by rotation-only visual odometry.

    ``fuse``: the bridged frames from :func:`softpipe.slam.rotation.fuse_rotations` over all the
    anchors, rather than chained from the anchors at the ends of their gap.

    Anchors are the trajectory frames SLAM tracked (state ``ok``) whose rotation agrees with the
    odometry chained from the straight start (within ``_ANCHOR_TOL_RAD`` plus ``_ANCHOR_DRIFT_RAD``
    a frame of chain, for its drift and bias: a wrong relocalisation is a radian or more off), and the
    straight-robot pose at t0 (DESIGN.md section 4). Everything else from t0 on is bridged,
    including ORB-SLAM3's RECENTLY_LOST motion-model guesses, which the measured rotation beats.
    Frame pairs are measured from t0 on only. Returns ``(R_S0_C, bridged, rejected, info)``:
    ``rejected`` marks tracked frames dropped as anchors (their SLAM pose is not used).
    """
    from softpipe.geometry import rotation_angle
    from softpipe.slam.rotation import FUSE_SLAM_RAD, FUSE_START_RAD, bridge_rotations, fuse_rotations

    n = len(posed)
    step_ok: NDArray[np.bool_] = np.all(np.isfinite(relative), axis=(1, 2))
    candidate = posed & (state == "ok")
    candidate[:t0] = False
    anchor_ok = np.zeros(n, dtype=bool)
    rejected = np.zeros(n, dtype=bool)
    anchors = np.full((n, 3, 3), np.nan)
    # Walk the trajectory with the odometry chained from the straight start. The chain is not
    # reset at accepted frames: one accepted frame that is a little off (a relocalisation settling)
    # would otherwise make every later, correct frame disagree with the prediction. It is re-based
    # only where a frame pair could not be measured (the next tracked frame is then taken as is).
    R_pred: FloatArray | None = T_S0[t0, :3, :3] if candidate[t0] else T_S0_C0[:3, :3]
    since = 0
    for k in range(t0, n):
        if k > t0:
            R_pred = R_pred @ relative[k].T if (R_pred is not None and step_ok[k]) else None
            since += 1
        if not candidate[k]:
            continue
        if R_pred is None:
            R_pred, since = T_S0[k, :3, :3], 0  # no odometry to check against: re-base here
        elif rotation_angle(R_pred.T @ T_S0[k, :3, :3]) > _ANCHOR_TOL_RAD + _ANCHOR_DRIFT_RAD * since:
            rejected[k] = True
            continue
        anchor_ok[k] = True
        anchors[k] = T_S0[k, :3, :3]
    if not anchor_ok[t0]:
        anchors[t0] = T_S0_C0[:3, :3]
    R, filled = bridge_rotations(anchors, relative)
    filled &= ~anchor_ok
    filled[:t0] = False
    if fuse and filled.any():
        # The gaps weighed against every anchor through the odometry, instead of chained from the
        # anchors at their ends (softpipe.slam.rotation.fuse_rotations); the anchors keep SLAM's.
        sigma = np.where(anchor_ok, FUSE_SLAM_RAD, np.nan)
        sigma[t0] = FUSE_START_RAD  # the straight start (S0 is tied there)
        R_init = R.copy()
        R_init[:t0] = np.nan
        R[filled] = fuse_rotations(R_init, anchors, sigma, relative)[filled]
    info = {"frames_bridged": int(filled.sum()), "tracked_frames_rejected": int(rejected.sum())}
    return R, filled, rejected, info


def _pose_frame(prefix: str, T: FloatArray) -> dict[str, FloatArray]:
    out = pose7_or_nan(T)
    return {prefix + name: out[:, j] for j, name in enumerate(POSE)}


#: λ_R of the kinematic retry's test cost: kinematic_retry_cost was chosen from costs at this weight,
#: so the test stays the same whatever weight the projection fits with.
RETRY_LAMBDA_R = 0.4


#: A frame's position is a spike when it lies further than this many times the distance between
#: its two neighbours (or the trial's median such distance, when larger) from their midpoint ...
GLITCH_SPIKE = 4.0
#: ... and a glitch when, besides, the translation residual of its segment's projection is above
#: this many times the trial's median. On the ORB-SLAM3 runs of 60 studies (158,000 tracked frames)
#: both held for 42 of the 165 frames whose SLAM position error was above 0.1 m and five times that
#: of their neighbours (projected error of those 42: 48 mm on average) and for 136 of the others
#: (projected error 1.8 mm: fitting them on their neighbours' halfway pose changes little).
GLITCH_TRANSLATION = 10.0


def _translation_glitches(T: FloatArray, f_t: FloatArray) -> NDArray[np.bool_]:
    """bool (N,): frames whose translation is a one-frame excursion the PCC model cannot fit.

    ``T`` (N, 4, 4): one camera's measurements on consecutive frames (NaN translation: rotation
    only, or none); ``f_t`` (N,): the translation residual of its segment's projection. A frame
    counts when both neighbours have a translation, its position is a spike (``GLITCH_SPIKE``) and
    its residual is large (``GLITCH_TRANSLATION``). Scale-free: the thresholds are ratios.
    """
    n = len(T)
    out = np.zeros(n, dtype=bool)
    if n < 3:
        return out
    p = T[:, :3, 3]
    full: NDArray[np.bool_] = np.all(np.isfinite(p), axis=1)
    both = full[:-2] & full[1:-1] & full[2:]
    fitted = np.isfinite(f_t) & full
    if both.sum() < 3 or fitted.sum() < 3:
        return out
    dev = np.linalg.norm(p[1:-1] - 0.5 * (p[:-2] + p[2:]), axis=1)
    span = np.linalg.norm(p[2:] - p[:-2], axis=1)
    typical = float(np.median(span[both]))
    residual = max(GLITCH_TRANSLATION * float(np.median(f_t[fitted])), 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        spike = dev > GLITCH_SPIKE * np.maximum(span, typical)
        large = f_t[1:-1] > residual
    out[1:-1] = both & spike & large
    return out


#: A jump in a camera's SLAM track: between two consecutive tracked frames, the positions
#: extrapolated to their midpoint from the JUMP_WINDOW tracked frames on either side (the JUMP_SKIP
#: frames next to the boundary left out, so that a jump spread over a few frames falls between the
#: windows) disagree by more than JUMP_STEPS times the larger of the trajectory's median step and the
#: median steps of the two windows. A camera moving smoothly, however fast, extrapolates to within a
#: few steps; ORB-SLAM3 re-placing a tracked camera (its pose and map shifted, every frame still
#: ``ok``) does not.
JUMP_WINDOW = 6
JUMP_SKIP = 2
JUMP_STEPS = 12.0


def _robust_extrapolation(f: FloatArray, p: FloatArray, at: float) -> FloatArray:
    """(3,): the position at frame ``at`` of the straight line through positions ``p`` (W, 3) at frames
    ``f`` (W,), its velocity and offset both medians (so that one stray frame does not move it)."""
    v = np.median(np.diff(p, axis=0) / np.diff(f)[:, None], axis=0)
    return np.median(p + v * (at - f)[:, None], axis=0)


def _pose_jumps(
    T: FloatArray, posed: NDArray[np.bool_], t0: int
) -> tuple[NDArray[np.bool_], list[dict[str, Any]]]:
    """Frames of one camera's SLAM track (from ``t0`` on) placed off by a jump that did not return.

    ``T`` (N, 4, 4) SLAM poses, ``posed`` (N,) the frames whose pose is used. Jumps are found as
    :data:`JUMP_STEPS` says (scale-free: the threshold is a ratio of steps), over runs of consecutive
    tracked frames only (a jump across a gap is not seen); the track from ``t0`` to the
    first jump is the reference, and each later stretch carries the sum of the jumps before it. A
    stretch whose offset is above the threshold of its jumps is off (a jump back to the reference
    frees the stretch after it); the :data:`JUMP_SKIP` frames at each side of a jump are off with it.
    Returns ``(off, jumps)``: ``off`` (N,) bool, ``jumps`` a list of ``{"after_frame", "before_frame",
    "size", "steps"}`` (``size`` in SLAM units, ``steps`` in the median steps the threshold counts).
    """
    n = len(posed)
    idx = np.flatnonzero(posed[t0:]) + t0
    w, s = JUMP_WINDOW, JUMP_SKIP
    if idx.size < 2 * (w + s) + 2:
        return np.zeros(n, dtype=bool), []
    p = T[idx, :3, 3]
    f = idx.astype(float)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(f)
    typical = float(np.median(step))
    gaps: list[tuple[int, FloatArray, float, float]] = []  # boundary after idx[j], offset, ratio, floor
    for j in _boundaries(f, w, s):
        left = slice(j - s - w + 1, j - s + 1)
        right = slice(j + s + 1, j + s + w + 1)
        at = 0.5 * (f[j] + f[j + 1])
        jump = _robust_extrapolation(f[right], p[right], at) - _robust_extrapolation(f[left], p[left], at)
        near = (np.median(step[j - s - w + 1 : j - s]), np.median(step[j + s + 1 : j + s + w]))
        floor = max(typical, float(near[0]), float(near[1]), 1e-12)
        gaps.append((j, jump, float(np.linalg.norm(jump)) / floor, floor))
    return _marked_jumps(n, idx, step, gaps, JUMP_STEPS, s)


def _boundaries(f: FloatArray, w: int, s: int) -> list[int]:
    """Indices ``j`` of the boundaries between frames ``f[j]`` and ``f[j + 1]`` with ``w + s``
    consecutive frames on either side (a line or level taken across a gap drifts off)."""
    return [j for j in range(s + w - 1, f.size - s - w) if f[j + s + w] - f[j - s - w + 1] == 2 * (s + w) - 1]


def _marked_jumps(
    n: int,
    idx: NDArray[np.int64],
    step: FloatArray,
    gaps: list[tuple[int, FloatArray, float, float]],
    threshold: float,
    s: int,
) -> tuple[NDArray[np.bool_], list[dict[str, Any]]]:
    """The frames off and the jumps of :func:`_pose_jumps` and :func:`_fit_jumps`, from their
    boundaries ``gaps`` (index in ``idx``, offset across it, offset over its floor, floor): one jump
    per run of boundaries above ``threshold`` (a jump lifts the boundaries near it too), placed at the
    run's largest ``step``; a stretch whose summed offset is above ``threshold`` times its floor is
    off, and the ``s`` frames at each side of every jump."""
    off = np.zeros(n, dtype=bool)
    ratios = np.array([g[2] for g in gaps])
    jumps: list[dict[str, Any]] = []
    above = ratios > threshold
    k = 0
    offset = np.zeros(3)
    marks: list[tuple[int, FloatArray, float]] = []
    while k < len(gaps):
        if not above[k]:
            k += 1
            continue
        end = k
        while end + 1 < len(gaps) and above[end + 1] and gaps[end + 1][0] == gaps[end][0] + 1:
            end += 1
        best = k + int(np.argmax([step[gaps[i][0]] for i in range(k, end + 1)]))
        j, jump, ratio, floor = gaps[best]
        offset = offset + jump
        marks.append((j, offset.copy(), floor))
        jumps.append(
            {
                "after_frame": int(idx[j]),
                "before_frame": int(idx[j + 1]),
                "size": float(np.linalg.norm(jump)),
                "steps": round(ratio, 1),
            }
        )
        k = end + 1
    for m, (j, total, floor) in enumerate(marks):
        stop = marks[m + 1][0] - s + 1 if m + 1 < len(marks) else idx.size
        off[idx[j - s + 1 : j + s + 1]] = True
        if np.linalg.norm(total) > threshold * floor:
            off[idx[j + 1 : max(stop, j + 1)]] = True
    return off, jumps


#: A jump the camera's own motion hides (a long robot's tip moving several centimetres a frame):
#: the residual of its tracked SLAM positions from the PCC fit (SLAM position minus fitted position)
#: follows SLAM's error, not the robot's motion, and moves by a few millimetres a frame where SLAM
#: drifts. Between two consecutive tracked frames, the residual's median over the FIT_JUMP_WINDOW
#: frames on each side (the FIT_JUMP_SKIP frames next to the boundary left out: the frames around a
#: re-placement scatter) moving by more than FIT_JUMP_STEPS times the residual's median step over
#: the trial is a jump. A steady drift moves the medians by about (FIT_JUMP_WINDOW + 2 *
#: FIT_JUMP_SKIP) steps. In the saved fits of 203 cameras (three paper-sim studies, multi-segment,
#: lab; docs/results.md, "Jumps the motion hides") the four cameras above 20 (21-34) had jumped in
#: their tracks; the largest ratio of the others was 15.7.
FIT_JUMP_WINDOW = 6
FIT_JUMP_SKIP = 3
FIT_JUMP_STEPS = 20.0
#: The residual's median step counts as at least this [m]: a fit that matches SLAM to numerical
#: precision (a replayed exact track) has no jumps. Far below the median steps measured on ORB-SLAM3
#: tracks (0.7 mm on the lab trials, 2-4 mm on paper-sim).
FIT_JUMP_MIN_STEP_M = 1e-4


def _fit_jumps(
    residual: FloatArray, used: NDArray[np.bool_], t0: int, threshold: float = FIT_JUMP_STEPS
) -> tuple[NDArray[np.bool_], list[dict[str, Any]]]:
    """Frames of one camera (from ``t0`` on) whose SLAM positions a jump moved off the PCC fit.

    ``residual`` (N, 3): SLAM position minus fitted position [m]; ``used`` (N,): the tracked frames
    whose residual counts. Returns ``(off, jumps)`` as :func:`_pose_jumps` does, ``size`` in metres
    and ``steps`` in median residual steps.
    """
    n = len(used)
    idx = np.flatnonzero(used[t0:]) + t0
    w, s = FIT_JUMP_WINDOW, FIT_JUMP_SKIP
    if idx.size < 2 * (w + s) + 2 or threshold <= 0:
        return np.zeros(n, dtype=bool), []
    r = residual[idx]
    f = idx.astype(float)
    step = np.linalg.norm(np.diff(r, axis=0), axis=1) / np.diff(f)
    floor = max(float(np.median(step)), FIT_JUMP_MIN_STEP_M)
    gaps: list[tuple[int, FloatArray, float, float]] = []
    for j in _boundaries(f, w, s):
        after, before = r[j + s + 1 : j + s + w + 1], r[j - s - w + 1 : j - s + 1]
        shift = np.median(after, axis=0) - np.median(before, axis=0)
        gaps.append((j, shift, float(np.linalg.norm(shift)) / floor, floor))
    return _marked_jumps(n, idx, step, gaps, threshold, s)


#: The track after a jump is SLAM's correction of its own drift, and used, when it lies less than
#: this fraction of the jump (median over its frames) further from the PCC fit made without it than
#: the tracked frames before the jump lie from the fit made on them (median).
JUMP_AGREE = 0.5


def _check_jumps(
    order: list[tuple[int, str]],
    jump_off: dict[str, NDArray[np.bool_]],
    cam_info: dict[str, dict[str, Any]],
    slam_rows: dict[str, pd.DataFrame],
    s0_poses: dict[str, tuple[Any, Any, FloatArray]],
    res: Any,
    t_traj: NDArray[np.int64],
) -> tuple[int | None, dict[str, dict[str, Any]]]:
    """Which side of each camera's jumps was off, from the projection made with the frames after them
    bridged (:func:`_pose_jumps` takes the track from the tie frame as the reference).

    A jump is also what SLAM does when it corrects a drift (a loop closed, the camera relocalised in
    its map): the track after it is then the right one, and where the PCC fit made without it puts
    the camera. Per camera with frames off, a record (estimate.json's ``jump_check``) of the median
    distance of their SLAM positions from the fitted ones (``off_from_fit_m``), the same for the
    tracked frames before the first jump (``before_from_fit_m``), and ``kept``: ``"slam"`` when the
    first is below the second plus :data:`JUMP_AGREE` times the smallest jump, else ``"bridged"``.
    Returns the index in ``order`` of the first camera to process again (its frames after the jump
    used), or None, and the records by camera name. ``order``: (index in
    the trial's cameras, name) in the order the cameras are processed.
    """
    first: int | None = None
    records: dict[str, dict[str, Any]] = {}
    for k, (ci, name) in enumerate(order):
        off = jump_off.get(name)
        if off is None or not off.any():
            continue
        rows = slam_rows[name]
        apart = np.linalg.norm(_fit_residual(rows, res, ci, s0_poses[name][1], t_traj), axis=1)
        d = apart[off & np.isfinite(apart)]
        if d.size == 0:
            continue
        jumps = cam_info[name]["jumps"]
        # the fit's own distance from the tracked frames it was made on, before the first jump
        before = ~off & np.isfinite(apart) & (rows["state"].to_numpy() == "ok")
        before &= rows["frame"].to_numpy() <= min(jump["after_frame"] for jump in jumps)
        usual = float(np.median(apart[before])) if before.any() else 0.0
        median = float(np.median(d))
        agree = median < usual + JUMP_AGREE * min(jump["size_m"] for jump in jumps)
        records[name] = {
            "off_from_fit_m": median,
            "before_from_fit_m": usual,
            "kept": "slam" if agree else "bridged",
        }
        if agree and first is None:
            first = k
    return first, records


def _fitted_poses(res: Any, ci: int, t_c: NDArray[np.int64], t_traj: NDArray[np.int64]) -> FloatArray:
    """(N, 4, 4): camera ``ci``'s poses in the projection ``res`` (over the trajectory frames at
    times ``t_traj``) at its own frames' times ``t_c``: the nearest trajectory frame within half a
    frame period, NaN where none."""
    period = float(np.median(np.diff(t_traj))) if len(t_traj) > 1 else 1e9
    j, close = _nearest(t_traj, t_c, period)
    fitted = np.full((len(t_c), 4, 4), np.nan)
    fitted[close] = np.asarray(res.T_S0_C_projected)[j[close], ci]
    return fitted


def _fit_residual(
    rows: pd.DataFrame, res: Any, ci: int, t_c: NDArray[np.int64], t_traj: NDArray[np.int64]
) -> FloatArray:
    """(N, 3): camera ``ci``'s SLAM positions in S0 (slam.parquet ``rows``) minus the positions the
    projection ``res`` fits it at (:func:`_fitted_poses`), NaN where either is missing [m]."""
    fitted = _fitted_poses(res, ci, t_c, t_traj)[:, :3, 3]
    return np.asarray(rows[["s0_tx", "s0_ty", "s0_tz"]].to_numpy(), dtype=np.float64) - fitted


def _jump_steps_said(jumps: list[dict[str, Any]]) -> list[str]:
    """What made each kind of jump in ``jumps`` one, for a warning: "34 times ..."."""
    out = []
    for kind, what in (
        ("track", "its usual step"),
        ("fit", "the usual change of its distance from the PCC fit, a jump its own motion hides"),
    ):
        steps = [j["steps"] for j in jumps if j.get("seen_in", "track") == kind]
        if steps:
            out.append(f"{min(steps):g} times {what}" + (" or more" if len(steps) > 1 else ""))
    return out


def _jumps_said(jumps: list[dict[str, Any]]) -> str:
    """A warning's list of jumps: "52 mm after frame 79, ..."."""
    return ", ".join(f"{j['size_m'] * 1000:.0f} mm after frame {j['after_frame']}" for j in jumps)


def _shown(frames: Any, most: int = 8) -> str:
    """The first ``most`` frame numbers of ``frames`` for a warning, "..." after them when there are more."""
    return ", ".join(str(int(f)) for f in frames[:most]) + (", ..." if len(frames) > most else "")


def _midway_poses(T: FloatArray, which: NDArray[np.bool_]) -> FloatArray:
    """``T`` (N, 4, 4) with each frame in ``which`` replaced by the pose halfway between its two
    neighbours' (as measured: a replaced neighbour is not used): slerp and linear at one half."""
    from scipy.spatial.transform import Rotation

    k = np.flatnonzero(which)
    out = T.copy()
    if k.size == 0:
        return out
    before, after = T[k - 1], T[k + 1]
    step = Rotation.from_matrix(np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3]))
    out[k, :3, :3] = before[:, :3, :3] @ Rotation.from_rotvec(0.5 * step.as_rotvec()).as_matrix()
    out[k, :3, 3] = 0.5 * (before[:, :3, 3] + after[:, :3, 3])
    return out


def _segment_cost(res: Any, segment: int) -> float:
    """Mean of ``f_t + RETRY_LAMBDA_R f_R`` of one segment over the frames it was fitted on (NaN: none)."""
    f_t = np.asarray(res.f_t)[:, segment]
    c = np.where(np.isfinite(f_t), f_t, 0.0) + RETRY_LAMBDA_R * np.asarray(res.f_R)[:, segment]
    c = c[np.isfinite(c)]
    return float(c.mean()) if c.size else math.nan


def _log_off(ratio: float | None) -> float | None:
    """|log ratio| of a scale-to-depth ratio (None when there is none to take): the warning and the
    scale retry act above ``log SCALE_DEPTH_WARN``, and the retry keeps the run with the smaller."""
    if ratio is None or not np.isfinite(ratio) or not ratio > 0:
        return None
    return abs(math.log(float(ratio)))


def _scale_ratio(info: dict[str, Any]) -> tuple[str, float] | None:
    """The ratio that checks a camera's scale against its scene depth, with its name: the map's
    first unit (``scale_to_depth``), or for a map started on a map video the depth of the points
    tracked during the move (``scale_to_map_depth``); None when neither was measured."""
    diag = info.get("scale_diagnostics") or {}
    key = next((k for k in ("scale_to_depth", "scale_to_map_depth") if k in diag), None)
    return None if key is None else (key, float(diag[key]))


def _scale_off(ratio: tuple[str, float] | None) -> float | None:
    """:func:`_log_off` of a :func:`_scale_ratio`, None when not measured."""
    return None if ratio is None else _log_off(ratio[1])


def _map_depth(track: Any, first: int, last: int) -> float | None:
    """Median over the frames ``first..last`` tracked ok of the median depth of the map points
    each tracked (SLAM units; ORB-SLAM3's ``info["tracked_depth"]``), None without any."""
    rec = dict(track.info).get("tracked_depth") or {}
    frames = np.asarray(rec.get("frames", []), np.int64)
    depth = np.asarray(rec.get("median", []), np.float64)
    if frames.size == 0:
        return None
    row = np.searchsorted(track.frame, frames)
    row = np.clip(row, 0, len(track.frame) - 1)
    use = (track.frame[row] == frames) & (track.state[row] == "ok") & (frames >= first) & (frames <= last)
    use &= np.isfinite(depth) & (depth > 0)
    return float(np.median(depth[use])) if use.any() else None


def _put_map_depth(diag: dict[str, Any], scale: float, units: float, depth_m: float) -> None:
    """Record in ``diag`` the SLAM depth ``units`` of the move's tracked points and where ``scale``
    puts them against the scene depth ``depth_m`` (``scale_to_map_depth``; 1: where they are)."""
    diag["map_depth_units"] = units
    diag["scale_to_map_depth"] = float(scale * units / depth_m)


def _retry_overrides(params: EstimateParams, info: dict[str, Any]) -> dict[str, Any]:
    """ORB-SLAM3 parameters for a kinematic retry: the next feature count after the runs already made."""
    from softpipe.slam.orbslam3 import DEFAULTS, retry_n_features

    runs_info = (info.get("backend_info") or {}).get("runs") or {}
    runs = int(runs_info.get("count", 1))
    n0 = int(params.orbslam3.get("n_features", DEFAULTS["n_features"]))
    size = runs_info.get("frame_size") or (None, None)  # as the backend's own retries scale it
    return {"n_features": retry_n_features(n0, runs, *size), "retries": 0, "runs": 1}


def _nearest(
    t_src: NDArray[np.int64], t_query: NDArray[np.int64], period: float
) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """For each time of ``t_query``, the index of the nearest time of the sorted ``t_src`` and
    whether it lies within half a ``period`` of it."""
    if len(t_src) > 1:
        j = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
        j = np.where(np.abs(t_src[j - 1] - t_query) < np.abs(t_src[j] - t_query), j - 1, j)
    else:
        j = np.zeros(len(t_query), dtype=np.intp)
    return j, np.abs(t_src[j] - t_query) <= 0.5 * period


def _pair_baselines(T: FloatArray) -> FloatArray:
    """(N, 3): the translation of ``T_{C_k C_{k-1}}`` for consecutive camera poses ``T`` (N, 4, 4)
    in S0, ``R_k^T (p_{k-1} - p_k)``; NaN where either pose is missing (and for k = 0)."""
    from softpipe.geometry import invert_transform

    out = np.full((len(T), 3), np.nan)
    if len(T) > 1:
        out[1:] = (invert_transform(T[1:]) @ T[:-1])[:, :3, 3]
    return out


def run_estimate(interim_dir: Path, params: EstimateParams, out_dir: Path) -> EstimateResult:
    """Estimate SLAM poses, scale and PCC shape for one ingested trial; see the module doc."""
    from softpipe import kinematics
    from softpipe.projection import project
    from softpipe.slam import align
    from softpipe.slam.parallax import view_window_deg
    from softpipe.sources.intrinsics import fit_to_video, read_intrinsics
    from softpipe.sources.trial import load_trial, to_robot
    from softpipe.sources.video import index_video

    start = time.perf_counter()
    interim_dir, out_dir = Path(interim_dir), Path(out_dir)
    ingest_doc, trial_dir = _read_ingest(interim_dir)
    trial = load_trial(trial_dir)
    spec = trial.spec
    robot = to_robot(spec)
    lambdas = segment_lambdas(params, robot)
    max_bend = None if params.max_bend_deg is None else math.radians(params.max_bend_deg)
    frames_df, _ = tables.read_table(interim_dir / "frames.parquet", tables.FRAMES)
    warnings: list[str] = []
    cam_info: dict[str, dict[str, Any]] = {}
    s0_poses: dict[str, tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]] = {}
    timings: dict[str, float] = {}

    # Base to tip (Algorithm 1 order): a distal camera's kinematic scale needs the proximal fit.
    order = sorted(range(len(spec.cameras)), key=lambda k: robot.cameras[k].segment)
    # camera -> (relative rotations, info, each pair's inlier bearings): see workers.odometry
    odometry_cache: dict[str, tuple[FloatArray, dict[str, Any], list[Any]]] = {}
    # Each camera's SLAM track of its first run: a camera whose scale is redone after a proximal
    # camera's kinematic retry is not tracked again.
    track_cache: dict[str, Any] = {}
    cam_warnings: dict[str, list[str]] = {}
    # Warnings and estimate.json entries of the checks after a camera's processing (the kinematic
    # retry): kept apart, so that processing the camera again on the same track keeps them.
    late_warnings: dict[str, list[str]] = {}
    late_info: dict[str, dict[str, Any]] = {}
    jump_off: dict[str, NDArray[np.bool_]] = {}  # per camera, the frames a jump took off (reject_jumps)
    jumps_used: set[str] = set()  # cameras whose track after a jump agreed with the kinematics
    # per camera, the frames and jumps found on the projection of its track (fit_jump_steps)
    fit_off: dict[str, NDArray[np.bool_]] = {}
    fit_found: dict[str, list[dict[str, Any]]] = {}
    slam_rows: dict[str, pd.DataFrame] = {}
    used_tracks: dict[str, Any] = {}  # the SLAM track each camera's current poses come from
    bridge_focal: dict[str, float] = {}  # focal length [px] of the frames the odometry measured
    view_window: dict[str, float] = {}  # softpipe.slam.parallax.view_window_deg of each camera

    def process_camera(
        ci: int, overrides: dict[str, Any], alongside: contextlib.ExitStack, track_given: Any = None
    ) -> None:
        """SLAM, scale, S0 alignment and bridge of camera ``ci`` (backend params ``overrides``;
        ``track_given``: this SLAM track instead of a run)."""
        cam = spec.cameras[ci]
        cam_w = cam_warnings[cam.name] = []
        t_cam = time.perf_counter()
        files = trial.files(cam.name)
        fdf = frames_df[frames_df["camera"] == cam.name].sort_values("frame")
        if fdf.empty:
            raise TrialError(f"{interim_dir / 'frames.parquet'}: no frames for camera {cam.name!r}")
        vindex = index_video(files.video, files.timestamps)
        # Its resolution was checked by ingest (ingest.json cameras.<name>.map_video).
        if files.map_video is not None and params.use_map_video and params.backend != "orbslam3":
            cam_w.append(
                f"camera {cam.name}: map_video {files.map_video.name} not used: only the orbslam3 "
                f"backend builds its map from it (backend {params.backend!r})"
            )
        intr, note = fit_to_video(read_intrinsics(files.intrinsics), vindex.width, vindex.height)
        if note:
            cam_w.append(f"camera {cam.name}: {note}")
        view_window[cam.name] = view_window_deg(intr.width, intr.height, intr.K[0, 0], intr.K[1, 1])
        t0 = cam.calibration.last_frame + 1 if cam.calibration is not None else 0
        gap = fdf["dropped_before"].to_numpy()[t0] if 0 < t0 < len(fdf) else 0
        if gap:
            cam_w.append(
                f"camera {cam.name}: {int(gap)} frame(s) dropped just before t0 (frame {t0}); if the "
                "robot had begun to bend by then, S0 is tied to a pose that is not straight"
            )
        size = _slam_size(vindex.width, vindex.height, params.slam_max_width)
        if size is not None:
            # ORB-SLAM3 is tuned for VGA-class images: at 1080p its fixed feature budget spreads over
            # four times the pixels, extraction costs more per frame, and initialisation on the
            # lab's repetitive checkerboard floor failed; the calibration is scaled to match.
            intr, note = fit_to_video(intr, *size)
            cam_w.append(f"camera {cam.name}: SLAM ran at {size[0]}x{size[1]} ({note})")
        # Started beside SLAM at the lowest CPU priority, the rotation odometry is usually done by
        # the time SLAM is (paced SLAM leaves a core mostly idle); dropped when SLAM tracked all.
        reuse = track_given is not None or (not overrides and cam.name in track_cache)
        vo_job = (
            alongside.enter_context(
                _AlongsideOdometry((files.video, size, intr, len(fdf), t0, _bridge_settings(params)))
            )
            if params.bridge_lost
            and params.bridge_alongside
            and params.isolate_backend
            and params.backend != "replay"
            and cam.name not in odometry_cache
            and not reuse
            else None
        )
        track = (
            (track_given if track_given is not None else track_cache[cam.name])
            if reuse
            else _run_backend(
                params.backend,
                files.video,
                intr,
                {
                    **_backend_params(
                        params,
                        cam.name,
                        fdf["t_camera_ns"].to_numpy(),
                        t0,
                        _fps(vindex),
                        None if cam.calibration is None else cam.calibration.baseline_m,
                        files.map_video,
                    ),
                    **overrides,
                },
                isolate=params.isolate_backend,
                retries=params.crash_retries,
                size=size,
                timeout_s=_slam_timeout(params, len(fdf)),
                stall_s=params.slam_stall_s,
            )
        )
        if not overrides and track_given is None:
            track_cache[cam.name] = track
        used_tracks[cam.name] = track
        if len(track) != len(fdf) or not np.array_equal(track.frame, fdf["frame"].to_numpy()):
            raise SlamError(
                f"camera {cam.name}: backend {params.backend!r} returned {len(track)} frames, "
                f"the video index has {len(fdf)}"
            )
        if t0 >= len(track):
            raise TrialError(
                f"{trial.yaml_path}: cameras[{ci}].calibration.last_frame = {t0 - 1} leaves no "
                f"trajectory frames in a video of {len(track)} frames"
            )
        # RECENTLY_LOST poses are the motion model's guesses while the tracker searches; a few
        # frames of them bridge a short dropout, a long run of them drifts without measurement.
        posed = track.posed & ~_stale_guesses(track.state, params.recently_lost_max_frames)
        traj_posed = np.flatnonzero(posed[t0:])
        if traj_posed.size == 0:
            raise SlamError(
                f"camera {cam.name}: {params.backend} never tracked a trajectory frame "
                f"(states: {dict(zip(*np.unique(track.state, return_counts=True), strict=True))}); "
                "check the video's texture and lighting, the intrinsics, or try another backend"
            )
        tie = t0 + int(traj_posed[0])
        jumped = np.zeros(len(track), dtype=bool)
        jumps: list[dict[str, Any]] = []
        if params.reject_jumps:
            # among the frames SLAM tracked: its RECENTLY_LOST guesses are bridged where bridge_lost
            jumped, jumps = _pose_jumps(track.T_slam_C, posed & (track.state == "ok"), tie)
            for jump in jumps:
                jump["seen_in"] = "track"
            seen_in_fit = fit_off.get(cam.name)
            if seen_in_fit is not None:  # found on the projection of this track (_fit_jumps)
                jumped = jumped | seen_in_fit
                jumps = sorted(jumps + [dict(j) for j in fit_found[cam.name]], key=lambda j: j["after_frame"])
            if cam.name in jumps_used:
                jumped[:] = False
            jump_off[cam.name] = jumped
        if tie != t0:
            cam_w.append(
                f"camera {cam.name}: not tracked at t0 (frame {t0}); S0 tied at frame {tie} instead, "
                "where the robot is assumed still straight"
            )
        # Scale: calibration baseline when available (and asked), else kinematics.
        calib = cam.calibration
        use_calib = (
            params.scale in ("auto", "calibration") and calib is not None and calib.baseline_m is not None
        )
        if params.scale == "calibration" and not use_calib:
            raise TrialError(
                f"{trial.yaml_path}: estimate.scale is 'calibration' but cameras[{ci}] has no "
                "calibration.baseline_m"
            )
        T_slam_all = track.T_slam_C.copy()
        T_slam_all[~posed] = np.nan  # slam.parquet's S0 poses: every frame SLAM posed
        posed &= ~jumped
        T_slam = T_slam_all.copy()
        T_slam[jumped] = np.nan  # the scale and the measurements: the frames before a jump
        depth = (dict(track.info).get("wide_start") or {}).get("scene_depth_m")
        map_first = bool((dict(track.info).get("map_video") or {}).get("used"))
        # SLAM depth of the points tracked during the move (does not depend on the scale)
        units = (
            _map_depth(track, calib.first_frame, calib.last_frame) if calib is not None and depth else None
        )
        if use_calib and params.scale == "auto":
            assert calib is not None
            # The baseline is the metric length of the whole move; when SLAM initialises part-way
            # through it, the SLAM length of the tracked part cannot be compared with it.
            tracked_move = np.flatnonzero(posed[calib.first_frame : calib.last_frame + 1])
            first_ok = calib.first_frame + int(tracked_move[0]) if tracked_move.size else None
            if first_ok is None or first_ok > calib.first_frame + params.calibration_slack_frames:
                use_calib = False
                cam_w.append(
                    f"camera {cam.name}: SLAM tracked the calibration move only from frame {first_ok} "
                    f"(move {calib.first_frame}..{calib.last_frame}); scale from the kinematics instead"
                )
        if use_calib:
            assert calib is not None and calib.baseline_m is not None
            scale, diag = align.scale_from_baseline(
                T_slam,
                calib.first_frame,
                calib.last_frame,
                calib.baseline_m,
                window=params.calibration_window,
            )
            source = "calibration"
            implausible = _implausible_move(diag)
            if implausible and params.scale == "auto":
                cam_w.append(
                    f"camera {cam.name}: in SLAM the calibration move {implausible}; "
                    "scale from the kinematics instead"
                )
                use_calib = False
            if use_calib and depth:
                diag["scene_depth_m"] = float(depth)
                # The depth of the map points tracked during the move, scaled, against the scene
                # depth of its image motion: a move whose SLAM length disagrees with the map it was
                # tracked in gives a scale that does not fit that map.
                if units is not None:
                    _put_map_depth(diag, scale, units, depth)
                if (
                    map_first
                    and units is not None
                    and (_log_off(scale * units / depth) or 0.0) > math.log(SCALE_DEPTH_WARN)
                ):
                    cam_w.append(
                        f"camera {cam.name}: the calibration move gives {scale:.3g} m per SLAM unit, which "
                        f"puts the map points tracked during it {scale * units / depth:.2g} times as far "
                        f"as the scene depth its image motion shows ({depth:.2g} m): the SLAM map's "
                        "scale, and with it this camera's translation, is suspect"
                    )
            if use_calib and depth and not map_first:
                # ORB-SLAM3 sets the median depth of its first map to one unit: a map that kept its
                # first scale through the move gives a scale near the scene depth the corner tracks
                # of the move give (fx * baseline / displacement). A map started on a map video has
                # the unit of that video's first frames instead.
                diag["scale_to_depth"] = float(scale / depth)
                if (_log_off(scale / depth) or 0.0) > math.log(SCALE_DEPTH_WARN):
                    cam_w.append(
                        f"camera {cam.name}: the calibration move gives {scale:.3g} m per SLAM unit, "
                        f"{scale / depth:.2g} times the scene depth its image motion shows ({depth:.2g} m; "
                        "ORB-SLAM3 starts its map at one unit of depth): the SLAM map's scale, and with it "
                        "this camera's translation, is suspect"
                    )
        kinematic: tuple[float, dict[str, Any]] | None = None
        if use_calib and map_first and params.scale == "auto" and params.map_video_scale_check is not None:
            # Tracked in the map a map video built, the move's SLAM length is not tied to the map's
            # scale as on a map started on the move itself, and a short move far from the scene can be
            # mostly jitter: on 96 map-video cameras the kinematic scale agreed within 1.2 times on
            # 91, and the 5 beyond 1.25 were calibration scales 1.27-1.57 times too large
            # (docs/results.md, "The kinematic scale beside the calibration on map-video runs").
            kinematic = _kinematic_scale(
                T_slam, robot, ci, tie, s0_poses, fdf["frame"].to_numpy(), lambdas, max_bend
            )
            ratio = scale / kinematic[0]
            diag["kinematic_scale"], diag["calibration_to_kinematic"] = float(kinematic[0]), float(ratio)
            # The scene depth of the move's image motion arbitrates: the kinematic scale must put the
            # map's points nearer that depth than the calibration scale does. A SLAM track the PCC
            # model cannot fit has a flat kinematic cost whose optimum can be any small scale (seen:
            # 0.1 against 3.05 m per unit, 0.03 of the scene depth, where the calibration gave 0.22).
            c_off = k_off = None
            if units is not None and depth:
                diag["kinematic_scale_to_map_depth"] = float(kinematic[0] * units / depth)
                c_off = _log_off(diag["scale_to_map_depth"])  # put there by _put_map_depth above
                k_off = _log_off(diag["kinematic_scale_to_map_depth"])
            check = math.log(params.map_video_scale_check)
            sided = c_off is not None and k_off is not None and k_off < c_off
            if not kinematic[1].get("at_bound") and abs(math.log(ratio)) > check and sided:
                cam_w.append(
                    f"camera {cam.name}: the calibration move gives {scale:.3g} m per SLAM unit, {ratio:.2f} "
                    f"times the kinematic scale {kinematic[0]:.3g}, which puts the map's points nearer the "
                    f"scene depth of the move's image motion ({depth:.2g} m); tracked in the map video's "
                    "map, the move is too short to set the scale: the kinematic scale is used "
                    f"(map_video_scale_check {params.map_video_scale_check:g})"
                )
                kinematic[1]["calibration"] = diag
                use_calib = False
        if not use_calib:
            if kinematic is None:
                kinematic = _kinematic_scale(
                    T_slam, robot, ci, tie, s0_poses, fdf["frame"].to_numpy(), lambdas, max_bend
                )
            scale, diag = kinematic
            source = "kinematics"
            if map_first and depth and units is not None:
                # Recorded for a kinematic scale too: a retry sent back by the map-depth check is
                # compared on it, and a first run whose kinematic scale misplaces the map's points by
                # more than SCALE_DEPTH_WARN is retried as a calibration-scaled one is (unwarned).
                diag["scene_depth_m"] = float(depth)
                _put_map_depth(diag, scale, units, depth)
            if diag.get("at_bound"):
                cam_w.append(
                    f"camera {cam.name}: the kinematic scale {scale:.3g} lies on its search bound: "
                    "the trajectory does not constrain it (too little bending, or SLAM translation "
                    "inconsistent with the PCC model); treat this camera's translation as unreliable"
                )
        T_S0_C0 = align.initial_camera_pose(robot, ci)
        bridge = params.bridge_lost and (not (track.state[t0:] == "ok").all() or jumped.any())
        relative: FloatArray | None = None
        vo_info: dict[str, Any] = {}
        T_tie = T_S0_C0
        if vo_job is not None and not bridge:
            vo_job.cancel()
        if bridge:
            t_vo = time.perf_counter()
            done = vo_job.result() if vo_job is not None else odometry_cache.get(cam.name)
            if done is not None:
                relative, vo_info, pair_bearings = done[0], dict(done[1]), done[2]
            else:  # not started beside SLAM, or not done (a busy machine starves nice 19)
                relative, vo_info, pair_bearings = workers.odometry(
                    files.video, size, intr, len(track), t0, _bridge_settings(params)
                )
                vo_info["alongside"] = False
            # the rotations do not depend on SLAM
            odometry_cache[cam.name] = (relative, dict(vo_info), pair_bearings)
            bridge_focal[cam.name] = float(np.sqrt(intr.K[0, 0] * intr.K[1, 1]))
            timings[f"bridge_{cam.name}_s"] = time.perf_counter() - t_vo
            late = _late_tie_pose(robot, ci, relative, t0, tie) if tie != t0 else None
            if late is not None:
                T_tie = late
                cam_w.append(
                    f"camera {cam.name}: S0 tied at frame {tie} to the pose the rotation odometry gives "
                    "there (chained from the straight start at t0)"
                )
        T_S0 = align.slam_to_s0(T_slam_all, T_tie, scale, tie)
        T_meas = T_S0.copy()
        T_meas[jumped] = np.nan
        for jump in jumps:
            if "size" in jump:  # in SLAM units (found in the track); a fit's jumps are in metres
                jump["size_m"] = jump.pop("size") * float(scale)
        if jumped.any():
            cam_w.append(
                f"camera {cam.name}: SLAM's pose jumps by {_jumps_said(jumps)} while tracking ("
                + "; ".join(_jump_steps_said(jumps))
                + f"); {int(jumped.sum())} frame(s) at and after it taken as lost "
                + ("(bridged by the rotation odometry)" if params.bridge_lost else "(not fitted)")
            )
        bridged = np.zeros(len(track), dtype=bool)
        R_bridged = np.full((len(track), 3, 3), np.nan)
        if bridge:
            assert relative is not None
            t_vo = time.perf_counter()
            R_bridged, bridged, rejected, more = _bridge(
                relative, T_S0, track.state, posed, t0, T_S0_C0, params.bridge_fuse
            )
            vo_info.update(more)
            T_meas[rejected] = np.nan
            T_meas[bridged] = _rotation_only(R_bridged[bridged])  # the projection fits these on rotation
            timings[f"bridge_{cam.name}_s"] += time.perf_counter() - t_vo
            vo_info["time_s"] = round(timings[f"bridge_{cam.name}_s"], 3)
        s0_poses[cam.name] = (fdf["frame"].to_numpy(), fdf["t_ns"].to_numpy(), T_meas)
        traj = slice(t0, None)
        # Frames the backend skipped (its ``stride``) and filled in between two tracked ones.
        stride = int(dict(track.info).get("stride", {}).get("stride", 1))
        interpolated = posed & ((track.frame - t0) % stride != 0)
        cam_info[cam.name] = {
            "backend": params.backend,
            "segment": cam.segment,
            "tracked_fraction": float(np.mean(track.state[traj] == "ok")),
            "tracked_fraction_all_frames": track.tracked_fraction,
            "posed_fraction": float(np.mean(posed[traj])),
            "stride": stride,
            "interpolated_fraction": float(np.mean(interpolated[traj])),
            "tracked_fraction_fed": float(
                np.mean(track.state[traj][(track.frame[traj] - t0) % stride == 0] == "ok")
            ),
            "jumps": json_safe(jumps),
            "frames_off_after_jump": int(jumped.sum()),
            "bridged_fraction": float(np.mean(bridged[traj])),
            "covered_fraction": float(np.mean((posed | bridged)[traj])),
            "rotation_odometry": json_safe(vo_info),
            "frames_total": len(track),
            "trajectory_start_frame": t0,
            "tie_frame": tie,
            "scale": float(scale),
            "scale_source": source,
            "scale_diagnostics": json_safe(diag),
            "states": {
                str(k): int(v) for k, v in zip(*np.unique(track.state, return_counts=True), strict=True)
            },
            "maps": sorted({int(m) for m in track.map_id if m >= 0}),
            "backend_info": json_safe(dict(track.info)),
            "intrinsics": str(files.intrinsics.name),
        }
        map_info = dict(track.info).get("map_video", {})
        mapped = bool(map_info.get("used"))
        if mapped and (map_info["map_segments"] > 1 or map_info["last_state"] != "ok"):
            cam_w.append(
                f"camera {cam.name}: ORB-SLAM3 tracked {map_info['tracked_fraction']:.0%} of the map video "
                f"{Path(map_info['video']).name} in {map_info['map_segments']} map(s) (its last frame: "
                f"{map_info['last_state']}): the trial may not be tracked in the map it built (turn the "
                "camera more slowly, or move it further sideways, while recording it)"
            )
        slam_rows[cam.name] = pd.DataFrame(
            {
                "backend": params.backend,
                "run": int(track.info.get("kept_run", 0)) if isinstance(track.info, dict) else 0,
                "camera": cam.name,
                "frame": track.frame,
                "t_ns": fdf["t_ns"].to_numpy(),
                "state": track.state.astype(str),
                "tracked_points": track.tracked_points,
                **_pose_frame("slam_", track.T_slam_C),
                **_pose_frame("s0_", T_S0),
                "bridged": bridged,
                **_bridged_quaternions(R_bridged, bridged),
            }
        )
        kind = "rebridge" if track_given is not None else "rescale" if reuse else "slam"
        timings[f"{kind}_{cam.name}_s"] = time.perf_counter() - t_cam

    def project_all() -> tuple[Any, NDArray[np.int64], NDArray[np.int64], str, dict[str, list[int]]]:
        """PCC projection of every camera's S0 poses over the reference camera's trajectory frames,
        and the frames of each camera whose translation was rejected (:func:`_translation_glitches`)."""
        # Projection over the trajectory frames of the reference camera (the first camera's clock).
        t_proj = time.perf_counter()
        ref_cam = spec.cameras[0].name
        ref_frames, ref_t, _ = s0_poses[ref_cam]
        t0_ref = cam_info[ref_cam]["trajectory_start_frame"]
        sel = ref_frames >= t0_ref
        frames_traj, t_traj = ref_frames[sel], ref_t[sel]
        period = float(np.median(np.diff(ref_t))) if len(ref_t) > 1 else 1e9
        T_meas = np.full((len(frames_traj), robot.n_cameras, 4, 4), np.nan)
        for ci, cam in enumerate(spec.cameras):
            _, t_c, T_c = s0_poses[cam.name]
            j, close = _nearest(t_c, t_traj, period)
            T_meas[close, ci] = T_c[j[close]]
        res = project(T_meas, robot, lambda_R=lambdas, method=params.projection_method, max_bend_rad=max_bend)
        rejected: dict[str, list[int]] = {}
        if params.reject_translation_glitches:
            glitch = np.zeros(T_meas.shape[:2], dtype=bool)
            for ci, cam in enumerate(spec.cameras):
                glitch[:, ci] = _translation_glitches(
                    T_meas[:, ci], np.asarray(res.f_t)[:, robot.cameras[ci].segment]
                )
                if glitch[:, ci].any():
                    rejected[cam.name] = [int(f) for f in frames_traj[glitch[:, ci]]]
            if glitch.any():  # fitted again with those frames' poses halfway between their neighbours'
                for ci in range(len(spec.cameras)):
                    T_meas[:, ci] = _midway_poses(T_meas[:, ci], glitch[:, ci])
                res = project(
                    T_meas, robot, lambda_R=lambdas, method=params.projection_method, max_bend_rad=max_bend
                )
        timings["projection_s"] = time.perf_counter() - t_proj
        return res, frames_traj, t_traj, ref_cam, rejected

    with contextlib.ExitStack() as alongside:  # odometry children still running are stopped
        for ci in order:
            process_camera(ci, {}, alongside)
    res, frames_traj, t_traj, ref_cam, rejected = project_all()
    # Kinematics-aware check of the SLAM run: a camera whose poses the PCC model fits badly (mean
    # projection cost over its segment above kinematic_retry_cost), or whose calibration scale is off
    # the scene depth of its move by more than SCALE_DEPTH_WARN (scale_retry), is tracked once more
    # with another number of ORB features, and the retry is kept when it does better on what sent
    # it. No ground truth is read.
    for k, ci in enumerate(order if params.backend == "orbslam3" else []):
        name = spec.cameras[ci].name
        cost = _segment_cost(res, robot.cameras[ci].segment)
        ratio = _scale_ratio(cam_info[name])
        off = _scale_off(ratio)
        reasons = []
        if params.kinematic_retry_cost > 0 and cost > params.kinematic_retry_cost:
            reasons.append("cost")
        if params.scale_retry and off is not None and off > math.log(SCALE_DEPTH_WARN):
            reasons.append("scale_to_depth")
        if not reasons:
            continue
        record: dict[str, Any] = {"reasons": reasons, "cost": cost, "threshold": params.kinematic_retry_cost}
        if ratio is not None:
            record["scale_check"], record["scale_to_depth"] = ratio
        # Later cameras whose kinematic scale was fitted on this camera's poses: their scale (and what
        # follows from it) is redone on their own SLAM track after the retry.
        redo = [
            cj for cj in order[k + 1 :] if cam_info[spec.cameras[cj].name]["scale_source"] == "kinematics"
        ]
        if redo:
            record["rescaled"] = [spec.cameras[cj].name for cj in redo]
        t_retry = time.perf_counter()
        names = [name] + [spec.cameras[cj].name for cj in redo]
        saved_cams = {
            c: (cam_info[c], slam_rows[c], s0_poses[c], cam_warnings[c], used_tracks[c], jump_off.get(c))
            for c in names
        }
        saved_timings = dict(timings)
        overrides = _retry_overrides(params, cam_info[name])
        ratio_again: tuple[str, float] | None = None
        try:
            with contextlib.ExitStack() as alongside:
                process_camera(ci, overrides, alongside)
                for cj in redo:
                    process_camera(cj, {}, alongside)
            again = project_all()
            cost_again = _segment_cost(again[0], robot.cameras[ci].segment)
            ratio_again = _scale_ratio(cam_info[name])
        except (SlamError, ProjectionError) as err:  # the first run stands; the reason is recorded
            again, cost_again, record["error"] = None, math.nan, str(err)
        off_again = _scale_off(ratio_again)
        better = {
            "cost": cost_again < cost,
            # a retry scaled from the kinematics has no first-map ratio: it is not nearer; with a map
            # video its kinematic scale is compared on the map-depth ratio like a calibration scale
            "scale_to_depth": off is not None and off_again is not None and off_again < off,
        }
        keep = again is not None and all(better[r] for r in reasons)
        if ratio_again is not None:
            record["scale_to_depth_retry"] = ratio_again[1]
        if keep:
            assert again is not None
            res, frames_traj, t_traj, ref_cam, rejected = again
        else:
            for c, (info_c, rows_c, s0_c, warn_c, track_c, off_c) in saved_cams.items():
                cam_info[c], slam_rows[c], s0_poses[c], cam_warnings[c] = info_c, rows_c, s0_c, warn_c
                used_tracks[c] = track_c
                if off_c is not None:
                    jump_off[c] = off_c
            timings.clear()
            timings.update(saved_timings)
        timings[f"kinematic_retry_{name}_s"] = time.perf_counter() - t_retry
        late_info.setdefault(name, {})["kinematic_retry"] = {
            **record,
            "done": True,
            "orbslam3": overrides,
            "cost_retry": cost_again,
            "kept": "retry" if keep else "first",
        }
        why = []
        if "cost" in reasons:
            why.append(
                f"the SLAM poses fitted the PCC model badly (mean cost {cost:.3g} > "
                f"{params.kinematic_retry_cost:g}; retry {cost_again:.3g})"
            )
        if "scale_to_depth" in reasons:
            after = record.get("scale_to_depth_retry")
            why.append(
                f"its calibration scale was {record['scale_to_depth']:.2g} times what the scene depth of "
                f"its move shows ({record['scale_check']}; retry "
                + (f"{after:.2g})" if after is not None else "not scaled by the move)")
            )
        late_warnings.setdefault(name, []).append(
            f"camera {name}: {'; '.join(why)}; tracked again with {overrides['n_features']} features: "
            f"kept the {'retry' if keep else 'first run'}"
        )
    if params.reject_jumps and params.fit_jump_steps > 0:
        # Jumps the track's own motion hides, in the residual of its tracked positions from the fit;
        # the cameras from the first with one are processed again with its frames after it off.
        redo_from = None
        for k, ci in enumerate(order):
            name = spec.cameras[ci].name
            rows = slam_rows[name]
            residual = _fit_residual(rows, res, ci, s0_poses[name][1], t_traj)
            used = (rows["state"].to_numpy() == "ok") & ~rows["bridged"].to_numpy() & ~jump_off[name]
            used &= np.all(np.isfinite(residual), axis=1)
            moved, found = _fit_jumps(residual, used, cam_info[name]["tie_frame"], params.fit_jump_steps)
            if not found or not (moved & ~jump_off[name]).any():
                continue
            for jump in found:
                jump["size_m"] = jump.pop("size")
                jump["seen_in"] = "fit"
            fit_off[name], fit_found[name] = moved, found
            redo_from = k if redo_from is None else redo_from
        if redo_from is not None:
            with contextlib.ExitStack() as alongside:
                for ci in order[redo_from:]:
                    process_camera(ci, {}, alongside, used_tracks[spec.cameras[ci].name])
            res, frames_traj, t_traj, ref_cam, rejected = project_all()
    if params.reject_jumps and any(off.any() for off in jump_off.values()):
        redo_from, checked = _check_jumps(
            [(ci, spec.cameras[ci].name) for ci in order],
            jump_off,
            cam_info,
            slam_rows,
            s0_poses,
            res,
            t_traj,
        )
        for name, record in checked.items():
            late_info.setdefault(name, {})["jump_check"] = record
            if record["kept"] == "slam":
                jumps_used.add(name)
                apart_mm, before_mm = record["off_from_fit_m"] * 1000, record["before_from_fit_m"] * 1000
                said = _jumps_said(cam_info[name]["jumps"])
                late_warnings.setdefault(name, []).append(
                    f"camera {name}: SLAM's pose jumps by {said} while tracking, and the track after it lies "
                    f"{apart_mm:.0f} mm (median) from the PCC fit made without it ({before_mm:.0f} mm before "
                    "the jump), less than half the jump further: SLAM corrected its own drift there, and its "
                    "poses after the jump are used"
                )
        if redo_from is not None:
            with contextlib.ExitStack() as alongside:
                for ci in order[redo_from:]:
                    process_camera(ci, {}, alongside, used_tracks[spec.cameras[ci].name])
            res, frames_traj, t_traj, ref_cam, rejected = project_all()
    if params.bridge_lost and params.bridge_kinematic:
        # Kinematics-aware odometry: each bridged camera's frame pairs fitted again on the baselines
        # the PCC fit gives them (softpipe.slam.rotation.refine_on_baselines), then the bridge and
        # the projection redone. From the first camera refined on (base to tip), every camera is
        # processed again on its track: a distal camera's kinematic scale is fitted on the proximal
        # camera's poses.
        from softpipe.geometry import rotation_angle
        from softpipe.slam.rotation import refine_on_baselines

        t_kin = time.perf_counter()
        first: int | None = None
        for k, ci in enumerate(order):
            name = spec.cameras[ci].name
            if name not in odometry_cache or not slam_rows[name]["bridged"].any():
                continue
            relative, vo_info, pair_bearings = odometry_cache[name]
            T_c = _fitted_poses(res, ci, s0_poses[name][1], t_traj)
            refined_rel, refined = refine_on_baselines(
                relative, pair_bearings, _pair_baselines(T_c), bridge_focal[name]
            )
            if not refined.any():
                continue
            change = [float(rotation_angle(refined_rel[i].T @ relative[i])) for i in np.flatnonzero(refined)]
            vo_info = {
                **vo_info,
                "pairs_refined_on_baselines": int(refined.sum()),
                "refined_change_rad_median": float(np.median(change)),
            }
            odometry_cache[name] = (refined_rel, vo_info, pair_bearings)
            first = k if first is None else first
        if first is not None:
            again_names = [spec.cameras[ci].name for ci in order[first:]]
            bridge_s = {cn: timings.get(f"bridge_{cn}_s", 0.0) for cn in again_names}
            with contextlib.ExitStack() as alongside:
                for ci in order[first:]:
                    process_camera(ci, {}, alongside, used_tracks[spec.cameras[ci].name])
            for cn, first_s in bridge_s.items():
                timings[f"bridge_{cn}_s"] = first_s + timings.get(f"bridge_{cn}_s", 0.0)
            res, frames_traj, t_traj, ref_cam, rejected = project_all()
        timings["bridge_kinematic_s"] = time.perf_counter() - t_kin
    for name, entries in late_info.items():
        cam_info[name].update(entries)
    for ci, cam in enumerate(spec.cameras):
        bounded = frames_traj[np.asarray(res.bend_bounded)[:, robot.cameras[ci].segment]]
        cam_info[cam.name]["bend_bounded_frames"] = [int(f) for f in bounded]
        if bounded.size:
            cam_warnings[cam.name].append(
                f"camera {cam.name}: {bounded.size} frame(s) ({_shown(bounded)}) kept within max_bend_deg "
                f"({params.max_bend_deg:g}): the SLAM translation there fits a loop of the segment better "
                "than the bend its rotation shows (a drifting map)"
            )
        budget = _parallax(
            cam_info[cam.name], s0_poses[cam.name], res.T_S0_C_projected[:, ci], view_window[cam.name]
        )
        cam_info[cam.name]["parallax"] = json_safe(budget)
        hint = _map_video_hint(cam.name, cam_info[cam.name], budget) if params.backend == "orbslam3" else None
        if hint:
            cam_warnings[cam.name].append(hint)
        glitches = rejected.get(cam.name, [])
        cam_info[cam.name]["translation_rejected_frames"] = glitches
        if glitches:
            cam_warnings[cam.name].append(
                f"camera {cam.name}: {len(glitches)} tracked frame(s) ({_shown(glitches)}) fitted on the "
                "pose halfway between their neighbours': SLAM put each far from both neighbouring frames, "
                "where the PCC model fits its translation far worse than the trial's others (a one-frame "
                "tracking glitch)"
            )
    for ci in order:
        name = spec.cameras[ci].name
        warnings.extend(cam_warnings[name] + late_warnings.get(name, []))

    shape_parts = []
    for si, seg in enumerate(robot.segments):
        ci = next(k for k, c in enumerate(robot.cameras) if c.segment == si)
        shape_parts.append(
            pd.DataFrame(
                {
                    "frame": frames_traj,
                    "t_ns": t_traj,
                    "segment": seg.name,
                    "camera": robot.cameras[ci].name,
                    "dx": res.q[:, si, 0],
                    "dy": res.q[:, si, 1],
                    "dl": res.q[:, si, 2],
                    "cost": res.cost[:, si],
                    "converged": res.converged[:, si],
                    **_pose_frame("", res.T_S0_C_projected[:, ci]),
                }
            )
        )
    shape_df = pd.concat(shape_parts, ignore_index=True)

    ok = np.isfinite(res.q).all(axis=(1, 2))
    bb_parts = []
    if ok.any():
        s, points, _ = kinematics.backbone(res.q[ok], robot, samples_per_segment=params.backbone_samples)
        # The base point (s = 0) belongs to the first segment; each segment owns its samples up to its tip.
        bounds = np.cumsum([seg.length_m for seg in robot.segments])
        seg_idx = np.minimum(np.searchsorted(bounds, s - 1e-12, side="left"), robot.n_segments - 1)
        seg_of = np.array([robot.segments[k].name for k in seg_idx])
        n_ok = int(ok.sum())
        bb_parts.append(
            pd.DataFrame(
                {
                    "frame": np.repeat(frames_traj[ok], len(s)),
                    "segment": np.tile(seg_of, n_ok),
                    "s": np.tile(s, n_ok),
                    "x": points[:, :, 0].ravel(),
                    "y": points[:, :, 1].ravel(),
                    "z": points[:, :, 2].ravel(),
                }
            )
        )
    bb_df = (
        pd.concat(bb_parts, ignore_index=True)
        if bb_parts
        else pd.DataFrame({c: [] for c in tables.BACKBONE.column_names})
    )

    doc = {
        "status": "ok",
        "trial": trial.name,
        "trial_dir": str(trial_dir),
        "softpipe_version": __version__,
        "backend": params.backend,
        "params": params.model_dump(),
        "cameras": cam_info,
        "projection": {
            "method": res.method,
            "lambda_R": list(res.lambda_R),
            "frames": len(frames_traj),
            "frames_projected": int(ok.sum()),
            "converged_fraction": float(np.mean(res.converged)) if res.converged.size else 0.0,
            "cost_median": float(np.nanmedian(res.cost)) if ok.any() else None,
            "reference_camera": ref_cam,
        },
        "sync": ingest_doc.get("sync", {}),
        "tags": dict(spec.tags or {}),
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "warnings": warnings,
    }
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        slam_df = pd.concat([slam_rows[spec.cameras[ci].name] for ci in order], ignore_index=True)
        write_table(tmp / "slam.parquet", tables.SLAM, slam_df)
        write_table(tmp / "shape.parquet", tables.SHAPE, shape_df)
        write_table(tmp / "backbone.parquet", tables.BACKBONE, bb_df)
        doc["timings_s"]["total"] = round(time.perf_counter() - start, 4)
        write_json(tmp / "estimate.json", doc)
    return EstimateResult(out_dir, cam_info, len(frames_traj), time.perf_counter() - start, warnings)


class _CameraDoc(BaseModel):
    """Per camera in estimate.json (more keys are written; these are always there)."""

    model_config = ConfigDict(extra="allow")
    backend: str
    tracked_fraction: float = Field(
        description="fraction of trajectory frames tracked (state ok; with a backend stride, a skipped frame "
        "between two ok frames is ok, and tracked_fraction_fed counts the frames the backend saw)"
    )
    scale: float = Field(description="metres per SLAM unit")
    scale_source: Literal["calibration", "kinematics"]
    trajectory_start_frame: int
    tie_frame: int = Field(description="frame where the SLAM frame was tied to S0 (t0 when tracked there)")
    frames_total: int
    translation_rejected_frames: list[int] = Field(
        default_factory=list,
        description="trajectory frames whose SLAM pose was rejected as a one-frame glitch and fitted on "
        "the pose halfway between their neighbours' (estimate.reject_translation_glitches)",
    )
    bend_bounded_frames: list[int] = Field(
        default_factory=list,
        description="trajectory frames where the fit of the camera's segment was kept within "
        "estimate.max_bend_deg: a loop beyond it fitted the measured pose better",
    )
    jumps: list[dict[str, Any]] = Field(
        default_factory=list,
        description="jumps of the SLAM position between two tracked frames (estimate.reject_jumps): "
        "after_frame, before_frame, size_m, seen_in (track: in the track itself, steps its median steps; "
        "fit: in the distance of its positions from the PCC fit, steps the median change of that)",
    )
    frames_off_after_jump: int = Field(
        0,
        description="frames not used as SLAM poses because a jump before them did not return (bridged "
        "where estimate.bridge_lost); 0 where jump_check kept the track after the jump",
    )
    parallax: dict[str, Any] | None = Field(
        None,
        description="the baseline the camera's path gave monocular SLAM (softpipe.slam.parallax): fraction "
        "(share of trajectory frames with an earlier view within window_deg seen from at least "
        "min_baseline_to_depth x scene_depth_m away; null with a reason where there is no scene depth), "
        "median_ratio, view_sweep_deg, frames, scene_depth_source, poses",
    )


class _EstimateDoc(BaseModel):
    """estimate.json of a trial that was estimated."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ok"]
    trial: str
    backend: str
    softpipe_version: str
    cameras: dict[str, _CameraDoc]
    projection: dict[str, Any]
    warnings: list[str]


JSON_SCHEMAS = {"estimate": _EstimateDoc.model_json_schema}
