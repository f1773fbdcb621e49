"""The ingest stage on small synthetic trials with known clock offset and known ground truth.

The trial is built in tmp_path with the project's own writers: a video of a far textured scene
seen by a rotating camera (rendered by homographies), a Motive CSV with a static base body and a
moving camera body (with an occlusion gap), an intrinsics file and trial.yaml.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softpipe.errors import SyncError, TrialError
from softpipe.geometry import invert_transform, transform_from_pose7, transform_from_rt
from softpipe.sources import tables
from softpipe.sources.intrinsics import Intrinsics, write_intrinsics
from softpipe.sources.mocap import BodyTrack
from softpipe.sources.motive import write_motive_csv
from softpipe.sources.trial import (
    BaseSpec,
    BodySpec,
    CalibrationSpec,
    CameraSpec,
    GroundTruthSpec,
    Mount,
    RobotSpec,
    SegmentSpec,
    SyncSpec,
    TrialSpec,
    dump_trial_yaml,
    parse_trial_yaml,
)
from softpipe.sources.video import write_video
from softpipe.stages.ingest import JSON_SCHEMAS, IngestParams, run_ingest
from tests.conftest import REPO

W, H, F = 160, 120, 140.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
OFFSET_S = 0.4373  # t_mocap = t_camera + offset
MOCAP_HZ = 120
N_FRAMES = 180  # 6 s at 30 fps, mocap clock 1.0003 .. 7.0003 s
# The first frame's camera time (0.563 s) is a whole millisecond: MP4 keeps the stream's start
# offset in its millisecond movie timescale, so a sub-ms start would shift every frame time.
T_START_S = 1.0003
GAP_S = (4.0, 4.3)  # camera body occluded
T_W_BASE = transform_from_rt(
    Rotation.from_euler("xyz", [-90, 0, 30], degrees=True).as_matrix(), [0.4, 0.9, -0.2]
)
T_BASE_S0 = transform_from_rt(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [0.0, 0.0, 0.015])
T_B_C = transform_from_rt(Rotation.from_euler("xz", [5, -8], degrees=True).as_matrix(), [0.003, -0.002, 0.01])


def camera_body_pose(t_s: np.ndarray) -> np.ndarray:
    """T_W_B(t) (N, 4, 4): bending-like, non-periodic rotation and a few cm of translation."""
    rv = np.stack(
        [
            0.12 * np.sin(2 * np.pi * 0.31 * t_s + 0.3) + 0.05 * np.sin(2 * np.pi * 0.83 * t_s),
            0.10 * np.sin(2 * np.pi * 0.47 * t_s + 1.1) + 0.04 * np.sin(2 * np.pi * 1.13 * t_s + 2),
            0.06 * np.sin(2 * np.pi * 0.23 * t_s + 2.0),
        ],
        axis=1,
    )
    p = np.stack(
        [0.03 * np.sin(0.9 * t_s), 0.02 * np.cos(0.7 * t_s), 0.11 + 0.01 * np.sin(1.3 * t_s)], axis=1
    )
    T_S0_B = transform_from_rt(Rotation.from_rotvec(rv).as_matrix(), p)
    return T_W_BASE @ T_BASE_S0 @ T_S0_B


def render(T_W_C: np.ndarray, seed: int = 3) -> list[np.ndarray]:
    """Frames of a far textured scene (pure rotation): H_i = K R_C0_Ci^T K_big^-1."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 256, (4 * H, 4 * W)).astype(np.uint8), (0, 0), 1.5)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    K_big = np.array([[F, 0, 2 * W], [0, F, 2 * H], [0, 0, 1.0]])
    R0 = T_W_C[0, :3, :3]
    return [cv2.warpPerspective(big, K @ (R0.T @ T[:3, :3]).T @ np.linalg.inv(K_big), (W, H)) for T in T_W_C]


def make_trial(
    root: Path, offset: float | str = "auto", static_video: bool = False, **spec_changes: Any
) -> Path:
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    # mocap: 0 .. 8 s on its own clock
    t_m = np.round(np.arange(8 * MOCAP_HZ + 1) * 1e9 / MOCAP_HZ).astype(np.int64)
    from softpipe.geometry import pose7_from_transform

    base = np.repeat(T_W_BASE[None], t_m.size, axis=0)
    base[:, :3, 3] += rng.normal(0, 1e-4, (t_m.size, 3))
    body = camera_body_pose(t_m * 1e-9)
    pose_b = pose7_from_transform(body)
    gap = (t_m >= GAP_S[0] * 1e9) & (t_m <= GAP_S[1] * 1e9)
    pose_b[gap] = np.nan
    write_motive_csv(
        root / "take.csv",
        {
            "base": BodyTrack("base", t_m, pose7_from_transform(base)),
            "tip_ring": BodyTrack("tip_ring", t_m, pose_b),
        },
        rate_hz=MOCAP_HZ,
        length_unit="mm",
    )
    # camera: frames at mocap times T_START_S + k/30 s, timestamps on the camera clock
    t_frames_m = np.round((T_START_S + np.arange(N_FRAMES) / 30.0) * 1e9).astype(np.int64)
    t_cam = t_frames_m - round(OFFSET_S * 1e9)
    frames = render(camera_body_pose(t_frames_m * 1e-9) @ T_B_C)
    if static_video:
        frames = [frames[0]] * len(frames)
    write_video(root / "tip.mp4", frames, t_cam, fps_nominal=30.0)
    write_intrinsics(root / "intrinsics.yaml", Intrinsics(W, H, K, np.zeros(5), "radtan", "synthetic"))
    spec = TrialSpec(
        schema_version=1,
        robot=RobotSpec(segments=[SegmentSpec(name="seg1", length_m=0.11, delta_radius_m=0.02)]),
        cameras=[
            CameraSpec(
                name="tip",
                segment="seg1",
                video="tip.mp4",
                intrinsics="intrinsics.yaml",
                calibration=CalibrationSpec(first_frame=0, last_frame=29, baseline_m=0.05),
            )
        ],
        groundtruth=GroundTruthSpec(
            file="take.csv",
            base=BaseSpec(rigid_body="base", body_to_base=Mount.from_matrix(T_BASE_S0)),
            bodies=[BodySpec(camera="tip", rigid_body="tip_ring", body_to_camera=Mount.from_matrix(T_B_C))],
        ),
        sync=SyncSpec(offset_s=offset),
        tags={"trajectory": "synthetic"},
    )
    if spec_changes:
        spec = spec.model_copy(update=spec_changes)
    (root / "trial.yaml").write_text(dump_trial_yaml(spec))
    # A simulator's truth sidecar: ingest must not read it.
    (root / "truth").mkdir()
    (root / "truth" / "truth.json").write_text('{"offset_s": 99.0}')
    return root


def true_T_S0_C(t_mocap_ns: np.ndarray) -> np.ndarray:
    return invert_transform(T_W_BASE @ T_BASE_S0) @ camera_body_pose(t_mocap_ns * 1e-9) @ T_B_C


@pytest.fixture(scope="module")
def auto_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    root = make_trial(tmp_path_factory.mktemp("ingest") / "trial")
    out = root.parent / "interim"
    return out, run_ingest(root, IngestParams(), out)


def pose_errors(gt: Any, t_true_ns: np.ndarray) -> tuple[float, float]:
    ok = gt["valid"].to_numpy()
    est = transform_from_pose7(gt.loc[ok, ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]].to_numpy())
    ref = true_T_S0_C(t_true_ns[ok])
    dt = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1).max()
    dR = Rotation.from_matrix(np.einsum("nji,njk->nik", est[:, :3, :3], ref[:, :3, :3])).magnitude().max()
    return float(dt), float(dR)


def test_auto_sync_recovers_offset_within_5ms(auto_run: tuple[Path, Any]) -> None:
    out, res = auto_run
    assert res.sync_source == "auto"
    assert abs(res.offset_s - OFFSET_S) <= 0.005, res.offset_s
    doc = json.loads((out / "ingest.json").read_text())
    assert doc["sync"]["offset_s"] == pytest.approx(res.offset_s)
    assert doc["sync"]["confidence"] == pytest.approx(res.confidence)
    assert doc["sync"]["confidence"] >= 0.1
    assert doc["sync"]["source"] == "auto"
    curve = doc["sync"]["curve"]
    assert 10 <= len(curve["lags_s"]) <= 400 and len(curve["lags_s"]) == len(curve["correlation"])
    assert abs(curve["lags_s"][int(np.argmax(curve["correlation"]))] - OFFSET_S) < 0.02
    JSON_SCHEMAS["ingest"]()  # the schema builds
    from softpipe.stages.ingest import _IngestDoc

    _IngestDoc.model_validate(doc)


def test_auto_groundtruth_matches_truth(auto_run: tuple[Path, Any]) -> None:
    out, _ = auto_run
    frames, _ = tables.read_table(out / "frames.parquet", tables.FRAMES)
    gt, meta = tables.read_table(out / "groundtruth.parquet", tables.GROUNDTRUTH)
    assert meta["softpipe.frames"] == "S0->C"
    assert len(frames) == len(gt) == N_FRAMES
    t_true = np.round((T_START_S + np.arange(N_FRAMES) / 30.0) * 1e9).astype(np.int64)
    # frame times on the mocap clock = camera time + estimated offset
    assert np.abs(frames["t_ns"].to_numpy() - t_true).max() < 5e6
    d_t, d_R = pose_errors(gt, t_true)
    assert d_t < 1e-3 and d_R < 5e-3, (d_t, d_R)  # a few ms of offset error at ~0.1 m/s, ~1 rad/s
    # frames inside the 0.3 s occlusion are invalid (gap > max_gap_s = 0.1), the others valid
    t_m = gt["t_ns"].to_numpy()
    inside = (t_m > GAP_S[0] * 1e9 + 1e7) & (t_m < GAP_S[1] * 1e9 - 1e7)
    assert not gt["valid"].to_numpy()[inside].any()
    outside = (t_m < GAP_S[0] * 1e9 - 1e7) | (t_m > GAP_S[1] * 1e9 + 1e7)
    assert gt["valid"].to_numpy()[outside].all()


def test_ingest_json_content(auto_run: tuple[Path, Any]) -> None:
    out, res = auto_run
    doc = json.loads((out / "ingest.json").read_text())
    assert Path(doc["trial_dir"]).name == "trial"
    cam = doc["cameras"]["tip"]
    assert cam["frames"] == N_FRAMES and cam["dropped"] == 0 and cam["t0_frame"] == 30
    assert cam["fps"] == pytest.approx(30.0, rel=1e-3)
    assert doc["mocap"]["length_unit"] == "mm" and doc["mocap"]["rate_hz"] == pytest.approx(120)
    assert doc["mocap"]["bodies"]["tip_ring"]["longest_gap_s"] == pytest.approx(0.3 + 2 / 120, abs=1e-6)
    static = doc["base"]["static"]
    assert static["samples"] in (120, 121) and static["translation_rms_m"] == pytest.approx(
        np.sqrt(3) * 1e-4, rel=0.3
    )
    assert doc["base"]["T_W_S0"]["tx"] == pytest.approx((T_W_BASE @ T_BASE_S0)[0, 3], abs=5e-5)
    assert "truth" not in json.dumps(doc["mocap"])  # the sidecar was not read
    mocap, _ = tables.read_table(out / "mocap.parquet", tables.MOCAP)
    assert set(mocap["body"]) == {"base", "tip_ring"}
    assert res.valid_frames["tip"] == int(
        json.loads((out / "ingest.json").read_text())["cameras"]["tip"]["groundtruth_valid_frames"]
    )
    assert "ingested" in res.summary() and "offset +0.43" in res.summary()


def test_given_offset_gives_exact_groundtruth(tmp_path: Path) -> None:
    root = make_trial(tmp_path / "t", offset=OFFSET_S)
    res = run_ingest(root, IngestParams(), tmp_path / "out")
    assert res.sync_source == "trial.yaml" and res.offset_s == OFFSET_S
    gt, _ = tables.read_table(tmp_path / "out" / "groundtruth.parquet", tables.GROUNDTRUTH)
    t_true = np.round((T_START_S + np.arange(N_FRAMES) / 30.0) * 1e9).astype(np.int64)
    d_t, d_R = pose_errors(gt, t_true)
    # left: base jitter averaged over 121 samples, CSV rounding (1e-6 mm / 1e-6), linear interpolation
    assert d_t < 1e-4 and d_R < 1e-4, (d_t, d_R)


def test_fixed_base(tmp_path: Path) -> None:
    base = BaseSpec(fixed=Mount.from_matrix(T_W_BASE @ T_BASE_S0))
    gt_spec = GroundTruthSpec(
        file="take.csv",
        base=base,
        bodies=[BodySpec(camera="tip", rigid_body="tip_ring", body_to_camera=Mount.from_matrix(T_B_C))],
    )
    root = make_trial(tmp_path / "t", offset=OFFSET_S, groundtruth=gt_spec)
    run_ingest(root, None, tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "ingest.json").read_text())
    assert doc["base"]["source"] == "fixed"
    gt, _ = tables.read_table(tmp_path / "out" / "groundtruth.parquet", tables.GROUNDTRUTH)
    d_t, _ = pose_errors(gt, np.round((T_START_S + np.arange(N_FRAMES) / 30.0) * 1e9).astype(np.int64))
    assert d_t < 1e-5


def test_failure_leaves_no_partial_output(tmp_path: Path) -> None:
    gt_spec = GroundTruthSpec(
        file="take.csv",
        base=BaseSpec(rigid_body="base"),
        bodies=[BodySpec(camera="tip", rigid_body="nobody")],
    )
    root = make_trial(tmp_path / "t", offset=0.0, groundtruth=gt_spec)
    out = tmp_path / "out"
    with pytest.raises(
        TrialError, match=r"groundtruth\.bodies\[0\]\.rigid_body: rigid body 'nobody' not found"
    ):
        run_ingest(root, IngestParams(), out)
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["t"]  # no temporary left behind either
    # an earlier good output survives a failed re-run untouched
    out.mkdir()
    (out / "ingest.json").write_text("{}")
    with pytest.raises(TrialError):
        run_ingest(root, IngestParams(), out)
    assert [p.name for p in out.iterdir()] == ["ingest.json"]


def test_static_video_refuses_auto_sync(tmp_path: Path) -> None:
    root = make_trial(tmp_path / "t", static_video=True)
    with pytest.raises(SyncError, match=r"set sync\.offset_s in trial\.yaml"):
        run_ingest(root, IngestParams(sync_max_frames=40), tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda s: s.replace("tags:", "colour: red\ntags:"), r"colour: unknown key 'colour'"),
        (lambda s: s.replace("  file: take.csv\n", ""), r"groundtruth\.file: required field missing"),
        (lambda s: s.replace("segment: seg1", "segment: seg7"), r"cameras\[0\]\.segment: found 'seg7'"),
        (
            lambda s: s.replace("video: tip.mp4", "video: missing.mp4"),
            r"cameras\[0\]\.video: file 'missing\.mp4'",
        ),
    ],
)
def test_bad_trial_yaml_writes_nothing(tmp_path: Path, edit: Any, match: str) -> None:
    root = tmp_path / "t"
    root.mkdir()
    src = make_trial(tmp_path / "src", offset=0.0)
    for p in src.iterdir():
        if p.is_file():
            shutil.copy(p, root / p.name)
    (root / "trial.yaml").write_text(edit((src / "trial.yaml").read_text()))
    with pytest.raises(TrialError, match=match):
        run_ingest(root, IngestParams(), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_calibration_longer_than_video(tmp_path: Path) -> None:
    cam = CameraSpec(
        name="tip",
        segment="seg1",
        video="tip.mp4",
        intrinsics="intrinsics.yaml",
        calibration=CalibrationSpec(first_frame=0, last_frame=N_FRAMES - 1),
    )
    root = make_trial(tmp_path / "t", offset=0.0, cameras=[cam])
    with pytest.raises(TrialError, match=r"cameras\[0\]\.calibration\.last_frame: found 179, expected fewer"):
        run_ingest(root, None, tmp_path / "out")


def test_params_are_validated() -> None:
    from softpipe.errors import ConfigError
    from softpipe.params import parse_params

    with pytest.raises(ConfigError, match="max_gap_s"):
        parse_params(IngestParams, {"max_gap_s": -1})
    with pytest.raises(ConfigError, match="unknown_key"):
        parse_params(IngestParams, {"unknown_key": 1})


def test_exported_ingest_schema_is_current() -> None:
    path = REPO / "schemas" / "ingest.schema.json"
    assert path.is_file(), "run 'softpipe schemas export'"
    assert json.loads(path.read_text()) == JSON_SCHEMAS["ingest"]()


def test_cli_ingest(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = make_trial(tmp_path / "t", offset=OFFSET_S)
    (tmp_path / "params.yaml").write_text("ingest:\n  max_gap_s: 0.5\nestimate: {}\n")

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "softpipe.cli", "ingest", *args],
            capture_output=True,
            text=True,
            check=False,
        )

    res = cli(str(root), "--out", str(tmp_path / "out"), "--params", str(tmp_path / "params.yaml"))
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("ingested ") and res.stdout.count("\n") == 1
    # with max_gap_s 0.5 the 0.32 s occlusion is bridged: every frame has ground truth
    assert "tip 180/180 frames with ground truth" in res.stdout
    assert json.loads((tmp_path / "out" / "ingest.json").read_text())["params"]["max_gap_s"] == 0.5
    (tmp_path / "bad.yaml").write_text("ingest:\n  max_gap: 0.5\n")
    res = cli(str(root), "--out", str(tmp_path / "out2"), "--params", str(tmp_path / "bad.yaml"))
    assert res.returncode == 1 and res.stderr.startswith("softpipe: error: ") and "max_gap" in res.stderr
    assert not (tmp_path / "out2").exists()


# ----------------------------------------------------------------------------- simulated trial


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Any]:
    """The simulator's demo trial, made small (320x240, 73 frames) to keep the test quick."""
    import dataclasses

    presets = pytest.importorskip("softpipe.sim.presets")
    camera = pytest.importorskip("softpipe.sim.camera")
    simulate = pytest.importorskip("softpipe.stages.simulate")
    plan = presets.study_plans("demo", 0)[0]
    plan = dataclasses.replace(
        plan,
        camera=camera.PinholeCamera.pi_camera_v2(320, 240),
        write_bag=True,
        motion=dataclasses.replace(plan.motion, n_t=60, calib_frames=15),
    )
    root = simulate.write_trial(plan, tmp_path_factory.mktemp("sim"))
    out = root.parent / "interim"
    return root, out, run_ingest(root, IngestParams(), out)


def test_simulated_trial_offset_within_5ms(simulated: tuple[Path, Path, Any]) -> None:
    root, _, res = simulated
    truth = json.loads((root / "truth" / "truth.json").read_text())
    assert res.sync_source == "auto"
    assert abs(res.offset_s - truth["clock"]["offset_s"]) <= 0.005, (res.offset_s, truth["clock"]["offset_s"])
    assert res.confidence >= 0.1


def test_simulated_groundtruth_matches_truth(simulated: tuple[Path, Path, Any]) -> None:
    import pandas as pd

    root, out, _ = simulated
    gt, _ = tables.read_table(out / "groundtruth.parquet", tables.GROUNDTRUTH)
    ref = pd.read_parquet(root / "truth" / "camera_poses.parquet")
    m = gt.merge(ref, on=["camera", "frame"], suffixes=("", "_true"))
    assert len(m) == len(ref) == len(gt)
    ok = m["valid"].to_numpy()
    assert ok.mean() > 0.9  # a short occlusion gap may remove a few frames
    cols = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
    est = transform_from_pose7(m.loc[ok, cols].to_numpy())
    tru = transform_from_pose7(m.loc[ok, [c + "_true" for c in cols]].to_numpy())
    d_t = np.linalg.norm(est[:, :3, 3] - tru[:, :3, 3], axis=1)
    d_R = Rotation.from_matrix(np.einsum("nji,njk->nik", est[:, :3, :3], tru[:, :3, :3])).magnitude()
    # The simulated mocap has 0.15 mm / 0.08 deg noise per sample; the rest is the offset error.
    assert np.median(d_t) < 5e-4 and d_t.max() < 2e-3, (np.median(d_t), d_t.max())
    assert np.median(d_R) < 4e-3 and d_R.max() < 1e-2, (np.median(d_R), d_R.max())


def test_ros2_bag_groundtruth_matches_motive_csv(simulated: tuple[Path, Path, Any], tmp_path: Path) -> None:
    """The same take as a ROS2 bag (vrpn topics, Unix-epoch stamps): same ground truth as from the CSV."""
    import yaml

    root, out_csv, res = simulated
    truth = json.loads((root / "truth" / "truth.json").read_text())
    doc = yaml.safe_load((root / "trial.yaml").read_text())
    for cam in doc["cameras"]:
        for key in ("video", "timestamps", "intrinsics"):
            cam[key] = str(root / cam[key])  # absolute paths are taken as they are
    gt_doc = doc["groundtruth"]
    gt_doc["file"] = str(root / "run")
    gt_doc["base"]["rigid_body"] = "/vrpn_client_node/base/pose"
    for body in gt_doc["bodies"]:
        body["rigid_body"] = f"/vrpn_client_node/{body['rigid_body']}/pose"
    # the bag's clock is the CSV's plus an epoch: the same offset, shifted
    doc["sync"]["offset_s"] = res.offset_s + truth["clock"]["bag_epoch_ns"] * 1e-9
    (tmp_path / "bag_trial").mkdir()
    (tmp_path / "bag_trial" / "trial.yaml").write_text(yaml.safe_dump(doc))
    run_ingest(tmp_path / "bag_trial", IngestParams(), tmp_path / "out")
    info = json.loads((tmp_path / "out" / "ingest.json").read_text())
    assert info["mocap"]["format"] == "ros2"
    a, _ = tables.read_table(out_csv / "groundtruth.parquet", tables.GROUNDTRUTH)
    b, _ = tables.read_table(tmp_path / "out" / "groundtruth.parquet", tables.GROUNDTRUTH)
    ok = a["valid"].to_numpy() & b["valid"].to_numpy()
    assert ok.mean() > 0.9
    cols = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
    # the CSV rounds to 1e-6 mm and 1e-6 per quaternion component; the bag holds doubles
    np.testing.assert_allclose(a.loc[ok, cols].to_numpy(), b.loc[ok, cols].to_numpy(), atol=2e-5)


def test_real_motive_export_interpolated_at_frame_times(shared_data: Path, tmp_path: Path) -> None:
    """A real Motive 1.22 export (60 Hz, Euler angles, cm): frames on and between its samples."""
    from scipy.spatial.transform import Slerp

    from softpipe.sources.motive import read_motive_csv

    src = shared_data / "motive_csv" / "rigid-body-motion__optitrack_v1.22_euler_240to60hz.csv"
    root = tmp_path / "real"
    root.mkdir()
    shutil.copy(src, root / "take.csv")
    body = read_motive_csv(root / "take.csv").bodies["RigidBody 02"]
    # 40 fps frames from 0.5 s: every 1.5 samples, so they fall alternately on and between samples
    t_frames = body.t_ns[30] + np.arange(60) * 25_000_000
    t_frames = (t_frames // 1000) * 1000  # the MP4 time base is 1 us
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (48, 64), dtype=np.uint8)
    write_video(root / "cam.mp4", [img] * t_frames.size, t_frames)
    write_intrinsics(
        root / "intrinsics.yaml",
        Intrinsics(64, 48, [[50, 0, 32], [0, 50, 24], [0, 0, 1]], np.zeros(5), "radtan", "test"),
    )
    spec = TrialSpec(
        schema_version=1,
        robot=RobotSpec(segments=[SegmentSpec(name="s", length_m=0.2, delta_radius_m=0.02)]),
        cameras=[CameraSpec(name="cam", segment="s", video="cam.mp4", intrinsics="intrinsics.yaml")],
        groundtruth=GroundTruthSpec(
            file="take.csv",
            base=BaseSpec(rigid_body="RigidBody 01"),
            bodies=[
                BodySpec(camera="cam", rigid_body="RigidBody 02", body_to_camera=Mount.from_matrix(T_B_C))
            ],
        ),
        sync=SyncSpec(offset_s=0.0),
    )
    (root / "trial.yaml").write_text(dump_trial_yaml(spec))
    run_ingest(root, IngestParams(), tmp_path / "out")
    gt, _ = tables.read_table(tmp_path / "out" / "groundtruth.parquet", tables.GROUNDTRUTH)
    doc = json.loads((tmp_path / "out" / "ingest.json").read_text())
    assert doc["mocap"]["length_unit"] == "cm" and doc["base"]["static"]["samples"] > 50
    assert gt["valid"].all()
    base_pose = doc["base"]["T_W_S0"]
    T_W_S0 = transform_from_pose7([base_pose[k] for k in ("tx", "ty", "tz", "qw", "qx", "qy", "qz")])
    # the expected body pose at each frame, computed from the two samples around it
    T_W_B = transform_from_pose7(body.pose)
    j = np.searchsorted(body.t_ns, t_frames, side="right") - 1
    w = (t_frames - body.t_ns[j]) / (body.t_ns[j + 1] - body.t_ns[j])
    expected = []
    for jj, ww in zip(j, w, strict=True):
        rot = Slerp([0.0, 1.0], Rotation.from_matrix(T_W_B[[jj, jj + 1], :3, :3]))([ww]).as_matrix()[0]
        pos = (1 - ww) * T_W_B[jj, :3, 3] + ww * T_W_B[jj + 1, :3, 3]
        expected.append(invert_transform(T_W_S0) @ transform_from_rt(rot, pos) @ T_B_C)
    est = transform_from_pose7(gt[["tx", "ty", "tz", "qw", "qx", "qy", "qz"]].to_numpy())
    np.testing.assert_allclose(est, np.array(expected), atol=1e-9)
    assert np.sum(np.abs(w - 0.5) < 1e-3) == 30  # half of the frames lie halfway between samples


def test_map_video_is_indexed_and_one_of_another_size_is_refused(tmp_path: Path) -> None:
    root = make_trial(tmp_path / "t")
    frames = render(camera_body_pose(np.full(12, T_START_S)) @ T_B_C)
    write_video(root / "tip_map.mp4", frames, np.arange(12) * 33_333_333, fps_nominal=30.0)
    spec = parse_trial_yaml((root / "trial.yaml").read_text())
    cams = [c.model_copy(update={"map_video": "tip_map.mp4"}) for c in spec.cameras]
    (root / "trial.yaml").write_text(dump_trial_yaml(spec.model_copy(update={"cameras": cams})))
    res = run_ingest(root, IngestParams(), tmp_path / "out")
    doc = json.loads((res.out_dir / "ingest.json").read_text())
    assert doc["cameras"]["tip"]["map_video"]["frames"] == 12
    small = [np.ascontiguousarray(f[::2, ::2]) for f in frames]
    write_video(root / "tip_map.mp4", small, np.arange(12) * 33_333_333, fps_nominal=30.0)
    with pytest.raises(
        TrialError, match=r"cameras\[0\]\.map_video: tip_map.mp4 is \d+x\d+; expected the trial video's"
    ):
        run_ingest(root, IngestParams(), tmp_path / "out2")
    assert not (tmp_path / "out2").exists()
