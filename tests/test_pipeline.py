"""The pipeline end to end on a tiny simulated trial: ingest -> estimate -> evaluate -> report."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from softpipe.errors import SlamError
from softpipe.geometry import transform_from_pose7
from softpipe.sources.tables import write_json
from softpipe.stages.batch import run_stage_batch
from softpipe.stages.estimate import EstimateResult

POSE = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]


@pytest.fixture(scope="module")
def tiny_raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A constant-curvature single-segment trial, 30 calibration + 60 trajectory frames, 640x360."""
    from softpipe.sim import presets
    from softpipe.sim.motion import Motion, SegmentMotion, trajectory
    from softpipe.stages.simulate import write_trial

    (plan,) = presets.demo(seed=3)
    motion = Motion(
        (SegmentMotion(trajectory("traj2"), 0.11, elongation=0.05),), n_t=60, calib_frames=30, baseline_m=0.05
    )
    plan = dataclasses.replace(
        plan, name="tiny", motion=motion, deformation="pcc", write_bag=False, dropped_frames=0
    )
    root = tmp_path_factory.mktemp("raw")
    write_trial(plan, root)
    return root


def _quiet(msg: str) -> None:
    pass


def _path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _scripted_orbslam3(
    runs: list[np.ndarray], calls: list[dict[str, object]], info: dict | None = None
) -> object:
    """An ORB-SLAM3 stand-in for the estimate stage's ``_run_backend``: call i returns ``runs[i]`` as the
    camera poses in the SLAM frame (every frame ok, 100 points, map 0, ``info``) and records its
    backend params in ``calls``."""
    from softpipe.slam.base import CameraTrack

    def run(backend: str, video: object, intr: object, params: dict, **kw: object) -> CameraTrack:
        calls.append(dict(params))
        T = runs[len(calls) - 1]
        n = len(T)
        ok, points, maps = np.full(n, "ok"), np.full(n, 100), np.zeros(n, int)
        return CameraTrack("orbslam3", np.arange(n), T, ok, points, maps, info=dict(info or {}))

    return run


def _replayed_truth(tiny_raw: Path, tmp_path: Path, s: float) -> tuple[Path, Path]:
    """Ingest the tiny trial; write its truth camera poses, moved by a similarity of scale ``s``, as
    a TUM file on the camera clock. Returns (interim folder, TUM file)."""
    from scipy.spatial.transform import Rotation

    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    frames = pd.read_parquet(interim / "frames.parquet")
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_S0_C = transform_from_pose7(truth[POSE].to_numpy())
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t = rng.normal(size=3)
    T_slam = T_S0_C.copy()
    T_slam[:, :3, :3] = R @ T_S0_C[:, :3, :3]
    T_slam[:, :3, 3] = s * (T_S0_C[:, :3, 3] @ R.T) + t
    t_cam = frames.sort_values("frame")["t_camera_ns"].to_numpy()
    tum = tmp_path / "tip.tum"
    write_tum(tum, Trajectory(t_cam[truth["frame"].to_numpy()], T_slam))
    return interim, tum


def test_replayed_truth_recovers_the_configuration(tiny_raw: Path, tmp_path: Path) -> None:
    """Truth camera poses, moved into an arbitrary similarity frame, are projected back exactly."""
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.evaluate import EvaluateParams, run_evaluate

    s = 7.3
    interim, tum = _replayed_truth(tiny_raw, tmp_path, s)
    processed = tmp_path / "processed"
    res = run_estimate(interim, EstimateParams(backend="replay", replay={"tip": str(tum)}), processed)
    info = res.cameras["tip"]
    assert info["tracked_fraction"] == 1.0
    assert info["scale_source"] == "calibration"
    assert info["scale"] == pytest.approx(1 / s, rel=0.02)
    # lambda_R auto: 1.0 x sqrt(0.11 m / 1 m) for the one 0.11 m segment
    projection = json.loads((processed / "estimate.json").read_text())["projection"]
    assert projection["lambda_R"] == [pytest.approx(0.11**0.5, rel=1e-12)]

    shape = pd.read_parquet(processed / "shape.parquet").sort_values("frame")
    q_true = pd.read_parquet(tiny_raw / "tiny" / "truth" / "q.parquet").sort_values("frame")
    merged = shape.merge(q_true, on=["frame", "segment"], suffixes=("", "_true"))
    assert len(merged) == 60, (sorted(set(range(30, 90)) - set(merged.frame)), len(shape), shape.frame.min())
    # a 2 % scale error becomes a small elongation error; bending is scale-free in rotation
    assert np.abs(merged["dx"] - merged["dx_true"]).max() < 1e-3
    assert np.abs(merged["dy"] - merged["dy_true"]).max() < 1e-3
    assert np.abs(merged["dl"] - merged["dl_true"]).max() < 0.03 * 0.11

    report = tmp_path / "report"
    run_evaluate(processed, interim, EvaluateParams(), report)
    m = json.loads((report / "metrics.json").read_text())["cameras"]["tip"]
    gt_valid = pd.read_parquet(interim / "groundtruth.parquet").query("frame >= 30")["valid"]
    assert m["frames_evaluated"] == int(gt_valid.sum()) >= 45  # occlusion gaps invalidate a few
    assert m["projected"]["e_theta_z_rad"] < 0.01
    # independent recomputation of e_t from the written series
    series = pd.read_parquet(report / "series.parquet")
    gt = series[(series.kind == "groundtruth")].sort_values("frame")
    pj = series[(series.kind == "projected")].sort_values("frame")
    both = gt.merge(pj, on="frame", suffixes=("_g", "_p"))
    both = both[both.valid_g & both.valid_p]
    d = both[["tx_g", "ty_g", "tz_g"]].to_numpy() - both[["tx_p", "ty_p", "tz_p"]].to_numpy()
    e_t = (
        100 * np.sqrt(np.mean(np.sum(d**2, axis=1))) / _path_length(both[["tx_g", "ty_g", "tz_g"]].to_numpy())
    )
    assert m["projected"]["e_t_percent"] == pytest.approx(e_t, rel=1e-9)


@pytest.mark.parametrize(("depth_m", "warned"), [(0.14, False), (0.05, True), (0.4, True)])
def test_a_calibration_scale_far_from_the_scene_depth_is_warned_about(
    tiny_raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, depth_m: float, warned: bool
) -> None:
    """The replayed map has 1 / 7.3 = 0.137 m per unit; the backend says how far the scene was."""
    from softpipe.stages import estimate

    real = estimate._run_backend

    def with_depth(*args: object, **kw: object) -> object:
        track = real(*args, **kw)  # type: ignore[arg-type]
        return dataclasses.replace(track, info={**track.info, "wide_start": {"scene_depth_m": depth_m}})

    monkeypatch.setattr(estimate, "_run_backend", with_depth)
    interim, tum = _replayed_truth(tiny_raw, tmp_path, 7.3)
    params = estimate.EstimateParams(backend="replay", replay={"tip": str(tum)})
    res = estimate.run_estimate(interim, params, tmp_path / "processed")
    info = res.cameras["tip"]
    assert info["scale_source"] == "calibration"
    ratio = info["scale"] / depth_m
    assert info["scale_diagnostics"]["scale_to_depth"] == pytest.approx(ratio, rel=1e-12)
    hits = [w for w in res.warnings if "times the scene depth" in w]
    assert bool(hits) == warned, (ratio, res.warnings)
    if warned:
        assert f"{ratio:.2g} times the scene depth its image motion shows ({depth_m:.2g} m" in hits[0]


@pytest.mark.parametrize(("retry_scale", "kept"), [(7.3, "retry"), (0.5, "first"), (None, None)])
def test_a_map_scaled_far_from_the_scene_depth_is_tracked_again(
    tiny_raw: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    retry_scale: float | None,
    kept: str | None,
) -> None:
    """ORB-SLAM3 stand-in: the true poses in a map of 1 unit per metre (calibration scale 1 m per
    unit, 7 times the 0.14 m the move's image motion showed), then in a map of 7.3 (0.137 m per
    unit, ratio 0.98) or of 0.5 (2 m per unit, ratio 14): the run nearer the scene depth is kept.
    ``None``: scale_retry off, one run."""
    from scipy.spatial.transform import Rotation

    import softpipe.stages.estimate as E
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_true = transform_from_pose7(truth[POSE].to_numpy())
    R = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()

    def in_map(s: float) -> np.ndarray:
        T = T_true.copy()
        T[:, :3, :3] = R @ T_true[:, :3, :3]
        T[:, :3, 3] = s * (T_true[:, :3, 3] @ R.T) + [0.2, -0.1, 0.5]
        return T

    runs = [in_map(1.0), in_map(retry_scale or 1.0)]
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(
        E, "_run_backend", _scripted_orbslam3(runs, calls, {"wide_start": {"scene_depth_m": 0.14}})
    )
    params = E.EstimateParams(backend="orbslam3", bridge_lost=False, scale_retry=retry_scale is not None)
    res = E.run_estimate(interim, params, tmp_path / "processed")
    info = res.cameras["tip"]
    if retry_scale is None:
        assert len(calls) == 1 and "kinematic_retry" not in info
        assert info["scale_diagnostics"]["scale_to_depth"] == pytest.approx(1 / 0.14, rel=1e-3)
        return
    retry = info["kinematic_retry"]
    assert len(calls) == 2 and calls[1]["n_features"] == 1250
    assert retry["reasons"] == ["scale_to_depth"] and retry["kept"] == kept
    assert retry["scale_to_depth"] == pytest.approx(1 / 0.14, rel=1e-3)
    assert retry["scale_to_depth_retry"] == pytest.approx(1 / (retry_scale * 0.14), rel=1e-3)
    kept_scale = retry_scale if kept == "retry" else 1.0
    assert info["scale"] == pytest.approx(1 / kept_scale, rel=1e-3)
    slam = pd.read_parquet(tmp_path / "processed" / "slam.parquet")
    assert np.allclose(slam[["slam_tx", "slam_ty", "slam_tz"]].to_numpy(), runs[kept == "retry"][:, :3, 3])
    warned = [w for w in res.warnings if "tracked again with 1250 features" in w]
    assert len(warned) == 1
    assert (
        "calibration scale was 7.1 times what the scene depth of its move shows (scale_to_depth" in warned[0]
    )
    assert f"kept the {'retry' if kept == 'retry' else 'first run'}" in warned[0]


@pytest.mark.parametrize(
    ("map_video", "shrink", "check", "units", "source"),
    [
        (True, 1.5, 1.25, 0.14, "kinematics"),
        (True, 1.1, 1.25, 0.14, "calibration"),
        (True, 1.5, 1.25, 0.14 / 1.5, "calibration"),  # the scene depth sides with the calibration
        (True, 1.5, 1.25, None, "calibration"),  # no depth to arbitrate
        (False, 1.5, 1.25, 0.14, "calibration"),
        (True, 1.5, None, 0.14, "calibration"),
    ],
)
def test_with_a_map_video_a_calibration_scale_far_from_the_kinematic_one_gives_way_to_it(
    tiny_raw: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    map_video: bool,
    shrink: float,
    check: float | None,
    units: float | None,
    source: str,
) -> None:
    """ORB-SLAM3 stand-in: the true poses (1 SLAM unit = 1 m, so the kinematic scale is 1), except
    that the calibration move's SLAM length is ``shrink`` times too short, so its scale is ``shrink``
    m per unit; the move's image motion shows a scene 0.14 m away and its tracked points lie
    ``units`` away in SLAM units. With a map video, a ratio beyond ``map_video_scale_check`` and the
    kinematic scale putting those points nearer the scene depth, the kinematic scale is used, with
    a warning; otherwise (within the check, the depth siding with the calibration or not measured,
    no map video, the check off) the calibration's."""
    import softpipe.stages.estimate as E
    from softpipe.slam.base import CameraTrack
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_true = transform_from_pose7(truth[POSE].to_numpy())
    end = 29  # the calibration move's last frame (30 calibration frames)
    T_slam = T_true.copy()
    T_slam[:end, :3, 3] = T_true[end, :3, 3] + (T_true[:end, :3, 3] - T_true[end, :3, 3]) / shrink

    def fake_backend(backend: str, video: object, intr: object, params: dict, **kw: object) -> CameraTrack:
        n = len(T_slam)
        info: dict[str, object] = {
            "map_video": {"used": map_video, "map_segments": 1, "last_state": "ok", "tracked_fraction": 1.0}
        }
        if units is not None:
            info["wide_start"] = {"scene_depth_m": 0.14}
            info["tracked_depth"] = {"frames": list(range(30)), "median": [units] * 30}
        state = np.full(n, "ok", dtype="<U16")
        return CameraTrack(
            "orbslam3", np.arange(n), T_slam.copy(), state, np.full(n, 100), np.zeros(n, int), info=info
        )

    monkeypatch.setattr(E, "_run_backend", fake_backend)
    params = E.EstimateParams(
        backend="orbslam3", bridge_lost=False, map_video_scale_check=check, scale_retry=False
    )
    res = E.run_estimate(interim, params, tmp_path / "processed")
    info = res.cameras["tip"]
    assert info["scale_source"] == source
    diag = info["scale_diagnostics"]
    warned = [w for w in res.warnings if "the kinematic scale is used" in w]
    if source == "kinematics":
        assert info["scale"] == pytest.approx(1.0, rel=0.02)
        assert diag["calibration"]["method"] == "baseline"
        assert diag["calibration"]["calibration_to_kinematic"] == pytest.approx(shrink, rel=0.02)
        assert diag["calibration"]["kinematic_scale_to_map_depth"] == pytest.approx(1.0, rel=0.02)
        assert len(warned) == 1 and f"{shrink:.2f} times the kinematic scale" in warned[0]
        return
    assert info["scale"] == pytest.approx(shrink, rel=1e-3) and not warned
    checked = map_video and check is not None
    assert ("calibration_to_kinematic" in diag) == checked
    if checked:
        assert diag["calibration_to_kinematic"] == pytest.approx(shrink, rel=0.02)
        assert ("kinematic_scale_to_map_depth" in diag) == (units is not None)


@pytest.mark.parametrize(
    ("map_video", "units", "retry_units", "kept", "late"),
    [
        (True, 0.7, 0.14, "retry", False),
        (True, 0.7, 1.4, "first", False),
        (True, 0.7, 0.14, "retry", True),
        (True, 0.14, None, None, False),
        (False, 0.7, None, None, False),
    ],
)
def test_a_calibration_scale_that_misplaces_the_map_video_map_is_tracked_again(
    tiny_raw: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    map_video: bool,
    units: float,
    retry_units: float | None,
    kept: str | None,
    late: bool,
) -> None:
    """ORB-SLAM3 stand-in: the true poses in a map of 1 unit per metre (calibration scale 1 m per
    unit), the move's image motion showing a scene 0.14 m away, and the map points tracked during
    the move ``units`` away (SLAM units): 0.7 puts them 5 times as far as the scene, as a move whose
    SLAM length disagrees with its map. With a map video (no first-map unit to compare with) that
    sends the camera to a retry, kept when its points lie nearer the scene depth; without one the
    first-map check decides (ratio 1 / 0.14 here would; scale_retry is off to see only the new one).
    ``late``: the retry tracks the move only from frame 10, so it takes the kinematic scale, and is
    compared on where that scale puts the map's points."""
    import softpipe.stages.estimate as E
    from softpipe.slam.base import CameraTrack
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_true = transform_from_pose7(truth[POSE].to_numpy())
    calls: list[dict[str, object]] = []
    depths = [units, retry_units]

    def fake_backend(backend: str, video: object, intr: object, params: dict, **kw: object) -> CameraTrack:
        calls.append(dict(params))
        n = len(T_true)
        before = [int(f) for f in range(n) if f < 30]
        state = np.full(n, "ok", dtype="<U16")
        if late and len(calls) == 2:
            state[:10] = "not_initialized"
        T = T_true.copy()
        T[state != "ok"] = np.nan
        info = {
            "wide_start": {"scene_depth_m": 0.14},
            "map_video": {"used": map_video, "map_segments": 1, "last_state": "ok", "tracked_fraction": 1.0},
            "tracked_depth": {"frames": before, "median": [depths[len(calls) - 1]] * len(before)},
        }
        return CameraTrack("orbslam3", np.arange(n), T, state, np.full(n, 100), np.zeros(n, int), info=info)

    monkeypatch.setattr(E, "_run_backend", fake_backend)
    params = E.EstimateParams(backend="orbslam3", bridge_lost=False, scale_retry=map_video)
    res = E.run_estimate(interim, params, tmp_path / "processed")
    info = res.cameras["tip"]
    diag = info["scale_diagnostics"]
    assert diag["map_depth_units"] == pytest.approx(units if kept != "retry" else retry_units)
    assert diag["scale_to_map_depth"] == pytest.approx(info["scale"] * diag["map_depth_units"] / 0.14)
    assert ("scale_to_depth" in diag) == (not map_video)  # a map video's map has no first unit
    if retry_units is None:
        assert len(calls) == 1 and "kinematic_retry" not in info
        suspect = [w for w in res.warnings if "puts the map points" in w]
        assert bool(suspect) == (map_video and units != 0.14), res.warnings
        return
    retry = info["kinematic_retry"]
    assert len(calls) == 2 and retry["reasons"] == ["scale_to_depth"] and retry["kept"] == kept
    assert retry["scale_check"] == "scale_to_map_depth"
    assert retry["scale_to_depth"] == pytest.approx(5.0, rel=1e-3)
    # the kinematic scale of the true poses is 1 m per unit too, up to the fit
    assert retry["scale_to_depth_retry"] == pytest.approx(retry_units / 0.14, rel=0.02 if late else 1e-3)
    assert info["scale_source"] == ("kinematics" if late and kept == "retry" else "calibration")
    warned = [w for w in res.warnings if "tracked again with 1250 features" in w]
    assert len(warned) == 1 and "was 5 times what the scene depth of its move shows" in warned[0]


@pytest.mark.parametrize(
    ("bridge", "kinematic", "fuse"),
    [(True, True, True), (True, True, False), (True, False, False), (False, True, True)],
)
def test_frames_missing_from_slam_are_bridged_by_rotation_odometry(
    tiny_raw: Path, tmp_path: Path, bridge: bool, kinematic: bool, fuse: bool
) -> None:
    """A trajectory file with 20 frames cut out: rotation odometry on the video fills them, its
    frame pairs fitted again on the baselines of the PCC fit (``bridge_kinematic``) or not, the gap
    weighed against all the anchors (``bridge_fuse``) or chained from its ends."""
    from softpipe.geometry import matrix_from_quat_wxyz, rotation_angle
    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    frames = pd.read_parquet(interim / "frames.parquet").sort_values("frame")
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_S0_C = transform_from_pose7(truth[POSE].to_numpy())
    gap = (truth["frame"] >= 50) & (truth["frame"] < 70)
    keep = ~gap.to_numpy()
    tum = tmp_path / "tip.tum"
    t_cam = frames["t_camera_ns"].to_numpy()[truth["frame"].to_numpy()]
    write_tum(tum, Trajectory(t_cam[keep], T_S0_C[keep]))
    processed = tmp_path / "processed"
    params = EstimateParams(
        backend="replay",
        replay={"tip": str(tum)},
        bridge_lost=bridge,
        bridge_kinematic=kinematic,
        bridge_fuse=fuse,
    )
    res = run_estimate(interim, params, processed)
    info = res.cameras["tip"]
    assert info["tracked_fraction"] == pytest.approx(40 / 60)
    shape = pd.read_parquet(processed / "shape.parquet").set_index("frame")
    slam = pd.read_parquet(processed / "slam.parquet").set_index("frame")
    cut = list(range(50, 70))
    if not bridge:
        assert info["bridged_fraction"] == 0.0 and not slam["bridged"].any()
        assert shape.loc[cut, "dx"].isna().all()
        return
    assert info["bridged_fraction"] == pytest.approx(20 / 60) and info["covered_fraction"] == 1.0
    assert info["rotation_odometry"]["pairs_measured"] == info["rotation_odometry"]["pairs"] == 59
    assert slam.loc[cut, "bridged"].all() and not slam.drop(index=cut)["bridged"].any()
    assert slam.loc[cut, "s0_qw"].isna().all()  # SLAM's own columns stay empty there
    R_b = matrix_from_quat_wxyz(
        slam.loc[cut, ["bridged_qw", "bridged_qx", "bridged_qy", "bridged_qz"]].to_numpy()
    )
    R_t = T_S0_C[gap.to_numpy(), :3, :3]
    err = rotation_angle(np.einsum("nji,njk->nik", R_b, R_t))
    assert err.max() < 0.01
    # The replayed "SLAM" poses are the truth here, exact anchors: chained from the gap's ends the
    # refitted odometry is 1.6 mrad off on average (2.5 without the refit); weighed against every
    # anchor as SLAM poses are (bridge_fuse, 10 mrad each), it follows the odometry more: 3.8 mrad.
    assert err.mean() < (0.005 if fuse else 0.002 if kinematic else 0.003)
    odo = info["rotation_odometry"]
    timings = json.loads((processed / "estimate.json").read_text())["timings_s"]
    if kinematic:
        assert odo["pairs_refined_on_baselines"] > 0 and "bridge_kinematic_s" in timings
    else:
        assert "pairs_refined_on_baselines" not in odo and "bridge_kinematic_s" not in timings
    q_true = pd.read_parquet(tiny_raw / "tiny" / "truth" / "q.parquet").set_index("frame")
    # The bending is recovered from the rotation alone; the elongation is not measured there (0).
    assert np.abs(shape.loc[cut, "dx"] - q_true.loc[cut, "dx"]).max() < 5e-4
    assert np.abs(shape.loc[cut, "dy"] - q_true.loc[cut, "dy"]).max() < 5e-4
    assert (shape.loc[cut, "dl"] == 0.0).all()


def test_pose_jumps_are_told_from_spikes_fast_motion_and_gaps() -> None:
    """A wandering track with 2 mm of noise, steps of about 5 cm a frame: a shift of 1.5 (30 steps)
    that stays, one that returns 50 frames later, and one spread over three frames are found at the
    largest step; one- and two-frame spikes of the same size, a start from rest, a reversal and a
    gap are not."""
    from softpipe.stages.estimate import JUMP_SKIP, _pose_jumps

    rng = np.random.default_rng(0)
    n = 300
    t = np.arange(n)
    wander = 0.5 * np.stack([np.sin(t / 20.0), np.cos(t / 13.0), 0.3 * np.sin(t / 7.0)], axis=1)
    wander += rng.normal(0.0, 0.002, wander.shape)

    def found(p: np.ndarray, posed: np.ndarray | None = None) -> tuple[list[int], list[int]]:
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, 3] = p
        off, jumps = _pose_jumps(T, np.ones(n, dtype=bool) if posed is None else posed, 10)
        return [j["after_frame"] for j in jumps], list(np.flatnonzero(off))

    stays = wander.copy()
    stays[150:, 0] += 1.5
    assert found(stays) == ([149], list(range(150 - JUMP_SKIP, n)))
    back = wander.copy()
    back[150:200, 0] += 1.5
    assert found(back) == ([149, 199], list(range(150 - JUMP_SKIP, 200 + JUMP_SKIP)))
    spread = wander.copy()
    spread[150:153, 0] += [0.3, 0.6, 1.4]
    spread[153:, 0] += 1.5
    assert found(spread)[0] == [151]  # its largest step, 0.8 of the 1.5
    for frames in ([150], [150, 151]):
        spike = wander.copy()
        spike[frames, 0] += 1.5
        assert found(spike) == ([], [])
    still = rng.normal(0.0, 0.0005, (n, 3))
    start = still.copy()
    start[100:, 0] += 0.01 * (t[100:] - 100)
    reverse = still.copy()
    reverse[:, 0] += 0.02 * np.where(t < 150, t, 300 - t)
    assert found(start) == found(reverse) == ([], [])
    gap = np.ones(n, dtype=bool)
    gap[140:160] = False
    shifted = wander.copy()
    shifted[160:, 0] += 1.5  # after a gap: not seen
    assert found(shifted, gap) == ([], [])


def _jumped_truth(
    tiny_raw: Path, tmp_path: Path, angle_deg: float, shift_m: list[float], noise_m: float, **params: object
) -> tuple[EstimateResult, Path, pd.Series]:
    """Estimate the tiny trial from its truth camera poses (``noise_m`` of noise on the positions)
    moved by a rigid ``angle_deg`` / ``shift_m`` from frame 66 on (ORB-SLAM3 re-placing a camera it
    keeps tracking), replayed with estimate ``params``. Returns (the stage's result, the processed
    folder, the bending error per projected frame, indexed by frame)."""
    from scipy.spatial.transform import Rotation

    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    frames = pd.read_parquet(interim / "frames.parquet").sort_values("frame")
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T = transform_from_pose7(truth[POSE].to_numpy())
    if noise_m:
        T[:, :3, 3] += np.random.default_rng(2).normal(0.0, noise_m, (len(T), 3))
    after = truth["frame"].to_numpy() >= 66
    shift = np.eye(4)
    shift[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * np.array([0.6, 0.8, 0.0])).as_matrix()
    shift[:3, 3] = shift_m
    T[after] = shift @ T[after]
    tum = tmp_path / "tip.tum"
    write_tum(tum, Trajectory(frames["t_camera_ns"].to_numpy()[truth["frame"].to_numpy()], T))
    processed = tmp_path / "processed"
    estimate = EstimateParams(backend="replay", replay={"tip": str(tum)}, **params)
    res = run_estimate(interim, estimate, processed)
    shape = pd.read_parquet(processed / "shape.parquet").set_index("frame")
    q = pd.read_parquet(tiny_raw / "tiny" / "truth" / "q.parquet").set_index("frame").loc[shape.index]
    return res, processed, np.hypot(shape["dx"] - q["dx"], shape["dy"] - q["dy"])


@pytest.mark.parametrize("reject", [True, False])
def test_a_pose_jump_that_stays_is_bridged(tiny_raw: Path, tmp_path: Path, reject: bool) -> None:
    """Truth poses moved by 5 cm and 5 degrees from frame 66 on (ORB-SLAM3 re-placing a camera it
    keeps tracking): the frames from just before the jump on are bridged by the rotation odometry
    and the bending there follows the truth; used as tracked, the bending is off by the 5 degrees."""
    from softpipe.stages.estimate import JUMP_SKIP

    shift = [0.03, -0.04, 0.0]
    res, processed, bend = _jumped_truth(tiny_raw, tmp_path, 5.0, shift, 0.0, reject_jumps=reject)
    info = res.cameras["tip"]
    late = bend.index >= 66
    assert bend[~late].max() < 1e-3
    if not reject:
        assert info["jumps"] == [] and info["frames_off_after_jump"] == 0
        assert bend[late].mean() > 2e-3
        return
    (jump,) = info["jumps"]
    assert (jump["after_frame"], jump["before_frame"]) == (65, 66)
    assert jump["size_m"] == pytest.approx(0.05, rel=0.2)  # the shift, give or take the motion
    slam = pd.read_parquet(processed / "slam.parquet").set_index("frame")
    off = slam.index[slam["bridged"]]
    assert list(off) == list(range(66 - JUMP_SKIP, int(slam.index.max()) + 1))
    assert info["frames_off_after_jump"] == len(off)
    assert slam.loc[70, "s0_qw"] == slam.loc[70, "s0_qw"]  # SLAM's own pose is still written there
    assert bend[late].max() < 1e-3
    assert info["jump_check"]["kept"] == "bridged"  # the track after it is 5 cm from the kinematics
    assert info["jump_check"]["off_from_fit_m"] == pytest.approx(0.05, rel=0.3)
    said = f"SLAM's pose jumps by {jump['size_m'] * 1000:.0f} mm after frame 65"
    assert any(said in w and f"{len(off)} frame(s) at and after it taken as lost" in w for w in res.warnings)


def test_fit_jumps_are_told_from_drift_spikes_and_numerical_noise() -> None:
    """A residual from the PCC fit with 1 mm of noise (steps of 2 mm): a shift of 6 cm that stays, and one
    that returns 40 frames later, are found; a steady drift of the same 6 cm over 60 frames, one- and
    two-frame spikes of it and a 1e-8 m shift of a residual at numerical zero are not."""
    from softpipe.stages.estimate import FIT_JUMP_SKIP, FIT_JUMP_STEPS, EstimateParams, _fit_jumps

    assert EstimateParams().fit_jump_steps == FIT_JUMP_STEPS  # the stage's default is the documented one
    rng = np.random.default_rng(1)
    n = 240
    noise = rng.normal(0.0, 0.001, (n, 3))  # steps of about 2 mm (median)
    used = np.ones(n, dtype=bool)

    def found(r: np.ndarray) -> tuple[list[int], list[int]]:
        off, jumps = _fit_jumps(r, used, 5, FIT_JUMP_STEPS)
        return [j["after_frame"] for j in jumps], list(np.flatnonzero(off))

    stays = noise.copy()
    stays[120:] += [0.0, 0.036, -0.048]
    assert found(stays) == ([119], list(range(120 - FIT_JUMP_SKIP, n)))
    (jump,) = _fit_jumps(stays, used, 5, FIT_JUMP_STEPS)[1]
    assert jump["size"] == pytest.approx(0.06, rel=0.1)
    back = noise.copy()
    back[120:160] += [0.0, 0.036, -0.048]
    assert found(back) == ([119, 159], list(range(120 - FIT_JUMP_SKIP, 160 + FIT_JUMP_SKIP)))
    drift = noise.copy()
    drift[:, 1] += 0.06 * np.clip((np.arange(n) - 100) / 60.0, 0.0, 1.0)
    assert found(drift) == ([], [])
    for frames in ([120], [120, 121]):
        spike = noise.copy()
        spike[frames] += [0.0, 0.036, -0.048]
        assert found(spike) == ([], [])
    exact = np.zeros((n, 3))
    exact[120:, 0] = 1e-8
    assert found(exact) == ([], [])


@pytest.mark.parametrize("steps", [20.0, 0.0])
def test_a_jump_hidden_by_the_motion_is_seen_in_the_fit(tiny_raw: Path, tmp_path: Path, steps: float) -> None:
    """Truth poses with 0.1 mm of noise, moved by 10 mm and 3 degrees from frame 66 on: about 8 of the
    camera's steps, too few for the track's own jump test, but far off the PCC fit. Found there
    (fit_jump_steps) and bridged, the bending after it follows the truth; with fit_jump_steps 0 it
    is used as tracked."""
    from softpipe.stages.estimate import FIT_JUMP_SKIP

    shift = [0.006, -0.008, 0.0]
    res, processed, bend = _jumped_truth(tiny_raw, tmp_path, 3.0, shift, 1e-4, fit_jump_steps=steps)
    info = res.cameras["tip"]
    late = bend.index >= 66 + FIT_JUMP_SKIP
    if not steps:
        assert info["jumps"] == [] and info["frames_off_after_jump"] == 0  # the track's test misses it
        assert bend[late].mean() > 1e-3
        return
    (jump,) = info["jumps"]
    assert (jump["after_frame"], jump["before_frame"], jump["seen_in"]) == (65, 66, "fit")
    assert jump["size_m"] == pytest.approx(0.01, rel=0.4) and jump["steps"] > 20.0
    slam = pd.read_parquet(processed / "slam.parquet").set_index("frame")
    assert list(slam.index[slam["bridged"]]) == list(range(66 - FIT_JUMP_SKIP, int(slam.index.max()) + 1))
    assert info["jump_check"]["kept"] == "bridged"
    assert bend[late].max() < 1e-3
    assert any("a jump its own motion hides" in w and "taken as lost" in w for w in res.warnings)


def test_a_jump_that_corrects_a_drift_keeps_the_track_after_it(tiny_raw: Path, tmp_path: Path) -> None:
    """Truth poses drifting away to 6 cm over frames 36-65, then back on the truth from frame 66 (SLAM
    closing a loop): the jump is found, the track after it agrees with the PCC fit made without it,
    and it is used as tracked, not bridged."""
    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    frames = pd.read_parquet(interim / "frames.parquet").sort_values("frame")
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T = transform_from_pose7(truth[POSE].to_numpy())
    f = truth["frame"].to_numpy()
    drift = np.clip((f - 35) / 30.0, 0.0, 1.0) * (f < 66)
    T[:, :3, 3] += np.outer(drift, [0.0, 0.036, -0.048])
    tum = tmp_path / "tip.tum"
    write_tum(tum, Trajectory(frames["t_camera_ns"].to_numpy()[f], T))
    processed = tmp_path / "processed"
    res = run_estimate(interim, EstimateParams(backend="replay", replay={"tip": str(tum)}), processed)
    info = res.cameras["tip"]
    (jump,) = info["jumps"]
    assert jump["before_frame"] == 66 and jump["size_m"] == pytest.approx(0.06, rel=0.2)
    assert info["jump_check"]["kept"] == "slam" and info["jump_check"]["off_from_fit_m"] < 0.01
    assert info["frames_off_after_jump"] == 0 and info["bridged_fraction"] == 0.0
    slam = pd.read_parquet(processed / "slam.parquet")
    assert not slam["bridged"].any()
    assert any("SLAM corrected its own drift there" in w for w in res.warnings)
    assert not any("taken as lost" in w for w in res.warnings)
    shape = pd.read_parquet(processed / "shape.parquet").set_index("frame")
    q = pd.read_parquet(tiny_raw / "tiny" / "truth" / "q.parquet").set_index("frame").loc[shape.index]
    late = shape.index >= 66
    assert np.abs(shape["dl"] - q["dl"])[late].max() < 1e-3  # fitted on the right SLAM poses again


@pytest.mark.parametrize("reject", [True, False])
def test_a_one_frame_translation_glitch_is_fitted_on_rotation(
    tiny_raw: Path, tmp_path: Path, reject: bool
) -> None:
    """Truth poses with one frame's position thrown 9 cm off (a tracking glitch, as ORB-SLAM3 gives
    on a frame it tracks with few points): that frame is fitted on its neighbours' midway pose."""
    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    frames = pd.read_parquet(interim / "frames.parquet").sort_values("frame")
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T = transform_from_pose7(truth[POSE].to_numpy())
    glitch = int(np.flatnonzero(truth["frame"].to_numpy() == 60)[0])
    T[glitch, :3, 3] += [0.05, -0.04, -0.06]
    tum = tmp_path / "tip.tum"
    write_tum(tum, Trajectory(frames["t_camera_ns"].to_numpy()[truth["frame"].to_numpy()], T))
    processed = tmp_path / "processed"
    params = EstimateParams(backend="replay", replay={"tip": str(tum)}, reject_translation_glitches=reject)
    res = run_estimate(interim, params, processed)
    doc = json.loads((processed / "estimate.json").read_text())
    shape = pd.read_parquet(processed / "shape.parquet").set_index("frame")
    q_true = pd.read_parquet(tiny_raw / "tiny" / "truth" / "q.parquet").set_index("frame")
    q = q_true.loc[shape.index]
    bend = np.hypot(shape["dx"] - q["dx"], shape["dy"] - q["dy"])
    stretch = (shape["dl"] - q["dl"]).abs()
    # the other frames as without the glitch; the bending follows from the rotation either way
    assert bend.max() < 1e-3 and stretch.drop(index=60).max() < 1e-3
    if not reject:
        assert doc["cameras"]["tip"]["translation_rejected_frames"] == []
        assert stretch[60] > 0.03  # the 9 cm went into the elongation of the 11 cm segment
        return
    assert doc["cameras"]["tip"]["translation_rejected_frames"] == [60]
    assert stretch[60] < 1e-3  # halfway between frames 59 and 61: the truth's smooth motion
    assert any("1 tracked frame(s) (60) fitted on the pose halfway" in w for w in res.warnings)


def test_rotation_odometry_run_alongside_gives_the_same_rotations(tiny_raw: Path, tmp_path: Path) -> None:
    """The odometry's child process (nice 19, started beside SLAM) against the same call in-process."""
    from softpipe.geometry import rotation_angle
    from softpipe.sources.intrinsics import read_intrinsics
    from softpipe.stages.estimate import EstimateParams, _AlongsideOdometry, _bridge_settings
    from softpipe.stages.workers import odometry

    trial = tiny_raw / "tiny"
    intr = read_intrinsics(trial / "intrinsics.yaml")
    args = (trial / "tip.mp4", None, intr, 90, 30, _bridge_settings(EstimateParams()))
    with _AlongsideOdometry(args) as job:
        done = job.result(wait_s=120.0)
    assert done is not None
    relative, info, bearings = done
    here, here_info, here_bearings = odometry(*args)
    assert info["alongside"] is True and info["odometry_s"] > 0
    assert info["pairs_measured"] == here_info["pairs_measured"] == 59
    # each measured pair's inlier bearings, for the fit on the kinematic baselines
    assert len(bearings) == len(here_bearings) == 90 and all(b is None for b in bearings[:31])
    for (a, b), (a_here, b_here) in zip(bearings[31:], here_bearings[31:], strict=True):
        assert a.shape == b.shape == a_here.shape == b_here.shape and a.shape[1] == 3 and a.shape[0] >= 25
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    assert np.isnan(relative[:31]).all() and np.isfinite(relative[31:]).all()
    assert rotation_angle(np.einsum("nji,njk->nik", relative[31:], here[31:])).max() < 1e-6

    with pytest.raises(SlamError, match="decoded 90 frames for rotation odometry, the index has 95"):
        _AlongsideOdometry((*args[:3], 95, 30, args[5])).result(wait_s=120.0)
    job = _AlongsideOdometry(args)
    assert job.result(wait_s=0.0) is None  # not done yet: the caller measures in-process
    job = _AlongsideOdometry(args)
    job.cancel()  # stopped before it is done: no result, no process left
    assert not job._child.is_alive()


def test_pipeline_end_to_end_with_orbslam3(tiny_raw: Path, tmp_path: Path) -> None:
    pytest.importorskip("pyorbslam3")
    from softpipe.stages.report import ReportParams, run_report

    raw = tmp_path / "raw"
    shutil.copytree(tiny_raw / "tiny", raw / "tiny")
    broken = raw / "broken"
    broken.mkdir()
    (broken / "trial.yaml").write_text("schema_version: 1\nrobot: {segments: []}\n")
    interim, processed, trials = tmp_path / "interim", tmp_path / "processed", tmp_path / "reports" / "trials"
    out = run_stage_batch("ingest", raw, interim, None, progress=_quiet)
    assert {o.trial: o.status for o in out} == {"broken": "failed", "tiny": "done"}
    run_stage_batch("estimate", interim, processed, None, progress=_quiet)
    run_stage_batch("evaluate", processed, trials, None, interim_root=interim, progress=_quiet)
    res = run_report(trials, ReportParams(pdf=True), tmp_path / "reports")
    assert res.trials == 2 and res.failed == 1

    doc = json.loads((trials / "tiny" / "metrics.json").read_text())
    cam = doc["cameras"]["tip"]
    for part in ("slam", "projected"):
        for key in ("e_t_percent", "e_R", "e_theta_z_rad"):
            assert np.isfinite(cam[part][key]), (part, key)
    assert cam["frames_total"] == 60  # trajectory frames (after the calibration move)
    assert cam["frames_evaluated"] >= 30
    html = (tmp_path / "reports" / "index.html").read_text()
    assert "broken" in html and "failed" in html
    summary = pd.read_csv(tmp_path / "reports" / "summary.csv")
    row = summary[summary.trial == "tiny"].iloc[0]
    assert row["e_t_projected"] == pytest.approx(cam["projected"]["e_t_percent"])
    # a second run recomputes nothing
    again = run_stage_batch("ingest", raw, interim, None, progress=_quiet)
    assert {o.trial: o.status for o in again} == {"broken": "skipped", "tiny": "skipped"}


def test_failed_estimate_is_reported_not_crashed(tmp_path: Path) -> None:
    from softpipe.stages.report import ReportParams, run_report

    processed = tmp_path / "processed" / "t1"
    processed.mkdir(parents=True)
    write_json(
        processed / "failed.json", {"status": "failed", "stage": "estimate", "reason": "never initialised"}
    )
    interim = tmp_path / "interim" / "t1"
    interim.mkdir(parents=True)
    trials = tmp_path / "trials"
    out = run_stage_batch(
        "evaluate", tmp_path / "processed", trials, None, interim_root=tmp_path / "interim", progress=_quiet
    )
    assert out[0].status == "failed"
    res = run_report(trials, ReportParams(pdf=False), tmp_path / "rep")
    assert res.failed == 1
    assert "upstream estimate: never initialised" in (tmp_path / "rep" / "index.html").read_text()


def test_frames_dropped_just_before_t0_are_warned_about(tiny_raw: Path, tmp_path: Path) -> None:
    from softpipe.sources import tables
    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    frames = pd.read_parquet(interim / "frames.parquet").sort_values("frame")
    tum = tmp_path / "tip.tum"
    t_cam = frames["t_camera_ns"].to_numpy()[truth["frame"].to_numpy()]
    write_tum(tum, Trajectory(t_cam, transform_from_pose7(truth[POSE].to_numpy())))
    params = EstimateParams(backend="replay", replay={"tip": str(tum)})

    def warned(out: str) -> list[str]:
        doc = json.loads((tmp_path / out / "estimate.json").read_text())
        return [w for w in doc["warnings"] if "dropped just before t0" in w]

    run_estimate(interim, params, tmp_path / "clean")
    assert warned("clean") == []
    frames.loc[frames["frame"] == 30, "dropped_before"] = 2  # t0 = 30: the calibration move is 0..29
    tables.write_table(interim / "frames.parquet", tables.FRAMES, frames)
    run_estimate(interim, params, tmp_path / "gap")
    assert warned("gap") == [
        "camera tip: 2 frame(s) dropped just before t0 (frame 30); if the robot had begun to bend by "
        "then, S0 is tied to a pose that is not straight"
    ]


def test_segment_lambdas_follow_the_length_or_the_number_given() -> None:
    from softpipe.kinematics import Camera, Robot, Segment
    from softpipe.stages.estimate import EstimateParams, segment_lambdas

    segs = tuple(Segment(f"s{i}", L, 0.01) for i, L in enumerate((0.15, 0.30, 1.00)))
    robot = Robot(segs, tuple(Camera(f"c{i}", i, seg.length_m) for i, seg in enumerate(segs)))
    assert segment_lambdas(EstimateParams(), robot) == pytest.approx((0.3873, 0.5477, 1.0), abs=1e-4)
    assert segment_lambdas(EstimateParams(lambda_R_1m=2.0), robot) == pytest.approx(
        (0.7746, 1.0954, 2.0), abs=1e-4
    )
    assert segment_lambdas(EstimateParams(lambda_R=0.4), robot) == (0.4, 0.4, 0.4)
    with pytest.raises(ValueError, match="greater than 0"):
        EstimateParams(lambda_R=0.0)


def test_orbslam3_is_given_the_trajectory_start_rate_calibration_length_and_frame_count() -> None:
    from softpipe.stages.estimate import EstimateParams, _backend_params

    t_ns = np.arange(5, dtype=np.int64) * 33_000_000
    group = _backend_params(EstimateParams(), "tip", t_ns, 60, 30.0, 0.05)
    assert group == {"trajectory_start": 60, "fps": 30.0, "calibration_baseline_m": 0.05, "frames_total": 5}
    # what params.yaml sets wins
    own = EstimateParams(orbslam3={"calibration_baseline_m": 0.1, "fps": 25.0})
    assert _backend_params(own, "tip", t_ns, 60, 30.0, 0.05) == {
        "trajectory_start": 60,
        "fps": 25.0,
        "calibration_baseline_m": 0.1,
        "frames_total": 5,
    }
    assert _backend_params(EstimateParams(), "tip", t_ns, 0, 30.0)["calibration_baseline_m"] is None
    # The trial's map video, unless turned off; only ORB-SLAM3 takes one.
    video = Path("/trials/t/tip_map.mp4")
    assert _backend_params(EstimateParams(), "tip", t_ns, 60, 30.0, 0.05, video)["map_video"] == str(video)
    off = EstimateParams(use_map_video=False)
    assert "map_video" not in _backend_params(off, "tip", t_ns, 60, 30.0, 0.05, video)
    assert "map_video" not in _backend_params(
        EstimateParams(backend="colmap"), "tip", t_ns, 60, 30.0, 0.05, video
    )


def _tri_trial(tmp_path: Path) -> tuple[Path, pd.DataFrame]:
    """A three-segment, three-camera trial (20 calibration + 30 trajectory frames), ingested.
    Returns (interim folder, truth camera poses)."""
    from softpipe.sim import presets
    from softpipe.sim.camera import PinholeCamera
    from softpipe.sim.motion import Motion
    from softpipe.stages.ingest import IngestParams, run_ingest
    from softpipe.stages.simulate import write_trial

    plan = presets.multi_segment(seed=0)[1]
    motion = Motion(plan.motion.segments, n_t=30, calib_frames=20, baseline_m=plan.motion.baseline_m)
    plan = dataclasses.replace(
        plan, name="tri", motion=motion, camera=PinholeCamera.pi_camera_v2(426, 240), dropped_frames=0
    )
    write_trial(plan, tmp_path / "raw")
    interim = tmp_path / "interim"
    run_ingest(tmp_path / "raw" / "tri", IngestParams(), interim)
    return interim, pd.read_parquet(tmp_path / "raw" / "tri" / "truth" / "camera_poses.parquet")


def test_three_segments_replayed_truth_recover_every_segment(tmp_path: Path) -> None:
    """Three segments, three cameras: Algorithm 1 base to tip recovers each segment's q."""
    from scipy.spatial.transform import Rotation

    from softpipe.sources.trajectory import Trajectory, write_tum
    from softpipe.stages.estimate import EstimateParams, run_estimate

    interim, truth = _tri_trial(tmp_path)
    frames = pd.read_parquet(interim / "frames.parquet")
    rng = np.random.default_rng(2)
    replay = {}
    for cam in ("cam1", "cam2", "cam3"):
        tr = truth[truth.camera == cam].sort_values("frame")
        T = transform_from_pose7(tr[POSE].to_numpy())
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        s = float(rng.uniform(0.5, 20))
        T_slam = T.copy()
        T_slam[:, :3, :3] = R @ T[:, :3, :3]
        T_slam[:, :3, 3] = s * (T[:, :3, 3] @ R.T) + rng.normal(size=3)
        t_cam = frames[frames.camera == cam].sort_values("frame")["t_camera_ns"].to_numpy()
        write_tum(tmp_path / f"{cam}.tum", Trajectory(t_cam[tr["frame"].to_numpy()], T_slam))
        replay[cam] = str(tmp_path / f"{cam}.tum")
    # no calibration baseline is used: every camera's scale comes from the kinematics
    params = EstimateParams(backend="replay", replay=replay, scale="kinematics")
    res = run_estimate(interim, params, tmp_path / "processed")
    assert all(info["scale_source"] == "kinematics" for info in res.cameras.values())
    shape = pd.read_parquet(tmp_path / "processed" / "shape.parquet")
    q_true = pd.read_parquet(tmp_path / "raw" / "tri" / "truth" / "q.parquet")
    merged = shape.merge(q_true, on=["frame", "segment"], suffixes=("", "_true"))
    assert sorted(merged.segment.unique()) == ["seg1", "seg2", "seg3"]
    assert len(merged) == 3 * 30
    for seg, g in merged.groupby("segment"):
        err = np.hypot(g["dx"] - g["dx_true"], g["dy"] - g["dy_true"]).max()
        assert err < 1e-4, (seg, err)
    backbone = pd.read_parquet(tmp_path / "processed" / "backbone.parquet")
    assert set(backbone.segment) == {"seg1", "seg2", "seg3"}


def test_a_retried_proximal_camera_has_the_later_kinematic_scales_redone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ORB-SLAM3 stand-in on three segments, every scale from the kinematics: cam1's first run has
    2 cm of noise, its retry is exact; cam2 and cam3 are exact and tracked once. After the retry
    their scales are fitted again on the retried cam1, so every segment is recovered."""
    from scipy.spatial.transform import Rotation

    import softpipe.stages.estimate as E
    from softpipe.slam.base import CameraTrack

    interim, truth = _tri_trial(tmp_path)
    rng = np.random.default_rng(5)
    exact, scales = {}, {}
    for cam in ("cam1", "cam2", "cam3"):
        T = transform_from_pose7(truth[truth.camera == cam].sort_values("frame")[POSE].to_numpy())
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        scales[cam] = float(rng.uniform(0.5, 20))
        T_slam = T.copy()
        T_slam[:, :3, :3] = R @ T[:, :3, :3]
        T_slam[:, :3, 3] = scales[cam] * (T[:, :3, 3] @ R.T) + rng.normal(size=3)
        exact[cam] = T_slam
    noisy = exact["cam1"].copy()
    noisy[20:, :3, 3] += rng.normal(0.0, 0.02 * scales["cam1"], (len(noisy) - 20, 3))
    calls: list[str] = []

    def fake_backend(backend: str, video: Path, intr: object, params: dict, **kw: object) -> CameraTrack:
        cam = Path(video).stem
        calls.append(cam)
        T = noisy if cam == "cam1" and calls.count(cam) == 1 else exact[cam]
        n = len(T)
        return CameraTrack("orbslam3", np.arange(n), T, np.full(n, "ok"), np.full(n, 100), np.zeros(n, int))

    monkeypatch.setattr(E, "_run_backend", fake_backend)
    params = E.EstimateParams(
        backend="orbslam3", bridge_lost=False, scale="kinematics", kinematic_retry_cost=0.01, lambda_R=0.4
    )
    res = E.run_estimate(interim, params, tmp_path / "processed")
    assert sorted(calls) == ["cam1", "cam1", "cam2", "cam3"]  # cam2 and cam3 were not tracked again
    retry = res.cameras["cam1"]["kinematic_retry"]
    assert retry["done"] and retry["kept"] == "retry" and retry["rescaled"] == ["cam2", "cam3"]
    for cam in ("cam1", "cam2", "cam3"):
        assert res.cameras[cam]["scale"] == pytest.approx(1 / scales[cam], rel=1e-4), cam
    shape = pd.read_parquet(tmp_path / "processed" / "shape.parquet")
    q_true = pd.read_parquet(tmp_path / "raw" / "tri" / "truth" / "q.parquet")
    merged = shape.merge(q_true, on=["frame", "segment"], suffixes=("", "_true"))
    for seg, g in merged.groupby("segment"):
        assert np.hypot(g["dx"] - g["dx_true"], g["dy"] - g["dy_true"]).max() < 1e-4, seg
    timings = json.loads((tmp_path / "processed" / "estimate.json").read_text())["timings_s"]
    assert {"rescale_cam2_s", "rescale_cam3_s", "kinematic_retry_cam1_s"} <= set(timings)


@pytest.mark.parametrize("retry_fits_better", [True, False])
def test_poses_the_kinematics_fit_badly_are_tracked_again(
    tiny_raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, retry_fits_better: bool
) -> None:
    """ORB-SLAM3 stand-in: a first run with 2 cm of noise on every camera position (no PCC shape
    fits it), then the true poses (or 4 cm of noise): the run the PCC model fits better is kept."""
    import softpipe.stages.estimate as E
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_true = transform_from_pose7(truth[POSE].to_numpy())
    rng = np.random.default_rng(0)

    def noisy(sigma_m: float) -> np.ndarray:
        T = T_true.copy()
        T[30:, :3, 3] += rng.normal(0.0, sigma_m, (len(T) - 30, 3))  # the calibration move stays exact
        return T

    runs = [noisy(0.02), T_true if retry_fits_better else noisy(0.04)]
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(E, "_run_backend", _scripted_orbslam3(runs, calls))
    # lambda_R 0.4: the projection's cost is then the retry's test cost (f_t + 0.4 f_R) as well
    params = E.EstimateParams(backend="orbslam3", bridge_lost=False, kinematic_retry_cost=0.01, lambda_R=0.4)
    result = E.run_estimate(interim, params, tmp_path / "processed")
    retry = result.cameras["tip"]["kinematic_retry"]
    assert len(calls) == 2 and calls[1]["n_features"] == 1250 and calls[1]["retries"] == 0
    assert retry["done"] and retry["cost"] > 0.01 and retry["orbslam3"]["n_features"] == 1250
    slam = pd.read_parquet(tmp_path / "processed" / "slam.parquet")
    kept = runs[1] if retry_fits_better else runs[0]
    assert np.allclose(slam[["slam_tx", "slam_ty", "slam_tz"]].to_numpy(), kept[:, :3, 3])
    shape = pd.read_parquet(tmp_path / "processed" / "shape.parquet")
    doc = json.loads((tmp_path / "processed" / "estimate.json").read_text())
    if retry_fits_better:
        assert retry["kept"] == "retry" and retry["cost_retry"] < 1e-3 < retry["cost"]
    else:
        assert retry["kept"] == "first" and retry["cost_retry"] > retry["cost"]
    assert shape["cost"].mean() == pytest.approx(min(retry["cost"], retry["cost_retry"]), rel=1e-9)
    assert sum("fitted the PCC model badly" in w for w in doc["warnings"]) == 1
    # Off (0) or a cost below the threshold: one run, no record.
    for cost, out in ((0.0, "p0"), (10.0, "p10")):
        calls.clear()
        params = E.EstimateParams(backend="orbslam3", bridge_lost=False, kinematic_retry_cost=cost)
        assert "kinematic_retry" not in E.run_estimate(interim, params, tmp_path / out).cameras["tip"]
        assert len(calls) == 1


def test_a_retry_not_kept_leaves_no_jump_of_its_own(
    tiny_raw: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ORB-SLAM3 stand-in: a first run with 1 cm of noise (a cost over the retry threshold), a retry
    with 4 cm and a 2 m jump from frame 66 on: the first run is kept, and with it its own record of
    jumps (none), not the retry's frames off."""
    import softpipe.stages.estimate as E
    from softpipe.stages.ingest import IngestParams, run_ingest

    interim = tmp_path / "interim"
    run_ingest(tiny_raw / "tiny", IngestParams(), interim)
    truth = pd.read_parquet(tiny_raw / "tiny" / "truth" / "camera_poses.parquet").sort_values("frame")
    T_true = transform_from_pose7(truth[POSE].to_numpy())
    rng = np.random.default_rng(0)
    first, retry = T_true.copy(), T_true.copy()
    first[30:, :3, 3] += rng.normal(0.0, 0.01, (len(T_true) - 30, 3))
    retry[30:, :3, 3] += rng.normal(0.0, 0.04, (len(T_true) - 30, 3))
    retry[66:, :3, 3] += [2.0, 0.0, 0.0]
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(E, "_run_backend", _scripted_orbslam3([first, retry], calls))
    params = E.EstimateParams(backend="orbslam3", bridge_lost=False, kinematic_retry_cost=0.005, lambda_R=0.4)
    info = E.run_estimate(interim, params, tmp_path / "processed").cameras["tip"]
    assert len(calls) == 2 and info["kinematic_retry"]["kept"] == "first"
    assert info["jumps"] == [] and info["frames_off_after_jump"] == 0 and "jump_check" not in info
    shape = pd.read_parquet(tmp_path / "processed" / "shape.parquet")
    assert shape["dx"].notna().all()  # every frame fitted on the first run's poses


def test_kinematic_retry_features_follow_the_runs_and_the_frame_size() -> None:
    import softpipe.stages.estimate as E

    params = E.EstimateParams(backend="orbslam3")
    one = {"backend_info": {"runs": {"count": 1, "frame_size": [640, 480]}}}
    two = {"backend_info": {"runs": {"count": 2, "frame_size": [640, 480]}}}
    large = {"backend_info": {"runs": {"count": 1, "frame_size": [960, 540]}}}
    assert E._retry_overrides(params, one) == {"n_features": 1250, "retries": 0, "runs": 1}
    assert E._retry_overrides(params, two)["n_features"] == 800  # the retry after the backend's own
    assert E._retry_overrides(params, large)["n_features"] == 1624  # 1250 * sqrt(960 * 540 / 307200)
    assert E._retry_overrides(params, {})["n_features"] == 1250  # a backend that records no size
