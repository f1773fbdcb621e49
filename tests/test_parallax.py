"""The baseline a camera's path gives monocular SLAM (softpipe.slam.parallax), and the estimate
stage's use of it (scene depth, the map-video hint)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.slam.parallax import parallax_budget, view_window_deg


def _poses(positions: np.ndarray, rotvecs: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    T[:, :3, 3] = positions
    return T


def test_the_baseline_asked_gives_a_point_at_the_scene_depth_orbslam3s_parallax() -> None:
    from softpipe.slam.parallax import MIN_BASELINE_TO_DEPTH, MIN_PARALLAX_RAD

    # two rays to a point at depth 1 from views b apart across the ray meet at atan(b): cos 0.9998
    assert math.cos(math.atan(MIN_BASELINE_TO_DEPTH)) == pytest.approx(0.9998, abs=1e-12)
    assert math.degrees(MIN_PARALLAX_RAD) == pytest.approx(1.146, abs=1e-3)


def test_the_window_is_half_the_narrower_field_of_view() -> None:
    # 640x480 at f = 533.33 px (a 30 mm lens on a 36 mm sensor): 61.9 x 48.5 degrees
    assert view_window_deg(640, 480, 533.33, 533.33) == pytest.approx(math.degrees(math.atan(240 / 533.33)))
    assert view_window_deg(480, 640, 533.33, 533.33) == pytest.approx(math.degrees(math.atan(240 / 533.33)))


def test_a_camera_that_only_turns_gets_no_baseline() -> None:
    n = 40
    angles = np.linspace(0.0, math.radians(60), n)
    T = _poses(np.zeros((n, 3)), np.column_stack([np.zeros(n), angles, np.zeros(n)]))
    b = parallax_budget(T, 10, scene_depth_m=3.0, window_deg=24.0)
    assert b["fraction"] == 0.0 and b["median_ratio"] == 0.0
    assert b["view_sweep_deg"] == pytest.approx(60 - 60 * 10 / (n - 1), abs=1e-9)
    assert b["frames"] == n - 10


def test_a_sideways_move_gives_each_frame_its_distance_from_the_first() -> None:
    # 11 frames 1 cm apart along x, all looking along z; from frame 5 on each frame's best earlier
    # partner is frame 0, x_j away: ratios 0.05 .. 0.10 of the 1 m depth
    x = np.arange(11) * 0.01
    T = _poses(np.column_stack([x, np.zeros(11), np.zeros(11)]), np.zeros((11, 3)))
    b = parallax_budget(T, 5, scene_depth_m=1.0, window_deg=10.0)
    assert b["fraction"] == 1.0
    assert b["median_ratio"] == pytest.approx(np.median(x[5:]))
    strict = parallax_budget(T, 5, scene_depth_m=1.0, window_deg=10.0, min_ratio=0.065)
    assert strict["fraction"] == pytest.approx(4 / 6)  # frames 7..10 of 5..10
    # the same path at 10 m: 0.5-1 % of the depth, one frame (x = 0.10) reaches 1 %
    far = parallax_budget(T, 5, scene_depth_m=10.0, window_deg=10.0, min_ratio=0.0095)
    assert far["fraction"] == pytest.approx(1 / 6)


def test_views_outside_the_window_do_not_count() -> None:
    # frame 1 stands 1 m from frame 0 but looks 90 degrees away; frame 2 is 3 cm from frame 1, same view
    T = _poses(
        np.array([[0.0, 0, 0], [1.0, 0, 0], [1.03, 0, 0]]),
        np.array([[0.0, 0, 0], [0, math.pi / 2, 0], [0, math.pi / 2, 0]]),
    )
    b = parallax_budget(T, 1, scene_depth_m=1.0, window_deg=24.0)
    assert b["frames"] == 2
    assert b["median_ratio"] == pytest.approx(0.015)  # frame 1: 0 (no partner), frame 2: 0.03
    assert b["fraction"] == pytest.approx(0.5)


def test_missing_poses_are_left_out_and_nothing_to_measure_is_said() -> None:
    x = np.arange(6) * 0.02
    T = _poses(np.column_stack([x, np.zeros(6), np.zeros(6)]), np.zeros((6, 3)))
    T[1] = np.nan
    b = parallax_budget(T, 2, scene_depth_m=1.0, window_deg=10.0)
    assert b["frames"] == 4 and b["fraction"] == 1.0
    assert b["median_ratio"] == pytest.approx(np.median(x[2:]))
    none = parallax_budget(T, 2, scene_depth_m=math.nan, window_deg=10.0)
    assert none["fraction"] is None and none["reason"] == "no scene depth" and none["scene_depth_m"] is None
    T[2:] = np.nan
    late = parallax_budget(T, 2, scene_depth_m=1.0, window_deg=10.0)
    assert late["fraction"] is None and "no pose" in late["reason"]
    with pytest.raises(ValueError, match=r"expected \(N, 4, 4\)"):
        parallax_budget(np.zeros((3, 3, 3)), 0, 1.0, 10.0)


def test_a_long_path_is_measured_on_evenly_spaced_frames() -> None:
    n = 400
    x = np.linspace(0.0, 0.2, n)
    T = _poses(np.column_stack([x, np.zeros(n), np.zeros(n)]), np.zeros((n, 3)))
    full = parallax_budget(T, 100, scene_depth_m=1.0, window_deg=10.0)
    thin = parallax_budget(T, 100, scene_depth_m=1.0, window_deg=10.0, max_frames=100)
    assert thin["frames"] < full["frames"] == 300
    assert thin["median_ratio"] == pytest.approx(full["median_ratio"], rel=0.02)


def _info(tracked: float, mapped: bool = False, **backend: object) -> dict[str, object]:
    return {
        "tracked_fraction": tracked,
        "scale": 2.0,
        "trajectory_start_frame": 3,
        "backend_info": {"map_video": {"used": mapped}, **backend},
    }


def test_the_scene_depth_comes_from_the_move_else_from_the_scaled_map() -> None:
    from softpipe.stages.estimate import _scene_depth

    assert _scene_depth(_info(1.0, wide_start={"scene_depth_m": 3.2})) == (
        3.2,
        "calibration move's image motion",
    )
    depth, source = _scene_depth(
        _info(
            1.0, wide_start={"scene_depth_m": None}, tracked_depth={"median": [1.0, 1.5, float("nan"), 2.0]}
        )
    )
    assert depth == pytest.approx(2.0 * 1.5) and "scaled" in source  # median 1.5 SLAM units x scale 2
    assert _scene_depth(_info(1.0)) == (None, "none")


def test_the_budget_reads_the_move_then_the_projected_poses() -> None:
    from softpipe.stages.estimate import _parallax

    x = np.arange(8) * 0.01
    T = _poses(np.column_stack([x, np.zeros(8), np.zeros(8)]), np.zeros((8, 3)))
    frames = np.arange(8)
    info = _info(1.0, wide_start={"scene_depth_m": 1.0})
    # S0 poses of frames 0..7 (t0 = 3); the projection gives frames 3..7 (here moved 1 cm further)
    projected = T[3:].copy()
    projected[:, 0, 3] += 0.01
    b = _parallax(info, (frames, frames * 10, T), projected, 10.0)
    expected = parallax_budget(np.concatenate([T[:3], projected]), 3, 1.0, 10.0)
    assert {k: b[k] for k in expected} == expected
    assert b["median_ratio"] == pytest.approx(np.median(x[3:] + 0.01))
    assert b["scene_depth_source"] == "calibration move's image motion"


@pytest.mark.parametrize(
    ("tracked", "mapped", "share", "said"),
    [
        (0.97, False, 0.1, None),
        (0.5, True, 0.1, None),
        (0.4, False, 0.18, "turns far but moves little"),
        (0.4, False, 1.0, "lost for another reason"),
        (0.4, False, None, "turns far but moves little"),
    ],
)
def test_the_map_video_hint_says_whether_the_geometry_explains_the_loss(
    tracked: float, mapped: bool, share: float | None, said: str | None
) -> None:
    from softpipe.stages.estimate import _map_video_hint

    budget = {"fraction": share, "window_deg": 24.2, "min_baseline_to_depth": 0.01, "scene_depth_m": 3.4}
    hint = _map_video_hint("tip", _info(tracked, mapped), budget)
    if said is None:
        assert hint is None
        return
    assert hint is not None and said in hint and "map_video" in hint
    assert hint.startswith(f"camera tip: ORB-SLAM3 tracked {tracked:.0%}")
    assert ("of all its trajectory frames" in hint) == (share is not None)
    if share is not None:
        assert f"{share:.0%} of all its trajectory frames" in hint
        assert "within 24 deg" in hint and "(3.4 m)" in hint
