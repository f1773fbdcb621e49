"""COLMAP backend: a tiny rendered sequence reconstructed up to Sim(3); model selection; bad input."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from softpipe.errors import ArgumentError, ConfigError  # noqa: E402
from softpipe.slam import get_backend  # noqa: E402
from softpipe.slam.base import CameraTrack  # noqa: E402
from softpipe.slam.colmap import DEFAULTS, ColmapBackend  # noqa: E402

from .test_orbslam3 import bending_trajectory, intrinsics, sequence  # noqa: E402


@pytest.mark.slow
def test_reconstructs_a_tiny_bending_sequence() -> None:
    """Known answer: 20 rendered frames at 320x240 (lateral move, then bending), camera path."""
    from evo.core.geometry import umeyama_alignment

    intr = intrinsics(320, 240)
    poses = bending_trajectory(n_calib=8, n_traj=24, A=0.08)[:20]
    tr = get_backend("colmap").run(
        sequence(poses, intr), intr, {"max_features": 1024, "overlap": 5, "num_threads": 2}
    )
    ok = tr.state == "ok"
    assert ok.mean() >= 0.9, tr.state
    est, ref = tr.T_slam_C[ok, :3, 3], poses[ok, :3, 3]
    R, t, s = umeyama_alignment(est.T, ref.T, with_scale=True)
    rmse = float(np.sqrt(np.mean(np.sum((ref - (s * est @ R.T + t)) ** 2, axis=1))))
    path = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    assert rmse < 0.02 * path, (rmse, path)
    # Orientations, independent of the world frames: each frame's rotation relative to the first.
    # (Through the position fit's R instead, a path that is nearly a line leaves R free to turn
    # about it: 1.1-1.8 degrees in 24 runs, 2.6 once in CI, the same offset on every frame.)
    Re, Rt = tr.T_slam_C[ok, :3, :3], poses[ok, :3, :3]
    rel_e = np.einsum("ji,njk->nik", Re[0], Re)
    rel_t = np.einsum("ji,njk->nik", Rt[0], Rt)
    dR = np.einsum("nji,njk->nik", rel_e, rel_t)
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    turned = np.degrees(np.arccos(np.clip((np.trace(rel_t, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert turned.max() > 30  # the camera did turn (68 degrees)
    # Measured: 0.13-0.42 degrees at most over 12 runs; a wrong convention is tens of degrees off.
    assert ang.max() < 1.5, ang.max()
    assert tr.map_points is not None and len(tr.map_points) > 100
    assert tr.tracked_points[ok].min() > 20
    assert tr.info["kept_model"] in {m["model"] for m in tr.info["maps"]}


def _image(name: str, pose: bool = True) -> SimpleNamespace:
    cfw = SimpleNamespace(matrix=lambda: np.eye(4)[:3])
    return SimpleNamespace(name=name, has_pose=pose, cam_from_world=cfw, num_points3D=30)


def test_model_holding_the_trajectory_start_is_kept() -> None:
    def rec(frames: list[int]) -> SimpleNamespace:
        imgs = {i: _image(f"frame_{f:08d}.png") for i, f in enumerate(frames)}
        return SimpleNamespace(images=imgs, points3D={0: SimpleNamespace(xyz=np.zeros(3))})

    # Model 0 covers the calibration move, model 1 the trajectory from frame 4 on.
    models = {0: rec([0, 1, 2, 3]), 1: rec([4, 5, 6, 8])}
    p = {**DEFAULTS, "trajectory_start": 4, "global_ba": False}
    fake = SimpleNamespace(__version__="test")
    tr = ColmapBackend()._assemble(np.arange(9), models, p, {"map_s": 1.0}, fake)
    assert tr.state.tolist() == ["other_map"] * 4 + ["ok"] * 3 + ["lost", "ok"]
    assert tr.map_id.tolist() == [0, 0, 0, 0, 1, 1, 1, -1, 1]
    assert np.isnan(tr.T_slam_C[:4]).all() and np.allclose(tr.T_slam_C[4], np.eye(4))


@pytest.mark.parametrize(
    ("params", "error", "match"),
    [
        ({"bogus": 1}, ConfigError, r"unknown parameter\(s\) \['bogus'\]"),
        ({"overlap": 0}, ArgumentError, r"overlap: found 0; expected an integer >= 1"),
        ({"stride": 0}, ArgumentError, r"stride: found 0; expected an integer >= 1"),
        ({"min_tri_angle": 0}, ArgumentError, r"min_tri_angle: found 0; expected degrees in \(0, 90\)"),
        (
            {"vocab_tree": "/nonexistent/tree.bin"},
            ArgumentError,
            "expected a local COLMAP vocabulary-tree file",
        ),
    ],
)
def test_bad_params(params: dict[str, object], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        ColmapBackend().run([], intrinsics(320, 240), params)


def test_stride_reconstructs_every_other_frame_and_interpolates_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from .test_orbslam3 import _screw

    seen: list[list[int]] = []

    def reconstruct(self: object, frames: object, *args: object) -> CameraTrack:
        idx = [i for i, _ in frames]  # type: ignore[attr-defined]
        seen.append(idx)
        n = len(idx)
        f = np.array(idx)
        return CameraTrack(
            "colmap", f, _screw(f), np.full(n, "ok"), np.full(n, 40), np.zeros(n), info={"k": 1}
        )

    monkeypatch.setattr(ColmapBackend, "_reconstruct", reconstruct)
    frames = [(i, np.zeros((240, 320), np.uint8)) for i in range(7)]
    tr = ColmapBackend().run(frames, intrinsics(320, 240), {"stride": 2, "trajectory_start": 1})
    assert seen == [[1, 3, 5]]
    assert tr.backend == "colmap" and len(tr) == 7
    assert tr.state.tolist() == ["not_initialized"] + ["ok"] * 5 + ["lost"]
    assert np.allclose(tr.T_slam_C[1:6], _screw(np.arange(1, 6)), atol=1e-12)
    assert tr.info["k"] == 1 and tr.info["stride"]["frames_interpolated"] == 2


def test_too_few_frames(tmp_path: Path) -> None:
    with pytest.raises(ArgumentError, match=r"1 frame\(s\) given; expected at least 2"):
        ColmapBackend().run([(0, np.zeros((240, 320), np.uint8))], intrinsics(320, 240), {})


def test_too_many_distortion_terms() -> None:
    intr = intrinsics(320, 240)
    bad = type(intr)(intr.width, intr.height, intr.K, np.r_[np.zeros(8), 0.1, 0, 0, 0])
    with pytest.raises(ArgumentError, match="COLMAP takes at most 8"):
        ColmapBackend().run([], bad, {})


def test_fisheye_camera_is_accepted_and_featureless_frames_are_lost() -> None:
    from .test_orbslam3 import FisheyeIntr

    base = intrinsics(64, 48)
    fish = FisheyeIntr(64, 48, base.K, np.array([0.01, 0.0, 0.0, 0.0]))
    frames = [(i, np.full((48, 64), 128, np.uint8)) for i in range(3)]
    tr = ColmapBackend().run(frames, fish, {"global_ba": False})
    assert tr.state.tolist() == ["lost"] * 3 and tr.info["kept_model"] == -1
    assert tr.info["camera_model"] == "OPENCV_FISHEYE"


@pytest.mark.parametrize(("given", "angle"), [({}, 1.5), ({"min_tri_angle": 0.5}, 0.5)])
def test_the_triangulation_angles_reach_the_mapper(
    monkeypatch: pytest.MonkeyPatch, given: dict[str, float], angle: float
) -> None:
    seen = {}

    def mapping(db: object, images: object, out: object, options: object) -> dict[int, object]:
        seen["min_angle"] = options.triangulation.min_angle  # type: ignore[attr-defined]
        seen["filter"] = options.mapper.filter_min_tri_angle  # type: ignore[attr-defined]
        seen["init"] = options.mapper.init_min_tri_angle  # type: ignore[attr-defined]
        return {}

    monkeypatch.setattr(pycolmap, "incremental_mapping", mapping)
    frames = [(i, np.full((48, 64), 128, np.uint8)) for i in range(3)]
    tr = ColmapBackend().run(frames, intrinsics(64, 48), {"global_ba": False, **given})
    assert tr.state.tolist() == ["lost"] * 3
    assert seen == {"min_angle": angle, "filter": angle, "init": DEFAULTS["init_min_tri_angle"]}
