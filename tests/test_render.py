"""The renderer draws scene points where OpenCV's camera model projects them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from softpipe.errors import ArgumentError
from softpipe.geometry import invert_transform, transform_from_rt, transform_points
from softpipe.sim.camera import PinholeCamera
from softpipe.sim.render import Renderer, RenderOptions
from softpipe.sim.scenes import Board, Scene, cage_scene, checkerboard_texture

DIST = (-0.18, 0.06, 0.0008, -0.0005, -0.01)


@pytest.fixture(scope="module")
def cage() -> Scene:
    return cage_scene(3)


def _looking_down(center: np.ndarray, height: float, tilt: float = 0.0) -> np.ndarray:
    """T_E_C of a camera above ``center`` looking down (optical z = -z_E), tilted about x_C."""
    R_down = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    c, s = np.cos(tilt), np.sin(tilt)
    R_tilt = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    return transform_from_rt(R_down @ R_tilt, center + np.array([0.0, 0.0, height]))


def _corner_errors(img: np.ndarray, board: Board, cam: PinholeCamera, T_E_C: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(gray, board.pattern)
    assert found, "OpenCV did not find the rendered checkerboard"
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)
    truth = cam.project(transform_points(invert_transform(T_E_C), board.corners_E))
    # Match each detection to its nearest projected corner: OpenCV may start the grid at
    # either end, and the nearest neighbour is unambiguous at these spacings.
    d = np.linalg.norm(corners[:, None, :] - truth[None, :, :], axis=-1)
    assert len(set(d.argmin(axis=1))) == len(truth)
    return np.asarray(d.min(axis=1))


@pytest.mark.parametrize(
    ("size", "options"),
    [((640, 480), RenderOptions.clean()), ((640, 480), RenderOptions()), ((1280, 720), RenderOptions())],
)
def test_checkerboard_corners_are_where_opencv_projects_them(
    cage: Scene, size: tuple[int, int], options: RenderOptions
) -> None:
    cam = PinholeCamera.from_fov(*size, 70.0, DIST)
    board = cage.boards[1]
    T_E_C = _looking_down(board.corners_E.mean(axis=0), 0.33, tilt=0.12)
    img = Renderer(cam, cage, options, seed=5).render(T_E_C, frame=3)
    assert img.shape == (size[1], size[0], 3) and img.dtype == np.uint8
    err = _corner_errors(img, board, cam, T_E_C)
    assert err.max() < 0.5, f"max corner error {err.max():.3f} px"


def test_pi_camera_1080p_corners(cage: Scene) -> None:
    cam = PinholeCamera.pi_camera_v2()
    board = cage.boards[2]
    T_E_C = _looking_down(board.corners_E.mean(axis=0), 0.42, tilt=-0.1)
    img = Renderer(cam, cage, RenderOptions(), seed=1).render(T_E_C, frame=0)
    assert img.shape == (1080, 1920, 3)
    assert _corner_errors(img, board, cam, T_E_C).max() < 0.5


def test_faces_crossing_behind_the_camera_are_clipped(cage: Scene) -> None:
    """A low camera tilted towards the horizon: the floor passes under and behind it."""
    cam = PinholeCamera.from_fov(640, 480, 70.0, DIST)
    board = cage.boards[0]
    center = board.corners_E.mean(axis=0)
    T_E_C = _looking_down(center + np.array([0.0, 0.22, 0.0]), 0.12, tilt=-0.95)
    floor = cage.quads[0]
    behind = transform_points(invert_transform(T_E_C), floor.corners)[:, 2]
    assert behind.min() < 0 < behind.max(), "the test pose must put the floor across the camera plane"
    img = Renderer(cam, cage, RenderOptions.clean(), seed=0).render(T_E_C)
    assert _corner_errors(img, board, cam, T_E_C).max() < 0.5


def test_same_seed_same_bytes_and_seed_changes_noise(cage: Scene) -> None:
    cam = PinholeCamera.from_fov(640, 480, 60.0, DIST)
    T = _looking_down(np.zeros(3), 0.5)
    T_prev = T.copy()
    T_prev[0, 3] += 0.01
    a = Renderer(cam, cage, seed=9).render(T, 4, T_prev)
    b = Renderer(cam, cage, seed=9).render(T, 4, T_prev)
    c = Renderer(cam, cage, seed=10).render(T, 4, T_prev)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_flow_of_a_sideways_move_over_a_plane_is_f_dx_over_z() -> None:
    """Known answer: translating by dx parallel to a plane at depth Z moves it f dx / Z pixels."""
    scene = Scene("plane")
    tex, _ = checkerboard_texture(9, 9, 64)
    scene.add(np.array([-0.6, -0.6, 0.0]), np.array([1.2, 0, 0]), np.array([0, 1.2, 0]), tex)
    cam = PinholeCamera.from_fov(640, 480, 60.0)
    quiet = RenderOptions(noise=False, exposure_drift=0.0, vignetting=0.0)
    r = Renderer(cam, scene, quiet, seed=0)
    T = _looking_down(np.zeros(3), 0.8)
    T_prev = T.copy()
    T_prev[0, 3] -= 0.02  # moved +x_E (= +x_C) since the previous frame: the image moves left
    flow = r.image_flow(T, T_prev)
    np.testing.assert_allclose(flow, [-cam.fx * 0.02 / 0.8, 0.0], atol=1e-9)
    blurred = r.render(T, 0, T_prev)
    sharp = Renderer(cam, scene, RenderOptions.clean(), seed=0).render(T, 0, T_prev)

    # Blur along x spreads the x-steps (squared gradients drop; |gradient| sums would not) and
    # leaves the y-steps alone.
    def energy(img: np.ndarray, axis: int) -> float:
        return float((np.diff(img.astype(float), axis=axis) ** 2).mean())

    assert energy(blurred, 1) < 0.5 * energy(sharp, 1)
    assert energy(blurred, 0) > 0.8 * energy(sharp, 0)


def test_view_depths_of_a_tilted_plane_follow_its_equation() -> None:
    """Known answer: a camera 0.8 m above the plane z = 0, looking straight down, sees it at 0.8 m
    everywhere; tilted about its x axis by t, a pixel row v sees it at h / (cos t + sin t (v - cy) / fy)
    along the optical axis, whatever the column."""
    scene = Scene("plane")
    tex, _ = checkerboard_texture(9, 9, 64)
    scene.add(np.array([-5.0, -5.0, 0.0]), np.array([10.0, 0, 0]), np.array([0, 10.0, 0]), tex)
    cam = PinholeCamera.from_fov(640, 480, 60.0)
    r = Renderer(cam, scene, RenderOptions.clean(), seed=0)
    np.testing.assert_allclose(r.view_depths(_looking_down(np.zeros(3), 0.8), n=5), 0.8, atol=1e-9)
    t = np.radians(20.0)
    depths = r.view_depths(_looking_down(np.zeros(3), 0.8, t), n=5).reshape(5, 5)
    K = r.canvas_K
    v = np.linspace(0.05, 0.95, 5) * r._canvas_size[1]
    expected = 0.8 / (np.cos(t) + np.sin(t) * (v - K[1, 2]) / K[1, 1])
    np.testing.assert_allclose(depths, np.repeat(expected[:, None], 5, axis=1), rtol=1e-9)
    assert np.ptp(depths) > 0.1  # the tilt shows


def test_rolling_shutter_keeps_the_centre_row() -> None:
    scene = Scene("plane")
    tex, _ = checkerboard_texture(7, 5, 16)
    scene.add(np.array([-0.5, -0.5, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), tex)
    cam = PinholeCamera.from_fov(640, 481, 60.0)
    T = _looking_down(np.zeros(3), 0.8)
    T_prev = T.copy()
    T_prev[0, 3] -= 0.02
    base = RenderOptions.clean()
    rs = RenderOptions(
        noise=False, motion_blur=False, exposure_drift=0.0, vignetting=0.0, rolling_shutter=True
    )
    a = Renderer(cam, scene, base).render(T, 0, T_prev)
    b = Renderer(cam, scene, rs).render(T, 0, T_prev)
    assert np.abs(a[240].astype(int) - b[240].astype(int)).max() <= 1
    assert np.abs(a[0].astype(int) - b[0].astype(int)).max() > 50


def test_exposure_changes_between_frames(cage: Scene) -> None:
    cam = PinholeCamera.from_fov(640, 480, 60.0)
    r = Renderer(cam, cage, RenderOptions(noise=False), seed=2)
    gains = [r.exposure_gain(k) for k in range(0, 300, 30)]
    assert max(gains) / min(gains) > 1.03


def test_bad_camera_size() -> None:
    with pytest.raises(ArgumentError, match=r"camera size: found 100x80"):
        PinholeCamera.from_fov(100, 80, 60.0)


def test_bad_focal_length() -> None:
    with pytest.raises(ArgumentError, match=r"focal length: found fx=-1"):
        PinholeCamera(640, 480, -1.0, 500.0, 320.0, 240.0)


def test_bad_fov() -> None:
    with pytest.raises(ArgumentError, match=r"hfov_deg: found 180"):
        PinholeCamera.from_fov(640, 480, 180.0)


def test_non_finite_intrinsics() -> None:
    with pytest.raises(ArgumentError, match=r"non-finite"):
        PinholeCamera(640, 480, 500.0, 500.0, float("nan"), 240.0)


def test_bad_pose(cage: Scene) -> None:
    r = Renderer(PinholeCamera.from_fov(640, 480, 60.0), cage)
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(ArgumentError, match=r"T_E_C .*not a rotation"):
        r.render(T)


def test_negative_frame(cage: Scene) -> None:
    r = Renderer(PinholeCamera.from_fov(640, 480, 60.0), cage)
    with pytest.raises(ArgumentError, match=r"frame: found -1"):
        r.render(np.eye(4), frame=-1)


def test_empty_scene() -> None:
    with pytest.raises(ArgumentError, match=r"scene 'empty': found no quads"):
        Renderer(PinholeCamera.from_fov(640, 480, 60.0), Scene("empty"))


def test_degenerate_quad() -> None:
    tex, _ = checkerboard_texture(3, 3, 8)
    with pytest.raises(ArgumentError, match=r"parallel"):
        Scene("x").add(np.zeros(3), np.array([1.0, 0, 0]), np.array([2.0, 0, 0]), tex)


def test_extreme_distortion() -> None:
    cam = PinholeCamera.from_fov(640, 480, 100.0, (-0.9, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ArgumentError, match=r"not invertible over the 640x480 image"):
        Renderer(cam, cage_scene(0))


def test_wrong_number_of_distortion_coefficients() -> None:
    with pytest.raises(ArgumentError, match=r"camera dist: found 4 coefficients; expected 5"):
        PinholeCamera(640, 480, 500.0, 500.0, 320.0, 240.0, (0.1, 0.0, 0.0, 0.0))  # type: ignore[arg-type]


def test_room_too_small() -> None:
    from softpipe.sim.scenes import room_scene

    with pytest.raises(
        ArgumentError, match=r"room size_m: found \(1.0, 6.0, 3.0\); expected every side >= 2 m"
    ):
        room_scene(0, (1.0, 6.0, 3.0))


def test_cage_too_small() -> None:
    with pytest.raises(ArgumentError, match=r"cage side_m: found 0.1; expected > 0.2 m"):
        cage_scene(0, side_m=0.1)


def test_boards_that_do_not_fit_the_cage() -> None:
    with pytest.raises(ArgumentError, match=r"does not fit a quadrant of a 0.3 m floor"):
        cage_scene(0, side_m=0.3)


def test_scene_free_space(cage: Scene) -> None:
    inside = np.array([[0.0, 0.0, 0.4]])
    assert not cage.blocked(inside)[0]
    assert cage.blocked(np.array([[0.0, 0.0, 0.01], [0.5, 0.0, 0.4]])).all()


def test_missing_scikit_image_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from softpipe.errors import SimulationError
    from softpipe.sim import scenes

    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    with pytest.raises(SimulationError, match=r"scikit-image is not installed; expected the 'sim' extra"):
        scenes._photo.__wrapped__("astronaut")


def test_resized_camera_keeps_the_field_of_view() -> None:
    cam = PinholeCamera.from_fov(640, 480, 61.9, DIST)
    big = cam.resized(960, 540)
    assert (big.width, big.height, big.dist) == (960, 540, cam.dist)
    # tan(hfov / 2) = (w / 2) / f is the same at both sizes.
    assert (big.width / 2) / big.fx == pytest.approx((cam.width / 2) / cam.fx, rel=1e-12)
    assert cam.resized(640, 480) is cam
