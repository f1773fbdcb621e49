"""The ingest stage: a raw trial folder -> time-synchronised Parquet tables and ``ingest.json``.

``run_ingest(trial_dir, params, out_dir)`` reads only what ``trial.yaml`` names (any other file
in the folder, e.g. a simulator's ``truth/``, is ignored):

1. validates ``trial.yaml`` (:func:`softpipe.sources.trial.load_trial`);
2. indexes each camera's video (frame count, exact times on the camera clock, dropped frames)
   and fits its intrinsics to the video's size;
3. reads the motion-capture file (Motive CSV, ROS1 bag, ROS2 bag) in SI units, in the mocap world W;
4. finds the clock offset ``t_mocap = t_camera + offset_s``: the number in ``sync.offset_s``, or,
   for ``auto``, the cross-correlation of each camera's rotation rate from image motion with its
   rigid body's rotation rate from mocap (:mod:`softpipe.timesync`); the most confident camera wins;
5. fixes S0: the base rigid body's pose at t0 (the first frame after the first camera's
   calibration move), estimated robustly from its samples just after t0, composed with
   ``body_to_base``; or ``groundtruth.base.fixed`` as given;
6. interpolates every camera body's pose at every frame time (SE(3), no extrapolation; frames
   outside the mocap span or inside a gap longer than ``max_gap_s`` are invalid) and writes
   ``T_S0_C = T_W_S0^-1 T_W_B(t) T_B_C``.

Outputs (written into a temporary folder renamed to ``out_dir`` only when all succeeded):
``frames.parquet``, ``mocap.parquet``, ``groundtruth.parquet`` (schemas in
:mod:`softpipe.sources.tables`) and ``ingest.json`` (:data:`JSON_SCHEMAS`).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from softpipe import __version__
from softpipe.errors import ArgumentError, SyncError, TrialError
from softpipe.geometry import FloatArray, pose7_from_transform, transform_from_pose7
from softpipe.groundtruth import groundtruth_camera_poses, static_base_pose
from softpipe.interpolate import interpolate_poses
from softpipe.sources import tables
from softpipe.sources.mocap import BodyTrack, MocapData, mocap_table
from softpipe.sources.trial import Trial, load_trial
from softpipe.timesync import SyncResult, estimate_offset, rotation_rate_from_poses


class IngestParams(BaseModel):
    """The ``ingest:`` group of params.yaml."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_gap_s: float = Field(
        default=0.1, gt=0, description="mocap gaps longer than this make the frames inside invalid, s"
    )
    base_window_s: float | None = Field(
        default=1.0,
        gt=0,
        description="base pose from its samples in [t0, t0 + window], s; null: all samples from t0 on",
    )
    sync_max_offset_s: float | None = Field(
        default=None,
        ge=0,
        description="search offsets within sync_center_s ± this, s; null: every offset with overlap",
    )
    sync_center_s: float = Field(default=0.0, description="centre of the offset search window, s")
    sync_min_overlap: float = Field(
        default=0.5, gt=0, le=1, description="least overlap, fraction of the shorter signal"
    )
    sync_min_confidence: float = Field(
        default=0.1, ge=0, le=1, description="refuse an offset less confident than this"
    )
    sync_min_correlation: float = Field(
        default=0.5, ge=-1, le=1, description="refuse a peak correlation below this"
    )
    sync_baseline_frames: int = Field(
        default=2, ge=1, le=30, description="rates compared over this many camera frame intervals"
    )
    sync_max_width: int = Field(
        default=480, ge=64, description="frames are downscaled to this width for image motion, px"
    )
    sync_max_frames: int | None = Field(
        default=None,
        ge=10,
        description="image motion from at most this many leading frames per camera; null: all",
    )
    curve_points: int = Field(
        default=400, ge=10, description="points of the correlation curve kept in ingest.json"
    )


@dataclass(frozen=True)
class IngestResult:
    """What :func:`run_ingest` wrote."""

    out_dir: Path
    offset_s: float
    confidence: float
    sync_source: Literal["trial.yaml", "auto"]
    frames: dict[str, int]  # camera -> frames
    valid_frames: dict[str, int]  # camera -> frames with valid ground truth
    warnings: tuple[str, ...]
    seconds: float

    def summary(self) -> str:
        cams = ", ".join(
            f"{c} {self.valid_frames[c]}/{n} frames with ground truth" for c, n in self.frames.items()
        )
        return (
            f"ingested {self.out_dir}: {cams}; offset {self.offset_s:+.4f} s ({self.sync_source}, confidence "
            f"{self.confidence:.2f}); {len(self.warnings)} warning(s); {self.seconds:.1f} s"
        )


# ----------------------------------------------------------------------------- ingest.json schema


class _CameraDoc(BaseModel):
    model_config = ConfigDict(extra="allow")
    frames: int
    dropped: int
    fps: float
    t0_frame: int = Field(description="first frame of the trajectory (after the calibration move)")
    groundtruth_valid_frames: int
    intrinsics_note: str | None


class _SyncDoc(BaseModel):
    model_config = ConfigDict(extra="allow")
    offset_s: float = Field(description="t_mocap = t_camera + offset_s, s")
    confidence: float = Field(
        description="peak - max(second peak, 0) of the correlation; 1 for a given offset"
    )
    source: Literal["trial.yaml", "auto"]
    camera: str | None = Field(description="camera whose estimate was used (auto)")
    curve: dict[str, list[float]] = Field(
        description="lags_s and correlation, downsampled ({} when not auto)"
    )


class _IngestDoc(BaseModel):
    """ingest.json of an ingested trial (more keys are written; these are always there)."""

    model_config = ConfigDict(extra="allow")
    status: Literal["ok"]
    trial: str
    trial_dir: str
    softpipe_version: str
    cameras: dict[str, _CameraDoc]
    mocap: dict[str, Any]
    sync: _SyncDoc
    base: dict[str, Any]
    units: dict[str, str]
    warnings: list[str]


JSON_SCHEMAS = {"ingest": _IngestDoc.model_json_schema}


# ----------------------------------------------------------------------------- helpers


@dataclass(frozen=True)
class _Camera:
    name: str
    index: Any  # softpipe.sources.video.VideoIndex
    K: FloatArray
    dist: FloatArray
    note: str | None
    t0_frame: int


def _read_mocap(trial: Trial) -> MocapData:
    path = trial.groundtruth_file
    names = [b.rigid_body for b in trial.spec.groundtruth.bodies]
    if trial.spec.groundtruth.base.rigid_body:
        names.append(trial.spec.groundtruth.base.rigid_body)
    if path.is_file() and path.suffix.lower() == ".csv":
        from softpipe.sources.motive import read_motive_csv

        return read_motive_csv(path)
    if path.is_dir() or path.suffix.lower() in (".bag", ".db3", ".mcap"):
        from softpipe.sources.rosbag import read_rosbag_poses

        # tf bodies are named "topic:child_frame"; the bag is asked for the topic.
        return read_rosbag_poses(path, sorted({n.split(":", 1)[0] for n in names}))
    raise TrialError(
        f"{trial.yaml_path}: groundtruth.file: found {path.name!r}, expected a Motive .csv, a ROS1 .bag, "
        "or a ROS2 bag (folder, .db3 or .mcap)"
    )


def _body(trial: Trial, data: MocapData, field: str, name: str) -> BodyTrack:
    body = data.bodies.get(name)
    if body is None or body.kind != "rigid_body":
        have = [n for n, b in data.bodies.items() if b.kind == "rigid_body"]
        raise TrialError(
            f"{trial.yaml_path}: {field}: rigid body {name!r} not found in {trial.groundtruth_file.name}; "
            f"it holds {have}"
        )
    if not np.any(body.valid):
        raise TrialError(f"{trial.yaml_path}: {field}: rigid body {name!r} is never tracked in the recording")
    return body


def _longest_gap_s(body: BodyTrack) -> float:
    t = body.t_ns[body.valid]
    return float(np.diff(t).max()) * 1e-9 if t.size > 1 else float("nan")


def _body_rate(body: BodyTrack, span_ns: float) -> tuple[NDArray[np.int64], FloatArray, float]:
    """The body's rotation rate over intervals as long as the camera's (``span_ns``); returns the
    times, the rates and the interval actually used, s."""
    R = np.full((len(body), 3, 3), np.nan)
    ok = body.valid
    R[ok] = Rotation.from_quat(body.pose[ok][:, [4, 5, 6, 3]]).as_matrix()
    dt = float(np.median(np.diff(body.t_ns))) if len(body) > 1 else span_ns
    step = max(1, round(span_ns / dt))
    t_mid, rate = rotation_rate_from_poses(body.t_ns, R, step=step)
    return t_mid, rate, step * dt * 1e-9


def _frames(path: Path, limit: int | None) -> Iterator[NDArray[np.uint8]]:
    from softpipe.sources.video import iter_frames

    for _, img in iter_frames(path, gray=True, stop=limit):
        yield img


def _downsample(x: FloatArray, y: FloatArray, n: int) -> dict[str, list[float]]:
    """At most ~n points of a curve, keeping each bucket's maximum so the peak survives."""
    if x.size <= n:
        return {"lags_s": x.tolist(), "correlation": y.tolist()}
    edges = np.linspace(0, x.size, n + 1).astype(int)
    idx = [lo + int(np.argmax(y[lo:hi])) for lo, hi in itertools.pairwise(edges) if hi > lo]
    return {"lags_s": x[idx].tolist(), "correlation": y[idx].tolist()}


def _auto_sync(
    trial: Trial, cams: list[_Camera], data: MocapData, params: IngestParams, warnings: list[str]
) -> tuple[SyncResult, str, dict[str, Any]]:
    from softpipe.visual_rate import rotation_rate_from_frames

    k = params.sync_baseline_frames

    results: dict[str, SyncResult] = {}
    per_camera: dict[str, Any] = {}
    errors: list[str] = []
    for cam in cams:
        body = _body(trial, data, "groundtruth.bodies", trial.spec.body_of(cam.name).rigid_body)
        # Both sides measure the mean rate over the same span (k camera frame intervals): equal
        # filters keep the correlation peak unbiased, and the longer span divides the mocap noise.
        t_ref, rate_ref, span_s = _body_rate(body, k * float(cam.index.frame_period_ns))
        n = (
            cam.index.n_frames
            if params.sync_max_frames is None
            else min(cam.index.n_frames, params.sync_max_frames)
        )
        t_cam, rate_cam = rotation_rate_from_frames(
            _frames(trial.files(cam.name).video, n),
            cam.index.t_camera_ns[:n],
            cam.K,
            cam.dist,
            baseline=k,
            max_width=params.sync_max_width,
        )
        failed = float(np.mean(~np.isfinite(rate_cam))) if rate_cam.size else 1.0
        if failed > 0.2:
            warnings.append(f"camera {cam.name}: image motion failed on {failed:.0%} of frame pairs")
        try:
            res = estimate_offset(
                t_cam,
                rate_cam,
                t_ref,
                rate_ref,
                params.sync_max_offset_s,
                center_s=params.sync_center_s,
                min_overlap=params.sync_min_overlap,
                min_peak_correlation=params.sync_min_correlation,
                min_confidence=params.sync_min_confidence,
                ref_window_s=span_s,
            )
        except SyncError as err:
            errors.append(f"camera {cam.name}: {err}")
            per_camera[cam.name] = {"error": str(err)}
            continue
        results[cam.name] = res
        per_camera[cam.name] = {
            "offset_s": res.offset_s,
            "confidence": res.confidence,
            "peak_correlation": res.peak_correlation,
            "second_peak_correlation": res.second_peak_correlation,
            "overlap_s": res.overlap_s,
            "image_motion_failed_fraction": failed,
        }
    if not results:
        raise SyncError(
            f"{trial.yaml_path}: sync.offset_s is 'auto' but no camera could be synchronised: "
            + " | ".join(errors)
        )
    best = max(results, key=lambda c: results[c].confidence)
    for name, res in results.items():
        period = float(cams[0].index.frame_period_ns) * 1e-9
        if name != best and abs(res.offset_s - results[best].offset_s) > period:
            warnings.append(
                f"sync: camera {name} gives offset {res.offset_s:.4f} s, camera {best} "
                f"{results[best].offset_s:.4f} s "
                f"(more than a frame apart); using {best}'s (more confident)"
            )
    return results[best], best, per_camera


# ----------------------------------------------------------------------------- the stage


def run_ingest(trial_dir: Path | str, params: IngestParams | None, out_dir: Path | str) -> IngestResult:
    """Ingest one raw trial folder into ``out_dir`` (see the module doc). Returns what was written.

    Raises:
        TrialError, VideoError, IntrinsicsError, MotiveCSVError, RosbagError, SyncError: bad input;
            nothing is written to ``out_dir`` then.
    """
    from softpipe.sources.intrinsics import fit_to_video, read_intrinsics
    from softpipe.sources.video import index_video

    start = time.perf_counter()
    params = params or IngestParams()
    out_dir = Path(out_dir)
    trial = load_trial(trial_dir)
    spec = trial.spec
    warnings: list[str] = []

    cams: list[_Camera] = []
    map_docs: dict[str, dict[str, Any]] = {}
    for i, cspec in enumerate(spec.cameras):
        files = trial.files(cspec.name)
        index = index_video(files.video, files.timestamps)
        intr, note = fit_to_video(read_intrinsics(files.intrinsics), index.width, index.height)
        warnings.extend(f"camera {cspec.name}: {w}" for w in index.warnings)
        t0 = cspec.calibration.last_frame + 1 if cspec.calibration is not None else 0
        if t0 >= index.n_frames:
            raise TrialError(
                f"{trial.yaml_path}: cameras[{i}].calibration.last_frame: found {t0 - 1}, expected fewer "
                f"than the video's {index.n_frames} frames (the trajectory starts after the calibration move)"
            )
        cams.append(_Camera(cspec.name, index, np.asarray(intr.K), np.asarray(intr.dist), note, t0))
        if files.map_video is not None:
            # Checked here so that a map video estimate cannot use fails the trial before SLAM runs.
            mindex = index_video(files.map_video)
            if (mindex.width, mindex.height) != (index.width, index.height):
                raise TrialError(
                    f"{trial.yaml_path}: cameras[{i}].map_video: {files.map_video.name} is "
                    f"{mindex.width}x{mindex.height}; expected the trial video's "
                    f"{index.width}x{index.height} (the same camera in the same mode)"
                )
            map_docs[cspec.name] = {
                "file": str(files.map_video),
                "frames": mindex.n_frames,
                "duration_s": mindex.duration_s,
            }

    data = _read_mocap(trial)
    warnings.extend(f"mocap: {w}" for w in data.warnings)
    bodies = {
        b.camera: _body(trial, data, f"groundtruth.bodies[{j}].rigid_body", b.rigid_body)
        for j, b in enumerate(spec.groundtruth.bodies)
    }

    # Clock offset.
    per_camera: dict[str, Any] = {}
    curve: dict[str, list[float]] = {}
    sync_camera: str | None = None
    if spec.sync.offset_s == "auto":
        res, sync_camera, per_camera = _auto_sync(trial, cams, data, params, warnings)
        offset_s, confidence, source = res.offset_s, res.confidence, "auto"
        curve = _downsample(res.lags_s, res.correlation, params.curve_points)
    else:
        offset_s, confidence, source = float(spec.sync.offset_s), 1.0, "trial.yaml"
    offset_ns = round(offset_s * 1e9)

    # S0, fixed for the trajectory, from the base at t0 of the first camera.
    t0_ns = int(cams[0].index.t_camera_ns[cams[0].t0_frame]) + offset_ns
    base_spec = spec.groundtruth.base
    base_doc: dict[str, Any]
    if base_spec.fixed is not None:
        T_W_S0 = base_spec.fixed.matrix()
        base_doc = {"source": "fixed"}
    else:
        assert base_spec.rigid_body is not None  # BaseSpec guarantees one of the two
        base = _body(trial, data, "groundtruth.base.rigid_body", base_spec.rigid_body)
        try:
            T_W_Bb, stats = static_base_pose(base.t_ns, base.pose, base.valid, t0_ns, params.base_window_s)
        except ArgumentError as err:
            raise TrialError(
                f"{trial.yaml_path}: groundtruth.base.rigid_body {base_spec.rigid_body!r}: {err}"
            ) from err
        T_W_S0 = T_W_Bb @ base_spec.T_B_S0
        base_doc = {
            "source": "rigid_body",
            "rigid_body": base_spec.rigid_body,
            "window_s": params.base_window_s,
            "static": stats.to_dict(),
        }
        if stats.translation_max_m > 0.005 or stats.rotation_max_rad > 0.02:
            warnings.append(
                f"base {base_spec.rigid_body!r} moved after t0 by up to "
                f"{stats.translation_max_m * 1e3:.1f} mm / "
                f"{np.degrees(stats.rotation_max_rad):.2f} deg (outliers left out of the estimate)"
            )
    base_doc["t0_ns"] = t0_ns
    base_doc["T_W_S0"] = dict(
        zip(("tx", "ty", "tz", "qw", "qx", "qy", "qz"), pose7_from_transform(T_W_S0).tolist(), strict=True)
    )

    frame_parts, gt_parts = [], []
    cam_docs: dict[str, Any] = {}
    for cam in cams:
        idx = cam.index
        n = idx.n_frames
        t_ns = idx.t_camera_ns + offset_ns
        frame_parts.append(
            pd.DataFrame(
                {
                    "camera": np.full(n, cam.name, dtype=object),
                    "frame": np.arange(n, dtype=np.int64),
                    "pts": idx.pts,
                    "t_camera_ns": idx.t_camera_ns,
                    "t_ns": t_ns,
                    "dropped_before": idx.dropped_before,
                }
            )
        )
        body = bodies[cam.name]
        pose_W_B, ok = interpolate_poses(body.t_ns, body.pose, body.valid, t_ns, params.max_gap_s)
        T_W_B = np.full((n, 4, 4), np.nan)
        if np.any(ok):
            T_W_B[ok] = transform_from_pose7(pose_W_B[ok])
        T_S0_C = groundtruth_camera_poses(T_W_S0, T_W_B, spec.body_of(cam.name).body_to_camera.matrix())
        pose = np.full((n, 7), np.nan)
        if np.any(ok):
            pose[ok] = pose7_from_transform(T_S0_C[ok])
        gt = pd.DataFrame(
            {
                "camera": np.full(n, cam.name, dtype=object),
                "frame": np.arange(n, dtype=np.int64),
                "t_ns": t_ns,
            }
        )
        for k, col in enumerate(("tx", "ty", "tz", "qw", "qx", "qy", "qz")):
            gt[col] = pose[:, k]
        gt["valid"] = ok
        gt_parts.append(gt)
        n_ok = int(ok.sum())
        if n_ok < n:
            warnings.append(
                f"camera {cam.name}: {n - n_ok} of {n} frames have no ground truth (outside the mocap "
                f"span or inside a gap longer than {params.max_gap_s} s)"
            )
        if not ok[cam.t0_frame]:
            warnings.append(f"camera {cam.name}: no ground truth at t0 (frame {cam.t0_frame})")
        cam_docs[cam.name] = {
            "video": str(trial.files(cam.name).video),
            "frames": n,
            "dropped": idx.n_dropped,
            "fps": 1e9 / idx.frame_period_ns if np.isfinite(idx.frame_period_ns) else 0.0,
            "width": idx.width,
            "height": idx.height,
            "duration_s": idx.duration_s,
            "timestamps_source": idx.timestamps_source,
            "t0_frame": cam.t0_frame,
            "groundtruth_valid_frames": n_ok,
            "intrinsics_note": cam.note,
            "rigid_body": spec.body_of(cam.name).rigid_body,
            "map_video": map_docs.get(cam.name),
        }

    mocap_df = mocap_table(data)
    mocap_doc = {
        "file": str(trial.groundtruth_file),
        "format": data.format,
        "format_version": data.format_version,
        "rate_hz": data.rate_hz,
        "length_unit": data.length_unit,
        "length_unit_source": data.length_unit_source,
        "rotation_type": data.rotation_type,
        "span_ns": [int(mocap_df["t_ns"].min()), int(mocap_df["t_ns"].max())] if len(mocap_df) else [],
        "bodies": {
            name: {"samples": len(b), "gap_fraction": b.gap_fraction, "longest_gap_s": _longest_gap_s(b)}
            for name, b in data.bodies.items()
            if b.kind == "rigid_body"
        },
    }
    doc = {
        "status": "ok",
        "trial": trial.name,
        "trial_dir": str(trial.root),
        "softpipe_version": __version__,
        "tags": dict(spec.tags),
        "cameras": cam_docs,
        "mocap": mocap_doc,
        "sync": {
            "offset_s": offset_s,
            "confidence": confidence,
            "source": source,
            "camera": sync_camera,
            "per_camera": per_camera,
            "curve": curve,
            "convention": "t_mocap = t_camera + offset_s",
        },
        "base": base_doc,
        "units": {
            "length": f"m (mocap file in {data.length_unit}, {data.length_unit_source}; converted on read)",
            "time": "int64 ns on the motion-capture clock (t_ns); camera clock in t_camera_ns",
            "rotation": "unit quaternions (w, x, y, z), qw >= 0",
            "groundtruth_frames": "S0->C",
            "mocap_frames": "W->B (W as the mocap system defines it)",
        },
        "params": params.model_dump(),
        "warnings": warnings,
    }
    doc = tables.json_safe(doc)
    _IngestDoc.model_validate(doc)  # the contract the later stages rely on

    with tables.atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        tables.write_table(tmp / "frames.parquet", tables.FRAMES, pd.concat(frame_parts, ignore_index=True))
        tables.write_table(tmp / "mocap.parquet", tables.MOCAP, mocap_df)
        tables.write_table(
            tmp / "groundtruth.parquet", tables.GROUNDTRUTH, pd.concat(gt_parts, ignore_index=True)
        )
        tables.write_json(tmp / "ingest.json", doc)
    return IngestResult(
        out_dir=out_dir,
        offset_s=offset_s,
        confidence=confidence,
        sync_source=source,  # type: ignore[arg-type]
        frames={c.name: c.index.n_frames for c in cams},
        valid_frames={c: v["groundtruth_valid_frames"] for c, v in cam_docs.items()},
        warnings=tuple(warnings),
        seconds=time.perf_counter() - start,
    )


__all__ = ["JSON_SCHEMAS", "IngestParams", "IngestResult", "run_ingest"]
