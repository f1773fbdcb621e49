"""ORB-SLAM3 (monocular) through the ``pyorbslam3`` bindings, with softpipe's own vocabulary.

What the backend does for one camera:

1. Writes an ORB-SLAM3 settings file (OpenCV YAML, the ``Camera.*`` / ``ORBextractor.*`` keys of
   ORB-SLAM3's settings parser) from the intrinsics and the parameters, and always passes a local
   vocabulary file (``pyorbslam3.vocabulary_path()`` would download the stock one: never called).
2. Feeds the camera's map video first when it has one (``map_video``, see :func:`_feed_map_video`),
   then the frames with timestamps ``frame / fps`` (after the map video's), and records per frame
   the tracking state, the pose ``T_slam_C`` (``TrackResult.pose_wc``: camera in the map's world
   frame) and the number of tracked map points.
3. Follows ORB-SLAM3's maps. ORB-SLAM3 writes its Atlas events to stdout; the backend redirects
   the process's stdout file descriptor to a log while it runs (library code must not print) and
   reads ``Creation of new map with id``, ``Reseting active map`` and ``Change to map with id``
   from it, frame by frame. Each new map or reset starts a new *map segment* (``map_id``); the
   track keeps the segment holding the trajectory start and flags frames of the other segments
   ``other_map`` (their poses live in unrelated world frames and are never mixed in).
4. After shutdown, refines the poses with ORB-SLAM3's own full-trajectory export
   (``save_trajectory_euroc``: every frame re-expressed through its reference keyframe's final,
   bundle-adjusted pose; timestamps in ns), when the exported map is the kept one. The export's
   world frame differs from the tracker's by a similarity, which is fitted (Umeyama) on the frames
   both hold, so frames the export skips keep a consistent tracker pose.
5. ``runs > 1`` repeats the whole run (ORB-SLAM3 is multi-threaded and not deterministic), reports
   the spread of tracked fractions and keeps the run with most ``ok`` frames in the kept map
   (ties: fewest map segments) -- a rule that never looks at ground truth. ``retries`` runs
   again, with another number of features, while the best run lost more than ``1 - retry_below``
   of the frames from the trajectory start (see :data:`RETRY_FEATURE_FACTORS`).

Why tracking was lost 10-50 frames after the robot started bending, with a small self-trained
vocabulary (docs/slam-backends.md has the measurements), and what fixes it:

- The vocabulary's depth. ORB-SLAM3 computes each frame's bag of words with ``levelsup = 4``: it
  groups features by their tree node four levels above the leaves and matches only inside a group
  (tracking against the reference keyframe, triangulation of new points in local mapping,
  relocalisation). A tree of L = 4 levels puts every feature in the root group, so each of those
  searches compares all feature pairs: ambiguous matches (the ratio test across the whole image)
  and a local-mapping thread so slow that few keyframes and new points reach the map. The tip
  camera's rotation-dominated sweep then leaves the initial map behind. softpipe's default
  vocabulary has L = 6 (k = 5: 25 groups of features).
- The feeding rate. The monocular tracker only inserts a keyframe while local mapping is idle;
  fed as fast as it tracks on two shared cores, local mapping rarely is. ``pace: rate`` feeds
  ``pace_fps`` (20) frames a second at most, as ORB-SLAM3's own example programs pace frames at the
  camera rate; ``pace: mapper`` (the default) as well, and each frame sooner once ORB-SLAM3's own
  threads are idle (softpipe.slam.pacing), where the tracker has no reason to wait, or while they
  map a keyframe if the tracker still holds its points (``pace_overlap``, ``pace_overlap_fall``).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, SlamError, VocabularyError
from softpipe.slam.base import (
    CameraTrack,
    IntrinsicsLike,
    check_intrinsics,
    check_params,
    distortion_model,
    empty_poses,
    fill_skipped,
    heartbeat,
    strided,
    to_gray,
)
from softpipe.slam.pacing import PACE_MODES, ThreadWatch, make_pacer
from softpipe.slam.vocab import DEFAULT_VOCABULARY

NAME = "orbslam3"

#: Parameters of the ``estimate.orbslam3`` group (params.yaml) and their defaults.
DEFAULTS: dict[str, Any] = {
    "vocabulary": None,  # path of a DBoW2 text vocabulary; None = softpipe's default
    "fps": 30.0,  # camera frame rate, Hz (ORB-SLAM3 uses it for keyframe spacing)
    "n_features": 1000,
    "scale_factor": 1.2,
    "n_levels": 8,
    "ini_th_fast": 20,
    "min_th_fast": 7,
    "runs": 1,  # repeat the SLAM run this many times and keep one (see module docstring)
    "trajectory_start": 0,  # frame index where the trajectory starts (t0): its map is kept
    "refine": True,  # refine poses with ORB-SLAM3's final trajectory export
    # How frames are fed (softpipe.slam.pacing). ORB-SLAM3's monocular tracker refuses new keyframes
    # while local mapping is busy; fed faster than local mapping keeps up, the map stops growing and
    # tracking dies once the view leaves it. "rate": pace_fps frames a second at most; "mapper": as
    # "rate", and sooner whenever ORB-SLAM3's own threads are idle; "none": as fast as the tracker
    # goes (so is pace_fps 0 with "rate").
    "pace": "mapper",
    "pace_fps": 20.0,
    # "mapper" only: feed a frame at once while local mapping works when the last frame tracked at
    # least this share of the map points of the frame it maps (0: every frame waits for it; see
    # softpipe.slam.pacing.MapperPacer). "first": OVERLAP on the plain runs, 0 on the retries; "auto":
    # OVERLAP on every run with a map video, as "first" without one.
    "pace_overlap": "auto",
    # ... but not after a frame that tracked more than this fraction fewer points than the one
    # before it (null: not checked). "auto": not checked with a map video,
    # OVERLAP_FALL_WITHOUT_MAP_VIDEO without one.
    "pace_overlap_fall": "auto",
    # Track every stride-th frame from the trajectory start on (1: every frame); the frames between
    # two tracked ones get the SE(3) interpolation of their poses (see softpipe.slam.base.fill_skipped).
    "stride": 1,
    # Runs again (up to this many times) while the best run so far tracked fewer than retry_below of
    # the fed frames from trajectory_start on; retry j extracts n_features * RETRY_FEATURE_FACTORS[j]
    # features (on an idle machine the same settings repeat the same run). See _retry_settings. On
    # 2 x 63 paper-sim trials a second retry (0.8x features) added no trial tracked >= 95 %.
    "retries": 1,
    "retry_below": 0.95,
    # Frames in the camera's video (filled in by the estimate stage; null: unknown). With it, a run
    # that a retry will follow once it ends below retry_below stops feeding ORB-SLAM3 as soon as it
    # has missed too many frames from trajectory_start on to reach it (see _hopeless_misses).
    "frames_total": None,
    # Frames held in memory for the retries (grayscale), at most this many MB; a longer video is
    # tracked once and estimate.json says why.
    "retry_memory_mb": 2048,
    # Wide-baseline start in near scenes (0: off): ORB-SLAM3 is fed the first frame, then directly
    # the first frame whose image features have moved by this angle (median displacement / focal
    # length, deg) from it, so that it initialises its map on that pair; decided on the frames up
    # to trajectory_start - init_margin_frames. See _WideStart.
    "init_parallax_deg": 4.0,
    "init_margin_frames": 15,
    # ... only when the calibration move shows the scene (median) within this distance, m
    "init_near_m": 1.0,
    # the calibration move's length, m (filled in by the estimate stage from trial.yaml)
    "calibration_baseline_m": None,
    # A video of the scene by the same camera (trial.yaml ``map_video``, filled in by the estimate
    # stage): fed before the frames, so that they are tracked in the map it built. See _feed_map_video.
    "map_video": None,
    # Seconds of video ORB-SLAM3 keeps relocalising in its map after it lost track from the
    # trajectory start on, before it gives the map up and starts a new one (its own rule: 3 s of frame
    # timestamps). While it is lost the timestamps fed advance 3 / relocalize_s as fast as the
    # video's (see LostClock); null: ORB-SLAM3's 3 s.
    "relocalize_s": 30.0,
}

#: ``pace_overlap: auto``: with a map video on every run, without one on the plain runs only (the
#: retries wait). Measured on the 63 paper-sim trials (docs/results.md, "Frames fed while ORB-SLAM3
#: maps" and "The overlap on first attempts"). With map videos: tracked >= 95 % in 60 against 62
#: with every frame waiting, projected e_t mean 0.09 % against 0.17, the estimate stage 27 % faster.
#: Without map videos, overlapping every run (with the fall check below) gave 9, 8 and 8 of 9 cells
#: no worse than Table II in three runs (e_t mean 0.19, 0.25, 0.31 %); overlapping the first runs
#: only, 9, 9 and 9 (0.22, 0.19, 0.20 %), against 9 of 9 with every frame waiting (0.17-0.19 %), and the
#: throughput clip ran at 31 frames/s at 640x480 against 26.
OVERLAP = 0.95
#: ``pace_overlap_fall: auto`` without a map video. Without map videos the overlap alone lost
#: trajectories ORB-SLAM3 tracks fully when every frame waits (e_t mean 0.26 against 0.19 %, 3
#: trials above 1 %): on a fast bend the tracked points fall every frame. With this check those
#: trials were tracked again (figures above). With a map video it is not checked.
OVERLAP_FALL_WITHOUT_MAP_VIDEO = 0.03


def pace_overlap(p: Mapping[str, Any]) -> tuple[float, float | None]:
    """The pacer's overlap and fall check for checked params ``p`` of a run, with "auto" and "first"
    resolved (a retry's params come from :func:`_retry_settings`)."""
    value = p["pace_overlap"]
    # "first" and "auto" on the plain runs; a retry that waits got 0 from _retry_settings
    overlap = OVERLAP if value in ("auto", "first") else float(value)
    fall = p["pace_overlap_fall"]
    if fall == "auto":
        return overlap, None if p["map_video"] else OVERLAP_FALL_WITHOUT_MAP_VIDEO
    return overlap, None if fall is None else float(fall)


#: Retry j (1-based) extracts ``n_features * RETRY_FEATURE_FACTORS[j - 1]`` ORB features (then the
#: factors repeat). Which features ORB-SLAM3 keeps decides which frame pair initialises the map and
#: which keyframes follow: on sim_traj1_L100_p5, 1000 features initialised at frame 74, 700 or 1500
#: at frame 14; in the paper-sim studies a 1250-feature retry was the run kept in 18-28 of 63 trials
#: (docs/slam-backends.md, docs/results.md).
RETRY_FEATURE_FACTORS = (1.25, 0.8, 1.5, 0.65)
#: On frames larger than this, a retry's factor is multiplied by the square root of the area ratio
#: (the frames' linear size; 1.3 at 960x540, the SLAM size of 1080p videos): the same features spread
#: over more pixels. On the throughput clip at 960x540, of the runs lost at the first attempt the
#: 1250-feature retry tracked 3 of 9 again; retries of 1625-2125 features (after first attempts of
#: 1300-1700) tracked 8 of 8. A first attempt with more features did track the clip more often
#: (12 of 20 against 7 of 16), but worsened the lab trials' trajectory 1 (docs/results.md): the
#: first attempt keeps ``n_features``; only a camera already lost pays for the larger search.
RETRY_REFERENCE_PIXELS = 640 * 480


def retry_n_features(n_features: int, j: int, width: int | None = None, height: int | None = None) -> int:
    """ORB features of retry ``j`` (1-based) of a camera tracked with ``n_features`` (on frames of
    ``width`` x ``height``, where given: see :data:`RETRY_REFERENCE_PIXELS`)."""
    factor = RETRY_FEATURE_FACTORS[(j - 1) % len(RETRY_FEATURE_FACTORS)]
    if width and height:
        factor *= max(1.0, math.sqrt(int(width) * int(height) / RETRY_REFERENCE_PIXELS))
    return max(100, round(int(n_features) * factor))


_STATE = {
    "SYSTEM_NOT_READY": "not_initialized",
    "NO_IMAGES_YET": "not_initialized",
    "NOT_INITIALIZED": "not_initialized",
    "OK": "ok",
    "OK_KLT": "ok",
    "RECENTLY_LOST": "recently_lost",
    "LOST": "lost",
}
# The initialisation's reference frame is posed from the keyframe export only when every shared
# keyframe's orientation agrees with the tracker's to this, once the two frames are aligned.
_KF_ROTATION_TOL_RAD = 0.05
_NEW_MAP = re.compile(r"Creation of new map with id: *(\d+)")
_CHANGE_MAP = re.compile(r"Change to map with id: *(\d+)")
_RESET = re.compile(r"Reseting active map|System Reseting")


def map_events(text: str, frame: int, segment: int, started: bool) -> tuple[int, list[dict[str, Any]]]:
    """Atlas events in ORB-SLAM3's output ``text`` printed while tracking ``frame``.

    A new map or a reset of the active one (once frames have been fed, ``started``) opens a new
    map segment: the poses after it are in a new world frame. A map merge (``Change to map``) is
    recorded but opens none. Returns the segment the frame belongs to and the events.
    """
    events = []
    for line in text.splitlines():
        new = bool(_NEW_MAP.search(line) or _RESET.search(line))
        if new or _CHANGE_MAP.search(line):
            if new and started:
                segment += 1
            events.append({"frame": frame, "event": line.strip(), "segment": segment})
    return segment, events


def median_depth(T_wc: NDArray[np.float64], points_w: NDArray[np.float64]) -> float:
    """Median depth along the optical axis of world points ``points_w`` (M, 3) seen from the camera
    posed ``T_wc`` (camera to world); NaN when none is in front of it."""
    z = ((points_w - T_wc[:3, 3]) @ T_wc[:3, :3])[:, 2]
    z = z[z > 0]
    return float(np.median(z)) if z.size else math.nan


def _real(x: object) -> str:
    """A float that OpenCV's YAML reader takes as real: ``repr`` always has a '.' or an exponent
    (``0`` would be read as an integer and refused by ORB-SLAM3's ``Camera.k1`` check)."""
    return repr(float(x))  # type: ignore[arg-type]


def _radtan_lines(dist: NDArray[np.float64]) -> list[str]:
    d = np.zeros(5)
    if dist.size > 5 and np.any(dist[5:] != 0):
        raise ArgumentError(
            f"intrinsics.dist: {dist.size} coefficients with non-zero terms beyond k3; ORB-SLAM3's pinhole "
            "model takes k1, k2, p1, p2, k3 only"
        )
    d[: min(5, dist.size)] = dist[:5]
    return [f"Camera.{name}: {_real(v)}" for name, v in zip(("k1", "k2", "p1", "p2", "k3"), d, strict=True)]


def settings_yaml(
    width: int,
    height: int,
    K: NDArray[np.float64],
    dist: NDArray[np.float64],
    p: Mapping[str, Any],
    model: str = "radtan",
) -> str:
    """ORB-SLAM3 settings (OpenCV YAML 1.0, ``Camera.*`` keys).

    ``model`` "radtan": ORB-SLAM3's ``PinHole`` camera, ``dist`` = OpenCV's ``(k1, k2, p1, p2[, k3])``
    (higher-order terms are refused: the pinhole model has no place for them). "equidistant":
    ORB-SLAM3's ``KannalaBrandt8`` fisheye camera, ``dist`` = ``(k1, k2, k3, k4)`` of cv2.fisheye.
    """
    if model == "equidistant":
        camera = ['Camera.type: "KannalaBrandt8"', *(f"Camera.k{i + 1}: {_real(dist[i])}" for i in range(4))]
    else:
        camera = ['Camera.type: "PinHole"', *_radtan_lines(dist)]
    lines = [
        "%YAML:1.0",
        camera[0],
        f"Camera.fx: {_real(K[0, 0])}",
        f"Camera.fy: {_real(K[1, 1])}",
        f"Camera.cx: {_real(K[0, 2])}",
        f"Camera.cy: {_real(K[1, 2])}",
        *camera[1:],
        f"Camera.width: {int(width)}",
        f"Camera.height: {int(height)}",
        # The rate of the frames ORB-SLAM3 sees (it spaces keyframes by it).
        f"Camera.fps: {_real(float(p['fps']) / int(p.get('stride', 1)))}",
        "Camera.RGB: 0",  # softpipe passes grayscale
        f"ORBextractor.nFeatures: {int(p['n_features'])}",
        f"ORBextractor.scaleFactor: {_real(p['scale_factor'])}",
        f"ORBextractor.nLevels: {int(p['n_levels'])}",
        f"ORBextractor.iniThFAST: {int(p['ini_th_fast'])}",
        f"ORBextractor.minThFAST: {int(p['min_th_fast'])}",
        "Viewer.KeyFrameSize: 0.05",
        "Viewer.KeyFrameLineWidth: 1.0",
        "Viewer.GraphLineWidth: 0.9",
        "Viewer.PointSize: 2.0",
        "Viewer.CameraSize: 0.08",
        "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0",
        "Viewer.ViewpointY: -0.7",
        "Viewer.ViewpointZ: -1.8",
        "Viewer.ViewpointF: 500.0",
    ]
    return "\n".join(lines) + "\n"


def _check(p: dict[str, Any]) -> dict[str, Any]:
    for key, lo in (("fps", 0.0), ("scale_factor", 1.0)):
        if not float(p[key]) > lo:
            raise ArgumentError(f"estimate.orbslam3.{key}: found {p[key]}; expected > {lo}")
    for key, lo in (
        ("n_features", 100),
        ("n_levels", 1),
        ("ini_th_fast", 1),
        ("min_th_fast", 1),
        ("runs", 1),
        ("stride", 1),
        ("retries", 0),
        ("retry_memory_mb", 0),
        ("init_margin_frames", 1),
    ):
        if int(p[key]) < lo:
            raise ArgumentError(f"estimate.orbslam3.{key}: found {p[key]}; expected an integer >= {lo}")
    if not 0.0 <= float(p["init_parallax_deg"]) < 45.0:
        raise ArgumentError(
            f"estimate.orbslam3.init_parallax_deg: found {p['init_parallax_deg']}; expected 0 (off) to 45 "
            "degrees"
        )
    if not float(p["init_near_m"]) > 0.0:
        raise ArgumentError(
            f"estimate.orbslam3.init_near_m: found {p['init_near_m']}; expected a distance > 0 (m)"
        )
    if p["map_video"] is not None and not Path(str(p["map_video"])).is_file():
        raise ArgumentError(f"estimate.orbslam3.map_video: file {str(p['map_video'])!r} not found")
    reloc = p["relocalize_s"]
    if reloc is not None and not float(reloc) >= ORBSLAM3_LOST_S:
        raise ArgumentError(
            f"estimate.orbslam3.relocalize_s: found {reloc}; expected seconds >= {ORBSLAM3_LOST_S:g} "
            "(ORB-SLAM3's own) or null"
        )
    base = p["calibration_baseline_m"]
    if base is not None and not float(base) > 0.0:
        raise ArgumentError(
            f"estimate.orbslam3.calibration_baseline_m: found {base}; expected a length > 0 (m) or null"
        )
    if p["pace"] not in PACE_MODES:
        raise ArgumentError(
            f"estimate.orbslam3.pace: found {p['pace']!r}; expected one of {', '.join(PACE_MODES)}"
        )
    if not float(p["pace_fps"]) >= 0.0:
        raise ArgumentError(f"estimate.orbslam3.pace_fps: found {p['pace_fps']}; expected a number >= 0")
    for key, words, off in (
        ("pace_overlap", ("auto", "first"), "0: off"),
        ("pace_overlap_fall", ("auto", None), "null: not checked"),
    ):
        value = p[key]
        if value in words:
            continue
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0):
            named = " or ".join(repr(w) for w in words if w is not None)
            raise ArgumentError(f"estimate.orbslam3.{key}: found {value!r}; expected 0..1 ({off}) or {named}")
    if not 0.0 <= float(p["retry_below"]) <= 1.0:
        raise ArgumentError(f"estimate.orbslam3.retry_below: found {p['retry_below']}; expected 0..1")
    total = p["frames_total"]
    if total is not None and (isinstance(total, bool) or not isinstance(total, int) or total < 0):
        raise ArgumentError(
            f"estimate.orbslam3.frames_total: found {total!r}; expected a frame count >= 0 or null"
        )
    if int(p["min_th_fast"]) > int(p["ini_th_fast"]):
        raise ArgumentError(
            f"estimate.orbslam3.min_th_fast: found {p['min_th_fast']} > ini_th_fast {p['ini_th_fast']}; "
            "expected min_th_fast <= ini_th_fast"
        )
    voc = Path(p["vocabulary"]) if p["vocabulary"] else DEFAULT_VOCABULARY
    if not voc.is_file():
        raise VocabularyError(
            f"estimate.orbslam3.vocabulary: {voc} does not exist; expected a DBoW2 text file"
        )
    # ORB-SLAM3 ends the whole process (exit) on a vocabulary it cannot load, so the header and
    # the last byte are checked here first, where a readable error can still be raised.
    with voc.open("rb") as f:
        head = f.readline(64).split()
        f.seek(-1, os.SEEK_END)
        last = f.read(1)
    ok = len(head) == 4 and all(h.isdigit() for h in head)
    k, L, scoring, weighting = (int(h) for h in head) if ok else (-1, -1, -1, -1)
    if not (ok and 2 <= k <= 20 and 1 <= L <= 10 and scoring <= 5 and weighting <= 3):
        raise VocabularyError(
            f"estimate.orbslam3.vocabulary: {voc} starts with {b' '.join(head)!r}; expected a DBoW2 text "
            "header 'k L scoring weighting' with k 2..20, L 1..10, scoring 0..5, weighting 0..3"
        )
    if last == b"\n":
        raise VocabularyError(
            f"estimate.orbslam3.vocabulary: {voc} ends with a newline; expected none (ORB-SLAM3 reads an "
            "empty last line as a node)"
        )
    p["vocabulary"] = voc
    return p


@contextlib.contextmanager
def _stdout_to(path: Path) -> Iterator[None]:
    """Send the process's stdout and stderr (file descriptors 1 and 2) to ``path`` meanwhile.

    ORB-SLAM3 reports to std::cout/std::cerr from C++; redirecting the descriptors is the only
    way to keep a library quiet and to read its Atlas events.
    """
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o600)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (*saved, fd):
            os.close(f)


def _umeyama(
    src: NDArray[np.float64], dst: NDArray[np.float64]
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Similarity (s, R, t) minimising ||dst - (s R src + t)||, points (n, 3) (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = float((a**2).sum() / len(src))
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


#: How long a run waits after ``System::Shutdown`` for ORB-SLAM3's local-mapping and loop-closing
#: threads to end before its exports are forked. On the 640x480 throughput clip they ended 20-70 ms
#: after it; forked at once, 1 export in 9 runs copied a mutex a thread still held and was killed
#: after 3 s (:func:`_survives`).
THREADS_END_S = 5.0


def _survives(export: Any, path: Path, timeout_s: float = 3.0, attempts: int = 3) -> int:
    """Run one of ORB-SLAM3's trajectory exports in a forked child; the attempts it took, or 0.

    ORB-SLAM3's ``SaveTrajectoryEuRoC`` dereferences keyframes of other or erased maps and ends
    the process with a segmentation fault on some runs (seen deterministically on 1080p trials
    with map resets). The exports only refine poses the tracker already gave, so a crash must not
    cost the run: the export runs in a fork, and a failed export is simply not used.

    ``System::Shutdown`` of ORB-SLAM3 1.0 asks local mapping and loop closing to finish but does
    not wait for them (that loop is commented out), so a fork right after it can copy a mutex one
    of them holds: the child then waits forever. The caller waits for those threads to end first
    (:data:`THREADS_END_S`); should one still run, the child is killed after ``timeout_s`` (an
    export takes well under a second) and the export is forked again, by when the thread has let
    go.
    """
    if not hasattr(os, "fork"):  # pragma: no cover - not POSIX
        export(str(path))
        return 1
    for attempt in range(1, attempts + 1):
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # child: export, then leave without running Python's exit handlers
            code = 1
            try:
                export(str(path))
                code = 0
            finally:
                os._exit(code)
        deadline = time.monotonic() + timeout_s
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                os.kill(pid, 9)
                os.waitpid(pid, 0)
                status = -1
                break
            time.sleep(0.005)
        if status != -1 and os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0:
            return attempt
        if path.exists():
            path.unlink()  # a partial file from a crashed export
    return 0


#: ORB-SLAM3's monocular tracker starts a new map once it has been lost (``RECENTLY_LOST``) for more
#: than this many seconds of frame timestamps without relocalising (Tracking::Track, a constant).
ORBSLAM3_LOST_S = 3.0


class LostClock:
    """The timestamps fed to ORB-SLAM3: the frames' own, slowed while the tracker is lost.

    ORB-SLAM3's tracker tries to relocalise every frame while it is lost, in the map it lost, and
    gives that map up for a new one after :data:`ORBSLAM3_LOST_S` of timestamps. A tip camera that
    bent out of its map often comes back to it later (the robot straightens), and only a
    relocalisation in the map that holds the trajectory start brings its frames back (a new map
    lives in another world frame and is not used). While the last frame fed was lost (from the
    trajectory start on: before it, a new map may still be the one that holds it), the clock
    advances ``ORBSLAM3_LOST_S / relocalize_s`` of each frame step, so that ORB-SLAM3 keeps trying for
    ``relocalize_s`` seconds of video (None: the frames' own timestamps). ORB-SLAM3 uses the
    timestamps of a monocular camera for nothing else (keyframe spacing counts frames). The fed
    times are kept, so that :func:`to_frame_clock` can map ORB-SLAM3's exports back to frames.
    """

    def __init__(self, fps: float, t_off: float, relocalize_s: float | None) -> None:
        self.fps, self.t_off = fps, t_off
        self.rate = 1.0 if relocalize_s is None else min(1.0, ORBSLAM3_LOST_S / float(relocalize_s))
        self.fed: list[float] = []  # per frame fed, on the frames' clock (t_off subtracted)
        self._last_frame: int | None = None

    def stamp(self, frame: int, lost: bool) -> float:
        """Timestamp (s) to feed ``frame`` with; ``lost``: the frame fed before it was lost."""
        if self._last_frame is None:
            t = frame / self.fps
        else:
            step = (frame - self._last_frame) / self.fps
            t = self.fed[-1] + (step * self.rate if lost else step)
        self._last_frame = frame
        self.fed.append(t)
        return t + self.t_off


def to_frame_clock(
    t: NDArray[np.float64],
    T: NDArray[np.float64],
    fed: NDArray[np.float64],
    frame: NDArray[np.int64],
    fps: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Export rows (times ``t`` on the frames' clock, poses ``T``) with each time replaced by
    ``frame / fps`` of the frame fed at it (``fed``, non-decreasing, one per ``frame``).

    A row matches the frame fed nearest its time, within a third of the gap to that frame's
    neighbours (ORB-SLAM3 prints the nanoseconds with 6 significant digits: 1 ms below 1000 s);
    rows before the first frame (a map video's) keep their times, rows that match no frame are
    dropped. With the frames' own timestamps this is the identity on the matched rows.
    """
    if not t.size or not fed.size:
        return t, T
    hi = np.clip(np.searchsorted(fed, t), 0, len(fed) - 1)
    lo = np.maximum(hi - 1, 0)
    pos = np.where(np.abs(fed[lo] - t) <= np.abs(fed[hi] - t), lo, hi)
    gaps = np.diff(fed)
    left = np.concatenate([[np.inf], gaps])[pos]
    right = np.concatenate([gaps, [np.inf]])[pos]
    tol = np.minimum(np.minimum(left, right), 1.0 / fps) / 3.0
    before = t < fed[0] - 1.0 / (3.0 * fps)
    keep = before | (np.abs(fed[pos] - t) < tol)
    return np.where(before, t, frame[pos] / fps)[keep], T[keep]


def _read_euroc(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """ORB-SLAM3's EuRoC export: rows ``t_ns tx ty tz qx qy qz qw`` -> (t_s (n,), T (n, 4, 4))."""
    from scipy.spatial.transform import Rotation

    if not path.is_file() or path.stat().st_size == 0:
        return np.zeros(0), np.zeros((0, 4, 4))
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 8:
        raise SlamError(f"{path}: ORB-SLAM3 trajectory export has {rows.shape[1]} columns; expected 8")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # scipy takes (x, y, z, w)
    T[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0] * 1e-9, T


def _retry_settings(p: dict[str, Any], j: int, width: int, height: int) -> dict[str, Any]:
    """The parameters of retry ``j`` (1-based; <= 0: the plain run) on ``width`` x ``height`` frames:
    another ``n_features``, and every frame waiting for local mapping where ``pace_overlap`` is
    "first" (or "auto" without a map video)."""
    if j <= 0:
        return p
    out = {**p, "n_features": retry_n_features(int(p["n_features"]), j, width, height)}
    if p["pace_overlap"] == "first" or (p["pace_overlap"] == "auto" and not p["map_video"]):
        out["pace_overlap"] = 0.0  # every frame of a retry waits
    return out


def _hopeless_misses(p: dict[str, Any], width: int, height: int) -> int | None:
    """Misses from the trajectory start on after which a run cannot reach ``retry_below``.

    With ``frames_total`` frames, ``stride`` and ``trajectory_start``, N frames at or after the start
    are fed; a run that has missed more than ``(1 - retry_below) * N`` of them ends below
    ``retry_below`` whatever it does next (from the start on, only the first frame of the pair ORB-SLAM3
    initialised on can become ``ok`` after the run, which ``_run_once`` allows for).
    None: no such bound (frames_total unknown, no frame after the start, or the frames would not all
    be held for the retry, so the run is the only one).
    """
    total, start, stride = p["frames_total"], int(p["trajectory_start"]), int(p["stride"])
    if total is None or int(total) <= start:
        return None
    if int(total) * width * height > float(p["retry_memory_mb"]) * 1e6:
        return None
    after = (int(total) - 1 - start) // stride + 1
    below = float(p["retry_below"])
    # The most misses that still reach retry_below, by the retry rule's own division (ok / after,
    # as _tracked_from_start computes it): (1 - retry_below) * after rounds either way in floats.
    allowed = min(after, math.floor((1.0 - below) * after) + 1)
    while allowed > 0 and (after - allowed) / after < below:
        allowed -= 1
    return allowed


def _misses(track: CameraTrack) -> int:
    """Frames fed to the run that it did not track (``ok``) in the kept map."""
    return int(np.sum(track.state != "ok"))


def _tracked_from_start(track: CameraTrack, start: int) -> float:
    """Fraction of the fed frames at or after ``start`` tracked (``ok``) in the kept map."""
    after = track.frame >= start
    return float(np.mean(track.state[after] == "ok")) if np.any(after) else 0.0


def _tracked_at(track: CameraTrack, start: int) -> bool:
    """The first frame at or after ``start`` has a pose (ok or recently lost)."""
    after = np.flatnonzero(track.frame >= start)
    return bool(after.size) and str(track.state[after[0]]) in ("ok", "recently_lost")


class _HeldFrames:
    """The frames of a camera, read once and held (up to ``budget_bytes``) to be fed again.

    ``frames()`` gives the source the first time, recording it; later calls replay the record.
    Once the record passes the budget it is dropped (``dropped``) and nothing can be replayed.
    """

    def __init__(self, source: Iterable[tuple[int, NDArray[np.uint8]]], budget_bytes: float) -> None:
        self._source: Iterable[tuple[int, NDArray[np.uint8]]] | None = source
        self._held: list[tuple[int, NDArray[np.uint8]]] = []
        self._budget = budget_bytes
        self.dropped = budget_bytes <= 0

    def frames(self) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        if self._source is None:
            if self.dropped:
                raise RuntimeError("the frames were not held; they cannot be fed again")
            yield from self._held
            return
        source, self._source = self._source, None
        size = 0
        for item in source:
            if not self.dropped:
                size += item[1].nbytes
                if size > self._budget:
                    self.dropped, self._held = True, []
                else:
                    self._held.append(item)
            yield item


class _FeatureDrift:
    """Median image displacement of corners of a first frame, tracked frame to frame.

    Corners (``cv2.goodFeaturesToTrack``) of the first frame are followed by pyramidal
    Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) from each frame to the next; a corner whose
    backward track misses its start by more than ``fb_px`` is dropped for good. ``update`` returns
    the median distance of the surviving corners from where they were in the first frame, or None
    once fewer than ``min_alive`` of them survive (the view changed too much to say).
    """

    def __init__(self, first: NDArray[np.uint8], max_corners: int = 400, fb_px: float = 0.5) -> None:
        import cv2

        corners = cv2.goodFeaturesToTrack(first, maxCorners=max_corners, qualityLevel=0.01, minDistance=8)
        self._p0 = np.zeros((0, 1, 2), np.float32) if corners is None else corners.astype(np.float32)
        self._p = self._p0.copy()
        self._alive = np.ones(len(self._p0), dtype=bool)
        self._prev = first
        self._fb = fb_px
        self.min_alive = max(30, len(self._p0) // 4)

    def update(self, img: NDArray[np.uint8]) -> float | None:
        from softpipe.visual_rate import track_corners

        if int(self._alive.sum()) < self.min_alive:
            return None
        p1, ok = track_corners(self._prev, img, self._p, self._fb, winSize=(21, 21), maxLevel=3)
        self._alive &= ok
        self._p, self._prev = p1, img
        if int(self._alive.sum()) < self.min_alive:
            return None
        return float(np.median(np.linalg.norm((p1 - self._p0)[self._alive, 0], axis=1)))


class _WideStart:
    """The frames to feed ORB-SLAM3, with the start of a calibration move in a near scene thinned out.

    ORB-SLAM3's monocular initialiser builds its map from the first frame pair with just enough
    parallax. On a short calibration move in front of a near scene (5 cm, 0.6 m away, on the
    lab trials) that pair is a few pixels apart: the first map is poorly triangulated and its
    scale drifts while the move goes on. Here the frames before ``last`` are held while the
    corners of the first frame are tracked (:class:`_FeatureDrift`), all before ORB-SLAM3 starts
    (:meth:`decide`: it then sees the frames at its usual pace). At ``last`` the median
    displacement says how far the scene is (``fx * baseline_m / displacement``); when it is within
    ``near_m``, the first frame is followed directly by the first held frame whose corners had
    moved ``min_px``, so that the initialiser sees a wide baseline, and the frames between are
    not fed (``skipped``; :meth:`with_skipped` puts them back for a run with every frame).
    Otherwise (a far scene, where a wide pair leaves too many points without parallax and the
    initialiser refused it in the rooms of paper-sim; corners lost; no baseline) every frame is
    fed in order, as without this step. No library call does this:
    ORB-SLAM3 takes no initial frame pair from outside.
    With ``thin`` False (a map video, on which ORB-SLAM3 initialises) only the scene depth is
    measured (``info["scene_depth_m"]``, for the estimate stage's check of the scale).
    """

    def __init__(
        self,
        source: Iterable[tuple[int, NDArray[np.uint8]]],
        min_px: float,
        last: int,
        fx: float,
        baseline_m: float | None,
        near_m: float,
        thin: bool = True,
    ) -> None:
        self._source = source
        self._thin = bool(thin)
        self._min_px = float(min_px)
        self._last = int(last)
        self._fx = float(fx)
        self._baseline = None if baseline_m is None else float(baseline_m)
        self._near = float(near_m)
        self.info: dict[str, Any] = {"min_px": self._min_px, "used": False}
        self._it: Iterator[tuple[int, NDArray[np.uint8]]] | None = None
        self._feed: list[tuple[int, NDArray[np.uint8]]] = []
        self._skipped_items: list[tuple[int, NDArray[np.uint8]]] = []

    def decide(self) -> None:
        """Read the frames up to ``last`` and decide what to feed; before ORB-SLAM3 starts."""
        self._it = iter(self._source)
        first = next(self._it, None)
        self._feed = [] if first is None else [first]
        why = (
            "off"
            if self._min_px <= 0
            else "no calibration baseline"
            if self._baseline is None
            else "no frames"
            if first is None
            else "no frames before the trajectory start"
            if first[0] >= self._last
            else ""
        )
        if why or first is None or self._baseline is None:
            self.info["reason"] = why
            return
        drift = _FeatureDrift(first[1])
        held: list[tuple[int, NDArray[np.uint8]]] = []
        wide: int | None = None  # position in held of the first frame moved min_px
        moved: float | None = 0.0
        for i, img in self._it:
            held.append((i, img))
            if i > self._last:
                break
            if moved is not None:
                moved = drift.update(img)
                if wide is None and moved is not None and moved >= self._min_px:
                    wide = len(held) - 1
        depth = self._fx * self._baseline / moved if moved else math.inf
        self.info.update(moved_px=moved, scene_depth_m=depth if math.isfinite(depth) else None)
        if moved is None:
            self.info["reason"] = "corners lost"
        elif not self._thin:
            self.info["reason"] = "a map video: every frame fed in order (the scene depth measured only)"
        elif wide is None:
            self.info["reason"] = f"corners moved {moved:.1f} px, expected {self._min_px:.1f}"
        elif depth > self._near:
            self.info["reason"] = f"scene {depth:.2f} m away, beyond {self._near} m"
        else:
            self._skipped_items = held[:wide]
            self.info.update(used=True, second_frame=int(held[wide][0]), reason="")
            held = held[wide:]
        self._feed.extend(held)

    def frames(self) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """The frames to feed: what :meth:`decide` kept, then the rest of the source."""
        if self._it is None:
            self.decide()
        assert self._it is not None
        feed, self._feed = self._feed, []
        yield from feed
        del feed  # the held frames are not kept while the rest of the video is fed
        yield from self._it

    @property
    def skipped(self) -> list[int]:
        """Indices of the frames the wide start leaves out (none when it is not used)."""
        return [i for i, _ in self._skipped_items]

    def with_skipped(
        self, fed: Iterable[tuple[int, NDArray[np.uint8]]]
    ) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """``fed`` (the frames :meth:`frames` gave, replayed) with the skipped frames put back."""
        it = iter(fed)
        first = next(it, None)
        if first is None:
            return
        yield first
        yield from self._skipped_items
        yield from it


#: Frame periods left between the map video's last frame and the trial's first on ORB-SLAM3's clock.
_MAP_GAP_FRAMES = 1


def _feed_map_video(
    slam: Any, pacer: Any, reader: Any, path: Path, width: int, height: int, fps: float
) -> tuple[int, dict[str, Any], list[dict[str, Any]]]:
    """Feed a map video's frames to ``slam`` before the trial's; (segment, info, Atlas events).

    Monocular SLAM maps what it sees with parallax: a tip camera that mostly turns (a short robot
    bending in front of walls metres away) soon looks at what its map does not hold, and can
    triangulate nothing new there. A video of the same scene recorded with the camera moved
    sideways as well as turned gives ORB-SLAM3 that map first; the trial's first frame then
    relocalises in it (ORB-SLAM3 relocalises a lost tracker by bag of words in the active map) and
    the trial is tracked in the map it built. The frames are stamped ``j / fps`` from 0 and the
    trial's after them; paced like the trial's. Every map segment the video opens counts, so the
    trial's frames belong to the segment that is active when the video ends.
    """
    from softpipe.sources.video import iter_frames

    seg, n, ok = 0, 0, 0
    states: list[str] = []
    events: list[dict[str, Any]] = []
    for j, img in iter_frames(path, gray=True, scale=(width, height)):
        gray = to_gray(NAME, j, img, width, height)
        pacer.before()
        res = slam.track_monocular(gray, j / fps)
        pacer.after(int(res.num_tracked_points))
        heartbeat()
        seg, new = map_events(reader.read(), -1, seg, started=n > 0)
        events.extend(dict(e, map_video_frame=j) for e in new)
        state = _STATE.get(res.state.name, "lost")
        states.append(state)
        n += 1
        ok += state == "ok"
    if n == 0:
        raise SlamError(f"{path}: the map video has no frames")
    info = {
        "used": True,
        "video": str(path),
        "frames": n,
        "tracked_fraction": ok / n,
        "last_state": states[-1],
        "map_segments": seg + 1,
    }
    return seg, info, events


class OrbSlam3Backend:
    """Monocular ORB-SLAM3. ``run`` returns a :class:`CameraTrack` (see the module docstring)."""

    name = NAME

    def run(
        self, frames: Iterable[tuple[int, np.ndarray]], intrinsics: IntrinsicsLike, params: Mapping[str, Any]
    ) -> CameraTrack:
        """Track the frames; ``params`` is the ``estimate.orbslam3`` group (keys of :data:`DEFAULTS`).

        With ``runs > 1`` or ``retries`` the frames are held in memory (grayscale, up to
        ``retry_memory_mb``) to be fed again.
        """
        p = _check(check_params(NAME, params, DEFAULTS))
        width, height, K, dist = check_intrinsics(intrinsics)
        model = distortion_model(intrinsics)
        settings_text = settings_yaml(width, height, K, dist, p, model)
        runs = int(p["runs"])
        retries = int(p["retries"])
        stride = int(p["stride"])
        every: list[int] = []  # every frame index given, fed or not
        source: Iterable[tuple[int, NDArray[np.uint8]]] = (
            (i, to_gray(NAME, i, img, width, height))
            for i, img in strided(frames, stride, int(p["trajectory_start"]), every)
        )
        start = int(p["trajectory_start"])
        min_px = float(K[0, 0]) * math.tan(math.radians(float(p["init_parallax_deg"])))
        # With a map video ORB-SLAM3 initialises on it: the trial's frames need no wide start, but
        # the scene depth of the calibration move still checks the scale.
        wide = _WideStart(
            source,
            min_px,
            start - int(p["init_margin_frames"]),
            float(K[0, 0]),
            p["calibration_baseline_m"],
            float(p["init_near_m"]),
            thin=not p["map_video"],
        )
        # Decided before ORB-SLAM3 starts, so that it sees the frames at its usual pace.
        wide.decide()
        keep = runs > 1 or retries or wide.skipped  # frames fed again: runs, retries, wide-start fallback
        held = _HeldFrames(wide.frames(), float(p["retry_memory_mb"]) * 1e6 if keep else 0.0)
        too_long = f"the frames exceed retry_memory_mb ({p['retry_memory_mb']} MB held at most)"
        hopeless_misses = _hopeless_misses(p, width, height)
        results: list[CameraTrack] = []
        settings: list[dict[str, Any]] = []
        retry_note = ""
        while True:
            j = len(results) - runs + 1  # retry number (<= 0: one of the plain runs)
            run_p = _retry_settings(p, j, width, height)
            text = settings_text if j <= 0 else settings_yaml(width, height, K, dist, run_p, model)
            # A retry that has missed more frames than the best run cannot beat it: it is stopped. (A
            # run stopped so has missed more than that minimum, and one stopped below retry_below
            # holds every frame: both count as they are.)
            most_misses = min((_misses(r) for r in results), default=None) if j > 0 else None
            # A run that a retry follows once it ends below retry_below (j < retries, every run so far
            # below it) stops feeding once it can no longer reach it; its frames are still read (and
            # held for the retry), as not tracked.
            below = all(_tracked_from_start(r, start) < float(p["retry_below"]) for r in results)
            hopeless = hopeless_misses if 0 <= j < retries and below else None
            t_run = time.perf_counter()
            results.append(self._run_once(held.frames(), width, height, text, run_p, most_misses, hopeless))
            settings.append(
                {
                    "n_features": int(run_p["n_features"]),
                    "pace_overlap": pace_overlap(run_p)[0],
                    "retry": max(j, 0),
                    "s": time.perf_counter() - t_run,
                }
            )
            if len(results) < runs:
                if held.dropped:
                    retry_note = f"1 of {runs} runs: {too_long}"
                    break
                continue
            best_fraction = max(_tracked_from_start(r, start) for r in results)
            if best_fraction >= float(p["retry_below"]) or j >= retries:
                break
            if held.dropped:
                retry_note = f"not retried: {too_long}"
                break
        wide_runs = [bool(wide.skipped)] * len(results)
        if wide.skipped and not any(_tracked_at(r, start) for r in results):
            # The wide pair did not give ORB-SLAM3 a map by the trajectory start (in a far scene a pair
            # far apart can be refused): once more with every frame, as without the wide start.
            if held.dropped:
                wide.info["fallback"] = f"not tracked at the trajectory start; not tracked again: {too_long}"
            else:
                t_run = time.perf_counter()
                results.append(
                    self._run_once(wide.with_skipped(held.frames()), width, height, settings_text, p)
                )
                settings.append(
                    {"n_features": int(p["n_features"]), "retry": 0, "s": time.perf_counter() - t_run}
                )
                wide_runs.append(False)
                wide.info["fallback"] = "not tracked at the trajectory start: tracked again with every frame"
        fractions = [float(np.mean(r.state == "ok")) if len(r) else 0.0 for r in results]
        # A stopped retry had missed more frames than the best run: it never has the most ok frames. A
        # run stopped as below retry_below holds every frame (the last ones not tracked): it competes.
        best = max(
            range(len(results)),
            key=lambda i: (int(np.sum(results[i].state == "ok")), -int(results[i].info["map_segments"])),
        )
        chosen = results[best]
        info = dict(chosen.info)
        info["runs"] = {
            "count": len(results),
            "chosen": best,
            "rule": "most frames ok in the map holding the trajectory start; ties: fewest map segments",
            "tracked_fraction": fractions,
            "tracked_fraction_spread": float(np.max(fractions) - np.min(fractions)),
            "tracked_fraction_from_start": [_tracked_from_start(r, start) for r in results],
            "settings": settings,
            "frame_size": [int(width), int(height)],  # the frames tracked (a retry's features follow it)
            "stopped_early": [bool(r.info.get("stopped_early", False)) for r in results],
            # the first frame a run read but did not feed, once it could no longer reach retry_below
            "stopped_below": [r.info.get("stopped_below", {}).get("frame") for r in results],
            "retries_used": max(0, len(results) - runs),
            "retry_below": float(p["retry_below"]),
        }
        if retry_note:
            info["runs"]["note"] = retry_note
        skipped = wide.skipped if wide_runs[best] else []
        info["wide_start"] = dict(wide.info, skipped_frames=len(skipped), fallback_kept=not wide_runs[best])
        if stride > 1 or skipped:
            track = fill_skipped(chosen, np.asarray(every, np.int64), info, stride)
            if skipped:
                # Held back before the map existed: not initialised, never a pose.
                rows = np.searchsorted(track.frame, np.asarray(skipped, np.int64))
                state, T, map_id = track.state.copy(), track.T_slam_C.copy(), track.map_id.copy()
                state[rows], T[rows], map_id[rows] = "not_initialized", np.nan, -1
                track = replace(track, state=state, T_slam_C=T, map_id=map_id)
            return track
        return CameraTrack(
            NAME,
            chosen.frame,
            chosen.T_slam_C,
            chosen.state,
            chosen.tracked_points,
            chosen.map_id,
            chosen.map_points,
            chosen.keyframe,
            info,
        )

    def _run_once(
        self,
        frames: Iterable[tuple[int, NDArray[np.uint8]]],
        width: int,
        height: int,
        settings_text: str,
        p: dict[str, Any],
        most_misses: int | None = None,
        hopeless: int | None = None,
    ) -> CameraTrack:
        """One ORB-SLAM3 run; it stops feeding once more than ``most_misses`` frames were not ok.

        Once more than ``hopeless`` frames from the trajectory start on were not ok (one more while
        no frame before the start has a pose), the run can no longer reach ``retry_below``: the
        frames after are read (so that they are held for the retry) but not fed, and are ``lost``
        in the track (``info["stopped_below"]``).
        """
        import pyorbslam3

        fps = float(p["fps"])
        idx: list[int] = []
        states: list[str] = []
        poses: list[NDArray[np.float64]] = []
        points: list[int] = []
        segment: list[int] = []
        events: list[dict[str, Any]] = []
        last_points: dict[int, NDArray[np.float64]] = {}
        # Median depth (SLAM units) of the map points tracked in each ok frame before the trajectory
        # start: the estimate stage checks the calibration scale against the scene depth with it.
        depths: dict[int, float] = {}
        start = int(p["trajectory_start"])
        timings = {"load_s": 0.0, "track_s": 0.0, "shutdown_s": 0.0}
        with tempfile.TemporaryDirectory(prefix="softpipe-orbslam3-") as tmp_name:
            tmp = Path(tmp_name)
            settings = tmp / "settings.yaml"
            settings.write_text(settings_text)
            log = tmp / "orbslam3.log"
            with _stdout_to(log), log.open("r", errors="replace") as reader:
                t0 = time.perf_counter()
                try:
                    slam, threads = ThreadWatch.started_by(
                        lambda: pyorbslam3.Slam(p["vocabulary"], settings, pyorbslam3.Sensor.MONOCULAR, False)
                    )
                except Exception as err:  # the C++ side raises plain RuntimeErrors
                    raise SlamError(f"ORB-SLAM3 could not start with {p['vocabulary']}: {err}") from err
                timings["load_s"] = time.perf_counter() - t0
                text = reader.read()
                if "Vocabulary loading failure" in text or "Wrong path to vocabulary" in text:
                    slam.shutdown()
                    raise VocabularyError(
                        f"{p['vocabulary']}: ORB-SLAM3 refused the vocabulary ({text.strip()[-200:]})"
                    )
                seg = 0
                misses = 0
                stopped = False
                missed_after = 0  # not ok from the trajectory start on
                # Until a frame before the start has a pose, one of those misses may still become ok:
                # the first frame of the pair ORB-SLAM3 initialised on (posed from the keyframe export).
                promotable = 1
                unfed: list[int] = []  # read after the run could no longer reach retry_below
                pacing: dict[str, Any] = {}
                pacer = make_pacer(
                    str(p["pace"]),
                    float(p["pace_fps"]),
                    threads,
                    *pace_overlap(p),
                )
                t_off = 0.0  # timestamp of frame 0: after the map video's frames
                lost = False  # the frame fed before was lost (ORB-SLAM3's RECENTLY_LOST)
                mapped: dict[str, Any] = {}
                try:
                    if p["map_video"]:
                        t0 = time.perf_counter()
                        seg, mapped, map_log = _feed_map_video(
                            slam, pacer, reader, Path(str(p["map_video"])), width, height, fps
                        )
                        events.extend(map_log)
                        t_off = (mapped["frames"] + _MAP_GAP_FRAMES) / fps
                        timings["map_s"] = time.perf_counter() - t0
                    clock = LostClock(fps, t_off, p["relocalize_s"])
                    t0 = time.perf_counter()
                    for i, gray in frames:
                        if most_misses is not None and misses > most_misses:
                            stopped = True
                            break
                        last = unfed[-1] if unfed else idx[-1] if idx else None
                        if last is not None and i <= last:
                            raise ArgumentError(
                                f"{NAME}: frame {i} after frame {last}; expected increasing frames"
                            )
                        if hopeless is not None and missed_after - promotable > hopeless:
                            unfed.append(i)
                            heartbeat()
                            continue
                        pacer.before()
                        # Before the trajectory start a new map may still hold it: ORB-SLAM3's own rule.
                        res = slam.track_monocular(gray, clock.stamp(i, lost and i > start))
                        lost = res.state.name == "RECENTLY_LOST"
                        pacer.after(int(res.num_tracked_points))
                        heartbeat()
                        seg, new_events = map_events(reader.read(), i, seg, started=bool(states or mapped))
                        events.extend(new_events)
                        state = _STATE.get(res.state.name, "lost")
                        idx.append(i)
                        states.append(state)
                        segment.append(seg if state in ("ok", "recently_lost") else -1)
                        points.append(int(res.num_tracked_points))
                        if res.pose_valid and state in ("ok", "recently_lost"):
                            poses.append(np.asarray(res.pose_wc, dtype=np.float64))
                            if state == "ok":
                                mp = np.asarray(slam.tracked_map_points(), dtype=np.float64).reshape(-1, 3)
                                last_points[seg] = mp
                                if i < start and len(mp):
                                    depths[i] = median_depth(poses[-1], mp)
                        else:
                            poses.append(np.full((4, 4), np.nan))
                            if state in ("ok", "recently_lost"):
                                states[-1] = "lost"
                                segment[-1] = -1
                        misses += states[-1] != "ok"
                        missed_after += i >= start and states[-1] != "ok"
                        if i < start and states[-1] in ("ok", "recently_lost"):
                            promotable = 0
                    timings["track_s"] = time.perf_counter() - t0
                    pacing = pacer.info()
                finally:
                    t0 = time.perf_counter()
                    slam.shutdown()
                    # Shutdown does not wait for local mapping and loop closing to finish: the exports
                    # below are forked once they have ended (see _survives).
                    timings["threads_ended"] = float(threads.wait_ended(THREADS_END_S))
                    timings["shutdown_s"] = time.perf_counter() - t0
                export = tmp / "trajectory_euroc.txt"
                kf_export = tmp / "keyframes_euroc.txt"
                # ORB-SLAM3's exports dereference the first keyframe without checking that the
                # map has one: a run that never initialised must not call them.
                if idx and any(st in ("ok", "recently_lost", "lost") for st in states):
                    t0 = time.perf_counter()
                    tries = [
                        _survives(slam.save_trajectory_euroc, export),
                        _survives(slam.save_keyframe_trajectory_euroc, kf_export),
                    ]
                    crashed = [n == 0 for n in tries]
                    timings["export_s"] = time.perf_counter() - t0
                    timings["export_attempts"] = float(sum(n if n else 3 for n in tries))
                    # counted with the timings so that estimate.json shows it
                    timings["exports_crashed"] = float(sum(crashed))
                log_tail = (text + reader.read())[-4000:]
            t_exp, T_exp = _read_euroc(export)
            t_kf, T_kf = _read_euroc(kf_export)
            # On the frames' clock (the map video's frames come before frame 0: negative times), each
            # row's time that of the frame fed at it.
            fed, fed_frames = np.asarray(clock.fed), np.asarray(idx, np.int64)  # one per frame fed
            t_exp, T_exp = to_frame_clock(t_exp - t_off, T_exp, fed, fed_frames, fps)
            t_kf, T_kf = to_frame_clock(t_kf - t_off, T_kf, fed, fed_frames, fps)
        if unfed:  # read, not fed: not tracked
            idx.extend(unfed)
            states.extend(["lost"] * len(unfed))
            poses.extend([np.full((4, 4), np.nan)] * len(unfed))
            points.extend([0] * len(unfed))
            segment.extend([-1] * len(unfed))
        return self._assemble(
            np.asarray(idx, np.int64),
            states,
            poses,
            points,
            np.asarray(segment, np.int64),
            last_points,
            t_exp,
            T_exp,
            t_kf,
            events,
            timings,
            log_tail,
            p,
            settings_text=settings_text,
            T_kf=T_kf,
            stopped=stopped,
            pacing=pacing,
            mapped=mapped,
            depths=depths,
            stopped_below=(
                {"frame": int(unfed[0]), "misses_from_start": int(missed_after)} if unfed else None
            ),
        )

    def _assemble(
        self,
        frame: NDArray[np.int64],
        states: list[str],
        poses: list[NDArray[np.float64]],
        points: list[int],
        segment: NDArray[np.int64],
        last_points: dict[int, NDArray[np.float64]],
        t_exp: NDArray[np.float64],
        T_exp: NDArray[np.float64],
        t_kf: NDArray[np.float64],
        events: list[dict[str, Any]],
        timings: dict[str, float],
        log_tail: str,
        p: dict[str, Any],
        settings_text: str,
        T_kf: NDArray[np.float64] | None = None,
        stopped: bool = False,
        pacing: dict[str, Any] | None = None,
        mapped: dict[str, Any] | None = None,
        depths: dict[int, float] | None = None,
        stopped_below: dict[str, int] | None = None,
    ) -> CameraTrack:
        n = len(frame)
        depths = depths or {}
        fps = float(p["fps"])
        state = np.asarray(states, dtype="<U16") if n else np.zeros(0, "<U16")
        T = np.asarray(poses).reshape(n, 4, 4) if n else empty_poses(0)
        # Keep the segment holding the trajectory start: the first posed frame at or after it (or,
        # when the start itself was never tracked, the segment tracked nearest before it).
        posed = segment >= 0
        start = int(p["trajectory_start"])
        after = np.flatnonzero(posed & (frame >= start))
        before = np.flatnonzero(posed & (frame < start))
        kept = int(segment[after[0]]) if after.size else int(segment[before[-1]]) if before.size else -1
        other = posed & (segment != kept)
        state = state.copy()
        state[other] = "other_map"
        T = T.copy()
        T[other] = np.nan
        in_map = segment == kept
        refined = 0
        info_refine: dict[str, Any] = {"used": False}
        map_points = last_points.get(kept)
        if p["refine"] and t_exp.size and kept >= 0:
            # Export timestamps are frame / fps in ns, printed with 6 significant digits by
            # ORB-SLAM3: match to the nearest frame within a third of a frame period.
            f_exp = t_exp * fps
            nearest = np.rint(f_exp).astype(np.int64)
            good = np.abs(f_exp - nearest) < 1 / 3
            pos = np.searchsorted(frame, nearest)
            pos = np.clip(pos, 0, max(n - 1, 0))
            match = good & (frame[pos] == nearest) & in_map[pos]
            rows, fidx = np.flatnonzero(match), pos[match]
            info_refine = {
                "used": False,
                "export_frames": int(t_exp.size),
                "matched_in_kept_map": int(rows.size),
            }
            # Use the export only when it is the kept map (ORB-SLAM3 exports its biggest map).
            if rows.size >= max(3, 0.5 * int(in_map.sum())):
                s, R, t = _umeyama(T_exp[rows, :3, 3], T[fidx, :3, 3])
                new = T_exp[rows].copy()
                new[:, :3, :3] = R @ T_exp[rows, :3, :3]  # the similarity's scale acts on positions only
                new[:, :3, 3] = s * (R @ T_exp[rows, :3, 3].T).T + t
                resid = np.linalg.norm(new[:, :3, 3] - T[fidx, :3, 3], axis=1)
                T[fidx] = new
                refined = int(rows.size)
                info_refine = {
                    **info_refine,
                    "used": True,
                    "sim3_scale": s,
                    "tracker_vs_refined_rms": float(np.sqrt(np.mean(resid**2))),
                }
        initial_kf = (
            None
            if T_kf is None
            else self._initial_keyframe(frame, state, T, segment, in_map, kept, t_kf, T_kf, fps)
        )
        if initial_kf is not None:
            j, pose = initial_kf
            state[j], T[j] = "ok", pose
            segment = segment.copy()
            segment[j] = kept
            in_map = segment == kept
            other = other & ~in_map
        keyframe = np.zeros(n, bool)
        if t_kf.size and n:
            kf = np.rint(t_kf * fps).astype(np.int64)
            keyframe = np.isin(frame, kf) & in_map
        map_id = np.where(in_map | other, segment, -1)
        info = {
            "initial_keyframe_frame": None if initial_kf is None else int(frame[initial_kf[0]]),
            "version": _version(),
            "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in p.items()},
            "settings_yaml": settings_text,
            "vocabulary": str(p["vocabulary"]),
            "timings": {
                **timings,
                "frames_per_s": (n / timings["track_s"]) if timings["track_s"] > 0 else 0.0,
            },
            "resets": sum(1 for e in events if _RESET.search(e["event"])),
            "maps": events,
            "map_segments": int(segment.max(initial=-1) + 1),
            "kept_segment": kept,
            "refined_frames": refined,
            "refine": info_refine,
            "log_tail": log_tail,
            "stopped_early": stopped,  # a retry stopped once it could no longer beat the best run
            **({"stopped_below": stopped_below} if stopped_below else {}),
            "pace": pacing or {},
            "map_video": mapped or {"used": False},
            # frames (ok when tracked; the kept map's are those ok in the returned track) and the
            # median depth of their tracked map points, SLAM units
            "tracked_depth": {"frames": sorted(depths), "median": [depths[k] for k in sorted(depths)]},
        }
        return CameraTrack(
            NAME, frame, T, state, np.asarray(points, np.int64), map_id, map_points, keyframe, info
        )

    @staticmethod
    def _initial_keyframe(
        frame: NDArray[np.int64],
        state: NDArray[np.str_],
        T: NDArray[np.float64],
        segment: NDArray[np.int64],
        in_map: NDArray[np.bool_],
        kept: int,
        t_kf: NDArray[np.float64],
        T_kf: NDArray[np.float64],
        fps: float,
    ) -> tuple[int, NDArray[np.float64]] | None:
        """The reference frame of the monocular initialisation, with its pose, or None.

        ORB-SLAM3 initialises from two frames: the reference frame (the first keyframe, placed at
        the map origin) and the frame where parallax sufficed. The tracker reports the reference
        frame, and every frame up to the second, as not initialised, although the map holds the
        reference frame's pose. That pose matters: it is often the start of the calibration move,
        whose known length sets the metric scale. It is taken from the keyframe export, moved into
        the tracker's frame by the similarity that maps the export's other keyframes onto their
        tracked poses, and kept only when those keyframes agree (the export is the kept map).
        """
        if kept < 0 or t_kf.size < 4 or not in_map.any():
            return None
        f_kf = np.rint(t_kf * fps).astype(np.int64)
        first_posed = int(frame[np.flatnonzero(in_map)[0]])
        pos = np.clip(np.searchsorted(frame, f_kf), 0, len(frame) - 1)
        present = frame[pos] == f_kf
        early = present & (f_kf < first_posed)
        if not early.any():
            return None
        i0 = int(np.flatnonzero(early)[0])
        j = int(pos[i0])
        if state[j] != "not_initialized":
            return None
        common = present & in_map[pos] & np.isfinite(T[pos]).all(axis=(1, 2))
        if common.sum() < 3:
            return None
        from softpipe.geometry import rotation_angle
        from softpipe.slam.rotation import kabsch_rotation

        src, dst = T_kf[common, :3, 3], T[pos[common], :3, 3]
        # The rotation between the two frames from the keyframes' orientations, not from their
        # positions: the calibration move's keyframes lie nearly on a line, which leaves a
        # position-only fit free to turn about it (a reference frame 11 degrees off was seen).
        # Columns of R_kf_i map onto columns of R_trk_i: R_trk_i = R R_kf_i.
        R_kf, R_trk = T_kf[common, :3, :3], T[pos[common], :3, :3]
        R = kabsch_rotation(np.swapaxes(R_kf, 1, 2).reshape(-1, 3), np.swapaxes(R_trk, 1, 2).reshape(-1, 3))
        if rotation_angle(np.einsum("ij,njk,nlk->nil", R, R_kf, R_trk)).max() > _KF_ROTATION_TOL_RAD:
            return None
        src_r = src @ R.T
        dc, sc = dst - dst.mean(axis=0), src_r - src_r.mean(axis=0)
        denom = float(np.sum(sc * sc))
        if denom <= 0:
            return None
        s = float(np.sum(dc * sc)) / denom
        t = dst.mean(axis=0) - s * src_r.mean(axis=0)
        resid = np.linalg.norm(s * src_r + t - dst, axis=1)
        spread = float(np.linalg.norm(dc, axis=1).max())
        if not (s > 0 and spread > 0 and float(np.sqrt(np.mean(resid**2))) < 0.05 * spread):
            return None
        pose = np.eye(4)
        pose[:3, :3] = R @ T_kf[i0, :3, :3]
        pose[:3, 3] = s * (R @ T_kf[i0, :3, 3]) + t
        return j, pose


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"pyorbslam3 {version('pyorbslam3')}"
    except PackageNotFoundError:  # pragma: no cover - imported from a source tree
        return "pyorbslam3 (unknown version)"
