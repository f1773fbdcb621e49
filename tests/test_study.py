"""The study runner's selection and aggregation (benchmarks/study.py) on small fake stage outputs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from softpipe.errors import ConfigError
from tests._bench import load_bench

study = load_bench("study")


def _write(path: Path, doc: dict[str, Any]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    name = "failed.json" if doc.get("status") == "failed" else None
    (path / (name or doc.pop("_file"))).write_text(json.dumps(doc), encoding="utf-8")


def _metrics(tags: dict[str, Any], e_t: tuple[float, float], tracked: float) -> dict[str, Any]:
    part = lambda v: {"e_t_percent": v, "e_R": v / 100, "e_theta_z_rad": v / 1000}  # noqa: E731
    cam = {
        "slam": part(e_t[0]),
        "projected": part(e_t[1]),
        "tracked_fraction": tracked,
        "frames_evaluated": 100,
        "frames_total": 119,
        "scale_source": "calibration",
    }
    return {"_file": "metrics.json", "status": "ok", "tags": tags, "cameras": {"tip": cam}}


@pytest.fixture()
def fake_study(tmp_path: Path) -> tuple[list[Any], Path, Path, Path]:
    """Cell traj1/0.15: poses 0-2 evaluated (projected e_t 1, 2, 3 %; tracked 1.0, 0.96, 0.5), pose 3
    failed in estimate. Cell traj1/0.30: pose 0 evaluated (e_t 10 %, tracked 0.99)."""
    plans = study.select_plans("paper-sim", 0, r"traj1_L015_p[0-3]$|traj1_L030_p0$")
    interim, processed, trials = tmp_path / "interim", tmp_path / "processed", tmp_path / "trials"
    runs = {
        "sim_traj1_L015_p0": ((5.0, 1.0), 1.0),
        "sim_traj1_L015_p1": ((6.0, 2.0), 0.96),
        "sim_traj1_L015_p2": ((7.0, 3.0), 0.5),
        "sim_traj1_L030_p0": ((20.0, 10.0), 0.99),
    }
    for p in plans:
        tags = dict(p.tags)
        _write(interim / p.name, {"_file": "ingest.json", "sync": {"offset_s": 1.25}})
        if p.name in runs:
            e_t, tracked = runs[p.name]
            _write(trials / p.name, _metrics(tags, e_t, tracked))
            est = {"_file": "estimate.json", "status": "ok", "warnings": ["w1"], "timings_s": {"total": 9.5}}
            est["cameras"] = {
                "tip": {
                    "scale": 0.5,
                    "scale_source": "calibration",
                    "tracked_fraction": tracked,
                    # the bridge covers what SLAM lost, except on the half-tracked trial
                    "covered_fraction": 0.8 if tracked == 0.5 else 1.0,
                    "bridged_fraction": (0.3 if tracked == 0.5 else 1.0 - tracked),
                }
            }
            _write(processed / p.name, est)
        else:
            _write(processed / p.name, {"status": "failed", "stage": "estimate", "reason": "backend crashed"})
            _write(trials / p.name, {"status": "failed", "stage": "evaluate", "reason": "upstream estimate"})
    return plans, interim, processed, trials


def test_select_plans_by_regex() -> None:
    names = [p.name for p in study.select_plans("paper-sim", 0, "traj2_L100")]
    assert names == [f"sim_traj2_L100_p{i}" for i in range(7)]
    assert len(study.select_plans("paper-sim", 0, None)) == 63


def test_select_plans_bad_regex() -> None:
    with pytest.raises(ConfigError, match=r"--only: '\[' is not a regular expression"):
        study.select_plans("paper-sim", 0, "[")


def test_select_plans_no_match() -> None:
    with pytest.raises(ConfigError, match=r"--only: 'traj9' matches none of the 63 trials of paper-sim"):
        study.select_plans("paper-sim", 0, "traj9")


def test_run_study_unknown_backend(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"--backend: found 'replay'; expected one of"):
        study.run_study("paper-sim", "replay", tmp_path)


def test_records_join_metrics_estimate_and_failures(fake_study: tuple[list[Any], Path, Path, Path]) -> None:
    plans, interim, processed, trials = fake_study
    records, rows = study.trial_records(plans, interim, processed, trials)
    by = {r["trial"]: r for r in records}
    assert len(records) == len(rows) == 5
    ok = by["sim_traj1_L015_p1"]
    assert (ok["e_t_slam"], ok["e_t_projected"], ok["e_R_projected"]) == (6.0, 2.0, 0.02)
    assert (ok["scale"], ok["scale_source"], ok["warnings"], ok["estimate_s"]) == (
        0.5,
        "calibration",
        ["w1"],
        9.5,
    )
    assert ok["sync_offset_s"] == 1.25
    bad = by["sim_traj1_L015_p3"]
    assert bad["status"] == "failed"
    assert bad["reason"] == "evaluate: upstream estimate"
    assert bad["tags"] == {"trajectory": "traj1", "length": 0.15, "start_pose": 3}


def test_cells_known_answers(fake_study: tuple[list[Any], Path, Path, Path]) -> None:
    plans, interim, processed, trials = fake_study
    records, rows = study.trial_records(plans, interim, processed, trials)
    cells = {(c["trajectory"], c["length"]): c for c in study.cell_table(rows, records, study.PAPER_SIM)}
    c = cells[("traj1", 0.15)]
    assert (c["n_rows"], c["n_trials"], c["n_failed"]) == (3, 4, 1)
    # Projected e_t 1, 2, 3 %: mean 2, sample std 1; SLAM 5, 6, 7.
    assert c["e_t_projected"] == {"mean": 2.0, "std": 1.0, "min": 1.0, "max": 3.0}
    assert c["e_t_slam"]["mean"] == 6.0
    assert math.isclose(c["e_R_projected"]["mean"], 0.02)
    assert math.isclose(c["e_tz_slam"]["max"], 0.007)
    assert c["tracked_95"] == 0.5  # poses 0 and 1 of 4 (pose 2 tracked 50 %, pose 3 failed)
    assert c["covered_95"] == 0.5  # pose 2 covered 80 %, pose 3 failed
    assert c["paper"]["e_t_projected"] == 0.4 and c["paper"]["e_t_slam"] == 9
    c30 = cells[("traj1", 0.30)]
    assert c30["e_t_projected"] == {"mean": 10.0, "std": 0.0, "min": 10.0, "max": 10.0}
    assert c30["tracked_95"] == 1.0
    assert study._tracked_all(records) == 3 / 5
    assert study._tracked_all(records, "covered_fraction") == 3 / 5
    assert {r["trial"]: r["bridged_fraction"] for r in records}["sim_traj1_L015_p2"] == 0.3


def test_cell_of_only_failed_trials_is_listed(fake_study: tuple[list[Any], Path, Path, Path]) -> None:
    plans, interim, processed, trials = fake_study
    only_failed = [p for p in plans if p.name == "sim_traj1_L015_p3"]
    records, rows = study.trial_records(only_failed, interim, processed, trials)
    cells = study.cell_table(rows, records, study.PAPER_SIM)
    assert cells == [
        {
            "trajectory": "traj1",
            "length": 0.15,
            "n_rows": 0,
            "n_trials": 1,
            "n_failed": 1,
            "tracked_95": 0.0,
            "covered_95": 0.0,
        }
    ]


def test_tracked_cells_and_markdown(fake_study: tuple[list[Any], Path, Path, Path]) -> None:
    plans, interim, processed, trials = fake_study
    records, rows = study.trial_records(plans, interim, processed, trials)
    cells = {(c["trajectory"], c["length"]): c for c in study.tracked_cells(records, study.PAPER_SIM)}
    # Only poses 0 and 1 of traj1/0.15 tracked >= 95 %: projected e_t 1 and 2 %.
    c = cells[("traj1", 0.15)]
    assert (c["n_trials"], c["n_failed"], c["tracked_95"]) == (2, 0, 1.0)
    assert c["e_t_projected"]["mean"] == 1.5 and c["e_t_projected"]["max"] == 2.0
    doc = {"study": "paper-sim", "backend": "orbslam3", "n_trials": 5, "n_failed": 1, "tracked_95_all": 0.6}
    text = study.markdown(
        doc | {"cells": study.cell_table(rows, records, study.PAPER_SIM), "trials": records}
    )
    assert "| traj1 | 0.15 | 3/4 | 50 % | 50 % | 6 ± 1 (5, 7) | 2 ± 1 (1, 3) | 9 / 0.4 |" in text
    assert "Only the trials tracked >= 95 %:" in text


def test_parse_sets_nests_dotted_keys_and_reads_yaml_values() -> None:
    assert study.parse_sets(["orbslam3.pace_fps=0", "lambda_R=0.5", "bridge_lost=false"]) == {
        "orbslam3": {"pace_fps": 0},
        "lambda_R": 0.5,
        "bridge_lost": False,
    }
    with pytest.raises(ConfigError, match=r"--set: found 'pace_fps'; expected KEY=VALUE"):
        study.parse_sets(["pace_fps"])
