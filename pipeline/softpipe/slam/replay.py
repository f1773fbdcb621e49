"""Replay backend: a camera trajectory computed elsewhere (TUM or EuRoC file) as a SLAM result.

Each frame gets the pose of the trajectory sample nearest in time, if that sample is within
``tolerance_s`` of the frame's time; other frames are ``lost``. The file's world frame becomes the
track's SLAM world frame and its poses are taken as the camera optical frame C (as ORB-SLAM3's
and most SLAM systems' exports are). Images are not looked at: ``run`` only reads frame indices.

Frame times, in the trajectory file's clock (ns): ``frame_t_ns`` (a mapping frame -> t_ns, or a
sequence indexed by frame) when given, else ``t0_ns + frame * 1e9 / fps``.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, ConfigError
from softpipe.slam.base import CameraTrack, IntrinsicsLike, check_params, empty_poses

NAME = "replay"

#: Parameters of the ``estimate.replay`` group and their defaults.
DEFAULTS: dict[str, Any] = {
    "trajectory": None,  # path of the TUM / EuRoC file (required)
    "format": None,  # "tum", "euroc" or None = detected from the file
    "frame_t_ns": None,  # frame -> time (ns) in the file's clock; None: t0_ns + frame / fps
    "fps": 30.0,
    "t0_ns": 0,
    "tolerance_s": None,  # largest |t_frame - t_pose|; None: half a frame period (0.5 / fps)
}


def _frame_times(frame: NDArray[np.int64], p: Mapping[str, Any]) -> NDArray[np.int64]:
    ft = p["frame_t_ns"]
    if ft is None:
        fps = float(p["fps"])
        if not fps > 0:
            raise ArgumentError(f"estimate.replay.fps: found {fps}; expected > 0")
        return int(p["t0_ns"]) + np.rint(frame * (1e9 / fps)).astype(np.int64)
    if isinstance(ft, Mapping):
        missing = [int(f) for f in frame if int(f) not in ft]
        if missing:
            raise ArgumentError(f"estimate.replay.frame_t_ns: no time for frame(s) {missing[:5]}")
        return np.array([int(ft[int(f)]) for f in frame], np.int64)
    arr = np.asarray(ft if isinstance(ft, Sequence | np.ndarray) else [], dtype=np.int64)
    if frame.size and (frame.min() < 0 or frame.max() >= arr.size):
        raise ArgumentError(
            f"estimate.replay.frame_t_ns: holds {arr.size} times; frame {int(frame.max())} asked for"
        )
    return arr[frame]


class ReplayBackend:
    """Poses from a trajectory file, matched to frames by time (see the module docstring)."""

    name = NAME

    def run(
        self,
        frames: Iterable[tuple[int, np.ndarray | None]],
        intrinsics: IntrinsicsLike | None,
        params: Mapping[str, Any],
    ) -> CameraTrack:
        """``params``: the ``estimate.replay`` group (keys of :data:`DEFAULTS`; ``trajectory`` required)."""
        from softpipe.sources.trajectory import read_trajectory

        t_start = time.perf_counter()
        p = check_params(NAME, params, DEFAULTS)
        if not p["trajectory"]:
            raise ConfigError("estimate.replay.trajectory: missing; expected the path of a TUM or EuRoC file")
        path = Path(p["trajectory"])
        traj = read_trajectory(path, p["format"])
        frame = np.array([int(i) for i, _ in frames], dtype=np.int64)
        if frame.size > 1 and np.any(np.diff(frame) <= 0):
            raise ArgumentError(f"{NAME}: frame indices must be strictly increasing, found {frame[:10]} ...")
        t_frame = _frame_times(frame, p)
        tol_s = 0.5 / float(p["fps"]) if p["tolerance_s"] is None else float(p["tolerance_s"])
        if tol_s < 0:
            raise ArgumentError(f"estimate.replay.tolerance_s: found {tol_s}; expected >= 0")
        t_pose = np.asarray(traj.t_ns, np.int64)
        n = frame.size
        T = empty_poses(n)
        state = np.full(n, "lost", dtype="<U16")
        dt_ns = np.full(n, np.iinfo(np.int64).max)
        if t_pose.size and n:
            right = np.clip(np.searchsorted(t_pose, t_frame), 0, t_pose.size - 1)
            left = np.clip(right - 1, 0, t_pose.size - 1)
            d_left, d_right = np.abs(t_frame - t_pose[left]), np.abs(t_pose[right] - t_frame)
            nearest = np.where(d_left <= d_right, left, right)
            dt_ns = np.minimum(d_left, d_right)
            hit = dt_ns <= round(tol_s * 1e9)
            T[hit] = np.asarray(traj.T)[nearest[hit]]
            state[hit] = "ok"
        matched = state == "ok"
        info: dict[str, Any] = {
            "version": "softpipe replay",
            "settings": {k: (None if k == "frame_t_ns" else v) for k, v in p.items()}
            | {"trajectory": str(path)},
            "vocabulary": None,
            "trajectory": str(path),
            "trajectory_poses": int(t_pose.size),
            "tolerance_s": tol_s,
            "matched": int(matched.sum()),
            "max_dt_s": float(dt_ns[matched].max() * 1e-9) if matched.any() else None,
            "timings": {"total_s": time.perf_counter() - t_start},
            "resets": 0,
            "maps": [],
        }
        return CameraTrack(
            NAME,
            frame,
            T,
            state,
            np.zeros(n, np.int64),
            np.where(matched, 0, -1),
            None,
            np.zeros(n, bool),
            info,
        )
