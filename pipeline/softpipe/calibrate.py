"""Camera intrinsics from a checkerboard video, with OpenCV.

Steps: decode the video in gray (:func:`softpipe.sources.video.iter_frames`), look for the
board's inner corners in every ``stride``-th frame (``cv2.findChessboardCornersSB``, on a
copy scaled to at most :data:`DETECT_MAX_SIDE` pixels, refined with ``cv2.cornerSubPix`` at
full resolution), keep a spread of views (:func:`select_views`: farthest-point sampling over
where the board sits in the image, how large it looks and how tilted it is), run
``cv2.calibrateCameraExtended``, drop views whose own reprojection error is far above the
rest and solve once more. The result is refused (:class:`~softpipe.errors.CalibrationError`)
with too few views or a reprojection RMSE above the threshold.

Units: corners and errors in pixels; the board's square size in metres (only the extrinsics
depend on it, the intrinsics do not).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from softpipe.errors import ArgumentError, CalibrationError
from softpipe.sources.intrinsics import Intrinsics
from softpipe.sources.video import count_frames, iter_frames

__all__ = [
    "DETECT_MAX_SIDE",
    "CalibrationResult",
    "Detection",
    "board_points",
    "calibrate_detections",
    "calibrate_video",
    "detect_board",
    "parse_board",
    "select_views",
]

FloatArray = NDArray[np.float64]

#: Corner detection runs on a copy whose longer side is at most this many pixels (speed).
DETECT_MAX_SIDE = 1000
# A view whose own RMSE exceeds this many times the median is dropped before the final solve.
_OUTLIER_FACTOR = 3.0
# Views closer than this in descriptor space add nothing (near-identical frames).
_MIN_DESCRIPTOR_GAP = 0.02
_COVERAGE_GRID = 8


@dataclass(frozen=True, eq=False)
class Detection:
    """Board corners found in one frame: ``corners`` (cols*rows, 2) float32 pixels, OpenCV order."""

    frame: int
    corners: NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of a calibration.

    Attributes:
        intrinsics: K and radtan (k1, k2, p1, p2, k3) distortion at the video's resolution.
        rms_px: reprojection RMSE over all corners of the views used, pixels.
        per_view_rms_px: (n_used,) RMSE of each view used, pixels.
        frames_used: frame indices of the views used, ascending.
        n_frames_scanned: frames examined for the board.
        n_detected: frames in which the board was found.
        coverage: fraction of an 8x8 grid over the image that holds at least one used corner.
        warnings: notes on dropped outlier views or poor coverage.
    """

    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: FloatArray
    frames_used: tuple[int, ...]
    n_frames_scanned: int
    n_detected: int
    coverage: float
    warnings: tuple[str, ...]


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6): inner corners per row (columns) and per column (rows), each >= 2."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if m is None or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise ArgumentError(
            f"--board: expected inner corners as COLSxROWS with each >= 2, e.g. 9x6; found '{text}'"
        )
    return int(m.group(1)), int(m.group(2))


def board_points(pattern: tuple[int, int], square_m: float) -> NDArray[np.float32]:
    """(cols*rows, 3) float32 corner positions on the board plane z = 0, metres, OpenCV's order
    (along a row first)."""
    if not (math.isfinite(square_m) and square_m > 0):
        raise ArgumentError(f"square: expected a positive square size in metres, found {square_m}")
    cols, rows = pattern
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return grid


def detect_board(gray: NDArray[np.uint8], pattern: tuple[int, int]) -> NDArray[np.float32] | None:
    """Inner corners of the board in a gray image, (cols*rows, 2) float32 pixels, or None."""
    h, w = gray.shape[:2]
    s = min(1.0, DETECT_MAX_SIDE / max(h, w))
    small = gray if s == 1.0 else cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    found, corners = cv2.findChessboardCornersSB(small, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    pts = np.asarray(corners, np.float32).reshape(-1, 1, 2)
    if s < 1.0:
        # Corners found at reduced size are only as good as that size; refine at full resolution.
        pts = ((pts + 0.5) / s - 0.5).astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        # The search window grows with the squares' size in the image (a wider window averages
        # more edge pixels) but stays well inside one square so no neighbouring corner enters it.
        grid = pts.reshape(pattern[1], pattern[0], 2)
        spacing = min(
            float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
            float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
        )
        win = int(np.clip(0.3 * spacing, 3, 11))
        pts = np.asarray(
            cv2.cornerSubPix(gray, np.ascontiguousarray(pts), (win, win), (-1, -1), crit), np.float32
        )
    return np.asarray(pts, np.float32).reshape(-1, 2)


def _descriptor(
    corners: NDArray[np.float32], pattern: tuple[int, int], width: int, height: int
) -> FloatArray:
    """(x, y, size, skew, tilt) of a view, each about 0..1: where the board is, how big, how sheared
    and how foreshortened (views that differ in these constrain K and distortion differently)."""
    cols, rows = pattern
    c = corners.reshape(rows, cols, 2).astype(np.float64)
    tl, tr, br, bl = c[0, 0], c[0, -1], c[-1, -1], c[-1, 0]
    centre = c.reshape(-1, 2).mean(axis=0)
    quad = np.array([tl, tr, br, bl])
    area = 0.5 * abs(np.dot(quad[:, 0], np.roll(quad[:, 1], 1)) - np.dot(quad[:, 1], np.roll(quad[:, 0], 1)))
    size = math.sqrt(area / (width * height))
    a, b = tr - tl, bl - tl
    angle = math.acos(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12), -1.0, 1.0))
    skew = min(1.0, 2.0 * abs(math.pi / 2 - angle))
    top, bottom = np.linalg.norm(tr - tl), np.linalg.norm(br - bl)
    left, right = np.linalg.norm(bl - tl), np.linalg.norm(br - tr)
    tilt = min(1.0, abs(math.log(top / bottom)) + abs(math.log(left / right)))
    return np.array([centre[0] / width, centre[1] / height, size, skew, tilt])


def select_views(
    detections: Sequence[Detection], pattern: tuple[int, int], width: int, height: int, max_views: int
) -> list[int]:
    """Indices into ``detections`` of at most ``max_views`` views spread over position, size and tilt.

    Greedy farthest-point sampling in the descriptor space, starting from the largest view;
    stops early when every remaining view nearly repeats a chosen one. Deterministic.
    """
    if not detections:
        return []
    desc = np.array([_descriptor(d.corners, pattern, width, height) for d in detections])
    chosen = [int(np.argmax(desc[:, 2]))]
    dist = np.linalg.norm(desc - desc[chosen[0]], axis=1)
    while len(chosen) < min(max_views, len(detections)):
        nxt = int(np.argmax(dist))
        if dist[nxt] < _MIN_DESCRIPTOR_GAP:
            break
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(desc - desc[nxt], axis=1))
    return sorted(chosen)


def _coverage(views: Iterable[Detection], width: int, height: int) -> float:
    seen = np.zeros((_COVERAGE_GRID, _COVERAGE_GRID), bool)
    for d in views:
        gx = np.clip((d.corners[:, 0] / width * _COVERAGE_GRID).astype(int), 0, _COVERAGE_GRID - 1)
        gy = np.clip((d.corners[:, 1] / height * _COVERAGE_GRID).astype(int), 0, _COVERAGE_GRID - 1)
        seen[gy, gx] = True
    return float(seen.mean())


def calibrate_detections(
    detections: Sequence[Detection],
    pattern: tuple[int, int],
    square_m: float,
    width: int,
    height: int,
    *,
    min_views: int = 10,
    max_rms_px: float = 1.0,
    source: str = "checkerboard calibration",
    where: str | None = None,
) -> tuple[Intrinsics, float, FloatArray, list[Detection], list[str]]:
    """Solve K and radtan distortion from the given views (all are used, outliers then dropped).

    ``source`` becomes the intrinsics' source; ``where`` (default ``source``) starts error messages.

    Returns (intrinsics, rms_px, per-view rms, views used, warnings).

    Raises:
        CalibrationError: fewer than ``min_views`` views, OpenCV failure, or RMSE > ``max_rms_px``.
    """
    where = where or source
    if len(detections) < min_views:
        raise CalibrationError(
            f"{where}: only {len(detections)} usable views of the {pattern[0]}x{pattern[1]} board; "
            f"need at least {min_views} (move the board through more of the image)"
        )
    obj = board_points(pattern, square_m)
    views = list(detections)
    warnings: list[str] = []
    K, dist, rms, per_view = _solve(views, obj, width, height, where)
    errors = per_view
    limit = _OUTLIER_FACTOR * float(np.median(errors))
    keep = [v for v, e in zip(views, errors, strict=True) if e <= limit]
    if len(keep) < len(views) and len(keep) >= min_views:
        dropped = [v.frame for v, e in zip(views, errors, strict=True) if e > limit]
        warnings.append(
            f"dropped {len(dropped)} view(s) with reprojection error above {limit:.3f} px "
            f"({_OUTLIER_FACTOR} x median): frames {dropped[:10]}"
        )
        views = keep
        K, dist, rms, per_view = _solve(views, obj, width, height, where)
    if not math.isfinite(rms) or rms > max_rms_px:
        raise CalibrationError(
            f"{where}: reprojection RMSE {rms:.3f} px over {len(views)} views is above the limit "
            f"{max_rms_px} px (--max-rms); check the board size/pattern or use sharper frames"
        )
    intr = Intrinsics(width, height, K, dist, "radtan", source)
    return intr, float(rms), per_view, views, warnings


def _solve(
    views: Sequence[Detection], obj: NDArray[np.float32], width: int, height: int, source: str
) -> tuple[FloatArray, FloatArray, float, FloatArray]:
    obj_pts = [obj] * len(views)
    img_pts = [v.corners.reshape(-1, 1, 2) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    try:
        rms, K, dist, _r, _t, _si, _se, per_view = cv2.calibrateCameraExtended(
            obj_pts, img_pts, (width, height), np.eye(3), np.zeros(5), flags=0, criteria=crit
        )
    except cv2.error as err:
        raise CalibrationError(
            f"{source}: cv2.calibrateCamera failed on {len(views)} views: {err.msg}"
        ) from err
    return (
        np.asarray(K, np.float64),
        np.asarray(dist, np.float64).reshape(-1),
        float(rms),
        np.asarray(per_view, np.float64).reshape(-1),
    )


def calibrate_video(
    video: Path | str,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    *,
    max_views: int = 40,
    min_views: int = 10,
    max_rms_px: float = 1.0,
    stride: int | None = None,
    max_scan: int = 300,
) -> CalibrationResult:
    """Calibrate the camera that filmed ``video`` (a checkerboard moved in front of it).

    Args:
        video: any video :func:`~softpipe.sources.video.iter_frames` decodes.
        pattern: inner corners (cols, rows).
        square_m: square size, metres.
        max_views: cap on the views given to calibrateCamera (its cost grows with them).
        min_views: fewer usable views than this is a refusal.
        max_rms_px: a reprojection RMSE above this is a refusal.
        stride: examine every stride-th frame; default: spread ``max_scan`` frames over the video.
        max_scan: frames examined when ``stride`` is None.
    """
    video = Path(video)
    board_points(pattern, square_m)  # validate before decoding anything
    if max_views < 3 or min_views < 3 or min_views > max_views:
        raise ArgumentError(
            f"min_views/max_views: expected 3 <= min_views <= max_views, found {min_views}/{max_views}"
        )
    if not (math.isfinite(max_rms_px) and max_rms_px > 0):
        raise ArgumentError(f"max_rms_px: expected a positive number of pixels, found {max_rms_px}")
    if stride is None:
        stride = max(1, math.ceil(count_frames(video) / max(1, max_scan)))
    elif stride < 1:
        raise ArgumentError(f"stride: expected an integer >= 1, found {stride}")
    detections: list[Detection] = []
    scanned = 0
    width = height = 0
    for i, gray in iter_frames(video, gray=True):
        height, width = gray.shape[:2]
        if i % stride:
            continue
        scanned += 1
        corners = detect_board(gray, pattern)
        if corners is not None:
            detections.append(Detection(i, corners))
    if scanned == 0:
        raise CalibrationError(f"{video}: holds no frames")
    chosen = select_views(detections, pattern, width, height, max_views)
    views = [detections[k] for k in chosen]
    source = f"calibrated from {video.name} ({pattern[0]}x{pattern[1]} board, {square_m} m squares)"
    if len(views) < min_views:
        raise CalibrationError(
            f"{video}: the {pattern[0]}x{pattern[1]} board was found in {len(detections)} of {scanned} "
            f"frames examined, giving {len(views)} distinct views; need at least {min_views} "
            "(check --board, or move the board through more of the image)"
        )
    intr, rms, per_view, used, warnings = calibrate_detections(
        views,
        pattern,
        square_m,
        width,
        height,
        min_views=min_views,
        max_rms_px=max_rms_px,
        source=source,
        where=str(video),
    )
    cov = _coverage(used, width, height)
    if cov < 0.5:
        warnings.append(
            f"the board covered only {cov:.0%} of the image: distortion near the borders is extrapolated"
        )
    return CalibrationResult(
        intrinsics=intr,
        rms_px=rms,
        per_view_rms_px=per_view,
        frames_used=tuple(sorted(v.frame for v in used)),
        n_frames_scanned=scanned,
        n_detected=len(detections),
        coverage=cov,
        warnings=tuple(warnings),
    )
