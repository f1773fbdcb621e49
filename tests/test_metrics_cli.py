"""``softpipe metrics``: JSON and table output checked against values computed here and by evo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evo import main_ape
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from softpipe.cli import app
from softpipe.sources.trajectory import Trajectory, write_euroc, write_tum
from tests.conftest import REPO

runner = CliRunner()


def make_files(tmp_path: Path) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """gt.tum and est.tum: the estimate is the ground truth shifted by c = (0.3, 0, 0.4) m, 1 ms late."""
    n = 50
    rng = np.random.default_rng(3)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=3).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    t = 10**9 + np.arange(n, dtype=np.int64) * 33_333_333
    est = T.copy()
    est[:, :3, 3] += [0.3, 0.0, 0.4]
    gt_path = write_tum(tmp_path / "gt.tum", Trajectory(t, T))
    est_path = write_tum(tmp_path / "est.tum", Trajectory(t + 1_000_000, est))
    return gt_path, est_path, T, est


def invoke_json(*args: str) -> dict:
    res = runner.invoke(app, ["metrics", *args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_json_known_offset(tmp_path: Path) -> None:
    gt, est, T, _ = make_files(tmp_path)
    out = invoke_json(str(gt), str(est))
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert out["pairs"] == 50 and out["align"] == "none" and out["sim3_scale"] is None
    assert out["ape_translation_rmse_m"] == pytest.approx(0.5, rel=1e-9)  # |(0.3, 0, 0.4)|
    assert out["e_t_percent"] == pytest.approx(100 * 0.5 / length, rel=1e-9)
    assert out["e_R"] == pytest.approx(0.0, abs=1e-12)
    assert out["e_theta_z_rad"] == pytest.approx(0.0, abs=1e-12)
    assert out["ape_rotation_rmse_rad"] == pytest.approx(0.0, abs=1e-12)
    assert out["rpe_translation_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert out["rpe_rotation_rmse_rad"] == pytest.approx(0.0, abs=1e-12)
    assert set(out["ape_translation_m"]) == {"rmse", "mean", "median", "std", "min", "max", "sse"}


def test_json_sim3_matches_evo(tmp_path: Path) -> None:
    gt, _, T, est = make_files(tmp_path)
    rng = np.random.default_rng(4)
    est = est.copy()
    est[:, :3, 3] = 0.7 * est[:, :3, 3] + rng.normal(scale=0.01, size=(len(est), 3))
    t = 10**9 + np.arange(len(T), dtype=np.int64) * 33_333_333
    est_path = write_euroc(tmp_path / "est.csv", Trajectory(t + 3_000_000, est))  # EuRoC CSV, detected
    out = invoke_json(str(gt), str(est_path), "--align", "sim3", "--max-dt", "0.005")
    ref_e = file_interface.read_tum_trajectory_file(str(gt))
    est_e = file_interface.read_euroc_csv_trajectory(str(est_path))
    ref_e, est_e = evo_sync.associate_trajectories(ref_e, est_e, max_diff=0.005)
    res = main_ape.ape(
        ref_e, est_e, evo_metrics.PoseRelation.translation_part, align=True, correct_scale=True
    )
    assert out["pairs"] == 50
    assert out["ape_translation_rmse_m"] == pytest.approx(res.stats["rmse"], rel=1e-9)
    assert out["ape_translation_m"]["max"] == pytest.approx(res.stats["max"], rel=1e-9)
    assert out["sim3_scale"] == pytest.approx(
        np.cbrt(np.linalg.det(res.np_arrays["alignment_transformation_sim3"][:3, :3]))
    )


def test_max_dt_excludes_late_poses(tmp_path: Path) -> None:
    gt, est, _, _ = make_files(tmp_path)  # the estimate is 1 ms late
    res = runner.invoke(app, ["metrics", str(gt), str(est), "--max-dt", "0.0005", "--json"])
    assert res.exit_code != 0
    assert "0 pose pairs within 0.0005 s" in str(res.exception)


def test_table_output(tmp_path: Path) -> None:
    gt, est, _, _ = make_files(tmp_path)
    res = runner.invoke(app, ["metrics", str(gt), str(est), "--align", "se3", "--delta", "2"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0] == f"{est} vs {gt}"
    e_t_line = next(line for line in lines if line.strip().startswith("e_t "))
    assert float(e_t_line.split()[1]) == pytest.approx(0.0, abs=1e-6)  # SE(3) alignment removes the shift
    assert any(line.strip().startswith("RPE translation [m] d=2") for line in lines)


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "softpipe.cli", *args], capture_output=True, text=True, cwd=REPO, check=False
    )


def test_errors_are_one_line_and_exit_1(tmp_path: Path) -> None:
    gt, est, _, _ = make_files(tmp_path)
    bad = tmp_path / "bad.tum"
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0\n")
    res = run_cli("metrics", str(gt), str(bad))
    assert res.returncode == 1
    assert (
        res.stderr.strip()
        == f"softpipe: error: {bad} line 2: TUM rows have 8 numbers (timestamp tx ty tz qx qy qz qw), found 6"
    )
    res = run_cli("metrics", str(gt), str(est), "--align", "rigid")
    assert res.returncode == 1
    assert "--align: expected one of none, se3, sim3, scale, origin, found 'rigid'" in res.stderr
