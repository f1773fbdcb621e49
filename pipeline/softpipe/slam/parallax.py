"""How much baseline a camera's path gives monocular SLAM to map what it newly sees.

Monocular ORB-SLAM3 adds a map point between two keyframes only when the rays to it meet at more
than acos(0.9998) = 1.15 degrees (``LocalMapping::CreateNewMapPoints``; it also skips keyframe
pairs closer than 1 % of the median scene depth, the weaker rule). A point at the median depth d,
seen from two views b apart across its ray, subtends about b / d: the views must stand at least
2 % of the scene depth apart (:data:`MIN_BASELINE_TO_DEPTH`; nearer points need less). A tip
camera that turns onto part of the scene its map does not hold keeps tracking only while map
points there can be made: some earlier view of that part must stand that far away. A short robot
bends its tip camera through the same angles as a long one but moves it a fraction as far, so at
room depth most of its new views have no such partner.

:func:`parallax_budget` measures this on a camera's poses: for every frame from the trajectory
start, the largest distance to an earlier frame whose optical axis lies within ``window_deg``
(views that share most of the image; :func:`view_window_deg` takes half the narrower field of
view), as a fraction of the scene depth, and the share of frames where that reaches
:data:`MIN_BASELINE_TO_DEPTH`. It reads poses only (the estimate stage gives it the PCC-projected
ones; benchmarks/parallax_budget.py also the simulator's truth), so it says before any tuning
whether a trial's geometry lets monocular SLAM hold it; where it does not, a map video does
(docs/trial-folder.md). No library computes this: it restates two rules of ORB-SLAM3's mapper.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Smallest parallax of a new map point in ORB-SLAM3's monocular mapper, rad (cos > 0.9998 is refused).
MIN_PARALLAX_RAD = math.acos(0.9998)
#: Baseline, as a fraction of the scene depth, that gives a point at that depth this parallax (0.020).
MIN_BASELINE_TO_DEPTH = math.tan(MIN_PARALLAX_RAD)
#: At most this many frames are compared (evenly spaced, in order); the pairs grow as its square.
MAX_FRAMES = 1500


def view_window_deg(width: int, height: int, fx: float, fy: float) -> float:
    """Half the narrower field of view of a ``width`` x ``height`` pinhole camera, degrees: two
    optical axes this close share at least about half of the image."""
    fov_x = 2.0 * math.degrees(math.atan(0.5 * width / fx))
    fov_y = 2.0 * math.degrees(math.atan(0.5 * height / fy))
    return 0.5 * min(fov_x, fov_y)


def parallax_budget(
    T_S0_C: NDArray[np.float64],
    start: int,
    scene_depth_m: float,
    window_deg: float,
    min_ratio: float = MIN_BASELINE_TO_DEPTH,
    max_frames: int = MAX_FRAMES,
) -> dict[str, Any]:
    """The baseline the path ``T_S0_C`` (N, 4, 4), in time order, gives each frame from row
    ``start`` on (rows before it, e.g. a calibration move, serve as earlier views only).

    Rows with a non-finite pose are left out. Returns ``fraction`` (share of the frames from
    ``start`` whose best earlier partner within ``window_deg`` stands at least ``min_ratio`` x
    ``scene_depth_m`` away), ``median_ratio`` (median over them of that distance / depth),
    ``view_sweep_deg`` (largest angle between the optical axis at the first frame from ``start``
    and a later one), ``frames`` (frames from ``start`` measured) and the inputs; ``fraction`` is
    None, with a ``reason``, where nothing can be measured."""
    T = np.asarray(T_S0_C, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_S0_C: found shape {T.shape}; expected (N, 4, 4)")
    out: dict[str, Any] = {
        "scene_depth_m": float(scene_depth_m) if math.isfinite(scene_depth_m) else None,
        "window_deg": float(window_deg),
        "min_baseline_to_depth": float(min_ratio),
    }
    rows = np.flatnonzero(np.isfinite(T).all(axis=(1, 2)))
    if not (math.isfinite(scene_depth_m) and scene_depth_m > 0):
        return {**out, "fraction": None, "frames": 0, "reason": "no scene depth"}
    if not (rows >= start).any():
        return {**out, "fraction": None, "frames": 0, "reason": "no pose from the trajectory start on"}
    if rows.size > max_frames:
        rows = rows[np.unique(np.linspace(0, rows.size - 1, max_frames).round().astype(np.int64))]
    pos = T[rows, :3, 3]
    axis = T[rows, :3, 2]  # optical axis (z of the OpenCV camera frame) in S0
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    cos_window = math.cos(math.radians(window_deg))
    measured = np.flatnonzero(rows >= start)  # positions in rows of the frames from start on
    ratios = []
    for j in measured:
        near = axis[:j] @ axis[j] >= cos_window
        best = np.linalg.norm(pos[:j][near] - pos[j], axis=1).max(initial=0.0)
        ratios.append(best / scene_depth_m)
    r = np.asarray(ratios)
    first = int(measured[0])
    sweep = np.degrees(np.arccos(np.clip(axis[first:] @ axis[first], -1.0, 1.0))).max()
    return {
        **out,
        "fraction": float(np.mean(r >= min_ratio)),
        "median_ratio": float(np.median(r)),
        "view_sweep_deg": float(sweep),
        "frames": int(r.size),
    }
