from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from softpipe.sources import tables
from softpipe.sources.tables import write_json, write_table
from softpipe.stages.report import ReportParams, aggregate_rows, load_results, run_report, summary_rows

POSE = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]


def _metrics(e_t_slam: float, e_t_proj: float, tags: dict[str, object]) -> dict[str, object]:
    cam = {
        "slam": {"e_t_percent": e_t_slam, "e_R": 0.2, "e_theta_z_rad": 0.05},
        "projected": {"e_t_percent": e_t_proj, "e_R": 0.1, "e_theta_z_rad": 0.04},
        "oracle_sim3": {"e_t_percent": 0.5, "e_R": 0.1, "e_theta_z_rad": 0.03},
        "frames_evaluated": 118,
        "frames_evaluated_projected": 119,
        "frames_total": 120,
        "tracked_fraction": 0.99,
        "covered_fraction": 1.0,
        "parallax_median_ratio": 0.0314,
        "scale": 1.02,
        "scale_source": "calibration",
    }
    return {
        "status": "ok",
        "backend": "orbslam3",
        "tags": tags,
        "cameras": {"tip": cam},
        "sync": {
            "offset_s": 0.25,
            "confidence": 0.9,
            "lags_s": [0.0, 0.25, 0.5],
            "correlation": [0.1, 0.9, 0.2],
        },
    }


def _series(n: int = 30) -> pd.DataFrame:
    rows = []
    t = np.arange(n) * 33_333_333
    for kind, noise in (("groundtruth", 0.0), ("slam", 0.01), ("projected", 0.003)):
        for k in range(n):
            a = 0.3 * np.sin(k / n * np.pi)
            rows.append(
                {
                    "camera": "tip",
                    "frame": k,
                    "t_ns": int(t[k]),
                    "kind": kind,
                    "tx": 0.05 * np.sin(a) + noise,
                    "ty": 0.0,
                    "tz": 0.15 - noise,
                    "qw": np.cos(a / 2),
                    "qx": 0.0,
                    "qy": np.sin(a / 2),
                    "qz": 0.0,
                    "valid": True,
                }
            )
    return pd.DataFrame(rows)


def _snapshots() -> pd.DataFrame:
    s = np.linspace(0, 0.15, 10)
    rows = []
    for frame in (0, 15, 29):
        for kind in ("estimate", "truth"):
            for si in s:
                rows.append(
                    {
                        "frame": frame,
                        "kind": kind,
                        "segment": "seg1",
                        "s": si,
                        "x": 0.01 * frame / 29 * si / 0.15,
                        "y": 0.0,
                        "z": si,
                    }
                )
    return pd.DataFrame(rows)


@pytest.fixture()
def trials_dir(tmp_path: Path) -> Path:
    root = tmp_path / "trials"
    for name, (es, ep, traj) in {
        "a": (9.0, 1.0, "traj1"),
        "b": (7.0, 3.0, "traj1"),
        "c": (5.0, 2.0, "traj2"),
    }.items():
        d = root / name
        d.mkdir(parents=True)
        write_json(d / "metrics.json", _metrics(es, ep, {"trajectory": traj, "length": 0.15}))
        write_table(d / "series.parquet", tables.SERIES, _series())
        write_table(d / "snapshots.parquet", tables.SNAPSHOTS, _snapshots())
    bad = root / "broken"
    bad.mkdir()
    write_json(
        bad / "failed.json",
        {"status": "failed", "stage": "estimate", "reason": "camera tip never initialised"},
    )
    return root


def test_summary_and_aggregates_are_right(trials_dir: Path) -> None:
    rows = summary_rows(load_results(trials_dir))
    assert [(r["trial"], r["status"]) for r in rows] == [
        ("a", "ok"),
        ("b", "ok"),
        ("broken", "failed"),
        ("c", "ok"),
    ]
    aggs = {(a["group"], a["value"]): a for a in aggregate_rows(rows, ["trajectory", "length", "backend"])}
    t1 = aggs[("trajectory", "traj1")]
    assert t1["n"] == 2
    assert t1["e_t_projected_mean"] == pytest.approx(2.0)
    assert t1["e_t_projected_std"] == pytest.approx(np.std([1.0, 3.0], ddof=1))
    assert (t1["e_t_slam_min"], t1["e_t_slam_max"]) == (7.0, 9.0)
    every = aggs[("all", "all trials")]
    assert every["n"] == 3 and every["e_t_slam_mean"] == pytest.approx(7.0)
    assert ("trajectory × length × backend", "traj2 / 0.15 / orbslam3") in aggs


def test_report_writes_every_file(trials_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = run_report(trials_dir, ReportParams(), out)
    assert res.trials == 4 and res.failed == 1
    for name in (
        "index.html",
        "report.pdf",
        "summary.csv",
        "summary.md",
        "aggregates.csv",
        "aggregates.md",
        "summary.json",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "report.pdf").read_bytes().startswith(b"%PDF")
    html = (out / "index.html").read_text()
    assert "camera tip never initialised" in html
    assert "<th>baseline / depth (SLAM maps from 2 %)</th>" in html and "<td>3.1 %</td>" in html
    assert "http://" not in html.replace("http://www.w3.org", "") and "https://" not in html
    # 3 ok trials x (trajectory, errors, shape, sync) figures
    assert html.count('<img src="data:image/png;base64,') == 12
    csv = pd.read_csv(out / "summary.csv")
    assert set(csv["trial"]) == {"a", "b", "c", "broken"}
    ok = csv[csv["trial"] == "a"].iloc[0]
    assert (ok["tracked_fraction"], ok["covered_fraction"], ok["frames_evaluated_projected"]) == (
        0.99,
        1.0,
        119,
    )
    md = (out / "summary.md").read_text()
    assert "| covered (SLAM + bridged) | baseline / depth (SLAM maps from 2 %) |" in md
    assert "| 99.0 % | 100.0 % | 3.1 % | 118 / 119 of 120 |" in md
    assert ok["parallax_median_ratio"] == 0.0314
    errors = pd.read_csv(out / "plots" / "errors.csv")
    a = errors[errors["trial"] == "a"]
    assert len(a) == 30
    # the slam series is offset by (+0.01, 0, -0.01) m from the ground truth in the fixture
    assert np.allclose(a["e_t_slam_mm"], 1000 * np.sqrt(2) * 0.01, rtol=1e-5)
    dvc = json.loads((out / "summary.json").read_text())
    assert dvc["a/tip"]["e_t_projected"] == 1.0 and dvc["failed"] == 1


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_html_renders_in_headless_chromium(trials_dir: Path, tmp_path: Path) -> None:
    browser = _chromium()
    if browser is None:
        pytest.skip("headless Chromium not installed (Debian package 'chromium'; .ci/run installs it)")
    out = tmp_path / "out"
    run_report(trials_dir, ReportParams(pdf=False), out)
    profile = tmp_path / "profile"
    cmd = [
        browser,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=5000",
        "--dump-dom",
        (out / "index.html").as_uri(),
    ]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    m = re.search(r'data-images-total="(\d+)"[^>]*data-images-loaded="(\d+)"', dom)
    assert m, "the page's load script did not run"
    assert int(m.group(1)) == 12 and int(m.group(2)) == 12, f"figures loaded: {m.group(2)}/{m.group(1)}"
    # the summary table holds the numbers of metrics.json
    table = dom[dom.index('id="summary-table"') : dom.index("</table>", dom.index('id="summary-table"'))]
    cells = re.findall(r"<td>([^<]*)</td>", table)
    for value in ("9", "1", "7", "3", "5", "2", "0.2", "0.1", "0.05", "0.04"):
        assert value in cells, value
    assert any("camera tip never initialised" in c for c in cells)
