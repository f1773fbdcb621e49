"""benchmarks/parallax_budget.py: the estimate-side budget it reads or recomputes, and its tables."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from softpipe.geometry import pose7_from_transform
from softpipe.slam.parallax import parallax_budget
from tests._bench import load_bench

bench = load_bench("parallax_budget")
POSE = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]


def _sideways(n: int, step: float) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step
    return T


def test_the_estimate_budget_is_recomputed_from_the_stages_tables(tmp_path: Path) -> None:
    processed, interim, raw = tmp_path / "processed", tmp_path / "interim", tmp_path / "raw"
    for d in (processed, interim, raw):
        d.mkdir()
    (raw / "intrinsics.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: tip\n"
        "camera_matrix: {rows: 3, cols: 3, data: [533.33, 0, 319.5, 0, 533.33, 239.5, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
    )
    (interim / "ingest.json").write_text(json.dumps({"cameras": {"tip": {"width": 640, "height": 480}}}))
    # frames 0..9 move 1 cm a frame; SLAM posed 1..9 (frame 0 not initialised); t0 = 4; the
    # projection gives frames 4..9, 5 mm further along x than SLAM
    T = _sideways(10, 0.01)
    s0 = pose7_from_transform(T)
    s0[0] = np.nan
    pd.DataFrame(
        {"camera": "tip", "frame": np.arange(10), **{f"s0_{c}": s0[:, i] for i, c in enumerate(POSE)}}
    ).to_parquet(processed / "slam.parquet")
    projected = T[4:].copy()
    projected[:, 0, 3] += 0.005
    p7 = pose7_from_transform(projected)
    pd.DataFrame(
        {"camera": "tip", "frame": np.arange(4, 10), **{c: p7[:, i] for i, c in enumerate(POSE)}}
    ).to_parquet(processed / "shape.parquet")
    info = {
        "tracked_fraction": 1.0,
        "scale": 1.0,
        "trajectory_start_frame": 4,
        "intrinsics": "intrinsics.yaml",
        "backend_info": {"wide_start": {"scene_depth_m": 0.5}},
    }
    (processed / "estimate.json").write_text(json.dumps({"cameras": {"tip": info}}))
    got = bench.estimate_budget(processed, interim, raw)["tip"]
    want = parallax_budget(np.concatenate([T[1:4], projected]), 3, 0.5, np.degrees(np.arctan(240 / 533.33)))
    assert {k: got[k] for k in want} == pytest.approx(want)
    # frame j (4..9) is 0.01 j + 0.005 from frame 1, the first SLAM posed: / 0.5 m
    assert got["median_ratio"] == pytest.approx(np.median((np.arange(4, 10) * 0.01 + 0.005 - 0.01) / 0.5))
    # a budget the stage wrote is read as it is
    info["parallax"] = {"fraction": 0.25}
    (processed / "estimate.json").write_text(json.dumps({"cameras": {"tip": info}}))
    assert bench.estimate_budget(processed, interim, raw)["tip"] == {"fraction": 0.25}


def test_lengths_average_both_budgets_and_count_the_trials_tracked() -> None:
    def row(
        length: float, truth: float, est: float | None, tracked: float, mapped: float
    ) -> dict[str, object]:
        return {
            "cell": f"traj1_L{round(length * 100):03d}",
            "length_m": length,
            "truth": {"fraction": truth, "median_ratio": truth / 10, "scene_depth_m": 3.0},
            "estimate": {
                "fraction": est,
                "median_ratio": None if est is None else est / 10,
                "scene_depth_m": 3.2,
            },
            "tracked": tracked,
            "tracked_map_video": mapped,
        }

    rows = [row(0.15, 0.1, 0.2, 0.3, 1.0), row(0.15, 0.3, None, 0.96, 0.9), row(1.0, 1.0, 1.0, 1.0, 1.0)]
    short, long_ = bench.summarise(rows, "length_m")
    assert short["length_m"] == 0.15 and short["cameras"] == 2
    assert short["truth_fraction"] == pytest.approx(0.2) and short["estimate_fraction"] == pytest.approx(0.2)
    assert short["truth_median_ratio"] == pytest.approx(0.02) and short["estimate_scene_depth_m"] == 3.2
    assert short["tracked_95"] == "1/2" and short["tracked_map_video_95"] == "1/2"
    assert long_["tracked_95"] == "1/1"
    table = bench.markdown({"by_length": [short, long_]})
    assert "| 0.15 | 2 | 0.20 / 0.20 | 0.0200 / 0.0200 | 3.00 / 3.20 | 1/2 / 1/2 |" in table
