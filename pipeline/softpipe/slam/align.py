"""Move monocular SLAM poses into the robot base frame S0 and fix their scale.

Pure functions on arrays (no file I/O), used by the estimate stage:

- :func:`initial_camera_pose`: ``T_S0_C`` at t0, where the robot is straight (q = 0; eq. 3);
- :func:`slam_to_s0`: tie a SLAM trajectory to S0 by anchoring its t0 pose there, after scaling;
- :func:`scale_from_baseline`: the scale from a lateral calibration move of known length;
- :func:`scale_from_kinematics`: the scale that makes the trajectory most consistent with the PCC
  kinematics (least total projection cost).

A SLAM trajectory ``T_slam_C`` (N, 4, 4) holds the pose of the camera's optical frame C in the
backend's world frame ``slam``, whose origin, orientation and (monocular) scale are arbitrary; NaN
rows mark untracked frames. Frame indices (``t0_index``, ``first_frame``, ``last_frame``) are row
indices into that array. A scale ``s`` multiplies SLAM translations: metres = s · SLAM units.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize_scalar
from scipy.stats import theilslopes

from softpipe.errors import ArgumentError, SlamError
from softpipe.geometry import check_transform, invert_transform, rotation_angle
from softpipe.kinematics import Robot, camera_poses, chain_transforms
from softpipe.projection import ProjectionResult, project

FloatArray = NDArray[np.float64]

__all__ = ["initial_camera_pose", "scale_from_baseline", "scale_from_kinematics", "slam_to_s0"]

# Frames used by the coarse log-scale scan of scale_from_kinematics.
_GRID_FRAMES = 300


def _check_robot_camera(robot: Robot, camera_index: int) -> None:
    if not isinstance(robot, Robot):
        raise ArgumentError(f"robot: expected a softpipe.kinematics.Robot, found {type(robot).__name__}")
    if isinstance(camera_index, bool) or not isinstance(camera_index, int | np.integer):
        raise ArgumentError(f"camera_index: expected an int, found {camera_index!r}")
    if not 0 <= camera_index < robot.n_cameras:
        raise ArgumentError(
            f"camera_index: found {camera_index}, expected 0 <= camera_index < {robot.n_cameras}"
        )


def _check_trajectory(name: str, T: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_]]:
    """(N, 4, 4) poses with NaN rows allowed; returns the array and the tracked mask."""
    arr = np.asarray(T, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ArgumentError(f"{name}: expected shape (N, 4, 4), found {arr.shape}")
    if np.any(np.isinf(arr)):
        raise ArgumentError(f"{name}: found inf values; expected finite poses, or NaN for untracked frames")
    tracked = np.all(np.isfinite(arr), axis=(1, 2))
    if np.any(tracked):
        check_transform(f"{name} (tracked frames)", arr[tracked])
    return arr, tracked


def _check_index(name: str, index: int, n: int) -> int:
    if isinstance(index, bool) or not isinstance(index, int | np.integer):
        raise ArgumentError(f"{name}: expected an int frame index, found {index!r}")
    if not 0 <= index < n:
        raise ArgumentError(f"{name}: found {index}, expected 0 <= {name} < {n} (the number of frames)")
    return int(index)


def _check_scale(scale: float) -> float:
    try:
        s = float(scale)
    except (TypeError, ValueError) as err:
        raise ArgumentError(f"scale: expected a number > 0, found {scale!r}") from err
    if not math.isfinite(s) or s <= 0:
        raise ArgumentError(f"scale: expected a finite number > 0, found {scale!r}")
    return s


def initial_camera_pose(robot: Robot, camera_index: int) -> FloatArray:
    """``T_S0_C`` (4, 4) of camera ``camera_index`` with the robot straight (q = 0), in m.

    The camera sits on the straight backbone at ``Σ L0`` of the proximal segments plus its arc
    length, then its mount: ``T_S0_C(t0) = Trans(0, 0, z) · T_Sč_C`` (the known initial pose of eq. 3).
    """
    _check_robot_camera(robot, camera_index)
    return camera_poses(np.zeros((1, robot.n_segments, 3)), robot)[0, int(camera_index)]


def slam_to_s0(T_slam_C: ArrayLike, T_S0_C0: ArrayLike, scale: float, t0_index: int) -> FloatArray:
    """SLAM poses moved to S0: ``T_S0_C`` (N, 4, 4), equal to ``T_S0_C0`` at ``t0_index``.

    ``T_slam_C`` (N, 4, 4) in SLAM units (NaN rows = untracked, kept NaN); ``T_S0_C0`` (4, 4) the
    camera's known pose at t0 (see :func:`initial_camera_pose`); ``scale`` (m per SLAM unit)
    multiplies the SLAM translations. With the scaled poses ``T'``, the result is
    ``T_S0_C0 · T'(t0)⁻¹ · T'(t)``: each pose relative to the t0 pose (the paper's SLAM output),
    placed at the known initial pose (eq. 3).
    """
    T, tracked = _check_trajectory("T_slam_C", T_slam_C)
    T0 = check_transform("T_S0_C0", np.asarray(T_S0_C0, dtype=np.float64))
    if T0.shape != (4, 4):
        raise ArgumentError(f"T_S0_C0: expected shape (4, 4), found {T0.shape}")
    s = _check_scale(scale)
    k = _check_index("t0_index", t0_index, T.shape[0])
    if not tracked[k]:
        raise ArgumentError(
            f"t0_index: frame {k} of T_slam_C is untracked (NaN); the SLAM trajectory must have a pose at t0"
        )
    return _anchor(T, tracked, T0, s, k)


def _anchor(T: FloatArray, tracked: NDArray[np.bool_], T0: FloatArray, s: float, k: int) -> FloatArray:
    scaled = T.copy()
    scaled[:, :3, 3] *= s
    T_S0_slam = T0 @ invert_transform(scaled[k])
    out = T_S0_slam @ scaled
    out[~tracked] = np.nan
    out[k] = T0  # exact at the anchor, not just to rounding
    return out


def scale_from_baseline(
    T_slam_C: ArrayLike, first_frame: int, last_frame: int, baseline_m: float, window: int = 5
) -> tuple[float, dict[str, Any]]:
    """Scale (m per SLAM unit) from a calibration move of known length ``baseline_m``.

    The move runs from row ``first_frame`` to row ``last_frame`` of ``T_slam_C`` (N, 4, 4). Its
    SLAM length is the distance between the camera positions at its first and last tracked
    frames, each read off a Theil–Sen line fitted (per coordinate, against the frame index) to the
    first / last ``window`` tracked frames: one bad pose at an end does not set the scale, and,
    unlike a window median, a line does not pull the end toward the middle of a moving window.
    ``scale = baseline_m / distance``.

    Diagnostics: ``slam_displacement`` (SLAM units), ``path_length`` (sum of steps between tracked
    frames, SLAM units), ``straightness`` (displacement / path length; 1 for a straight move),
    ``rotation_change_rad`` (rotation between the end frames; ~0 for a lateral move),
    ``tracked_frames``, ``frames``, ``window``, ``start_frames`` and ``end_frames`` (rows used).

    Raises ArgumentError for bad indices or baseline, SlamError when fewer than two frames of the
    move are tracked or the SLAM camera did not move.
    """
    T, tracked = _check_trajectory("T_slam_C", T_slam_C)
    n = T.shape[0]
    a = _check_index("first_frame", first_frame, n)
    b = _check_index("last_frame", last_frame, n)
    if b <= a:
        raise ArgumentError(f"last_frame: found {b}, expected > first_frame = {a}")
    try:
        base = float(baseline_m)
    except (TypeError, ValueError) as err:
        raise ArgumentError(f"baseline_m: expected a number > 0, found {baseline_m!r}") from err
    if not math.isfinite(base) or base <= 0:
        raise ArgumentError(f"baseline_m: expected a finite number > 0 (m), found {baseline_m!r}")
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
        raise ArgumentError(f"window: expected an int >= 1, found {window!r}")
    rows = np.arange(a, b + 1)[tracked[a : b + 1]]
    if rows.size < 2:
        raise SlamError(
            f"calibration move frames {a}..{b}: {rows.size} tracked frame(s), expected at least 2 to measure "
            "the SLAM baseline"
        )
    # Each end gets at most half of the tracked frames so that the two windows never overlap.
    w = int(min(window, rows.size // 2))
    start_rows, end_rows = rows[:w], rows[-w:]
    p = T[:, :3, 3]
    start = _robust_end(p, start_rows, rows[0])
    end = _robust_end(p, end_rows, rows[-1])
    disp = float(np.linalg.norm(end - start))
    path = float(np.linalg.norm(np.diff(p[rows], axis=0), axis=1).sum())
    if not disp > 1e-12 * max(1.0, float(np.abs(p[rows]).max())):
        raise SlamError(
            f"calibration move frames {a}..{b}: the SLAM camera did not move (displacement {disp:.3g}); "
            "expected a lateral move of non-zero length"
        )
    rot = float(rotation_angle(T[start_rows[0], :3, :3].T @ T[end_rows[-1], :3, :3]))
    diagnostics = {
        "method": "baseline",
        "baseline_m": base,
        "slam_displacement": disp,
        "path_length": path,
        "straightness": disp / path if path > 0 else float("nan"),
        "rotation_change_rad": rot,
        "frames": int(b - a + 1),
        "tracked_frames": int(rows.size),
        "window": w,
        "start_frames": [int(r) for r in start_rows],
        "end_frames": [int(r) for r in end_rows],
    }
    return base / disp, diagnostics


def _robust_end(p: FloatArray, rows: NDArray[np.intp], at: int) -> FloatArray:
    """Position (3,) at row ``at`` from a Theil–Sen line through the positions ``p[rows]``."""
    if rows.size < 2:
        return p[at].copy()
    out = np.empty(3)
    for j in range(3):
        # "joint": intercept = median(y - slope x), which one outlier cannot move (the default
        # median(y) - slope median(x) can shift by one rank).
        slope, intercept = theilslopes(p[rows, j], rows.astype(np.float64), method="joint")[:2]
        out[j] = intercept + slope * at
    return out


def scale_from_kinematics(
    T_slam_C: ArrayLike,
    robot: Robot,
    camera_index: int,
    t0_index: int,
    *,
    q_proximal: ArrayLike | None = None,
    lambda_R: float = 0.4,
    scale_bounds: tuple[float, float] = (1e-3, 1e3),
    grid_points: int = 31,
    xtol: float = 1e-10,
    max_bend_rad: float | None = math.pi,
) -> tuple[float, dict[str, Any]]:
    """The scale (m per SLAM unit) that minimises the total projection cost of one camera's trial.

    For a scale s the SLAM poses of frames ``t0_index..N-1`` are moved to S0 with
    :func:`slam_to_s0` (anchored at the straight-robot pose) and the camera's segment is fitted to
    them with the batched Algorithm 1; the objective is the sum over tracked frames of the reported
    cost ``f_t + λ_R f_R``. PCC ties rotation to translation (a bend by θ moves the camera by a
    length set by the segment), which is what makes the scale observable. The objective is
    scanned on ``grid_points`` log-spaced scales within ``scale_bounds`` (on at most 300 frames
    spread over the trial), then refined on all frames by bounded Brent minimisation in log s
    between the best grid point's neighbours (tolerance ``xtol`` in log s). ``max_bend_rad`` is the
    projection's bound on the segment's bend (:func:`softpipe.projection.project`).

    For a camera on segment i > 0, ``q_proximal`` (N, i, 3) gives the already fitted proximal
    segments (Algorithm 1 order): the camera is fitted in segment i's base frame through them.

    Diagnostics: ``cost_total``, ``cost_mean`` (per frame), ``frames_used``, ``evaluations``,
    ``grid_scales`` / ``grid_costs`` (coarse scan, on its frames), ``at_bound`` (optimum on the
    search boundary: widen the bounds), ``converged_fraction`` of the projection at the optimum.
    A trajectory without bending (pure elongation) leaves the scale unobservable: the grid costs
    are then flat.

    Raises ArgumentError on bad input, SlamError when no frame from t0 on is tracked.
    """
    _check_robot_camera(robot, camera_index)
    T, tracked = _check_trajectory("T_slam_C", T_slam_C)
    n = T.shape[0]
    k0 = _check_index("t0_index", t0_index, n)
    lo, hi = (float(v) for v in scale_bounds)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ArgumentError(f"scale_bounds: expected 0 < low < high, found {scale_bounds!r}")
    if isinstance(grid_points, bool) or not isinstance(grid_points, int) or grid_points < 3:
        raise ArgumentError(f"grid_points: expected an int >= 3, found {grid_points!r}")
    cam = robot.cameras[int(camera_index)]
    i = cam.segment
    # Only the trajectory from t0 on: before it the base was moved by hand (calibration move).
    rows = np.arange(k0, n)
    if not tracked[k0]:
        raise ArgumentError(
            f"t0_index: frame {k0} of T_slam_C is untracked (NaN); the SLAM trajectory must have a pose at t0"
        )
    if i > 0:
        if q_proximal is None:
            raise ArgumentError(
                f"q_proximal: camera {cam.name!r} rides on segment {i}; expected the fitted configuration "
                f"of segments 0..{i - 1}, shape (N, {i}, 3), found None"
            )
        qp = np.asarray(q_proximal, dtype=np.float64)
        if qp.shape != (n, i, 3):
            raise ArgumentError(f"q_proximal: expected shape ({n}, {i}, 3), found {qp.shape}")
        sub = Robot(robot.segments[:i], ())
        base_ok = np.all(np.isfinite(qp), axis=(1, 2))
        T_S0_base = np.full((n, 4, 4), np.nan)
        if np.any(base_ok):
            T_S0_base[base_ok] = chain_transforms(qp[base_ok], sub)[:, -1]
    else:
        T_S0_base = np.broadcast_to(np.eye(4), (n, 4, 4))
    single = Robot((robot.segments[i],), (replace(cam, segment=0),))
    T_S0_C0 = initial_camera_pose(robot, int(camera_index))
    usable = rows[tracked[rows] & np.all(np.isfinite(T_S0_base[rows]), axis=(1, 2))]
    if usable.size == 0:
        raise SlamError(f"camera {cam.name!r}: no usable frame from t0 = {k0} on; cannot fit a scale")
    T_base_inv = invert_transform(T_S0_base[usable])
    evaluations = 0

    def fit(log_s: float, sel: NDArray[np.intp] | slice) -> ProjectionResult:
        nonlocal evaluations
        evaluations += 1
        T_S0_C = _anchor(T, tracked, T_S0_C0, math.exp(log_s), k0)
        # Eq. (5): the camera in its segment's base frame through the fitted proximal segments.
        target = T_base_inv[sel] @ T_S0_C[usable[sel]]
        return project(
            target[:, None], single, lambda_R=lambda_R, method="batched", max_bend_rad=max_bend_rad
        )

    # The coarse scan only has to find the basin: it runs on at most _GRID_FRAMES evenly spread
    # frames; the refinement uses them all.
    coarse = np.unique(
        np.linspace(0, usable.size - 1, min(usable.size, _GRID_FRAMES)).round().astype(np.intp)
    )
    grid = np.linspace(math.log(lo), math.log(hi), grid_points)
    costs = np.array([float(np.sum(fit(g, coarse).cost)) for g in grid])
    best = int(np.argmin(costs))
    a = grid[max(best - 1, 0)]
    b = grid[min(best + 1, grid_points - 1)]
    opt = minimize_scalar(
        lambda g: float(np.sum(fit(g, slice(None)).cost)),
        bounds=(a, b),
        method="bounded",
        options={"xatol": xtol},
    )
    log_s = float(opt.x)
    scale = math.exp(log_s)
    res = fit(log_s, slice(None))
    final = float(np.sum(res.cost))
    step = (grid[1] - grid[0]) / 2
    diagnostics = {
        "method": "kinematics",
        "cost_total": final,
        "cost_mean": final / usable.size,
        "frames_used": int(usable.size),
        "evaluations": evaluations,
        "grid_scales": [float(math.exp(g)) for g in grid],
        "grid_costs": [float(c) for c in costs],
        "at_bound": bool(log_s <= grid[0] + step or log_s >= grid[-1] - step),
        "converged_fraction": float(res.converged.mean()),
        "lambda_R": float(lambda_R),
    }
    return scale, diagnostics
