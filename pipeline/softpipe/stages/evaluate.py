"""The evaluate stage: the seed paper's metrics (eqs. 10-13), APE/RPE, and per-frame tables for plots.

``run_evaluate(processed_dir, interim_dir, params, out_dir)`` compares, per camera, the SLAM poses
moved into S0 (``slam.parquet``, ``s0_*`` columns) and the projected camera poses
(``shape.parquet``) with the ground truth ``T_S0_C`` (``groundtruth.parquet``). Nothing is aligned
for the headline figures: the estimate stage already put SLAM in S0 with its scale, so the numbers
say how well softpipe did, not how well an oracle could have done. ``oracle_sim3`` is an extra,
labelled as such: the SLAM poses aligned to the ground truth by Sim(3) Umeyama.

Frames evaluated, per camera: the trajectory frames (from ``trajectory_start_frame`` in
estimate.json, i.e. after the calibration move) where the ground truth is valid and, for
``slam``, SLAM has a pose (``frames_evaluated``), for ``projected``, the projection has one
(``frames_evaluated_projected``). Where SLAM posed every frame the two sets are the same (Table
IV). Where it lost track, the estimate stage bridges the camera's orientation by rotation-only
odometry and the projection still gives a shape: ``projected`` then covers those frames too, so
it scores what the pipeline delivers over the trial, and ``frames_evaluated_projected`` says how
much of it that is. RPE pairs consecutive evaluated frames (``rpe_delta_frames`` apart in that
list), as evo does on associated trajectories. Projected poses live on the reference camera's
frames (estimate's first camera); they are matched to each camera's frames by nearest time within
half a frame period.

Simulated trials: when the raw trial folder (``trial_dir`` of ingest.json) holds
``truth/configuration.parquet`` (schema :data:`TRUTH_CONFIGURATION`: the true q per frame of the
reference camera and segment), ``metrics.json`` gets a ``truth`` object: the configuration error
per segment and the backbone error, both backbones computed by the same PCC kinematics
(``kinematics.backbone``) from the true and the estimated q.

Outputs (one folder, written atomically; a failed evaluation leaves no partial output):

- ``metrics.json`` (schema :class:`MetricsDoc`);
- ``errors.parquet`` (:data:`ERRORS`): per camera, frame and kind (slam, projected, oracle_sim3) the
  per-frame errors behind the aggregate figures;
- ``series.parquet`` (``tables.SERIES``): ground truth, SLAM and projected poses per frame;
- ``snapshots.parquet`` (``tables.SNAPSHOTS``): backbones at a few instants (estimate, and truth).

A trial whose estimate failed (``estimate.json`` with ``status: failed``, or a ``failed.json``) gets a
``metrics.json`` with ``status: failed`` and the reason, and nothing else.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from softpipe import __version__
from softpipe.errors import EvaluationError
from softpipe.geometry import (
    POSE_COLUMNS,
    pose7_or_nan,
    rotation_angle,
    transform_from_pose7,
)
from softpipe.metrics import Comparison, compare_poses
from softpipe.sources import tables
from softpipe.sources.tables import Column, TableSchema, atomic_path, write_json, write_table

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
POSE = list(POSE_COLUMNS)
TRUTH_DIR = "truth"
TRUTH_FILE = "configuration.parquet"

ERRORS = TableSchema(
    name="errors",
    version=1,
    description=(
        "Per-frame errors of one trial behind metrics.json (written by evaluate): one row per camera, "
        "evaluated frame and kind (slam, projected, oracle_sim3), estimate against ground truth in S0."
    ),
    columns=(
        Column("camera", "string", "camera name"),
        Column("frame", "int64", "0-based video frame index of the camera"),
        Column("t_ns", "int64", "frame time on the reference clock", "ns"),
        Column("kind", "string", "slam, projected or oracle_sim3 (SLAM after a Sim(3) fit to the truth)"),
        Column("e_t_m", "float64", "||t_est - t_gt||, camera position error", "m"),
        Column("e_R", "float64", "||R_est - R_gt||_F, the summand of e_R (eq. 11)"),
        Column("e_theta_z_rad", "float64", "angle between the estimated and true camera z axes", "rad"),
        Column("rotation_angle_rad", "float64", "angle of R_est^T R_gt (APE rotation)", "rad"),
    ),
)

TRUTH_CONFIGURATION = TableSchema(
    name="truth_configuration",
    version=1,
    description=(
        "True PCC configuration of a simulated trial, in the raw trial folder as "
        "truth/configuration.parquet: one row per frame of the first camera and segment."
    ),
    columns=(
        Column("frame", "int64", "0-based video frame index of the first camera in trial.yaml"),
        Column("segment", "string", "segment name from trial.yaml"),
        Column("dx", "float64", "Delta_x of the segment", "m"),
        Column("dy", "float64", "Delta_y of the segment", "m"),
        Column("dl", "float64", "elongation delta L of the segment", "m"),
    ),
)


class EvaluateParams(BaseModel):
    """The ``evaluate`` group of params.yaml."""

    model_config = ConfigDict(extra="forbid")
    rpe_delta_frames: int = Field(1, ge=1, description="RPE step, in evaluated frames")
    snapshots: int = Field(4, ge=1, le=50, description="instants whose backbones go to snapshots.parquet")
    backbone_samples: int = Field(20, ge=1, le=200, description="backbone points per segment (truth error)")


@dataclass(frozen=True)
class EvaluateResult:
    """What :func:`run_evaluate` wrote: status, per-camera metrics (metrics.json's ``cameras``), files."""

    out_dir: Path
    status: str
    reason: str
    cameras: dict[str, dict[str, Any]]
    files: list[Path] = field(default_factory=list)
    seconds: float = 0.0


# ----------------------------------------------------------------------------- metrics.json model


class ErrorStatsDoc(BaseModel):
    """evo's statistics of an error array."""

    rmse: float
    mean: float
    median: float
    std: float = Field(description="population standard deviation, as evo")
    min: float
    max: float
    sse: float = Field(description="sum of squared errors")


class PoseMetricsDoc(BaseModel):
    """One estimate (SLAM, projected, or the Sim(3) oracle) against the ground truth of one camera."""

    model_config = ConfigDict(extra="forbid")
    align: Literal["none", "sim3"] = Field(description="alignment applied to the estimate first")
    frames_evaluated: int
    path_length_m: float = Field(description="ground-truth camera path length over the evaluated frames")
    e_t_percent: float = Field(description="eq. 10: 100 sqrt(mean ||t_est - t||^2) / path_length_m, %")
    e_R: float = Field(description="eq. 11: sqrt(mean ||R_est - R||_F^2)")
    e_theta_z_rad: float = Field(description="eq. 12: sqrt(mean angle(z_est, z)^2), rad")
    ape_translation_rmse_m: float
    ape_rotation_rmse_rad: float
    rpe_translation_rmse_m: float
    rpe_rotation_rmse_rad: float
    rpe_delta_frames: int
    ape_translation_m: ErrorStatsDoc
    ape_rotation_rad: ErrorStatsDoc
    rpe_translation_m: ErrorStatsDoc
    rpe_rotation_rad: ErrorStatsDoc
    sim3_scale: float | None = Field(None, description="Sim(3) scale (oracle only)")
    alignment: dict[str, Any] = Field(description="rotation, translation_m, scale applied to the estimate")


class FailedPartDoc(BaseModel):
    """A part that could not be computed, and why."""

    status: Literal["failed"]
    reason: str


class CameraMetricsDoc(BaseModel):
    """Per camera in metrics.json."""

    model_config = ConfigDict(extra="forbid")
    status: Literal["ok", "failed"]
    reason: str = ""
    slam: PoseMetricsDoc | None
    projected: PoseMetricsDoc | None
    oracle_sim3: PoseMetricsDoc | FailedPartDoc | None = Field(
        description="EXTRA, not a result: SLAM aligned to the ground truth by Sim(3) Umeyama"
    )
    frames_evaluated: int = Field(description="trajectory frames with ground truth, SLAM and projection")
    frames_evaluated_projected: int = Field(
        description="trajectory frames with ground truth and projection (those of 'projected')"
    )
    frames_total: int = Field(description="trajectory frames of the camera (from trajectory_start_frame)")
    frames_groundtruth_valid: int
    frames_slam_posed: int
    frames_projected: int
    trajectory_start_frame: int
    backend: str
    tracked_fraction: float | None = Field(description="from estimate.json: trajectory frames tracked")
    covered_fraction: float | None = Field(
        description="from estimate.json: trajectory frames SLAM posed or rotation odometry bridged"
    )
    parallax_median_ratio: float | None = Field(
        None,
        description="from estimate.json cameras[].parallax: median over the trajectory frames of the "
        "farthest earlier view within the window, over the scene depth (ORB-SLAM3 maps new points "
        "from about 0.02 on); null where unknown",
    )
    parallax_fraction: float | None = Field(
        None, description="from estimate.json cameras[].parallax: share of trajectory frames that reach it"
    )
    scale: float | None = Field(description="from estimate.json: metres per SLAM unit")
    scale_source: str
    sync_offset_s: float | None = Field(description="t_mocap = t_camera + offset_s (ingest.json)")
    sync_confidence: float | None


class SegmentTruthDoc(BaseModel):
    """Configuration error of one segment against the simulator's truth."""

    frames: int
    q_rmse_m: float = Field(description="sqrt(mean ||q_est - q||^2), q = (dx, dy, dl), m")
    dx_rmse_m: float
    dy_rmse_m: float
    dl_rmse_m: float
    bending_angle_rmse_rad: float = Field(description="RMSE of theta = sqrt(dx^2 + dy^2) / d")


class BackboneTruthDoc(BaseModel):
    """Distance between the estimated and true backbones at the same rest arc lengths."""

    frames: int
    points_per_frame: int
    rmse_m: float
    mean_m: float
    max_m: float
    tip_rmse_m: float = Field(description="RMSE of the robot tip position")


class TruthDoc(BaseModel):
    """Against the simulator's truth (simulated trials only)."""

    source: str
    segments: dict[str, SegmentTruthDoc]
    backbone: BackboneTruthDoc


class MetricsDoc(BaseModel):
    """metrics.json of one trial."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ok", "failed"]
    reason: str = ""
    stage: str = Field("evaluate", description="the stage that failed, when status is failed")
    trial: str = ""
    backend: str = ""
    softpipe_version: str
    tags: dict[str, Any] = Field(default_factory=dict)
    sync: dict[str, Any] = Field(default_factory=dict, description="ingest.json's sync object")
    cameras: dict[str, CameraMetricsDoc] = Field(default_factory=dict)
    truth: TruthDoc | None = None


JSON_SCHEMAS = {"metrics": MetricsDoc.model_json_schema, "errors": ERRORS.to_json}


# ----------------------------------------------------------------------------- reading inputs


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise EvaluationError(f"{path}: {what} not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise EvaluationError(f"{path}: not readable JSON: {err}") from err
    if not isinstance(doc, dict):
        raise EvaluationError(f"{path}: expected a JSON object, found {type(doc).__name__}")
    return doc


def _poses(df: pd.DataFrame, prefix: str = "") -> FloatArray:
    """(N, 4, 4) transforms from pose columns; NaN rows where any pose value is missing."""
    pose = df[[prefix + c for c in POSE]].to_numpy(np.float64)
    out = np.full((len(df), 4, 4), np.nan)
    ok = np.isfinite(pose).all(axis=1)
    if ok.any():
        out[ok] = transform_from_pose7(pose[ok])
    return out


def _nearest(t_target: IntArray, t_source: IntArray, tol_ns: int) -> IntArray:
    """For each target time, the index of the nearest source time within tol_ns, else -1."""
    if len(t_source) == 0:
        return np.full(len(t_target), -1, dtype=np.int64)
    j = np.clip(np.searchsorted(t_source, t_target), 1, max(len(t_source) - 1, 1))
    if len(t_source) == 1:
        j = np.zeros(len(t_target), dtype=np.int64)
    else:
        left = np.abs(t_source[j - 1] - t_target) <= np.abs(t_source[j] - t_target)
        j = np.where(left, j - 1, j)
    return np.where(np.abs(t_source[j] - t_target) <= tol_ns, j, -1).astype(np.int64)


def _num(value: Any) -> float | None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


# ----------------------------------------------------------------------------- per camera


def _pose_doc(c: Comparison, frames: int) -> dict[str, Any]:
    s = c.summary()
    keep = {k: s[k] for k in PoseMetricsDoc.model_fields if k in s}
    keep["frames_evaluated"] = frames
    return keep


def _error_rows(
    camera: str, kind: str, frame: IntArray, t_ns: IntArray, gt: FloatArray, c: Comparison, est: FloatArray
) -> pd.DataFrame:
    est_a = c.alignment.apply(est)
    R_gt, R_est = gt[:, :3, :3], est_a[:, :3, :3]
    return pd.DataFrame(
        {
            "camera": camera,
            "frame": frame,
            "t_ns": t_ns,
            "kind": kind,
            "e_t_m": np.linalg.norm(est_a[:, :3, 3] - gt[:, :3, 3], axis=1),
            "e_R": np.linalg.norm(R_est - R_gt, axis=(1, 2)),
            "e_theta_z_rad": c.theta_z_errors_rad,
            "rotation_angle_rad": rotation_angle(np.swapaxes(R_est, 1, 2) @ R_gt),
        }
    )


def _series_rows(camera: str, kind: str, frame: IntArray, t_ns: IntArray, T: FloatArray) -> pd.DataFrame:
    ok = np.isfinite(T).all(axis=(1, 2))
    # rows without a pose hold the identity and valid=False
    pose = pose7_or_nan(T)
    pose[~ok] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    return pd.DataFrame(
        {
            "camera": camera,
            "frame": frame,
            "t_ns": t_ns,
            "kind": kind,
            **dict(zip(POSE, pose.T, strict=True)),
            "valid": ok,
        }
    )


def _evaluate_camera(
    cam: str,
    gt_df: pd.DataFrame,
    slam_df: pd.DataFrame,
    shape_df: pd.DataFrame,
    cam_info: dict[str, Any],
    sync: dict[str, Any],
    params: EvaluateParams,
) -> tuple[dict[str, Any], list[pd.DataFrame], list[pd.DataFrame]]:
    """metrics.json's entry for one camera, its error rows and its series rows."""
    t0 = int(cam_info.get("trajectory_start_frame", 0))
    g = gt_df[(gt_df["camera"] == cam) & (gt_df["frame"] >= t0)].sort_values("frame")
    frame = g["frame"].to_numpy(np.int64)
    t_ns = g["t_ns"].to_numpy(np.int64)
    T_gt = _poses(g)
    gt_ok = g["valid"].to_numpy(bool) & np.isfinite(T_gt).all(axis=(1, 2))

    s = slam_df[slam_df["camera"] == cam].drop_duplicates("frame", keep="last").set_index("frame")
    s = s.reindex(frame)
    T_slam = _poses(s, "s0_")
    slam_ok = np.isfinite(T_slam).all(axis=(1, 2))

    p = shape_df[shape_df["camera"] == cam].drop_duplicates("t_ns").sort_values("t_ns")
    period = int(np.median(np.diff(t_ns))) if len(t_ns) > 1 else 0
    j = _nearest(t_ns, p["t_ns"].to_numpy(np.int64), period // 2)
    T_all_proj = _poses(p)
    T_proj = np.full((len(frame), 4, 4), np.nan)
    T_proj[j >= 0] = T_all_proj[j[j >= 0]]
    proj_ok = np.isfinite(T_proj).all(axis=(1, 2))

    series = [
        _series_rows(cam, "groundtruth", frame, t_ns, np.where(gt_ok[:, None, None], T_gt, np.nan)),
        _series_rows(cam, "slam", frame, t_ns, T_slam),
        _series_rows(cam, "projected", frame, t_ns, T_proj),
    ]
    common = gt_ok & slam_ok & proj_ok
    n = int(common.sum())
    with_proj = gt_ok & proj_ok
    n_proj = int(with_proj.sum())
    entry: dict[str, Any] = {
        "status": "ok",
        "reason": "",
        "slam": None,
        "projected": None,
        "oracle_sim3": None,
        "frames_evaluated": n,
        "frames_evaluated_projected": n_proj,
        "frames_total": len(frame),
        "frames_groundtruth_valid": int(gt_ok.sum()),
        "frames_slam_posed": int(slam_ok.sum()),
        "frames_projected": int(proj_ok.sum()),
        "trajectory_start_frame": t0,
        "backend": str(cam_info.get("backend", "")),
        "tracked_fraction": _num(cam_info.get("tracked_fraction")),
        "covered_fraction": _num(cam_info.get("covered_fraction", cam_info.get("posed_fraction"))),
        "parallax_median_ratio": _num((cam_info.get("parallax") or {}).get("median_ratio")),
        "parallax_fraction": _num((cam_info.get("parallax") or {}).get("fraction")),
        "scale": _num(cam_info.get("scale")),
        "scale_source": str(cam_info.get("scale_source", "")),
        "sync_offset_s": _num(sync.get("offset_s")),
        "sync_confidence": _num(sync.get("confidence")),
    }
    errors: list[pd.DataFrame] = []
    if n_proj < 2:
        entry["status"] = "failed"
        entry["reason"] = (
            f"camera {cam}: {n_proj} frames have ground truth and a projected pose "
            f"(of {len(frame)} trajectory frames: {int(gt_ok.sum())} with valid ground truth, "
            f"{int(slam_ok.sum())} posed by SLAM, {int(proj_ok.sum())} projected); at least 2 are needed"
        )
        return entry, errors, series
    fr, tn, gt = frame[common], t_ns[common], T_gt[common]
    delta = params.rpe_delta_frames
    try:
        c_proj = compare_poses(T_gt[with_proj], T_proj[with_proj], "none", delta)
        c_slam = compare_poses(gt, T_slam[common], "none", delta) if n >= 2 else None
    except EvaluationError as err:  # e.g. a motionless camera: e_t is undefined; the trial goes on
        entry["status"] = "failed"
        entry["reason"] = f"camera {cam}: {err}"
        return entry, errors, series
    entry["projected"] = _pose_doc(c_proj, n_proj)
    errors.append(
        _error_rows(
            cam, "projected", frame[with_proj], t_ns[with_proj], T_gt[with_proj], c_proj, T_proj[with_proj]
        )
    )
    if c_slam is None:  # SLAM posed fewer than 2 of the frames: nothing to score it on
        return entry, errors, series
    entry["slam"] = _pose_doc(c_slam, n)
    errors.insert(0, _error_rows(cam, "slam", fr, tn, gt, c_slam, T_slam[common]))
    try:
        c_oracle = compare_poses(gt, T_slam[common], "sim3", delta)
    except EvaluationError as err:  # degenerate (e.g. collinear) positions: no Sim(3) fit exists
        entry["oracle_sim3"] = {"status": "failed", "reason": str(err)}
    else:
        entry["oracle_sim3"] = _pose_doc(c_oracle, n)
        errors.append(_error_rows(cam, "oracle_sim3", fr, tn, gt, c_oracle, T_slam[common]))
    return entry, errors, series


# ----------------------------------------------------------------------------- truth (simulated trials)


def _truth(
    trial_dir: Path, shape_df: pd.DataFrame, backbone_df: pd.DataFrame | None, params: EvaluateParams
) -> tuple[dict[str, Any] | None, pd.DataFrame | None]:
    """metrics.json's ``truth`` object and the truth snapshot rows, or (None, None) without a sidecar."""
    path = trial_dir / TRUTH_DIR / TRUTH_FILE
    if not path.is_file():
        return None, None
    from softpipe import kinematics
    from softpipe.sources.trial import load_trial, to_robot

    robot = to_robot(load_trial(trial_dir).spec)
    truth_df, _ = tables.read_table(path, TRUTH_CONFIGURATION)
    names = [seg.name for seg in robot.segments]
    unknown = sorted(set(truth_df["segment"]) - set(names))
    if unknown:
        raise EvaluationError(f"{path}: segments {unknown} are not in trial.yaml (expected {names})")

    def q_table(df: pd.DataFrame) -> pd.DataFrame:
        wide = df.pivot_table(index="frame", columns="segment", values=["dx", "dy", "dl"], aggfunc="last")
        return wide.reindex(columns=pd.MultiIndex.from_product([["dx", "dy", "dl"], names]))

    q_true_w, q_est_w = q_table(truth_df), q_table(shape_df)
    frames = q_true_w.index.intersection(q_est_w.index)

    def q_array(wide: pd.DataFrame) -> FloatArray:
        arr = wide.loc[frames].to_numpy(np.float64).reshape(len(frames), 3, len(names))
        return np.transpose(arr, (0, 2, 1))  # (F, nS, 3) with (dx, dy, dl)

    q_true, q_est = q_array(q_true_w), q_array(q_est_w)
    ok = np.isfinite(q_true).all(axis=(1, 2)) & np.isfinite(q_est).all(axis=(1, 2))
    if ok.sum() < 1:
        raise EvaluationError(
            f"{path}: no frame has both a true and an estimated configuration "
            f"({len(q_true_w)} truth frames, {len(q_est_w)} estimated frames, {len(frames)} in common)"
        )
    q_true, q_est, fr = q_true[ok], q_est[ok], frames.to_numpy(np.int64)[ok]
    segments = {}
    for i, seg in enumerate(robot.segments):
        d = q_est[:, i] - q_true[:, i]
        # Bending angle theta = Delta / d (DESIGN section 5).
        theta_est = np.hypot(q_est[:, i, 0], q_est[:, i, 1]) / seg.delta_radius_m
        theta_true = np.hypot(q_true[:, i, 0], q_true[:, i, 1]) / seg.delta_radius_m
        segments[seg.name] = {
            "frames": len(fr),
            "q_rmse_m": float(np.sqrt(np.mean(np.sum(d**2, axis=1)))),
            "dx_rmse_m": float(np.sqrt(np.mean(d[:, 0] ** 2))),
            "dy_rmse_m": float(np.sqrt(np.mean(d[:, 1] ** 2))),
            "dl_rmse_m": float(np.sqrt(np.mean(d[:, 2] ** 2))),
            "bending_angle_rmse_rad": float(np.sqrt(np.mean((theta_est - theta_true) ** 2))),
        }
    s, p_true, _ = kinematics.backbone(q_true, robot, samples_per_segment=params.backbone_samples)
    _, p_est, _ = kinematics.backbone(q_est, robot, samples_per_segment=params.backbone_samples)
    dist = np.linalg.norm(p_est - p_true, axis=2)  # (F, M)
    backbone = {
        "frames": len(fr),
        "points_per_frame": len(s),
        "rmse_m": float(np.sqrt(np.mean(dist**2))),
        "mean_m": float(np.mean(dist)),
        "max_m": float(np.max(dist)),
        "tip_rmse_m": float(np.sqrt(np.mean(dist[:, -1] ** 2))),
    }
    # Truth backbones at the snapshot frames, at the same rest arc lengths.
    snap = _snapshot_frames(backbone_df, fr, params.snapshots)
    rows = []
    seg_of = np.concatenate([[names[0]], np.repeat(names, params.backbone_samples)])
    for f in snap:
        k = int(np.searchsorted(fr, f))
        if k < len(fr) and fr[k] == f:
            rows.append(
                pd.DataFrame(
                    {
                        "frame": int(f),
                        "kind": "truth",
                        "segment": seg_of,
                        "s": s,
                        "x": p_true[k, :, 0],
                        "y": p_true[k, :, 1],
                        "z": p_true[k, :, 2],
                    }
                )
            )
    truth = {"source": str(path), "segments": segments, "backbone": backbone}
    return truth, (pd.concat(rows, ignore_index=True) if rows else None)


def _snapshot_frames(backbone_df: pd.DataFrame | None, fallback: IntArray, count: int) -> IntArray:
    """``count`` evenly spaced frames of the estimated backbone (or of ``fallback`` without one)."""
    frames = np.unique(backbone_df["frame"].to_numpy(np.int64)) if backbone_df is not None else fallback
    if len(frames) == 0:
        return frames
    return np.unique(frames[np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)])


# ----------------------------------------------------------------------------- the stage


def _failed_doc(reason: str, stage: str, estimate_doc: dict[str, Any]) -> dict[str, Any]:
    return {
        "status": "failed",
        "stage": stage,
        "reason": reason,
        "trial": str(estimate_doc.get("trial", "")),
        "backend": str(estimate_doc.get("backend", "")),
        "softpipe_version": __version__,
        "tags": dict(estimate_doc.get("tags") or {}),
        "cameras": {},
    }


def _write_failed(out_dir: Path, doc: dict[str, Any], start: float) -> EvaluateResult:
    MetricsDoc.model_validate(doc)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        write_json(tmp / "metrics.json", doc)
    return EvaluateResult(
        out_dir, "failed", doc["reason"], {}, [out_dir / "metrics.json"], time.perf_counter() - start
    )


def run_evaluate(
    processed_dir: Path | str, interim_dir: Path | str, params: EvaluateParams, out_dir: Path | str
) -> EvaluateResult:
    """Evaluate one estimated trial against its ground truth; see the module doc for what is written."""
    start = time.perf_counter()
    processed_dir, interim_dir, out_dir = Path(processed_dir), Path(interim_dir), Path(out_dir)
    failed_marker = processed_dir / "failed.json"
    if failed_marker.is_file() and not (processed_dir / "estimate.json").is_file():
        marker = _read_json(failed_marker, "failure record")
        reason = str(marker.get("reason", "unknown reason"))
        return _write_failed(
            out_dir, _failed_doc(reason, str(marker.get("stage", "estimate")), marker), start
        )
    est_doc = _read_json(processed_dir / "estimate.json", "estimate.json (output of the estimate stage)")
    if est_doc.get("status") == "failed":
        reason = str(est_doc.get("reason") or "estimate.json has status 'failed' and no reason")
        return _write_failed(out_dir, _failed_doc(reason, "estimate", est_doc), start)
    ingest_doc = _read_json(interim_dir / "ingest.json", "ingest.json (output of the ingest stage)")
    sync = ingest_doc.get("sync") or {}
    if not isinstance(sync, dict):
        raise EvaluationError(f"{interim_dir / 'ingest.json'}: 'sync' must be an object, found {sync!r}")
    cameras = est_doc.get("cameras")
    if not isinstance(cameras, dict) or not cameras:
        raise EvaluationError(f"{processed_dir / 'estimate.json'}: 'cameras' must name at least one camera")

    gt_df, _ = tables.read_table(interim_dir / "groundtruth.parquet", tables.GROUNDTRUTH)
    slam_df, _ = tables.read_table(processed_dir / "slam.parquet", tables.SLAM)
    shape_df, _ = tables.read_table(processed_dir / "shape.parquet", tables.SHAPE)
    bb_path = processed_dir / "backbone.parquet"
    backbone_df = tables.read_table(bb_path, tables.BACKBONE)[0] if bb_path.is_file() else None

    cam_docs: dict[str, dict[str, Any]] = {}
    error_parts: list[pd.DataFrame] = []
    series_parts: list[pd.DataFrame] = []
    for cam, info in cameras.items():
        if not (gt_df["camera"] == cam).any():
            raise EvaluationError(
                f"{interim_dir / 'groundtruth.parquet'}: no ground truth for camera {cam!r} "
                f"(cameras there: {sorted(set(gt_df['camera']))})"
            )
        entry, errs, series = _evaluate_camera(
            str(cam), gt_df, slam_df, shape_df, dict(info or {}), sync, params
        )
        cam_docs[str(cam)] = entry
        error_parts += errs
        series_parts += series

    trial_value = ingest_doc.get("trial_dir") or est_doc.get("trial_dir")
    truth, truth_snap = None, None
    if trial_value:
        trial_dir = Path(trial_value)
        trial_dir = trial_dir if trial_dir.is_absolute() else (interim_dir / trial_dir).resolve()
        truth, truth_snap = _truth(trial_dir, shape_df, backbone_df, params)

    snap_parts = []
    if backbone_df is not None and len(backbone_df):
        frames = _snapshot_frames(backbone_df, np.zeros(0, np.int64), params.snapshots)
        if truth_snap is not None:
            frames = np.unique(truth_snap["frame"].to_numpy(np.int64))
        est = backbone_df[backbone_df["frame"].isin(frames)].assign(kind="estimate")
        snap_parts.append(est[tables.SNAPSHOTS.column_names])
    if truth_snap is not None:
        snap_parts.append(truth_snap[tables.SNAPSHOTS.column_names])

    ok = [c for c in cam_docs.values() if c["status"] == "ok"]
    doc: dict[str, Any] = {
        "status": "ok" if ok else "failed",
        "stage": "evaluate",
        "reason": "" if ok else "; ".join(c["reason"] for c in cam_docs.values()),
        "trial": str(est_doc.get("trial", processed_dir.name)),
        "backend": str(est_doc.get("backend", "")),
        "softpipe_version": __version__,
        "tags": dict(est_doc.get("tags") or {}),
        "sync": sync,
        "params": params.model_dump(),
        "cameras": cam_docs,
        "truth": truth,
    }
    MetricsDoc.model_validate(doc)  # the contract, checked before anything is written

    def frame_of(parts: list[pd.DataFrame], schema: TableSchema) -> pd.DataFrame:
        if parts:
            return pd.concat(parts, ignore_index=True)
        return pd.DataFrame({c.name: pd.Series(dtype=_PANDAS_TYPES[c.dtype]) for c in schema.columns})

    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        write_table(tmp / "errors.parquet", ERRORS, frame_of(error_parts, ERRORS))
        write_table(tmp / "series.parquet", tables.SERIES, frame_of(series_parts, tables.SERIES))
        write_table(tmp / "snapshots.parquet", tables.SNAPSHOTS, frame_of(snap_parts, tables.SNAPSHOTS))
        write_json(tmp / "metrics.json", doc)
    files = [out_dir / n for n in ("metrics.json", "errors.parquet", "series.parquet", "snapshots.parquet")]
    return EvaluateResult(out_dir, doc["status"], doc["reason"], cam_docs, files, time.perf_counter() - start)


_PANDAS_TYPES = {
    "int64": "int64",
    "int32": "int32",
    "int8": "int8",
    "float64": "float64",
    "bool": "bool",
    "string": "object",
}
