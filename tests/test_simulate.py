"""The simulate stage writes trial folders that softpipe's own readers (and rosbags, PyAV) accept."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pytest

from softpipe.errors import SimulationError
from softpipe.geometry import invert_transform, transform_from_mount, transform_from_pose7
from softpipe.sim.motion import Motion, SegmentMotion, trajectory
from softpipe.sim.presets import TrialPlan, demo, paper_sim
from softpipe.sources.tables import read_table
from softpipe.stages.simulate import TRUTH_POSES, TRUTH_Q, run_simulate, write_trial
from tests.conftest import REPO


def _small(seed: int = 0, name: str = "small") -> TrialPlan:
    """The demo trial cut to 10 calibration + 24 trajectory frames (fast to render)."""
    plan = demo(seed)[0]
    motion = Motion(
        (SegmentMotion(trajectory("traj2"), 0.11, elongation=0.08),), n_t=24, calib_frames=10, baseline_m=0.05
    )
    return dataclasses.replace(plan, name=name, motion=motion, dropped_frames=2)


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_trial(_small(), tmp_path_factory.mktemp("sim"))


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_layout(trial: Path) -> None:
    names = {p.name for p in trial.iterdir()}
    assert {"trial.yaml", "tip.mp4", "tip_pts.txt", "take.csv", "intrinsics.yaml", "run", "truth"} <= names
    assert {p.name for p in (trial / "truth").iterdir()} == {
        "truth.json",
        "q.parquet",
        "camera_poses.parquet",
    }
    assert not list(trial.parent.glob(".*")), "no temporary folders are left behind"


def test_trial_yaml_loads_and_carries_the_tags(trial: Path) -> None:
    from softpipe.sources.trial import load_trial

    t = load_trial(trial)
    tags = t.spec.tags
    for key in ("trajectory", "length", "start_pose", "scene", "deformation", "d", "theta_max"):
        assert key in tags
    assert tags["deformation"] == "rod-sag" and tags["scene"] == "cage"
    truth = json.loads((trial / "truth" / "truth.json").read_text())
    assert tags["theta_max"] == pytest.approx(max(truth["theta_max_rad"].values()), abs=1e-6)


def test_video_decodes_to_the_written_frames_and_pts(trial: Path) -> None:
    from softpipe.sources.video import read_timestamps_file

    t_file = read_timestamps_file(trial / "tip_pts.txt")
    with av.open(str(trial / "tip.mp4")) as c:
        stream = c.streams.video[0]
        pts = [int(f.pts) for f in c.decode(stream) if f.pts is not None]
        tb = stream.time_base
    truth = json.loads((trial / "truth" / "truth.json").read_text())
    assert len(pts) == len(t_file) == truth["frames_written"] == 34 - 2
    assert tb is not None
    np.testing.assert_array_equal(np.array([int(p * tb * 10**9) for p in pts]), t_file)
    assert len(truth["dropped_motion_frames"]) == 2
    assert np.diff(t_file).max() > 1.5e9 / 30  # the drop shows as a long frame interval


def test_motive_csv_parses_and_matches_the_truth(trial: Path) -> None:
    from softpipe.sources.motive import read_motive_csv

    data = read_motive_csv(trial / "take.csv")
    assert data.format_version == "1.23" and data.length_unit == "mm" and data.rate_hz == pytest.approx(120.0)
    assert set(data.bodies) == {"base", "tip_ring"}
    truth = json.loads((trial / "truth" / "truth.json").read_text())
    offset_s = truth["clock"]["offset_s"]
    ring = data.bodies["tip_ring"]
    assert not ring.valid.all(), "occlusion gaps are expected on the ring"
    poses, _ = read_table(trial / "truth" / "camera_poses.parquet", TRUTH_POSES)
    # Ground truth at a frame from the CSV alone: the mocap sample at t_camera + offset.
    T_W_S0 = transform_from_mount(**truth["T_W_S0"])
    T_B_C = transform_from_mount(**truth["body_to_camera"]["tip_ring"])
    errors = []
    for _, row in poses.iterrows():
        t_mocap = row.t_camera_ns + offset_s * 1e9
        i = int(np.searchsorted(ring.t_ns, t_mocap)) - 1
        if not (ring.valid[i] and ring.valid[i + 1]):
            continue
        # Camera positions at the two samples around the frame, interpolated linearly in time.
        a, b = (invert_transform(T_W_S0) @ transform_from_pose7(ring.pose[j]) @ T_B_C for j in (i, i + 1))
        alpha = (t_mocap - ring.t_ns[i]) / (ring.t_ns[i + 1] - ring.t_ns[i])
        p = (1 - alpha) * a[:3, 3] + alpha * b[:3, 3]
        errors.append(np.linalg.norm(p - row[["tx", "ty", "tz"]].to_numpy(float)))
    assert len(errors) >= 20
    assert max(errors) < 0.001  # 0.15 mm position noise, 0.08 deg rotation noise over a 1-3 cm lever
    t = data.bodies["base"].t_ns
    assert t[0] / 1e9 < offset_s and t[-1] / 1e9 > offset_s + poses.t_camera_ns.max() / 1e9


def test_ros2_bag_opens_with_rosbags(trial: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([trial / "run"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts.keys() == {"/vrpn_client_node/base/pose", "/vrpn_client_node/tip_ring/pose"}
    from softpipe.sources.motive import read_motive_csv

    ring = read_motive_csv(trial / "take.csv").bodies["tip_ring"]
    assert counts["/vrpn_client_node/tip_ring/pose"] == int(ring.valid.sum())


def test_truth_tables(trial: Path) -> None:
    q, _ = read_table(trial / "truth" / "q.parquet", TRUTH_Q)
    poses, meta = read_table(trial / "truth" / "camera_poses.parquet", TRUTH_POSES)
    assert meta["softpipe.frames"] == "S0->C"
    truth = json.loads((trial / "truth" / "truth.json").read_text())
    t0 = truth["t0_frame"]
    # The robot is straight at t0, at S0: the tip camera sits at (0, 0, L0) with S0's axes.
    np.testing.assert_allclose(q.loc[q.frame == t0, ["dx", "dy", "dl"]].to_numpy(), 0.0, atol=1e-12)
    p = poses.loc[poses.frame == t0, ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]].to_numpy()[0]
    np.testing.assert_allclose(p, [0, 0, 0.11, 1, 0, 0, 0], atol=1e-9)
    # Before t0 the base moves along S0 x only.
    early = poses[poses.frame < t0]
    assert early.tx.min() < -0.04 and np.abs(early[["ty", "tz"]].to_numpy() - [0, 0.11]).max() < 1e-9
    assert (q.dl > 0).any()


def test_same_seed_same_bytes_other_seed_differs(trial: Path, tmp_path: Path) -> None:
    again = write_trial(_small(), tmp_path / "a")
    assert _digest(again) == _digest(trial)
    other = write_trial(_small(seed=1), tmp_path / "b")
    assert _digest(other)["tip.mp4"] != _digest(trial)["tip.mp4"]


def test_unknown_study_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match=r"--study: found 'paper'; expected one of"):
        run_simulate("paper", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_length_must_be_positive() -> None:
    with pytest.raises(SimulationError, match=r"lengths_m: found 0.0; expected lengths > 0 m"):
        paper_sim(0, lengths_m=(0.0,))


def test_impossible_geometry_writes_nothing(tmp_path: Path) -> None:
    plan = _small()
    long_motion = Motion((SegmentMotion(trajectory("traj1"), 1.0),), n_t=24, calib_frames=10, baseline_m=0.05)
    seg = dataclasses.replace(plan.segments[0], length_m=1.0)
    cam = dataclasses.replace(plan.cameras[0], arc_length_m=1.0)
    bad = dataclasses.replace(plan, segments=(seg,), cameras=(cam,), motion=long_motion, deformation="pcc")
    with pytest.raises(SimulationError, match=r"outside the free space .* of the cage scene"):
        write_trial(bad, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_camera_beyond_its_segment() -> None:
    plan = _small()
    with pytest.raises(SimulationError, match=r"arc_length_m=0.2; expected in \(0, 0.11\] m"):
        dataclasses.replace(plan, cameras=(dataclasses.replace(plan.cameras[0], arc_length_m=0.2),))


def test_cli_unknown_study_exits_1(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "softpipe.cli", "simulate", "--study", "x", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=False,
    )
    assert res.returncode == 1
    assert "--study: found 'x'" in res.stderr
    assert not (tmp_path / "o").exists()


def test_truth_table_columns(trial: Path) -> None:
    df = pd.read_parquet(trial / "truth" / "q.parquet")
    assert list(df.columns) == ["frame", "t_camera_ns", "segment", "dx", "dy", "dl"]
    df = pd.read_parquet(trial / "truth" / "camera_poses.parquet")
    assert list(df.columns) == ["camera", "frame", "t_camera_ns", "tx", "ty", "tz", "qw", "qx", "qy", "qz"]


def test_plan_bad_deformation() -> None:
    with pytest.raises(SimulationError, match=r"deformation 'fem'; expected one of"):
        dataclasses.replace(_small(), deformation="fem")


def test_plan_bad_segment_length() -> None:
    plan = _small()
    with pytest.raises(SimulationError, match=r"segment seg1 length_m=0.0; expected > 0 m"):
        dataclasses.replace(plan, segments=(dataclasses.replace(plan.segments[0], length_m=0.0),))


def test_plan_bad_delta_radius() -> None:
    plan = _small()
    with pytest.raises(SimulationError, match=r"delta_radius_m=0.5; expected 0 < d < L0 = 0.11 m"):
        dataclasses.replace(plan, segments=(dataclasses.replace(plan.segments[0], delta_radius_m=0.5),))


def test_plan_camera_on_missing_segment() -> None:
    plan = _small()
    with pytest.raises(SimulationError, match=r"camera tip on segment 3; no such segment"):
        dataclasses.replace(plan, cameras=(dataclasses.replace(plan.cameras[0], segment=3),))


def test_bad_jobs(tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match=r"--jobs: found 0; expected >= 1"):
        run_simulate("demo", tmp_path, jobs=0)


def test_out_is_a_file(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SimulationError, match=r"--out: .* exists and is not a folder"):
        run_simulate("demo", f)


def test_errors_of_other_modules_name_the_trial(tmp_path: Path) -> None:
    plan = dataclasses.replace(_small(), crf=99)  # the video writer refuses crf > 51
    with pytest.raises(SimulationError, match=r"trial small: crf: expected 0..51, found 99"):
        run_simulate("demo", tmp_path, plans=[plan])
    assert list(tmp_path.iterdir()) == []


def test_drops_never_hit_the_straight_start_t0() -> None:
    # The same draws as before the rule, except that a drop on t0 moves to the last kept frame before it.
    from softpipe.stages.simulate import _Timeline

    plan = paper_sim(0)[0]
    m = plan.motion
    n, t0 = m.n_frames, m.calib_frames
    moved = 0
    for seed in range(400):
        ref = np.random.default_rng(seed)
        ref.normal(0.0, 5e-5, n)
        drawn = set(ref.choice(np.arange(10, n - 10), plan.dropped_frames, replace=False).tolist())
        kept = set(_Timeline(plan, np.random.default_rng(seed)).frame_ids.tolist())
        assert t0 in kept
        dropped = set(range(n)) - kept
        assert len(dropped) == plan.dropped_frames
        if t0 in drawn:
            moved += 1
            assert dropped == (drawn - {t0}) | {max(set(range(10, t0)) - drawn)}
        else:
            assert dropped == drawn
    assert moved > 0  # the rule was exercised


def test_a_map_video_is_written_and_named_and_changes_nothing_else(trial: Path, tmp_path: Path) -> None:
    from softpipe.sources.trial import load_trial
    from softpipe.sources.video import index_video
    from softpipe.stages.simulate import add_map_videos

    mapped = write_trial(dataclasses.replace(_small(), map_frames=60), tmp_path / "with")
    loaded = load_trial(mapped)
    assert loaded.files("tip").map_video == mapped / "tip_map.mp4"
    index = index_video(mapped / "tip_map.mp4")
    assert (index.n_frames, index.width, index.height) == (60, 640, 360)
    # Its own random stream: every other file is the trial written without it, byte for byte.
    plain, with_map = _digest(trial), _digest(mapped)
    assert with_map.pop("tip_map.mp4") and with_map.pop("trial.yaml") != plain.pop("trial.yaml")
    assert with_map == plain
    # Added afterwards to a copy of the plain folder: the same video, and trial.yaml names it.
    copy = tmp_path / "copy" / trial.name
    copy.parent.mkdir()
    subprocess.run(["cp", "-r", str(trial), str(copy)], check=True)
    assert add_map_videos(dataclasses.replace(_small(), map_frames=60), copy) == [copy / "tip_map.mp4"]
    assert _digest(copy)["tip_map.mp4"] == _digest(mapped)["tip_map.mp4"]
    assert load_trial(copy).files("tip").map_video == copy / "tip_map.mp4"
    assert add_map_videos(dataclasses.replace(_small(), map_frames=60), copy) == []  # already there
