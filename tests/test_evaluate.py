"""The evaluate stage on inputs built here with write_table; golden numbers from closed forms and evo."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from evo import main_rpe
from evo.core import metrics as evo_metrics
from evo.core import trajectory as evo_trajectory
from scipy.spatial.transform import Rotation

from softpipe.errors import EvaluationError
from softpipe.geometry import pose7_from_transform
from softpipe.sources import tables
from softpipe.sources.tables import write_json, write_table
from softpipe.stages.evaluate import (
    ERRORS,
    JSON_SCHEMAS,
    TRUTH_CONFIGURATION,
    EvaluateParams,
    MetricsDoc,
    run_evaluate,
)

POSE = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
N, T0 = 40, 5  # frames 0..4 are the calibration move
GT_INVALID, SLAM_LOST, NOT_PROJECTED = 10, 20, 30
C_SLAM = np.array([0.003, -0.004, 0.0])  # |c| = 5 mm
C_PROJ = np.array([0.0, 0.0, 0.002])
ALPHA, BETA = 0.05, 0.02  # SLAM turned about the camera z axis; projection tilted about x
L0 = 0.11

TRIAL_YAML = f"""\
schema_version: 1
robot:
  segments:
    - {{name: seg1, length_m: {L0}, delta_radius_m: 0.021, extensible: true}}
cameras:
  - {{name: tip, segment: seg1, video: tip.mp4, intrinsics: intrinsics.yaml}}
groundtruth:
  file: take.csv
  base: {{rigid_body: base}}
  bodies:
    - {{camera: tip, rigid_body: tip_ring}}
"""


def gt_poses() -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(N)
    a = 0.4 * np.sin(2 * np.pi * k / N)
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("y", a[:, None]).as_matrix()
    T[:, :3, 3] = np.c_[0.05 * np.sin(a), 0.01 * np.cos(3 * a), 0.11 - 0.01 * a**2]
    return k, T


def pose_cols(T: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    return {prefix + c: v for c, v in zip(POSE, pose7_from_transform(T).T, strict=True)}


def build(
    tmp_path: Path, *, trial_dir: Path | None = None, shape_q: np.ndarray | None = None
) -> tuple[Path, Path]:
    interim, processed = tmp_path / "interim", tmp_path / "processed"
    interim.mkdir()
    processed.mkdir()
    k, T = gt_poses()
    t_ns = 10**9 + k * 33_333_333
    valid = k != GT_INVALID
    gt_pose = pose_cols(T)
    for c in POSE:
        gt_pose[c] = np.where(valid, gt_pose[c], np.nan)
    write_table(
        interim / "groundtruth.parquet",
        tables.GROUNDTRUTH,
        {"camera": "tip", "frame": k, "t_ns": t_ns, **gt_pose, "valid": valid},
    )
    slam = T.copy()
    slam[:, :3, :3] = T[:, :3, :3] @ Rotation.from_euler("z", ALPHA).as_matrix()
    slam[:, :3, 3] += C_SLAM
    posed = k != SLAM_LOST  # a frame SLAM did not pose has no row here
    write_table(
        processed / "slam.parquet",
        tables.SLAM,
        pd.DataFrame(
            {
                "backend": "replay",
                "run": 0,
                "camera": "tip",
                "frame": k,
                "t_ns": t_ns,
                "state": "ok",
                "tracked_points": 100,
                **pose_cols(slam, "slam_"),
                **pose_cols(slam, "s0_"),
                "bridged": False,
                **{f"bridged_{c}": np.nan for c in ("qw", "qx", "qy", "qz")},
            }
        )[posed],
    )
    proj = T.copy()
    proj[:, :3, :3] = T[:, :3, :3] @ Rotation.from_euler("x", BETA).as_matrix()
    proj[:, :3, 3] += C_PROJ
    keep = (k >= T0) & (k != NOT_PROJECTED)
    q = np.zeros((N, 3)) if shape_q is None else shape_q
    write_table(
        processed / "shape.parquet",
        tables.SHAPE,
        pd.DataFrame(
            {
                "frame": k,
                "t_ns": t_ns,
                "segment": "seg1",
                "camera": "tip",
                "dx": q[:, 0],
                "dy": q[:, 1],
                "dl": q[:, 2],
                "cost": 0.0,
                "converged": True,
                **pose_cols(proj),
            }
        )[keep],
    )
    s = np.linspace(0, L0, 21)
    write_table(
        processed / "backbone.parquet",
        tables.BACKBONE,
        pd.DataFrame(
            {
                "frame": np.repeat(k[keep], len(s)),
                "segment": "seg1",
                "s": np.tile(s, keep.sum()),
                "x": 0.0,
                "y": 0.0,
                "z": np.tile(s, keep.sum()),
            }
        ),
    )
    cams = {
        "tip": {
            "backend": "replay",
            "tracked_fraction": 0.97,
            "scale": 1.25,
            "scale_source": "kinematics",
            "trajectory_start_frame": T0,
            "frames_total": N,
        }
    }
    write_json(
        processed / "estimate.json",
        {
            "status": "ok",
            "trial": "demo",
            "backend": "replay",
            "cameras": cams,
            "tags": {"trajectory": "traj1"},
        },
    )
    ingest: dict[str, Any] = {"sync": {"offset_s": 0.125, "confidence": 0.8}}
    if trial_dir is not None:
        ingest["trial_dir"] = str(trial_dir)
    write_json(interim / "ingest.json", ingest)
    return processed, interim


def evaluated_frames() -> np.ndarray:
    k = np.arange(N)
    return k[(k >= T0) & (k != GT_INVALID) & (k != SLAM_LOST) & (k != NOT_PROJECTED)]


def projected_frames() -> np.ndarray:
    """The frames 'projected' is scored on: SLAM's lost frame has a projected pose too."""
    k = np.arange(N)
    return k[(k >= T0) & (k != GT_INVALID) & (k != NOT_PROJECTED)]


def test_golden_numbers(tmp_path: Path) -> None:
    processed, interim = build(tmp_path)
    out = tmp_path / "report"
    res = run_evaluate(processed, interim, EvaluateParams(), out)
    assert res.status == "ok"
    doc = json.loads((out / "metrics.json").read_text())
    MetricsDoc.model_validate(doc)
    cam = doc["cameras"]["tip"]
    frames = evaluated_frames()
    assert cam["frames_evaluated"] == len(frames) == 32
    assert cam["frames_evaluated_projected"] == len(projected_frames()) == 33
    assert cam["frames_total"] == N - T0
    assert (cam["frames_groundtruth_valid"], cam["frames_slam_posed"], cam["frames_projected"]) == (
        34,
        34,
        34,
    )
    assert (cam["tracked_fraction"], cam["scale"], cam["scale_source"]) == (0.97, 1.25, "kinematics")
    assert (cam["sync_offset_s"], cam["sync_confidence"]) == (0.125, 0.8)
    _, T = gt_poses()
    p = T[frames, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    slam, proj, oracle = cam["slam"], cam["projected"], cam["oracle_sim3"]
    # Constant offsets: e_t = 100 |c| / l_traj; APE translation = |c|.
    assert slam["path_length_m"] == pytest.approx(length, rel=1e-12)
    assert slam["e_t_percent"] == pytest.approx(100 * 0.005 / length, rel=1e-9)
    p_proj = T[projected_frames(), :3, 3]
    length_proj = float(np.sum(np.linalg.norm(np.diff(p_proj, axis=0), axis=1)))
    assert proj["frames_evaluated"] == 33 and proj["path_length_m"] == pytest.approx(length_proj, rel=1e-12)
    assert proj["e_t_percent"] == pytest.approx(100 * 0.002 / length_proj, rel=1e-9)
    assert slam["ape_translation_rmse_m"] == pytest.approx(0.005, rel=1e-9)
    # A turn by alpha about the camera's own z axis: e_R = 2 sqrt(2) sin(alpha / 2), the z axis is untouched.
    assert slam["e_R"] == pytest.approx(2 * np.sqrt(2) * np.sin(ALPHA / 2), rel=1e-9)
    assert slam["e_theta_z_rad"] == pytest.approx(0.0, abs=1e-14)
    assert slam["ape_rotation_rmse_rad"] == pytest.approx(ALPHA, rel=1e-9)
    # A tilt by beta about x moves the z axis by beta.
    assert proj["e_theta_z_rad"] == pytest.approx(BETA, rel=1e-9)
    assert proj["e_R"] == pytest.approx(2 * np.sqrt(2) * np.sin(BETA / 2), rel=1e-9)
    # RPE against evo on the same evaluated poses.
    est = T[frames].copy()
    est[:, :3, :3] = est[:, :3, :3] @ Rotation.from_euler("z", ALPHA).as_matrix()
    est[:, :3, 3] += C_SLAM
    ts = np.arange(len(frames), dtype=float)
    for key, rel in (
        ("rpe_translation_rmse_m", "translation_part"),
        ("rpe_rotation_rmse_rad", "rotation_angle_rad"),
    ):
        ref_e = evo_trajectory.PoseTrajectory3D(poses_se3=list(T[frames]), timestamps=ts)
        est_e = evo_trajectory.PoseTrajectory3D(poses_se3=list(est), timestamps=ts)
        r = main_rpe.rpe(
            ref_e, est_e, evo_metrics.PoseRelation[rel], delta=1, delta_unit=evo_metrics.Unit.frames
        )
        assert slam[key] == pytest.approx(r.stats["rmse"], rel=1e-9, abs=1e-15)
    # The Sim(3) oracle removes the shift (scale 1, rotation identity) but not the turn.
    assert oracle["align"] == "sim3" and oracle["sim3_scale"] == pytest.approx(1.0, rel=1e-9)
    assert oracle["e_t_percent"] == pytest.approx(0.0, abs=1e-9)
    assert oracle["e_R"] == pytest.approx(slam["e_R"], rel=1e-9)
    assert doc["sync"] == {"offset_s": 0.125, "confidence": 0.8}
    assert doc["tags"] == {"trajectory": "traj1"} and doc["backend"] == "replay" and doc["truth"] is None


def test_per_frame_tables(tmp_path: Path) -> None:
    processed, interim = build(tmp_path)
    out = tmp_path / "report"
    run_evaluate(processed, interim, EvaluateParams(), out)
    errors, meta = tables.read_table(out / "errors.parquet", ERRORS)
    assert meta["softpipe.schema"] == "errors"
    slam = errors[errors["kind"] == "slam"]
    assert slam["frame"].tolist() == evaluated_frames().tolist()
    np.testing.assert_allclose(slam["e_t_m"], 0.005, rtol=1e-9)
    np.testing.assert_allclose(slam["rotation_angle_rad"], ALPHA, rtol=1e-9)
    proj = errors[errors["kind"] == "projected"]
    assert proj["frame"].tolist() == projected_frames().tolist()
    np.testing.assert_allclose(proj["e_theta_z_rad"], BETA, rtol=1e-9)
    assert set(errors["kind"]) == {"slam", "projected", "oracle_sim3"}
    series, _ = tables.read_table(out / "series.parquet", tables.SERIES)
    assert len(series) == 3 * (N - T0)
    gt = series[series["kind"] == "groundtruth"]
    assert gt.loc[gt["frame"] == GT_INVALID, "valid"].tolist() == [False]
    assert series[(series["kind"] == "slam") & (series["frame"] == SLAM_LOST)]["valid"].tolist() == [False]
    assert series[(series["kind"] == "projected") & (series["frame"] == NOT_PROJECTED)]["valid"].tolist() == [
        False
    ]
    snaps, _ = tables.read_table(out / "snapshots.parquet", tables.SNAPSHOTS)
    projected = [f for f in range(T0, N) if f != NOT_PROJECTED]  # the frames with a backbone
    assert sorted(set(snaps["frame"])) == [projected[i] for i in (0, 11, 22, 33)]  # 4 evenly spaced
    assert set(snaps["kind"]) == {"estimate"}


def test_simulated_truth(tmp_path: Path) -> None:
    trial = tmp_path / "raw"
    trial.mkdir()
    for name in ("tip.mp4", "intrinsics.yaml", "take.csv"):
        (trial / name).write_bytes(b"")
    (trial / "trial.yaml").write_text(TRIAL_YAML)
    (trial / "truth").mkdir()
    k = np.arange(N)
    write_table(
        trial / "truth" / "configuration.parquet",
        TRUTH_CONFIGURATION,
        {"frame": k, "segment": "seg1", "dx": 0.0, "dy": 0.0, "dl": 0.0},
    )
    dl = 0.004  # the estimate is straight too, but 4 mm longer
    processed, interim = build(tmp_path, trial_dir=trial, shape_q=np.tile([0.0, 0.0, dl], (N, 1)))
    out = tmp_path / "report"
    run_evaluate(processed, interim, EvaluateParams(backbone_samples=10), out)
    truth = json.loads((out / "metrics.json").read_text())["truth"]
    seg = truth["segments"]["seg1"]
    assert seg["frames"] == N - T0 - 1  # the projected frames
    assert seg["q_rmse_m"] == pytest.approx(dl) and seg["dl_rmse_m"] == pytest.approx(dl)
    assert seg["dx_rmse_m"] == 0.0 and seg["bending_angle_rmse_rad"] == 0.0
    # A straight backbone stretched by dl: the point at rest arc length s moves by s dl / L0 along z.
    s = np.linspace(0, L0, 11)
    bb = truth["backbone"]
    assert bb["points_per_frame"] == 11
    assert bb["tip_rmse_m"] == pytest.approx(dl, rel=1e-9)
    assert bb["max_m"] == pytest.approx(dl, rel=1e-9)
    assert bb["rmse_m"] == pytest.approx(dl / L0 * np.sqrt(np.mean(s**2)), rel=1e-9)
    assert bb["mean_m"] == pytest.approx(dl / L0 * np.mean(s), rel=1e-9)
    snaps, _ = tables.read_table(out / "snapshots.parquet", tables.SNAPSHOTS)
    truth_snap = snaps[snaps["kind"] == "truth"]
    assert set(truth_snap["frame"]) == set(snaps[snaps["kind"] == "estimate"]["frame"])
    np.testing.assert_allclose(truth_snap.groupby("frame")["z"].max(), L0, rtol=1e-12)


def test_truth_with_unknown_segment(tmp_path: Path) -> None:
    trial = tmp_path / "raw"
    (trial / "truth").mkdir(parents=True)
    for name in ("tip.mp4", "intrinsics.yaml", "take.csv"):
        (trial / name).write_bytes(b"")
    (trial / "trial.yaml").write_text(TRIAL_YAML)
    write_table(
        trial / "truth" / "configuration.parquet",
        TRUTH_CONFIGURATION,
        {"frame": [0], "segment": "seg9", "dx": 0.0, "dy": 0.0, "dl": 0.0},
    )
    processed, interim = build(tmp_path, trial_dir=trial)
    with pytest.raises(
        EvaluationError, match=r"configuration.parquet: segments \['seg9'\] are not in trial.yaml"
    ):
        run_evaluate(processed, interim, EvaluateParams(), tmp_path / "report")
    assert not (tmp_path / "report").exists()  # nothing partial


def test_failed_estimate(tmp_path: Path) -> None:
    processed, interim = tmp_path / "p", tmp_path / "i"
    processed.mkdir()
    write_json(
        processed / "estimate.json", {"status": "failed", "reason": "camera tip: never tracked", "trial": "x"}
    )
    out = tmp_path / "report"
    res = run_evaluate(processed, interim, EvaluateParams(), out)
    doc = json.loads((out / "metrics.json").read_text())
    assert res.status == doc["status"] == "failed"
    assert doc["reason"] == "camera tip: never tracked" and doc["stage"] == "estimate"
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
    MetricsDoc.model_validate(doc)


def test_failed_marker(tmp_path: Path) -> None:
    processed = tmp_path / "p"
    processed.mkdir()
    write_json(processed / "failed.json", {"stage": "ingest", "reason": "take.csv: no rigid body"})
    doc_path = run_evaluate(processed, tmp_path / "i", EvaluateParams(), tmp_path / "r").files[0]
    doc = json.loads(doc_path.read_text())
    assert (doc["status"], doc["stage"], doc["reason"]) == ("failed", "ingest", "take.csv: no rigid body")


def test_camera_without_enough_frames(tmp_path: Path) -> None:
    processed, interim = build(tmp_path)
    est = json.loads((processed / "estimate.json").read_text())
    est["cameras"]["tip"]["trajectory_start_frame"] = N - 1  # one trajectory frame left
    write_json(processed / "estimate.json", est)
    res = run_evaluate(processed, interim, EvaluateParams(), tmp_path / "report")
    cam = res.cameras["tip"]
    assert res.status == "failed" and cam["status"] == "failed" and cam["slam"] is None
    assert "camera tip: 1 frames have ground truth and a projected pose" in cam["reason"]


def test_missing_inputs(tmp_path: Path) -> None:
    processed, interim = build(tmp_path)
    (interim / "ingest.json").unlink()
    with pytest.raises(
        EvaluationError, match=r"ingest.json: ingest.json \(output of the ingest stage\) not found"
    ):
        run_evaluate(processed, interim, EvaluateParams(), tmp_path / "report")
    with pytest.raises(
        EvaluationError, match=r"estimate.json: estimate.json \(output of the estimate stage\)"
    ):
        run_evaluate(tmp_path / "nowhere", interim, EvaluateParams(), tmp_path / "report")


def test_camera_missing_from_groundtruth(tmp_path: Path) -> None:
    processed, interim = build(tmp_path)
    est = json.loads((processed / "estimate.json").read_text())
    est["cameras"]["mid"] = est["cameras"]["tip"]
    write_json(processed / "estimate.json", est)
    with pytest.raises(EvaluationError, match=r"groundtruth.parquet: no ground truth for camera 'mid'"):
        run_evaluate(processed, interim, EvaluateParams(), tmp_path / "report")


def test_schemas_and_params() -> None:
    doc = JSON_SCHEMAS["metrics"]()
    assert doc["title"] == "MetricsDoc" and "cameras" in doc["properties"]
    assert JSON_SCHEMAS["errors"]()["x-softpipe-schema-version"] == 1
    with pytest.raises(ValueError, match="rpe_delta_frames"):
        EvaluateParams(rpe_delta_frames=0)


def test_cli_evaluate(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from softpipe.cli import app

    processed, interim = build(tmp_path)
    params = tmp_path / "params.yaml"
    params.write_text("evaluate:\n  rpe_delta_frames: 2\n")
    out = tmp_path / "report"
    res = CliRunner().invoke(
        app,
        ["evaluate", str(processed), "--interim", str(interim), "--out", str(out), "--params", str(params)],
    )
    assert res.exit_code == 0, res.output
    assert (
        "evaluate: camera tip: SLAM e_t 7.74 %" in res.stdout
        and "on 32/35 frames; projected e_t" in res.stdout
    )
    assert "on 33/35 frames" in res.stdout
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["params"]["rpe_delta_frames"] == 2 and doc["cameras"]["tip"]["slam"]["rpe_delta_frames"] == 2
