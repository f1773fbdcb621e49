"""Camera intrinsics readers, fitting to a video's resolution, and the OpenCV YAML writer."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from softpipe.errors import IntrinsicsError
from softpipe.sources.intrinsics import Intrinsics, fit_to_video, read_intrinsics, write_intrinsics

FX, FY, CX, CY = 1002.5, 1001.25, 963.75, 541.5
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
DIST = np.array([-0.285, 0.0812, 0.00031, -0.00042, -0.0107])

OPENCV_FILESTORAGE = f"""%YAML:1.0
---
image_width: 1920
image_height: 1080
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {FX}, 0., {CX}, 0., {FY}, {CY}, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.285, 0.0812, 0.00031, -0.00042, -0.0107 ]
avg_reprojection_error: 0.31
"""

OPENCV_PLAIN = f"""image_width: 1920
image_height: 1080
camera_matrix:
  rows: 3
  cols: 3
  data: [{FX}, 0, {CX}, 0, {FY}, {CY}, 0, 0, 1]
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.285, 0.0812, 0.00031, -0.00042, -0.0107]
"""

ROS_CAMERA_INFO = f"""image_width: 1920
image_height: 1080
camera_name: tip
camera_matrix:
  rows: 3
  cols: 3
  data: [{FX}, 0, {CX}, 0, {FY}, {CY}, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.285, 0.0812, 0.00031, -0.00042, -0.0107]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [{FX}, 0, {CX}, 0, 0, {FY}, {CY}, 0, 0, 0, 1, 0]
"""

KALIBR = f"""cam0:
  cam_overlaps: []
  camera_model: pinhole
  distortion_coeffs: [-0.285, 0.0812, 0.00031, -0.00042]
  distortion_model: radtan
  intrinsics: [{FX}, {FY}, {CX}, {CY}]
  resolution: [1920, 1080]
  rostopic: /tip/image_raw
cam1:
  camera_model: pinhole
  distortion_coeffs: [0.01, -0.002, 0.0003, 0.0001]
  distortion_model: equidistant
  intrinsics: [400.0, 401.0, 320.0, 240.0]
  resolution: [640, 480]
"""

ROS2_MESSAGE = f"""header:
  stamp: {{sec: 0, nanosec: 0}}
  frame_id: tip
height: 1080
width: 1920
distortion_model: plumb_bob
d: [-0.285, 0.0812, 0.00031, -0.00042, -0.0107]
k: [{FX}, 0.0, {CX}, 0.0, {FY}, {CY}, 0.0, 0.0, 1.0]
"""


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "kind", "n_dist"),
    [
        (OPENCV_FILESTORAGE, "OpenCV FileStorage YAML", 5),
        (OPENCV_PLAIN, "OpenCV YAML", 5),
        (ROS_CAMERA_INFO, "ROS camera_info", 5),
        (KALIBR, "Kalibr camchain cam0", 4),
        (ROS2_MESSAGE, "ROS CameraInfo message", 5),
    ],
)
def test_every_format_gives_the_same_calibration(tmp_path: Path, text: str, kind: str, n_dist: int) -> None:
    intr = read_intrinsics(_write(tmp_path, "intrinsics.yaml", text))
    assert (intr.width, intr.height, intr.model) == (1920, 1080, "radtan")
    np.testing.assert_array_equal(intr.K, K)
    np.testing.assert_array_equal(intr.dist, DIST[:n_dist])  # Kalibr radtan has no k3
    assert kind in intr.source
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (FX, FY, CX, CY)


def test_kalibr_second_camera_equidistant(tmp_path: Path) -> None:
    intr = read_intrinsics(_write(tmp_path, "camchain.yaml", KALIBR), camera="cam1")
    assert intr.model == "equidistant" and intr.size == (640, 480)
    np.testing.assert_array_equal(intr.dist, [0.01, -0.002, 0.0003, 0.0001])
    assert intr.fx == 400.0 and intr.cy == 240.0


def test_write_then_read_back_and_opencv_reads_it(tmp_path: Path) -> None:
    intr = Intrinsics(1920, 1080, K, DIST, "radtan", "test")
    path = write_intrinsics(tmp_path / "out" / "intrinsics.yaml", intr, {"rms_px": 0.25, "views_used": 30})
    back = read_intrinsics(path)
    np.testing.assert_array_equal(back.K, K)
    np.testing.assert_array_equal(back.dist, DIST)
    assert back.size == (1920, 1080) and back.model == "radtan"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), K)
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), DIST)
    assert fs.getNode("image_width").real() == 1920 and fs.getNode("rms_px").real() == 0.25
    fs.release()
    assert [p.name for p in path.parent.iterdir()] == ["intrinsics.yaml"]  # no temporary left


def test_equidistant_roundtrip(tmp_path: Path) -> None:
    intr = Intrinsics(
        640,
        480,
        np.array([[400.0, 0, 320], [0, 401, 240], [0, 0, 1]]),
        np.array([0.1, 0, 0, 0]),
        "equidistant",
        "",
    )
    back = read_intrinsics(write_intrinsics(tmp_path / "i.yaml", intr))
    assert back.model == "equidistant"
    np.testing.assert_array_equal(back.dist, [0.1, 0, 0, 0])


# ----------------------------------------------------------------------------- fit to video


def test_fit_same_resolution_passes() -> None:
    intr = Intrinsics(1920, 1080, K, DIST, "radtan", "cal")
    same, note = fit_to_video(intr, 1920, 1080)
    assert same is intr and note is None


def test_fit_binned_mode_scales_k_and_says_so() -> None:
    intr = Intrinsics(1920, 1080, K, DIST, "radtan", "cal")
    half, note = fit_to_video(intr, 960, 540)
    assert note is not None and "1920x1080 scaled by 1/2" in note and "960x540" in note
    np.testing.assert_allclose(
        half.K, np.array([[FX / 2, 0, (CX + 0.5) / 2 - 0.5], [0, FY / 2, (CY + 0.5) / 2 - 0.5], [0, 0, 1]])
    )
    np.testing.assert_array_equal(half.dist, DIST)
    # Known answer another way: a point projected at full resolution lands, after 2x2 binning
    # (pixel-centre mapping u' = (u + 0.5) / 2 - 0.5), where the scaled K projects it.
    pts = np.array([[0.1, -0.05, 1.0], [-0.3, 0.2, 2.0]])
    full, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.K, intr.dist)
    small, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), half.K, half.dist)
    np.testing.assert_allclose((full.reshape(-1, 2) + 0.5) / 2 - 0.5, small.reshape(-1, 2), atol=1e-9)


def test_fit_other_aspect_ratio_is_refused() -> None:
    intr = Intrinsics(1920, 1080, K, DIST, "radtan", "cal.yaml")
    with pytest.raises(
        IntrinsicsError, match=r"cal.yaml: calibrated at 1920x1080 but the video is 1640x1232"
    ):
        fit_to_video(intr, 1640, 1232)


# ----------------------------------------------------------------------------- bad inputs


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(IntrinsicsError, match="intrinsics file not found"):
        read_intrinsics(tmp_path / "none.yaml")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (OPENCV_PLAIN.replace("image_width: 1920\n", ""), "missing field 'image_width'"),
        (
            OPENCV_PLAIN.replace("image_height: 1080", "image_height: -4"),
            "field 'image_height' must be a positive",
        ),
        (
            OPENCV_PLAIN.replace(f"{FX}, 0, {CX}, 0, ", f"{FX}, 0, {CX}, "),
            "field 'camera_matrix' must hold 9 numbers",
        ),
        (OPENCV_PLAIN.replace("-0.0107]", "-0.0107, 0.2]"), r"radtan distortion needs \(4, 5, 8, 12, 14\)"),
        (OPENCV_PLAIN.replace(f"[{FX}", "[-1"), "fx, fy > 0"),
        (
            OPENCV_PLAIN.replace("-0.285,", "abc,"),
            "field 'distortion_coefficients' must be a list of numbers",
        ),
        (OPENCV_FILESTORAGE.replace("camera_matrix", "cam_matrix"), "missing field 'camera_matrix'"),
        (ROS_CAMERA_INFO.replace("plumb_bob", "fov"), "field 'distortion_model' is 'fov'"),
        (ROS_CAMERA_INFO.replace("distortion_model: plumb_bob\n", ""), "missing field 'distortion_model'"),
        (KALIBR.replace("camera_model: pinhole", "camera_model: omni", 1), "'cam0.camera_model' is 'omni'"),
        (
            KALIBR.replace("distortion_model: radtan", "distortion_model: fov"),
            "'cam0.distortion_model' is 'fov'",
        ),
        (KALIBR.replace("resolution: [1920, 1080]", "resolution: [1920]"), "'cam0.resolution' must hold 2"),
        ("- 1\n- 2\n", "expected a YAML mapping of calibration fields, found list"),
        ("fx: 500\nfy: 500\n", "unknown calibration layout"),
        ("a: [1, 2\n", "not valid YAML"),
    ],
)
def test_bad_files_name_file_and_field(tmp_path: Path, text: str, match: str) -> None:
    path = _write(tmp_path, "bad.yaml", text)
    with pytest.raises(IntrinsicsError, match=match) as err:
        read_intrinsics(path)
    assert str(path) in str(err.value)


def test_kalibr_unknown_camera(tmp_path: Path) -> None:
    with pytest.raises(
        IntrinsicsError, match=r"no camera 'cam7' in the Kalibr camchain; it has \['cam0', 'cam1'\]"
    ):
        read_intrinsics(_write(tmp_path, "camchain.yaml", KALIBR), camera="cam7")


def test_equidistant_needs_four_coefficients() -> None:
    with pytest.raises(
        IntrinsicsError, match=r"equidistant distortion needs \(4,\) finite coefficients, found 5"
    ):
        Intrinsics(640, 480, K, DIST, "equidistant", "x.yaml")


def test_write_refuses_bad_extra(tmp_path: Path) -> None:
    intr = Intrinsics(1920, 1080, K, DIST, "radtan", "t")
    with pytest.raises(IntrinsicsError, match="extra: key 'rms px' must be an identifier"):
        write_intrinsics(tmp_path / "i.yaml", intr, {"rms px": 1.0})
    with pytest.raises(IntrinsicsError, match="extra: key 'rms' must be finite"):
        write_intrinsics(tmp_path / "i.yaml", intr, {"rms": float("nan")})
    assert not (tmp_path / "i.yaml").exists()
