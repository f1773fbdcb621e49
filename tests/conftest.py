"""Shared fixtures: the real third-party files in ../shared/data (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _shared_data_dir() -> Path:
    env = os.environ.get("SOFTPIPE_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Folder of real Motive CSVs, ROS bags and a Pi video; the test skips when it is missing."""
    path = _shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real third-party data not found at {path} (set SOFTPIPE_SHARED_DATA)")
    return path
