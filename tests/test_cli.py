from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from softpipe import __version__
from softpipe.cli import app
from tests.conftest import REPO


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "softpipe.cli", *args], capture_output=True, text=True, cwd=REPO, check=False
    )


def test_version() -> None:
    res = run_cli("--version")
    assert res.returncode == 0
    assert res.stdout.strip() == f"softpipe {__version__}"


def test_help_lists_stages() -> None:
    res = run_cli("--help")
    assert res.returncode == 0
    for stage in ("ingest", "estimate", "evaluate", "report", "simulate", "metrics"):
        assert stage in res.stdout


def test_every_command_has_help_with_an_example() -> None:
    import typer.main

    group = typer.main.get_command(app)
    for name, cmd in group.commands.items():  # type: ignore[attr-defined]
        if hasattr(cmd, "commands"):
            continue
        assert cmd.help and "Example:" in cmd.help, f"'softpipe {name}' help lacks an example"


def test_usage_error_exits_nonzero() -> None:
    res = run_cli("ingest")
    assert res.returncode == 2
    assert "Missing argument" in res.stderr or "Missing" in res.stderr


@pytest.mark.parametrize("name", ["frames", "mocap", "groundtruth", "slam", "shape", "backbone"])
def test_exported_table_schemas_are_current(name: str) -> None:
    from softpipe.schemas import all_schemas

    path = REPO / "schemas" / f"{name}.schema.json"
    assert path.is_file(), f"{path} missing: run 'softpipe schemas export'"
    assert json.loads(path.read_text()) == all_schemas()[name], (
        f"{path} is stale: run 'softpipe schemas export'"
    )


def test_all_exported_schemas_are_current() -> None:
    from softpipe.schemas import all_schemas

    for name, doc in all_schemas().items():
        path = REPO / "schemas" / f"{name}.schema.json"
        assert path.is_file() and json.loads(path.read_text()) == doc, (
            f"{path} missing or stale: run 'softpipe schemas export'"
        )


def test_estimate_prints_each_cameras_tracking_scale_and_baseline(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    import softpipe.stages.estimate as est

    cams = {
        "tip": {
            "tracked_fraction": 0.36,
            "bridged_fraction": 0.64,
            "scale": 3.031,
            "scale_source": "calibration",
            "parallax": {"median_ratio": 0.0087},
        },
        "cam2": {
            "tracked_fraction": 1.0,
            "scale": 0.5,
            "scale_source": "kinematics",
            "parallax": {"fraction": None},
        },
    }
    seen = {}

    def fake(interim: Path, params: object, out: Path) -> object:
        seen["interim"], seen["out"] = interim, out
        return est.EstimateResult(out, cams, 119, 1.5, ["camera tip: lost"])

    monkeypatch.setattr(est, "run_estimate", fake)
    res = CliRunner().invoke(app, ["estimate", str(tmp_path), "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert seen == {"interim": tmp_path, "out": tmp_path / "o"}
    lines = res.stdout.splitlines()
    assert (
        "tip: tracked 36.0 %, bridged by rotation odometry 64.0 %, scale 3.031 (calibration), "
        "baseline 0.9 % of the scene depth" in lines
    )
    assert "cam2: tracked 100.0 %, scale 0.5 (kinematics)" in lines
    assert "warning: camera tip: lost" in res.stderr
