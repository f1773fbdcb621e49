from __future__ import annotations

import json
import subprocess
import sys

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
