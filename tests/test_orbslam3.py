"""ORB-SLAM3 backend: settings, vocabulary handling, tracking of a rendered bending-tip sequence.

The sequence is rendered here (not with softpipe.sim) so that the test pins its own known
answer: a pinhole camera inside a box room whose walls carry real photographs (scikit-image),
moving like the tip camera of a 15 cm PCC segment (d = 10 mm): a sideways calibration move of
L0/2, then the paper's trajectory Δx = L0 A sin(2π F k / n) bending the tip up to θ = 1.5 rad.
Each wall is a plane, so every frame is an exact per-pixel projective mapping (cv2.remap).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from softpipe.kinematics import segment_transform

ROOM_HALF = np.array([0.45, 0.40, 0.0])  # half extents x, y of the room, m
ROOM_Z = (-0.40, 0.55)  # back and front wall, m (camera looks along +z at the start)
TEXEL_M = 0.0012  # m per texture pixel on the walls
PHOTOS = ("astronaut", "coffee", "immunohistochemistry", "rocket", "brick", "gravel")


@dataclass(frozen=True, eq=False)
class Intr:
    """Minimal intrinsics object (width, height, K, dist) for the backends."""

    width: int
    height: int
    K: NDArray[np.float64]
    dist: NDArray[np.float64]


def intrinsics(width: int = 640, height: int = 480, hfov_deg: float = 70.0) -> Intr:
    f = width / 2 / np.tan(np.deg2rad(hfov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return Intr(width, height, K, np.zeros(5))


@cache
def _textures() -> tuple[NDArray[np.uint8], ...]:
    from skimage import data

    out = []
    for name in PHOTOS:
        img = np.asarray(getattr(data, name)())
        if img.ndim == 3:
            img = cv2.cvtColor(img[:, :, :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
        out.append(np.ascontiguousarray(img.astype(np.uint8)))
    return tuple(out)


def render(T_W_C: NDArray[np.float64], intr: Intr) -> NDArray[np.uint8]:
    """Grayscale view (H, W) from camera pose T_W_C inside the box room (convex: the first wall a
    ray hits is the one it sees, so no depth sorting is needed)."""
    h, w = intr.height, intr.width
    rays = _pixel_rays(intr) @ T_W_C[:3, :3].T.astype(np.float32)  # (h * w, 3) in W
    o = T_W_C[:3, 3]
    # Walls: (axis, coordinate, texture index, in-plane axes)
    walls = [
        (2, ROOM_Z[1], 0, (0, 1)), (2, ROOM_Z[0], 1, (0, 1)),
        (0, ROOM_HALF[0], 2, (2, 1)), (0, -ROOM_HALF[0], 3, (2, 1)),
        (1, ROOM_HALF[1], 4, (0, 2)), (1, -ROOM_HALF[1], 5, (0, 2)),
    ]  # fmt: skip
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.stack([(c - o[ax]) / rays[:, ax] for ax, c, _, _ in walls])  # (6, h * w)
    t[~(t > 0)] = np.inf
    which = np.argmin(t, axis=0)
    texel = TEXEL_M
    out = np.zeros(h * w, np.uint8)
    tex = _textures()
    for j, (_, _, ti, (a1, a2)) in enumerate(walls):
        idx = np.flatnonzero(which == j)
        if idx.size == 0:
            continue
        p = o.astype(np.float32) + rays[idx] * t[j, idx, None]
        img = tex[ti]
        th, tw = img.shape
        # Mirror-tile the photograph over the wall (reflect border) so that every texel is real.
        pad = (-idx.size) % 1024  # remap wants maps narrower than 32767: fold into rows of 1024
        mx = np.pad(p[:, a1] / texel + tw / 2, (0, pad)).astype(np.float32).reshape(-1, 1024)
        my = np.pad(p[:, a2] / texel + th / 2, (0, pad)).astype(np.float32).reshape(-1, 1024)
        vals = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        out[idx] = vals.ravel()[: idx.size]
    return out.reshape(h, w)


@cache
def _pixel_rays(intr: Intr) -> NDArray[np.float32]:
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
    return (pix @ np.linalg.inv(intr.K).T).astype(np.float32)


def bending_trajectory(
    n_calib: int = 40, n_traj: int = 120, L0: float = 0.15, d: float = 0.01, A: float = 0.1, F: float = 0.5
) -> NDArray[np.float64]:
    """Camera poses T_W_C (n_calib + n_traj, 4, 4): a lateral move of L0/2 along x with the robot
    straight, then Δx = L0 A sin(2π F k / n_traj) (θ up to A L0 / d rad). The base sits at
    z = -L0 so the straight tip camera is at the room's origin; camera = segment tip frame."""
    out = []
    for k in range(n_calib):
        T = np.eye(4)
        T[0, 3] = L0 / 2 * k / max(n_calib - 1, 1)
        T[2, 3] = 0.0
        out.append(T)
    base = np.eye(4)
    base[0, 3], base[2, 3] = L0 / 2, -L0
    for k in range(n_traj):
        dx = L0 * A * np.sin(2 * np.pi * F * k / n_traj)
        out.append(base @ segment_transform(np.array([dx, 0.0, 0.0]), L0, d))
    return np.asarray(out)


def sequence(poses: NDArray[np.float64], intr: Intr) -> list[tuple[int, NDArray[np.uint8]]]:
    return [(i, render(T, intr)) for i, T in enumerate(poses)]


def umeyama_sim3_rmse(est: NDArray[np.float64], ref: NDArray[np.float64]) -> tuple[float, float]:
    """RMS position error after the best similarity est -> ref (points (n, 3)); returns (rmse, scale)."""
    from softpipe.slam.orbslam3 import _umeyama

    s, R, t = _umeyama(est, ref)
    res = ref - (s * est @ R.T + t)
    return float(np.sqrt(np.mean(np.sum(res**2, 1)))), s


# ----------------------------------------------------------------------------- tests

pyorbslam3 = pytest.importorskip("pyorbslam3")

from softpipe.errors import ArgumentError, ConfigError  # noqa: E402
from softpipe.slam import get_backend  # noqa: E402
from softpipe.slam import orbslam3 as O  # noqa: E402
from softpipe.slam.base import CameraTrack, fill_skipped  # noqa: E402


def test_settings_yaml_reads_back_in_opencv(tmp_path: Path) -> None:
    K = np.array([[500.0, 0, 319.5], [0, 501.0, 239.5], [0, 0, 1]])
    text = O.settings_yaml(640, 480, K, np.array([0.1, -0.2, 0.001, 0.002]), O.DEFAULTS)
    f = tmp_path / "s.yaml"
    f.write_text(text)
    fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
    assert fs.getNode("Camera.fx").isReal() and fs.getNode("Camera.fx").real() == 500.0
    assert fs.getNode("Camera.k1").real() == 0.1 and fs.getNode("Camera.k3").isReal()
    assert fs.getNode("Camera.k3").real() == 0.0  # a zero is still written as a real
    assert fs.getNode("Camera.width").isInt() and int(fs.getNode("Camera.width").real()) == 640
    assert int(fs.getNode("ORBextractor.nFeatures").real()) == O.DEFAULTS["n_features"]
    fs.release()
    with pytest.raises(ArgumentError, match="beyond k3"):
        O.settings_yaml(640, 480, K, np.array([0, 0, 0, 0, 0, 0.1, 0, 0.0]), O.DEFAULTS)


@pytest.mark.parametrize(
    ("params", "error", "match"),
    [
        ({"bogus": 1}, ConfigError, r"unknown parameter\(s\) \['bogus'\]"),
        ({"min_th_fast": 30}, ArgumentError, "expected min_th_fast <= ini_th_fast"),
        ({"runs": 0}, ArgumentError, r"runs: found 0; expected an integer >= 1"),
        ({"fps": 0}, ArgumentError, r"fps: found 0; expected > 0\.0"),
        ({"stride": 0}, ArgumentError, r"stride: found 0; expected an integer >= 1"),
        ({"init_parallax_deg": -1}, ArgumentError, r"init_parallax_deg: found -1; expected 0 \(off\) to 45"),
        ({"init_near_m": 0}, ArgumentError, r"init_near_m: found 0; expected a distance > 0"),
        ({"calibration_baseline_m": -0.05}, ArgumentError, r"calibration_baseline_m: found -0.05"),
        ({"pace": "fast"}, ArgumentError, r"pace: found 'fast'; expected one of mapper, rate, none"),
        ({"pace_fps": -1}, ArgumentError, r"pace_fps: found -1; expected a number >= 0"),
        ({"pace_overlap": 1.5}, ArgumentError, r"pace_overlap: found 1.5; expected 0..1 \(0: off\)"),
        ({"relocalize_s": 2}, ArgumentError, r"relocalize_s: found 2; expected seconds >= 3 \(ORB-SLAM3's"),
    ],
)
def test_bad_params(params: dict[str, object], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        O.OrbSlam3Backend().run([], intrinsics(320, 240), params)


def test_pace_overlap_auto_is_on_with_a_map_video_and_on_first_attempts_without_one() -> None:
    assert O.DEFAULTS["pace_overlap"] == "auto" and O.DEFAULTS["pace_overlap_fall"] == "auto"
    auto = {"pace_overlap": "auto", "pace_overlap_fall": "auto", "n_features": 1000}
    mapped = {**auto, "map_video": "/x/tip_map.mp4"}
    assert O.pace_overlap(mapped) == (O.OVERLAP, None)
    assert O.pace_overlap(O._retry_settings(mapped, 1, 640, 480)) == (O.OVERLAP, None)  # retries too
    bare = {**auto, "map_video": None}
    assert O.pace_overlap(bare) == (O.OVERLAP, O.OVERLAP_FALL_WITHOUT_MAP_VIDEO)
    assert O.pace_overlap(O._retry_settings(bare, 1, 640, 480))[0] == 0.0  # a retry waits
    asked = {"pace_overlap": 0.95, "pace_overlap_fall": "auto", "map_video": None}
    assert O.pace_overlap(asked) == (0.95, O.OVERLAP_FALL_WITHOUT_MAP_VIDEO)
    assert O.pace_overlap({"pace_overlap": 0.8, "pace_overlap_fall": None, "map_video": None}) == (0.8, None)
    assert O.pace_overlap({"pace_overlap": 0, "pace_overlap_fall": 0.1, "map_video": "m.mp4"}) == (0.0, 0.1)
    # "first": the overlap on the plain runs, every frame waiting on the retries
    first = {"pace_overlap": "first", "pace_overlap_fall": "auto", "map_video": None}
    assert O.pace_overlap(first) == (O.OVERLAP, O.OVERLAP_FALL_WITHOUT_MAP_VIDEO)
    assert O._retry_settings({**first, "n_features": 1000}, 0, 640, 480)["pace_overlap"] == "first"
    retry = O._retry_settings({**first, "n_features": 1000}, 1, 640, 480)
    assert O.pace_overlap(retry) == (0.0, O.OVERLAP_FALL_WITHOUT_MAP_VIDEO)
    assert (
        O._retry_settings({**first, "n_features": 1000, "pace_overlap": 0.9}, 1, 640, 480)["pace_overlap"]
        == 0.9
    )  # a number holds on every run
    with pytest.raises(
        ArgumentError, match=r"pace_overlap: found 'yes'; expected 0..1 \(0: off\) or 'auto' or 'first'"
    ):
        O.OrbSlam3Backend().run([], intrinsics(320, 240), {"pace_overlap": "yes"})
    with pytest.raises(
        ArgumentError, match=r"pace_overlap_fall: found -0.1; expected 0..1 \(null: not checked\)"
    ):
        O.OrbSlam3Backend().run([], intrinsics(320, 240), {"pace_overlap_fall": -0.1})


def test_bad_frame_size() -> None:
    frames = [(0, np.zeros((100, 100), np.uint8))]
    with pytest.raises(ArgumentError, match="frame 0 is 100x100; the intrinsics are for 320x240"):
        O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {})


def _assemble(segment: list[int], start: int, **kw: object) -> CameraTrack:
    n = len(segment)
    states = ["ok" if s >= 0 else "lost" for s in segment]
    poses = [np.eye(4) if s >= 0 else np.full((4, 4), np.nan) for s in segment]
    p = {**O.DEFAULTS, "vocabulary": O.DEFAULT_VOCABULARY, "trajectory_start": start, "refine": False}
    args: dict[str, object] = {
        "t_exp": np.zeros(0),
        "T_exp": np.zeros((0, 4, 4)),
        "t_kf": np.zeros(0),
        "events": [],
        "timings": {"track_s": 1.0},
        "log_tail": "",
        "p": p,
        "settings_text": "",
    }
    args.update(kw)
    return O.OrbSlam3Backend()._assemble(  # type: ignore[arg-type]
        np.arange(n), states, poses, [50] * n, np.asarray(segment), {}, **args
    )


def test_frames_of_other_maps_are_flagged_not_mixed() -> None:
    # Map segment 0 (initialisation), a reset, segment 1 holds the trajectory start (frame 4).
    tr = _assemble([0, 0, -1, 1, 1, 1, -1, 2], start=4)
    assert tr.state.tolist() == ["other_map", "other_map", "lost", "ok", "ok", "ok", "lost", "other_map"]
    assert np.isnan(tr.T_slam_C[[0, 1, 2, 6, 7]]).all() and np.isfinite(tr.T_slam_C[3:6]).all()
    assert tr.map_id.tolist() == [0, 0, -1, 1, 1, 1, -1, 2]
    assert tr.info["kept_segment"] == 1 and tr.info["map_segments"] == 3


def test_refinement_uses_export_through_a_similarity() -> None:
    from scipy.spatial.transform import Rotation

    n = 6
    truth = np.tile(np.eye(4), (n, 1, 1))
    truth[:, :3, 3] = np.c_[np.arange(n) * 0.1, np.sin(np.arange(n)), np.zeros(n)]
    # The export is the same trajectory in another world: rotated, shifted and scaled by 2.
    S_R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    T_exp = truth.copy()
    T_exp[:, :3, :3] = S_R.T @ truth[:, :3, :3]
    T_exp[:, :3, 3] = (S_R.T @ (truth[:, :3, 3] - [1, 2, 3]).T).T / 2
    p = {**O.DEFAULTS, "vocabulary": O.DEFAULT_VOCABULARY, "trajectory_start": 0, "refine": True}
    tr = O.OrbSlam3Backend()._assemble(
        np.arange(n),
        ["ok"] * n,
        list(truth + 1e-3 * np.random.default_rng(0).standard_normal((n, 4, 4)) * 0),
        [50] * n,
        np.zeros(n, np.int64),
        {},
        np.arange(n) / 30.0,
        T_exp,
        np.array([0.0, 3 / 30]),
        [],
        {"track_s": 1.0},
        "",
        p,
        "",
    )
    assert tr.info["refine"]["used"] and abs(tr.info["refine"]["sim3_scale"] - 2) < 1e-9
    assert np.allclose(tr.T_slam_C, truth, atol=1e-9)
    assert tr.keyframe is not None and tr.keyframe.tolist() == [True, False, False, True, False, False]


def test_runs_keep_the_run_with_most_ok_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    tracks = iter([_assemble([0, -1, -1, -1], 0), _assemble([0, 0, 0, -1], 0), _assemble([0, 0, -1, -1], 0)])
    monkeypatch.setattr(O.OrbSlam3Backend, "_run_once", lambda *a, **k: next(tracks))
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(4)]
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {"runs": 3, "retries": 0})
    assert tr.info["runs"]["chosen"] == 1 and tr.state.tolist() == ["ok", "ok", "ok", "lost"]
    assert tr.info["runs"]["tracked_fraction"] == [0.25, 0.75, 0.5]
    assert tr.info["runs"]["tracked_fraction_spread"] == 0.5


def _fake_runs(monkeypatch: pytest.MonkeyPatch, segments: list[list[int]]) -> list[dict[str, object]]:
    """Make ``_run_once`` return the tracks of ``segments`` in turn; returns what each call got."""
    calls: list[dict[str, object]] = []
    tracks = iter([_assemble(seg, 2) for seg in segments])

    def run_once(
        self: object,
        frames: object,
        w: int,
        h: int,
        text: str,
        p: dict,
        most: object = None,
        hopeless: object = None,
    ) -> Any:
        fed = [i for i, _ in frames]  # type: ignore[attr-defined]
        calls.append(
            {
                "fed": fed,
                "n_features": p["n_features"],
                "text": text,
                "most_misses": most,
                "hopeless": hopeless,
            }
        )
        return next(tracks)

    monkeypatch.setattr(O.OrbSlam3Backend, "_run_once", run_once)
    return calls


def test_a_lost_run_is_retried_with_other_features_until_one_tracks(monkeypatch: pytest.MonkeyPatch) -> None:
    # 8 frames, trajectory from frame 2: run 1 tracks 3 of 6 (50 %), retry 1 tracks 6 of 6.
    calls = _fake_runs(monkeypatch, [[0, 0, 0, 0, 0, -1, -1, -1], [-1, 0, 0, 0, 0, 0, 0, 0], [0] * 8])
    frames = [(i, np.full((240, 320), i, np.uint8)) for i in range(8)]
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {"trajectory_start": 2, "retries": 2})
    runs = tr.info["runs"]
    assert runs["count"] == 2 and runs["chosen"] == 1 and runs["retries_used"] == 1  # 100 %: no 2nd retry
    assert runs["tracked_fraction_from_start"] == [0.5, 1.0]
    assert [c["n_features"] for c in calls] == [1000, 1250]
    assert "ORBextractor.nFeatures: 1250" in str(calls[1]["text"])
    # Every run is fed every frame (the retry replays the held ones); the retry may stop after 3 misses.
    assert calls[0]["fed"] == calls[1]["fed"] == list(range(8))
    assert calls[0]["most_misses"] is None and calls[1]["most_misses"] == 3
    assert tr.state.tolist() == ["lost"] + ["ok"] * 7


def test_a_retry_on_larger_frames_extracts_more_features(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _fake_runs(monkeypatch, [[0, 0, 0, -1, -1, -1], [0] * 6])
    frames = [(i, np.zeros((540, 960), np.uint8)) for i in range(6)]
    tr = O.OrbSlam3Backend().run(frames, intrinsics(960, 540), {"trajectory_start": 2})
    assert [c["n_features"] for c in calls] == [1000, 1624]  # 1000 * 1.25 * sqrt(960 * 540 / 307200)
    assert "ORBextractor.nFeatures: 1624" in str(calls[1]["text"])
    assert tr.info["runs"]["frame_size"] == [960, 540]
    assert [s["n_features"] for s in tr.info["runs"]["settings"]] == [1000, 1624]
    # no map video: the first attempt overlaps local mapping, the retry waits for it on every frame
    assert [s["pace_overlap"] for s in tr.info["runs"]["settings"]] == [O.OVERLAP, 0.0]


def test_retries_stop_at_their_count_and_keep_the_best(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _fake_runs(monkeypatch, [[0, 0, 0, 0, -1, -1, -1, -1], [0] * 5 + [-1] * 3, [0] * 3 + [-1] * 5])
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(8)]
    params = {"trajectory_start": 2, "n_features": 2000, "retries": 2}
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), params)
    runs = tr.info["runs"]
    assert runs["count"] == 3 and runs["chosen"] == 1 and runs["retries_used"] == 2
    assert [c["n_features"] for c in calls] == [2000, 2500, 1600]
    assert [c["most_misses"] for c in calls] == [None, 4, 3]  # the fewest misses so far


def test_retries_off_or_a_video_too_long_to_hold_track_once(monkeypatch: pytest.MonkeyPatch) -> None:
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(8)]
    calls = _fake_runs(monkeypatch, [[0, 0, 0, 0, -1, -1, -1, -1]])
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {"trajectory_start": 2, "retries": 0})
    assert len(calls) == 1 and tr.info["runs"]["count"] == 1 and "note" not in tr.info["runs"]
    calls = _fake_runs(monkeypatch, [[0, 0, 0, 0, -1, -1, -1, -1]])
    # 8 frames of 76.8 kB do not fit in 0.5 MB: one run, and the note says why there was no retry.
    params = {"trajectory_start": 2, "retry_memory_mb": 0.5}
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), params)
    assert len(calls) == 1 and "retry_memory_mb" in tr.info["runs"]["note"]
    with pytest.raises(ArgumentError, match="retry_below"):
        O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {"retry_below": 1.5})


def test_a_run_that_cannot_beat_the_best_stops_feeding() -> None:
    # Blank frames never initialise: every frame is a miss, so with most_misses 2 the third miss
    # is the last frame fed, and a run without the bound takes all of them.
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(12)]
    p = O._check(O.check_params(O.NAME, {}, O.DEFAULTS))
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    text = O.settings_yaml(320, 240, K, np.zeros(4), p)
    backend = O.OrbSlam3Backend()
    stopped = backend._run_once(iter(frames), 320, 240, text, {**p, "pace": "none"}, 2)
    assert len(stopped) == 3 and stopped.info["stopped_early"] is True
    whole = backend._run_once(iter(frames), 320, 240, text, {**p, "pace": "none"})
    assert len(whole) == 12 and whole.info["stopped_early"] is False
    assert set(whole.state.tolist()) == {"not_initialized"}


def test_a_run_below_retry_below_for_good_reads_the_rest_without_feeding_it() -> None:
    # Blank frames never initialise: every frame is a miss. With the bound 2, and one miss that the
    # initialisation could still have made ok, the fourth is the last frame fed; the other eight are
    # still read (a retry replays them) and are lost, unfed.
    read: list[int] = []

    def frames() -> Any:
        for i in range(12):
            read.append(i)
            yield i, np.zeros((240, 320), np.uint8)

    p = O._check(O.check_params(O.NAME, {}, O.DEFAULTS))
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    text = O.settings_yaml(320, 240, K, np.zeros(4), p)
    tr = O.OrbSlam3Backend()._run_once(frames(), 320, 240, text, {**p, "pace": "none"}, None, 2)
    assert read == list(range(12)) and tr.frame.tolist() == list(range(12))
    assert tr.state.tolist() == ["not_initialized"] * 4 + ["lost"] * 8
    assert tr.info["stopped_below"] == {"frame": 4, "misses_from_start": 4}
    assert tr.info["stopped_early"] is False and np.isnan(tr.T_slam_C[3:]).all()


def test_misses_that_keep_a_run_below_retry_below() -> None:
    p = O._check(O.check_params(O.NAME, {"trajectory_start": 59, "frames_total": 178}, O.DEFAULTS))
    assert O._hopeless_misses(p, 640, 480) == 5  # 119 frames from the start: 5.95 may be missed
    assert O._hopeless_misses({**p, "stride": 2}, 640, 480) == 3  # frames 59, 61, ..., 177: 60
    assert O._hopeless_misses({**p, "retry_below": 0.5}, 640, 480) == 59
    # 10 frames from the start, retry_below 0.9: one miss still reaches it (9 / 10 = 0.9), though
    # (1 - 0.9) * 10 is 0.9999999999999998 in floats; retry_below 0 and 1: all misses, none.
    ten = {**p, "frames_total": 69}
    assert O._hopeless_misses({**ten, "retry_below": 0.9}, 640, 480) == 1
    assert O._hopeless_misses({**ten, "retry_below": 0.0}, 640, 480) == 10
    assert O._hopeless_misses({**ten, "retry_below": 1.0}, 640, 480) == 0
    assert O._hopeless_misses({**p, "frames_total": None}, 640, 480) is None  # length unknown
    assert O._hopeless_misses({**p, "frames_total": 59}, 640, 480) is None  # nothing after the start
    # 178 frames of 960x540 are 92 MB: with 50 MB held at most there is no retry to stop for.
    assert O._hopeless_misses({**p, "retry_memory_mb": 50}, 960, 540) is None
    for bad in (-1, 2.5, True, "178"):
        with pytest.raises(ArgumentError, match="frames_total: found"):
            O._check(O.check_params(O.NAME, {"frames_total": bad}, O.DEFAULTS))


def test_only_a_run_that_a_retry_follows_stops_below_retry_below(monkeypatch: pytest.MonkeyPatch) -> None:
    # 8 frames from frame 2 on: 6, of which 5 % (0.3) may be missed: the first miss stops a run.
    segs = [[0, 0, 0, 0, -1, -1, -1, -1], [0] * 5 + [-1] * 3, [0] * 3 + [-1] * 5]
    calls = _fake_runs(monkeypatch, segs)
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(8)]
    params = {"trajectory_start": 2, "retries": 2, "frames_total": 8}
    O.OrbSlam3Backend().run(frames, intrinsics(320, 240), params)
    assert [c["hopeless"] for c in calls] == [0, 0, None]  # the last retry goes to the end
    calls = _fake_runs(monkeypatch, segs[:1])
    O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {**params, "retries": 0})
    assert [c["hopeless"] for c in calls] == [None]  # no retry to follow
    calls = _fake_runs(monkeypatch, [[0] * 8, segs[0]])
    O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {**params, "runs": 2, "retries": 1})
    assert [c["hopeless"] for c in calls] == [None, None]  # the first run reached retry_below
    calls = _fake_runs(monkeypatch, [segs[0], segs[1], [0] * 8])
    O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {**params, "runs": 2, "retries": 1})
    assert [c["hopeless"] for c in calls] == [None, 0, None]  # plain runs before the last go to the end


def test_retry_settings_alternate_more_and_fewer_features() -> None:
    p = {**O.DEFAULTS, "n_features": 1000}
    assert O._retry_settings(p, 0, 640, 480) is p
    got = [O._retry_settings(p, j, 640, 480)["n_features"] for j in range(1, 6)]
    assert got == [1250, 800, 1500, 650, 1250]
    assert O._retry_settings({**p, "n_features": 100}, 4, 320, 240)["n_features"] == 100  # never below 100
    # Larger frames: the factors times sqrt(960 * 540 / (640 * 480)) = 1.299
    got = [O._retry_settings(p, j, 960, 540)["n_features"] for j in range(1, 5)]
    assert got == [1624, 1039, 1949, 844]
    assert O._retry_settings(p, 0, 960, 540)["n_features"] == 1000  # the first attempt keeps its count


def _screw(frames: NDArray[np.int64]) -> NDArray[np.float64]:
    """Poses turning at a constant rate about one axis and moving at a constant velocity: their
    slerp-and-linear interpolation at a frame between two of them is exactly the pose there."""
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (len(frames), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(frames * 0.03, [0.3, -0.5, 0.81])).as_matrix()
    T[:, :3, 3] = np.outer(frames, [0.01, -0.02, 0.005]) + np.array([0.1, 0.2, 0.3])
    return T


def test_skipped_frames_get_the_interpolation_of_their_fed_neighbours() -> None:
    # Fed frames 0, 2, ..., 14 of 16 (stride 2). States of the fed frames, by frame:
    fed_states = {
        0: "not_initialized",
        2: "ok",
        4: "ok",
        6: "recently_lost",
        8: "lost",
        10: "ok",
        12: "other_map",
        14: "ok",
    }
    fed_frames = np.array(sorted(fed_states), np.int64)
    states = [fed_states[int(f)] for f in fed_frames]
    posed = np.isin(states, ["ok", "recently_lost"])
    T = _screw(fed_frames)
    T[~posed] = np.nan
    map_id = np.where(posed, 1, -1)
    map_id[states.index("other_map")] = 0
    fed = CameraTrack(
        "orbslam3",
        fed_frames,
        T,
        np.array(states),
        np.arange(len(fed_frames)) * 10 + 50,
        map_id,
        keyframe=fed_frames == 4,
    )
    tr = fill_skipped(fed, np.arange(16, dtype=np.int64), {"x": 1}, 2)
    assert tr.state.tolist() == [
        "not_initialized",
        "not_initialized",
        "ok",
        "ok",
        "ok",
        "recently_lost",
        "recently_lost",
        "lost",
        "lost",
        "lost",
        "ok",
        "lost",
        "other_map",
        "other_map",
        "ok",
        "lost",
    ]
    interpolated = [3, 5]
    truth = _screw(np.arange(16, dtype=np.int64))
    assert np.allclose(tr.T_slam_C[interpolated], truth[interpolated], atol=1e-12)
    assert np.array_equal(tr.T_slam_C[fed_frames[posed]], T[posed])  # fed frames as they were
    assert np.isnan(tr.T_slam_C[[0, 1, 7, 8, 9, 11, 12, 13, 15]]).all()
    assert tr.tracked_points[3] == 60 and tr.tracked_points[5] == 70  # the fewer of the two
    assert tr.map_id.tolist() == [-1, -1, 1, 1, 1, 1, 1, -1, -1, -1, 1, -1, 0, 0, 1, -1]
    assert tr.keyframe is not None and np.flatnonzero(tr.keyframe).tolist() == [4]
    assert tr.info["x"] == 1
    assert tr.info["stride"] == {
        "stride": 2,
        "frames_fed": 8,
        "frames_interpolated": 2,
        "tracked_fraction_fed": 0.5,
    }


def _record_fed(monkeypatch: pytest.MonkeyPatch) -> list[list[int]]:
    """ORB-SLAM3 stand-in: every fed frame ok on a screw motion; returns the frame lists fed."""
    seen: list[list[int]] = []

    def run_once(self: object, frames: object, *args: object) -> CameraTrack:
        idx = [i for i, _ in frames]  # type: ignore[attr-defined]
        seen.append(idx)
        n = len(idx)
        return CameraTrack(
            "orbslam3",
            np.array(idx),
            _screw(np.array(idx)),
            np.full(n, "ok"),
            np.full(n, 50),
            np.zeros(n),
            info={"map_segments": 1},
        )

    monkeypatch.setattr(O.OrbSlam3Backend, "_run_once", run_once)
    return seen


def test_stride_feeds_every_other_frame_from_the_trajectory_start(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = _record_fed(monkeypatch)
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(10)]
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), {"stride": 3, "trajectory_start": 4})
    assert seen == [[1, 4, 7]]
    assert len(tr) == 10 and tr.state.tolist() == ["not_initialized"] + ["ok"] * 7 + ["lost"] * 2
    assert np.allclose(tr.T_slam_C[1:8], _screw(np.arange(1, 8)), atol=1e-12)
    text = O.settings_yaml(320, 240, intrinsics(320, 240).K, np.zeros(4), {**O.DEFAULTS, "stride": 3})
    assert "Camera.fps: 10.0" in text  # the rate of the frames ORB-SLAM3 sees


def _shifted(shift_px: float, width: int = 320, height: int = 240) -> NDArray[np.uint8]:
    """A photograph (scikit-image) moved right by ``shift_px`` (sub-pixel, bilinear)."""
    tex = _textures()[0]
    M = np.array([[1.0, 0.0, 40.0 + shift_px], [0.0, 1.0, 40.0]])
    return cv2.warpAffine(tex, M, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_feature_drift_is_the_shift_of_the_image() -> None:
    drift = O._FeatureDrift(_shifted(0.0))
    moved = [drift.update(_shifted(1.5 * k)) for k in range(1, 11)]
    assert all(m is not None for m in moved)
    assert np.allclose(moved, 1.5 * np.arange(1, 11), atol=0.1)


@pytest.mark.parametrize(
    ("params", "skipped"),
    [
        # 3 px a frame up to frame 20 (60 px), f = 228.5 px: 4 deg is 16.0 px, reached at frame 6;
        # a 5 cm move that shifts the image 60 px puts the scene 0.19 m away (near)
        ({"calibration_baseline_m": 0.05}, [1, 2, 3, 4, 5]),
        ({"calibration_baseline_m": 0.05, "init_parallax_deg": 6.0}, list(range(1, 9))),  # 24.02 px: frame 9
        ({"calibration_baseline_m": 1.0}, []),  # 3.8 m away: far, every frame fed
        ({"calibration_baseline_m": 0.05, "init_parallax_deg": 0.0}, []),  # off
        ({}, []),  # no calibration move length
        ({"calibration_baseline_m": 0.05, "init_parallax_deg": 20.0}, []),  # 83 px: never reached
    ],
)
def test_wide_start_feeds_the_first_frame_then_the_first_moved_far_enough_in_a_near_scene(
    monkeypatch: pytest.MonkeyPatch, params: dict[str, Any], skipped: list[int]
) -> None:
    seen = _record_fed(monkeypatch)
    read: list[int] = []
    reads_at_start: list[int] = []
    real_run_once = O.OrbSlam3Backend._run_once

    def run_once(self: object, frames: object, *args: object) -> CameraTrack:
        reads_at_start.append(len(read))
        return real_run_once(self, frames, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(O.OrbSlam3Backend, "_run_once", run_once)

    def frames() -> Any:
        for i in range(40):
            read.append(i)
            yield i, _shifted(3.0 * min(i, 20))

    intr = intrinsics(320, 240)
    tr = O.OrbSlam3Backend().run(frames(), intr, {"trajectory_start": 30, "init_margin_frames": 5, **params})
    assert seen == [[i for i in range(40) if i not in skipped]]
    # decided on frames 0..25 (and the one after) before ORB-SLAM3 started, when it was on
    deciding = params.get("calibration_baseline_m") and params.get("init_parallax_deg", 4.0) > 0
    assert reads_at_start == [27 if deciding else 1]
    assert len(tr) == 40 and tr.frame.tolist() == list(range(40))
    info = tr.info["wide_start"]
    assert info["used"] == bool(skipped) and info["skipped_frames"] == len(skipped)
    if skipped:
        assert info["second_frame"] == skipped[-1] + 1
        assert info["scene_depth_m"] == pytest.approx(intr.K[0, 0] * 0.05 / 60.0, rel=0.01)
        assert tr.state[skipped].tolist() == ["not_initialized"] * len(skipped)
        assert np.isnan(tr.T_slam_C[skipped]).all() and (tr.map_id[skipped] == -1).all()
    assert (tr.state[[i for i in range(40) if i not in skipped]] == "ok").all()


def test_with_a_map_video_every_frame_is_fed_and_the_scene_depth_still_measured(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The near scene of the test above, with a map video: ORB-SLAM3 initialises on the video, so
    no frame of the trial is held back, but the move's scene depth is measured for the scale check."""
    seen = _record_fed(monkeypatch)
    video = tmp_path / "map.mp4"
    video.write_bytes(b"stand-in: _run_once is replaced")
    frames = [(i, _shifted(3.0 * min(i, 20))) for i in range(40)]
    intr = intrinsics(320, 240)
    params = {"trajectory_start": 30, "init_margin_frames": 5, "calibration_baseline_m": 0.05}
    tr = O.OrbSlam3Backend().run(frames, intr, {**params, "map_video": str(video)})
    assert seen == [list(range(40))]
    info = tr.info["wide_start"]
    assert not info["used"] and info["skipped_frames"] == 0 and "map video" in info["reason"]
    assert info["scene_depth_m"] == pytest.approx(intr.K[0, 0] * 0.05 / 60.0, rel=0.01)


def test_median_depth_is_along_the_optical_axis_of_the_posed_camera() -> None:
    from scipy.spatial.transform import Rotation

    T_wc = np.eye(4)
    T_wc[:3, :3] = Rotation.from_rotvec([0.2, -0.7, 0.4]).as_matrix()
    T_wc[:3, 3] = [1.0, -2.0, 0.5]
    z = np.array([0.5, 1.0, 2.0, 3.0, -1.0])  # the last one behind the camera
    in_camera = np.column_stack([0.3 * z, -0.2 * z, z])
    points_w = in_camera @ T_wc[:3, :3].T + T_wc[:3, 3]
    assert O.median_depth(T_wc, points_w) == pytest.approx(1.5)  # median of the four in front
    assert np.isnan(O.median_depth(T_wc, points_w[-1:]))


@pytest.mark.parametrize("retries", [1, 0])
def test_a_wide_start_without_a_map_by_the_trajectory_start_is_tracked_again_with_every_frame(
    monkeypatch: pytest.MonkeyPatch, retries: int
) -> None:
    """Stand-in: fed the wide pair (frame 1 missing), ORB-SLAM3 first initialises at frame 35,
    after the trajectory start (30); fed every frame, it tracks them all."""
    seen: list[list[int]] = []

    def run_once(self: object, frames: object, *args: object) -> CameraTrack:
        idx = [i for i, _ in frames]  # type: ignore[attr-defined]
        seen.append(idx)
        n = len(idx)
        late = 1 not in idx
        state = np.array(["not_initialized" if late and i < 35 else "ok" for i in idx])
        T = _screw(np.array(idx))
        T[state != "ok"] = np.nan
        return CameraTrack(
            "orbslam3", np.array(idx), T, state, np.full(n, 50), np.zeros(n), info={"map_segments": 1}
        )

    monkeypatch.setattr(O.OrbSlam3Backend, "_run_once", run_once)
    frames = [(i, _shifted(3.0 * min(i, 20))) for i in range(40)]
    params = {
        "trajectory_start": 30,
        "init_margin_frames": 5,
        "calibration_baseline_m": 0.05,
        "retries": retries,
    }
    tr = O.OrbSlam3Backend().run(frames, intrinsics(320, 240), params)
    wide = [0, *range(6, 40)]  # as in the test above: frames 1-5 skipped
    # retry 1 (more features) also gets the wide pair and is also late; then every frame
    assert seen == [wide] * (1 + retries) + [list(range(40))]
    info = tr.info["wide_start"]
    assert info["used"] and "tracked again with every frame" in info["fallback"] and info["fallback_kept"]
    assert info["skipped_frames"] == 0 and (tr.state == "ok").all()
    assert tr.info["runs"]["chosen"] == 1 + retries


@pytest.mark.slow
def test_tracks_a_bending_tip_camera_up_to_sim3() -> None:
    """Known answer: the rendered camera path. 480x360, 25 calibration + 75 bending frames."""
    from evo.core.geometry import umeyama_alignment

    intr = intrinsics(480, 360)
    # θ up to 0.75 rad: the full 1.5 rad sweep, where tracking is not yet reliable, is the
    # benchmark's case (benchmarks/bench_vocab.py, docs/slam-backends.md).
    poses = bending_trajectory(n_calib=25, n_traj=75, A=0.05)
    tr = get_backend("orbslam3").run(sequence(poses, intr), intr, {"trajectory_start": 25})
    assert len(tr) == 100 and "other_map" not in set(tr.state)
    bending = tr.state[25:]
    assert np.mean(bending == "ok") >= 0.8, "".join(s[0] for s in tr.state)
    ok = tr.state == "ok"
    est, ref = tr.T_slam_C[ok, :3, 3], poses[ok, :3, 3]
    R, t, s = umeyama_alignment(est.T, ref.T, with_scale=True)
    rmse = float(np.sqrt(np.mean(np.sum((ref - (s * est @ R.T + t)) ** 2, axis=1))))
    path = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    # Measured: 1.0-1.9 % of the path on a quiet machine with the pacer's overlap (the default on a
    # first attempt), 0.7-0.8 % with every frame waiting (pace_overlap 0), up to 6 % with the cores
    # overloaded; a wrong pose convention gives tens of %.
    assert rmse < 0.10 * path, (rmse, path)
    # Orientation, independent of the world frames: rotation of each frame relative to the first.
    Re, Rt = tr.T_slam_C[ok, :3, :3], poses[ok, :3, :3]
    rel_e = np.einsum("ji,njk->nik", Re[0], Re)
    rel_t = np.einsum("ji,njk->nik", Rt[0], Rt)
    dR = np.einsum("nji,njk->nik", rel_e, rel_t)
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    turned = np.degrees(np.arccos(np.clip((np.trace(rel_t, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert turned.max() > 30  # the camera did rotate
    # Measured: 0.5-2.3 degrees at most (6 runs with the cores busy), over 3 once with them
    # overloaded; a wrong convention or a misplaced reference frame is off by 10 degrees or more.
    assert ang.max() < 5.0, ang.max()
    assert tr.info["timings"]["frames_per_s"] > 0 and tr.keyframe is not None and tr.keyframe.sum() >= 3
    # its exports were forked once local mapping and loop closing had ended
    assert tr.info["timings"]["threads_ended"] == 1.0
    # Fed as ORB-SLAM3's threads allowed (the default): its local mapping and loop closing threads
    # were found and worked while frames waited for them.
    pace = tr.info["pace"]
    assert pace["mode"] == "mapper" and pace["threads"] >= 2 and pace["frames"] == 100
    assert pace["busy_frames"] >= 1 and pace["threads_cpu_s"] > 0
    # a first attempt (no map video): frames also go while the threads work, where the points hold
    assert pace["overlap"] == O.OVERLAP and pace["overlap_fall"] == O.OVERLAP_FALL_WITHOUT_MAP_VIDEO


def _states(track: CameraTrack) -> str:
    """A track's states one letter a frame (n, o, r, l; ``other_map`` as m)."""
    return "".join("m" if s == "other_map" else s[0] for s in track.state)


@pytest.mark.slow
def test_a_camera_lost_for_longer_than_orbslam3_waits_is_relocalised_in_its_map() -> None:
    """25 calibration + 75 bending frames, 4 s of blank frames (tracking lost), then the first 40
    bending frames again: relocalised in the map of the trajectory start, where ORB-SLAM3's own 3 s rule
    (``relocalize_s: null``) has started a new map (or reset its map) by then and cannot track them."""
    intr = intrinsics(320, 240)
    poses = bending_trajectory(n_calib=25, n_traj=75, A=0.05)
    images = [render(T, intr) for T in poses]
    n_back = 40  # ORB-SLAM3 has relocalised after 0-14 of them
    seq = list(enumerate([*images, *[np.full((240, 320), 128, np.uint8)] * 120, *images[25 : 25 + n_back]]))
    backend = get_backend("orbslam3")
    # ORB-SLAM3 resets a map of 10 keyframes or fewer as soon as it loses track (Tracking::Track:
    # LOST at once instead of RECENTLY_LOST), before any relocalisation; the first pass makes 7-13,
    # and 1 of 29 single runs was reset so (this test failed on it once in 15). The kept track is
    # therefore the better of two runs (``runs: 2``, by frames ok in the trajectory start's map).
    tracks = {
        r: backend.run(seq, intr, {"trajectory_start": 25, "relocalize_s": r, "runs": 2 if r else 1})
        for r in (30.0, None)
    }
    back = slice(len(seq) - n_back, None)  # the frames seen again
    kept = tracks[30.0]
    said = _states(kept)  # ORB-SLAM3's draw, to read when an assertion fails
    assert np.mean(kept.state[:100] == "ok") >= 0.8, said
    assert set(kept.state[100:220]) <= {"recently_lost", "lost"}, said
    assert np.mean(kept.state[back] == "ok") >= 0.6, said
    assert not [e for e in kept.info["maps"] if e["frame"] >= 25], kept.info["maps"]  # never gave its map up
    # Relocalised where it was: with the similarity that fits the first pass to the rendered path,
    # the frames seen again are where they were rendered (measured 2-13 mm on the 185 mm path, first
    # pass 3-32 mm; a pose in another world frame would be off by the scene's size).
    ok = kept.state == "ok"
    first, again = ok & (np.arange(len(seq)) < 100), ok & (np.arange(len(seq)) >= len(seq) - n_back)
    truth = np.concatenate([poses[:, :3, 3], np.full((120, 3), np.nan), poses[25 : 25 + n_back, :3, 3]])
    s, R, t = O._umeyama(kept.T_slam_C[first, :3, 3], truth[first])
    err = np.linalg.norm(s * kept.T_slam_C[again, :3, 3] @ R.T + t - truth[again], axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    assert np.sqrt(np.mean(err**2)) < 0.15 * path, (np.sqrt(np.mean(err**2)), path)
    own = tracks[None]
    # ORB-SLAM3 gives its map up: a new map, or a reset of the active one when it holds fewer than
    # 10 keyframes (its Tracking::Track rule; the first pass makes about that many, so either occurs).
    gave_up = [e for e in own.info["maps"] if e["frame"] >= 100 and re.search("new map|Reseting", e["event"])]
    assert gave_up, own.info["maps"]
    assert np.mean(own.state[back] == "ok") < 0.2, _states(own)


@dataclass(frozen=True, eq=False)
class FisheyeIntr(Intr):
    model: str = "equidistant"


def test_fisheye_intrinsics_give_a_kannala_brandt_camera() -> None:
    base = intrinsics(320, 240)
    fish = FisheyeIntr(320, 240, base.K, np.array([0.01, -0.002, 0.0003, -0.00004]))
    text = O.settings_yaml(320, 240, fish.K, fish.dist, O.DEFAULTS, "equidistant")
    assert 'Camera.type: "KannalaBrandt8"' in text and "Camera.k4: -4e-05" in text and "Camera.p1" not in text
    tr = O.OrbSlam3Backend().run([], fish, {})
    assert "Fisheye" in tr.info["log_tail"]  # ORB-SLAM3 reports the camera model it built
    with pytest.raises(ArgumentError, match="5 coefficients for the equidistant model; expected 4"):
        O.OrbSlam3Backend().run([], FisheyeIntr(320, 240, base.K, np.zeros(5)), {})
    with pytest.raises(ArgumentError, match=r"intrinsics\.model: found 'omni'"):
        O.OrbSlam3Backend().run([], FisheyeIntr(320, 240, base.K, np.zeros(4), "omni"), {})


def test_the_clock_slows_while_the_tracker_is_lost() -> None:
    clock = O.LostClock(30.0, 2.0, 30.0)  # lost: a tenth of each step (3 s of ORB-SLAM3 = 30 s of video)
    lost = [False, False, True, True, False, False]
    fed = [clock.stamp(i, was_lost) for i, was_lost in zip([0, 1, 2, 3, 4, 6], lost, strict=True)]
    step = 1 / 30
    want = np.cumsum([0, step, step / 10, step / 10, step, 2 * step]) + 2.0  # frame 6 follows 4: two steps
    np.testing.assert_allclose(fed, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(clock.fed, want - 2.0, rtol=0, atol=1e-12)
    plain = O.LostClock(30.0, 0.0, None)
    assert [plain.stamp(i, True) for i in (0, 1, 5)] == [0.0, 1 / 30, 5 / 30]


def _six_digits(t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Times as ORB-SLAM3's EuRoC export prints them: nanoseconds to 6 significant digits."""
    return np.array([float(f"{x * 1e9:.6g}") for x in t_s]) * 1e-9


def test_exports_are_mapped_back_to_the_frames_fed_at_their_times() -> None:
    clock = O.LostClock(30.0, 0.0, 30.0)
    frames = np.array([0, 1, 2, 3, 4, 5, 6, 7])
    lost = [False, False, True, True, True, False, False, False]  # frames 2-4 fed after a lost frame
    for f, was_lost in zip(frames, lost, strict=True):
        clock.stamp(int(f), was_lost)
    fed = np.asarray(clock.fed)
    # The export holds every frame but 5 (its row is between frames), plus a map video's row (-1 s),
    # at times around 200 s (so the 6 digits leave 1 ms).
    shift = 200.0
    rows = _six_digits(np.concatenate([[-1.0], fed]) + shift)
    rows[6] += (rows[7] - rows[6]) / 2  # frame 5's row moved half-way to frame 6
    T = np.arange(len(rows))
    t, T_out = O.to_frame_clock(rows - shift, T, fed, frames, 30.0)
    np.testing.assert_allclose(t, np.r_[-1.0, np.array([0, 1, 2, 3, 4, 6, 7]) / 30.0], atol=1e-9)
    assert T_out.tolist() == [0, 1, 2, 3, 4, 5, 7, 8]
    # The frames' own clock: the identity on the frames' times.
    plain = O.LostClock(30.0, 0.0, None)
    for f in frames:
        plain.stamp(int(f), True)
    rows = _six_digits(frames / 30.0 + 0.01) - 0.01
    t, _ = O.to_frame_clock(rows, T[:8], np.asarray(plain.fed), frames, 30.0)
    np.testing.assert_allclose(t, frames / 30.0, atol=1e-12)


def test_map_events_open_segments() -> None:
    # Printed at start-up, before any frame: map 0 is the first segment.
    seg, ev = O.map_events(
        "Initialization of Atlas from scratch \nCreation of new map with id: 0\n", 0, 0, False
    )
    assert seg == 0 and [e["segment"] for e in ev] == [0]
    text = (
        "Fail to track local map!\nSYSTEM-> Reseting active map in monocular case\n"
        "LM: Active map reset recieved\n"
    )
    seg, ev = O.map_events(text, 41, seg, True)
    assert seg == 1 and ev == [
        {"frame": 41, "event": "SYSTEM-> Reseting active map in monocular case", "segment": 1}
    ]
    text = "Creation of new map with id: 1\nCreation of new map with last KF id: 12\n"
    seg, ev = O.map_events(text, 90, seg, True)
    assert seg == 2 and len(ev) == 1
    seg, ev = O.map_events("Change to map with id: 0\n", 120, seg, True)  # a merge: recorded only
    assert seg == 2 and ev[0]["event"] == "Change to map with id: 0"
    assert O.map_events("Relocalized!!\n", 130, seg, True) == (2, [])


def test_initial_keyframe_pose_is_recovered_from_the_keyframe_export() -> None:
    """The initialisation's reference frame gets the export's pose, moved into the tracker frame."""
    from scipy.spatial.transform import Rotation

    from softpipe.slam.orbslam3 import OrbSlam3Backend

    rng = np.random.default_rng(4)
    n, fps = 12, 30.0
    frame = np.arange(n, dtype=np.int64)
    truth = np.tile(np.eye(4), (n, 1, 1))
    truth[:, :3, 3] = np.c_[np.linspace(0, 1, n), 0.1 * np.sin(frame), 0.05 * frame]
    truth[:, :3, :3] = Rotation.from_rotvec(0.05 * rng.normal(size=(n, 3))).as_matrix()
    state = np.array(["not_initialized"] * 4 + ["ok"] * (n - 4))
    T = truth.copy()
    T[:4] = np.nan
    segment = np.where(state == "ok", 0, -1)
    kf = np.array([0, 4, 6, 9, 11])
    # the export is the same map in another similarity frame
    s, R, t = 2.5, Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), np.array([1.0, 2.0, 3.0])
    T_kf = truth[kf].copy()
    T_kf[:, :3, 3] = (s * (R @ truth[kf, :3, 3].T)).T + t
    T_kf[:, :3, :3] = R @ truth[kf, :3, :3]
    got = OrbSlam3Backend._initial_keyframe(frame, state, T, segment, segment == 0, 0, kf / fps, T_kf, fps)
    assert got is not None
    j, pose = got
    assert j == 0
    np.testing.assert_allclose(pose, truth[0], atol=1e-9)
    # an export that does not agree with the tracked keyframes (another map) is not used
    T_bad = T_kf.copy()
    T_bad[1:, :3, 3] += rng.normal(scale=5.0, size=(4, 3))
    assert (
        OrbSlam3Backend._initial_keyframe(frame, state, T, segment, segment == 0, 0, kf / fps, T_bad, fps)
        is None
    )


def test_an_export_that_hangs_is_forked_again_and_one_that_crashes_is_given_up(tmp_path: Path) -> None:
    import os
    import signal
    import time

    marker, out = tmp_path / "first_try", tmp_path / "traj.txt"

    def hangs_once(path: str) -> None:
        if not marker.exists():
            marker.write_text("")
            time.sleep(60)  # as a child stuck on a copied mutex
        Path(path).write_text("ok")

    assert O._survives(hangs_once, out, timeout_s=0.5) == 2 and out.read_text() == "ok"
    assert O._survives(lambda path: Path(path).write_text("ok"), out, timeout_s=5.0) == 1

    def crashes(path: str) -> None:
        Path(path).write_text("partial")
        os.kill(os.getpid(), signal.SIGKILL)  # ended by a signal, as by a segmentation fault

    out.unlink()
    assert O._survives(crashes, out, timeout_s=5.0, attempts=2) == 0
    assert not out.exists()  # no partial export left behind


@pytest.mark.slow
def test_a_map_video_is_fed_first_and_the_trial_is_tracked_in_its_map(tmp_path: Path) -> None:
    """The map video's frames come before the trial's on ORB-SLAM3's clock, are not reported, and the
    trial's frames are tracked in the map they built, refined by the export (matched on the trial's
    clock) and accurate up to Sim(3)."""
    from evo.core.geometry import umeyama_alignment

    from softpipe.sim.motion import map_sweep
    from softpipe.sources.video import write_video

    intr = intrinsics(480, 360)
    poses = bending_trajectory(n_calib=25, n_traj=75, A=0.05)
    # A sweep from the trial's straight start: sideways 8 cm, then turning +-15 and +-10 degrees.
    sweep = poses[25] @ map_sweep(160, span_m=0.08, lift_m=0.03, yaw_deg=15.0, pitch_deg=10.0, move_frames=40)
    video = tmp_path / "map.mp4"
    t_ns = np.rint(np.arange(len(sweep)) * 1e9 / 30).astype(np.int64)
    write_video(video, (np.repeat(render(T, intr)[:, :, None], 3, axis=2) for T in sweep), t_ns, crf=12)
    tr = get_backend("orbslam3").run(
        sequence(poses, intr), intr, {"trajectory_start": 25, "map_video": str(video)}
    )
    info = tr.info["map_video"]
    assert info["used"] and info["frames"] == 160 and info["tracked_fraction"] > 0.5, info
    assert tr.frame.tolist() == list(range(100))  # the trial's frames only
    # nothing held back (no calibration move length is given, so no scene depth either)
    assert not tr.info["wide_start"]["used"] and tr.info["wide_start"]["skipped_frames"] == 0
    ok = tr.state == "ok"
    depth = tr.info["tracked_depth"]  # of the tracked points, each ok frame before the trajectory start
    assert depth["frames"] and max(depth["frames"]) < 25 and min(depth["median"]) > 0
    assert np.mean(ok[25:]) >= 0.8, "".join(s[0] for s in tr.state)
    assert tr.info["refine"]["used"], tr.info["refine"]  # export times matched on the trial's clock
    est, ref = tr.T_slam_C[ok, :3, 3], poses[ok, :3, 3]
    R, t, s = umeyama_alignment(est.T, ref.T, with_scale=True)
    rmse = float(np.sqrt(np.mean(np.sum((ref - (s * est @ R.T + t)) ** 2, axis=1))))
    path = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    # Measured: 1.1-2.3 mm on the 185 mm path (4 runs), 20.5 mm in one CI run (ORB-SLAM3 is not
    # deterministic); a wrong pose convention gives tens of % of the path.
    assert rmse < 0.15 * path, (rmse, path)
