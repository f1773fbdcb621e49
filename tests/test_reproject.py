"""benchmarks/reproject.py: the replay files it writes and the cells it tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from softpipe.geometry import transform_from_pose7
from softpipe.sources.trajectory import read_tum
from tests._bench import load_bench

reproject = load_bench("reproject")


def test_replay_files_hold_the_tracked_frames_at_camera_clock_times(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 12
    quat = Rotation.random(n, random_state=1).as_quat()  # x, y, z, w
    slam = pd.DataFrame(
        {
            "camera": ["tip"] * n,
            "frame": np.arange(n),
            "state": ["ok"] * 5 + ["recently_lost"] * 3 + ["ok"] * 3 + ["lost"],
            "slam_tx": rng.normal(size=n),
            "slam_ty": rng.normal(size=n),
            "slam_tz": rng.normal(size=n),
            "slam_qw": quat[:, 3],
            "slam_qx": quat[:, 0],
            "slam_qy": quat[:, 1],
            "slam_qz": quat[:, 2],
        }
    )
    slam.loc[11, ["slam_tx", "slam_qw"]] = np.nan
    t_cam = 1_000_000_000 + np.arange(n) * 33_366_700 + rng.integers(0, 1000, n)
    frames = pd.DataFrame({"camera": ["tip"] * n, "frame": np.arange(n), "t_camera_ns": t_cam, "pts": 0})
    slam.to_parquet(tmp_path / "slam.parquet")
    frames.to_parquet(tmp_path / "frames.parquet")
    files = reproject.write_replay_files(
        tmp_path / "slam.parquet", tmp_path / "frames.parquet", tmp_path / "out"
    )
    assert list(files) == ["tip"]
    traj = read_tum(files["tip"])
    ok = np.r_[0:5, 8:11]
    assert np.abs(traj.t_ns - t_cam[ok]).max() <= 1  # TUM stores seconds with 9 decimals
    want = transform_from_pose7(slam.loc[ok, reproject.SLAM_POSE].to_numpy())
    np.testing.assert_allclose(traj.T, want, atol=1e-8)


def _record(trial: str, study: float, *variants: float) -> dict[str, object]:
    def errs(v: float) -> dict[str, dict[str, float]]:
        return {"tip": {"e_t_projected": v, "e_t_slam": 2 * v, "tracked_fraction": 1.0}}

    return {"trial": trial, "study": errs(study), "variants": [errs(v) for v in variants]}


def test_cells_average_the_trials_and_count_those_no_worse_than_the_paper() -> None:
    records = [
        _record("sim_traj1_L015_p0", 0.3, 0.2),
        _record("sim_traj1_L015_p1", 0.7, 0.4),  # cell means 0.5 and 0.3 against the paper's 0.4
        _record("sim_traj2_L100_p0", 0.5, 0.9),  # 0.5 and 0.9 against 0.6
        _record("lab_traj1_run1", 9.0, 9.0),  # not a paper-sim name: no cell
        {"trial": "sim_traj3_L030_p0", "study": _record("x", 0.1)["study"], "variants": [{"error": "boom"}]},
    ]
    table = reproject.cells(records, 1)
    assert [(c["trajectory"], c["length_m"], c["trials"]) for c in table] == [
        ("traj1", 0.15, 2),
        ("traj2", 1.0, 1),
        ("traj3", 0.3, 1),
    ]
    assert table[0]["study"] == pytest.approx(0.5) and table[0]["variants"] == [pytest.approx(0.3)]
    assert table[2]["study"] == pytest.approx(0.1) and table[2]["variants"] == [None]  # the failed variant
    assert reproject._cells_met(table, lambda c: c["study"]) == 2  # 0.5 > 0.4; 0.5 <= 0.6; 0.1 <= 0.5
    assert reproject._cells_met(table, lambda c: c["variants"][0]) == 1  # 0.3 <= 0.4 only
