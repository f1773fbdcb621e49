"""Checkerboard calibration on a synthetic video of a board seen through a known camera.

The renderer below draws a planar board with a known K and radtan distortion exactly: every
output pixel is undistorted to its ray (cv2.undistortPoints, iterated to convergence), the
ray is intersected with the board plane (inverse homography) and the board texture sampled
there (cv2.remap). cv2.projectPoints of the board corners is the independent check that the
pictures are right; the frames are then written with write_video and calibrated.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.calibrate import (
    CalibrationResult,
    Detection,
    board_points,
    calibrate_detections,
    calibrate_video,
    detect_board,
    parse_board,
    select_views,
)
from softpipe.errors import ArgumentError, CalibrationError
from softpipe.sources.intrinsics import read_intrinsics
from softpipe.sources.video import write_video

W, H = 640, 480
K_TRUE = np.array([[520.0, 0.0, 322.3], [0.0, 518.0, 238.7], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.28, 0.09, 0.001, -0.0015, 0.0])
PATTERN = (9, 6)
SQUARE = 0.025
PX_PER_SQUARE = 32


def board_texture() -> tuple[np.ndarray, float]:
    """Board image (a white margin of one square around 10x7 squares) and the texture
    coordinate of the first inner corner (board-plane origin), pixel centres at integers."""
    cols, rows = PATTERN
    tex = np.full(((rows + 3) * PX_PER_SQUARE, (cols + 3) * PX_PER_SQUARE), 255, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                y0, x0 = (j + 1) * PX_PER_SQUARE, (i + 1) * PX_PER_SQUARE
                tex[y0 : y0 + PX_PER_SQUARE, x0 : x0 + PX_PER_SQUARE] = 0
    # A slight blur stands in for the lens; it also keeps the sampling free of aliasing.
    return cv2.GaussianBlur(tex, (0, 0), 0.8), 2 * PX_PER_SQUARE - 0.5


def pixel_rays() -> np.ndarray:
    """(H, W, 2) undistorted normalised coordinates of every pixel of the true camera."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    return cv2.undistortPoints(pix, K_TRUE, DIST_TRUE, None, None, None, crit).reshape(H, W, 2)


def render(R: np.ndarray, t: np.ndarray, rays: np.ndarray, tex: np.ndarray, origin: float) -> np.ndarray:
    """Gray image of the board at pose (R, t) = T_C_board (board plane z = 0, metres)."""
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    x, y = rays[..., 0], rays[..., 1]
    X = Hinv[0, 0] * x + Hinv[0, 1] * y + Hinv[0, 2]
    Y = Hinv[1, 0] * x + Hinv[1, 1] * y + Hinv[1, 2]
    Z = Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]
    scale = PX_PER_SQUARE / SQUARE
    mx = (X / Z * scale + origin).astype(np.float32)
    my = (Y / Z * scale + origin).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=110)


def board_poses(n: int, seed: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses that put the board centre on a 3x3 grid over the image, 0.32-0.5 m away, tilted."""
    rng = np.random.default_rng(seed)
    cols, rows = PATTERN
    centre = np.array([(cols - 1) * SQUARE / 2, (rows - 1) * SQUARE / 2, 0.0])
    out = []
    for k in range(n):
        u0 = W * (0.3 + 0.2 * (k % 3)) + rng.uniform(-20, 20)
        v0 = H * (0.3 + 0.2 * ((k // 3) % 3)) + rng.uniform(-20, 20)
        z = rng.uniform(0.32, 0.5)
        angles = [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)]
        R = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        t = z * np.linalg.inv(K_TRUE) @ np.array([u0, v0, 1.0]) - R @ centre
        out.append((R, t))
    return out


def projected_corners(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    img, _ = cv2.projectPoints(
        board_points(PATTERN, SQUARE).astype(np.float64), cv2.Rodrigues(R)[0], t, K_TRUE, DIST_TRUE
    )
    return img.reshape(-1, 2)


@pytest.fixture(scope="module")
def scene() -> dict:
    tex, origin = board_texture()
    rays = pixel_rays()
    poses = board_poses(30)
    frames = [render(R, t, rays, tex, origin) for R, t in poses]
    return {"poses": poses, "frames": frames, "blank": np.full((H, W), 110, np.uint8)}


@pytest.fixture(scope="module")
def board_video(scene: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("calib") / "board.mp4"
    n = len(scene["frames"])
    return write_video(path, scene["frames"], np.arange(n, dtype=np.int64) * 33_333_000)


@pytest.fixture(scope="module")
def result(board_video: Path) -> CalibrationResult:
    return calibrate_video(board_video, PATTERN, SQUARE)


def _match_order(det: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The detector may start from either end of a 9x6 board (180 degree symmetric): align."""
    return det if np.abs(det - ref).max() < np.abs(det[::-1] - ref).max() else det[::-1]


def test_rendered_corners_agree_with_project_points(scene: dict) -> None:
    for (R, t), img in list(zip(scene["poses"], scene["frames"], strict=True))[:4]:
        det = detect_board(img, PATTERN)
        assert det is not None
        ref = projected_corners(R, t)
        err = np.linalg.norm(_match_order(det, ref) - ref, axis=1)
        assert err.mean() < 0.3 and err.max() < 0.8


def test_detection_on_large_frames_maps_back_to_full_resolution(scene: dict) -> None:
    # A 2x upscaled frame (1280x960 > DETECT_MAX_SIDE) is searched at reduced size and refined at
    # full size; its corners must land at 2 (c + 0.5) - 0.5 of the true (projected) corners.
    for (R, t), small in list(zip(scene["poses"], scene["frames"], strict=True))[:3]:
        det = detect_board(cv2.resize(small, (2 * W, 2 * H), interpolation=cv2.INTER_CUBIC), PATTERN)
        assert det is not None
        expected = 2 * (projected_corners(R, t) + 0.5) - 0.5
        err = np.linalg.norm(_match_order(det, expected) - expected, axis=1)
        assert err.max() < 0.5 and err.mean() < 0.15


def test_recovers_k_and_distortion_from_the_video(result: CalibrationResult) -> None:
    intr = result.intrinsics
    assert intr.size == (W, H) and intr.model == "radtan"
    assert intr.fx == pytest.approx(K_TRUE[0, 0], rel=0.01)
    assert intr.fy == pytest.approx(K_TRUE[1, 1], rel=0.01)
    assert intr.cx == pytest.approx(K_TRUE[0, 2], abs=3.0)
    assert intr.cy == pytest.approx(K_TRUE[1, 2], abs=3.0)
    np.testing.assert_allclose(intr.dist[:2], DIST_TRUE[:2], atol=0.02)
    np.testing.assert_allclose(intr.dist[2:4], DIST_TRUE[2:4], atol=0.002)
    assert result.rms_px < 0.5 and result.n_detected == 30 and len(result.frames_used) >= 20
    assert result.coverage > 0.7 and len(result.per_view_rms_px) == len(result.frames_used)


def test_known_answer_from_exact_corners() -> None:
    # Corners from cv2.projectPoints (no rendering, no noise) give back K and dist exactly.
    dets = [
        Detection(i, projected_corners(R, t).astype(np.float32))
        for i, (R, t) in enumerate(board_poses(15, 3))
    ]
    intr, rms, per_view, used, warnings = calibrate_detections(dets, PATTERN, SQUARE, W, H)
    assert rms < 1e-3 and len(used) == 15 and warnings == [] and per_view.shape == (15,)
    np.testing.assert_allclose(intr.K, K_TRUE, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(intr.dist, DIST_TRUE, atol=1e-4)


def test_outlier_view_is_dropped() -> None:
    dets = [
        Detection(i, projected_corners(R, t).astype(np.float32))
        for i, (R, t) in enumerate(board_poses(15, 3))
    ]
    rng = np.random.default_rng(0)
    dets[4] = Detection(4, dets[4].corners + rng.normal(0, 3.0, dets[4].corners.shape).astype(np.float32))
    dets = [
        Detection(d.frame, d.corners + rng.normal(0, 0.05, d.corners.shape).astype(np.float32)) for d in dets
    ]
    _, rms, _, used, warnings = calibrate_detections(dets, PATTERN, SQUARE, W, H)
    assert 4 not in [d.frame for d in used] and "frames [4]" in warnings[0] and rms < 0.2


def test_cli_writes_intrinsics(board_video: Path, result: CalibrationResult, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from softpipe.cli import app

    out = tmp_path / "intrinsics.yaml"
    res = CliRunner().invoke(
        app, ["calibrate", str(board_video), "--board", "9x6", "--square", "0.025", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "rms=" in res.output and "board in 30 of 30 frames examined" in res.output
    back = read_intrinsics(out)
    np.testing.assert_allclose(back.K, result.intrinsics.K, rtol=1e-12)
    np.testing.assert_allclose(back.dist, result.intrinsics.dist, rtol=1e-12)


# ----------------------------------------------------------------------------- refusals and bad input


def test_cli_refusal_is_one_line_and_exit_1(board_video: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "intrinsics.yaml"
    args = [
        "calibrate",
        str(board_video),
        "--out",
        str(out),
        "--max-rms",
        "0.01",
        "--stride",
        "3",
        "--min-views",
        "8",
    ]
    res = subprocess.run(
        [sys.executable, "-m", "softpipe.cli", *args], capture_output=True, text=True, check=False
    )
    assert res.returncode == 1
    assert res.stderr.startswith("softpipe: error: ") and "above the limit 0.01 px (--max-rms)" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()


def test_refuses_when_rmse_above_threshold(board_video: Path) -> None:
    with pytest.raises(
        CalibrationError,
        match=r"board.mp4: reprojection RMSE 0\.\d+ px over \d+ views is above the limit 0.01",
    ):
        calibrate_video(board_video, PATTERN, SQUARE, max_rms_px=0.01, stride=3, min_views=8)


def test_refuses_too_few_views(scene: dict, tmp_path: Path) -> None:
    frames = scene["frames"][:4] + [scene["blank"]] * 6
    video = write_video(tmp_path / "few.mp4", frames, np.arange(10, dtype=np.int64) * 33_333_000)
    with pytest.raises(
        CalibrationError, match=r"9x6 board was found in 4 of 10 frames examined.*at least 10"
    ):
        calibrate_video(video, PATTERN, SQUARE)


def test_calibrate_detections_refuses_too_few() -> None:
    with pytest.raises(CalibrationError, match="only 2 usable views of the 9x6 board; need at least 10"):
        calibrate_detections([Detection(0, np.zeros((54, 2), np.float32))] * 2, PATTERN, SQUARE, W, H)


def test_select_views_caps_and_skips_repeats(scene: dict) -> None:
    dets = [
        Detection(i, projected_corners(R, t).astype(np.float32)) for i, (R, t) in enumerate(scene["poses"])
    ]
    assert len(select_views(dets, PATTERN, W, H, max_views=12)) == 12
    same = [Detection(i, dets[0].corners) for i in range(20)]
    assert select_views(same, PATTERN, W, H, max_views=12) == [0]
    assert select_views([], PATTERN, W, H, max_views=12) == []


@pytest.mark.parametrize("text", ["9by6", "1x6", "9x", "x6", ""])
def test_parse_board_refuses(text: str) -> None:
    with pytest.raises(ArgumentError, match="--board: expected inner corners as COLSxROWS"):
        parse_board(text)


def test_parse_board() -> None:
    assert parse_board("9x6") == (9, 6) and parse_board(" 7X5 ") == (7, 5)


def test_bad_arguments(board_video: Path) -> None:
    with pytest.raises(
        ArgumentError, match=r"square: expected a positive square size in metres, found -0\.02"
    ):
        calibrate_video(board_video, PATTERN, -0.02)
    with pytest.raises(ArgumentError, match="expected 3 <= min_views <= max_views, found 20/10"):
        calibrate_video(board_video, PATTERN, SQUARE, min_views=20, max_views=10)
    with pytest.raises(ArgumentError, match="max_rms_px: expected a positive number"):
        calibrate_video(board_video, PATTERN, SQUARE, max_rms_px=0.0)
    with pytest.raises(ArgumentError, match="stride: expected an integer >= 1"):
        calibrate_video(board_video, PATTERN, SQUARE, stride=0)
