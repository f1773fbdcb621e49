"""Speed and accuracy of the rotation-only odometry that bridges frames SLAM lost (JSON on stdout).

    python benchmarks/bench_rotation.py [--trial sim_traj1_L015_p0] [--sizes 640x480,960x540] [--repeat 2]
        [--pair-models rotation,essential]

Renders one paper-sim trial (default: a 0.15 m robot, where ORB-SLAM3 loses its track) at each
size with the preset's field of view, decodes its video to gray once (timed apart), and times
:func:`softpipe.slam.rotation.relative_rotations` over the trajectory frames (best of
``--repeat``). Accuracy: per-pair angle against the simulator's true relative rotations, and the
error of the chain from the straight start. frames/s = trajectory frames / wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from softpipe.geometry import matrix_from_quat_wxyz, rotation_angle
from softpipe.sim.presets import study_plans
from softpipe.slam.rotation import relative_rotations
from softpipe.sources.intrinsics import read_intrinsics
from softpipe.sources.video import iter_frames
from softpipe.stages.simulate import write_trial


def run(trial: str, width: int, height: int, repeat: int, work: Path, pair_model: str) -> dict[str, object]:
    plan = next(p for p in study_plans("paper-sim", 0) if p.name == trial)
    cam = plan.camera.resized(width, height)
    plan = dataclasses.replace(plan, name=f"{trial}_{width}x{height}", camera=cam)
    raw = work / plan.name if (work / plan.name).is_dir() else write_trial(plan, work)
    t0 = plan.motion.calib_frames
    intr = read_intrinsics(raw / "intrinsics.yaml")
    start = time.perf_counter()
    frames = [img for _, img in iter_frames(raw / "tip.mp4", gray=True)]
    decode_s = time.perf_counter() - start
    traj = frames[t0:]
    best = math.inf
    rel = None
    for _ in range(repeat):
        start = time.perf_counter()
        rel = relative_rotations(traj, intr.K, intr.dist, intr.model, pair_model=pair_model)
        best = min(best, time.perf_counter() - start)
    assert rel is not None
    truth = pd.read_parquet(raw / "truth" / "camera_poses.parquet").sort_values("frame")
    R_t = matrix_from_quat_wxyz(truth[["qw", "qx", "qy", "qz"]].to_numpy())
    frame = truth["frame"].to_numpy()
    R_t = R_t[(frame >= t0) & (frame < len(frames))]
    true_rel = np.einsum("nji,njk->nik", R_t[1:], R_t[:-1])  # R_{C_k C_{k-1}} = R_k^T R_{k-1}
    ok = rel.measured[1:]
    err = rotation_angle(np.einsum("nji,njk->nik", rel.R[1:][ok], true_rel[ok]))
    chain = np.eye(3)
    chain_err = []
    for k in range(1, len(rel.R)):
        if not rel.measured[k]:
            break
        chain = chain @ rel.R[k].T
        chain_err.append(rotation_angle(chain.T @ (R_t[0].T @ R_t[k])))
    n = len(traj)
    return {
        "trial": trial,
        "size": f"{width}x{height}",
        "pair_model": pair_model,
        "frames": n,
        "decode_s": round(decode_s, 3),
        "decode_frames_per_s": round(len(frames) / decode_s, 1),
        "odometry_s": round(best, 3),
        "odometry_frames_per_s": round(n / best, 1),
        "odometry_ms_per_frame": round(1000 * best / n, 2),
        "pairs_measured": int(ok.sum()),
        "pairs": n - 1,
        "median_inliers": float(np.median(rel.inliers[1:][ok])) if ok.any() else 0.0,
        "pair_error_mrad": {
            "median": round(1000 * float(np.median(err)), 3),
            "p95": round(1000 * float(np.percentile(err, 95)), 3),
            "max": round(1000 * float(err.max()), 3),
        },
        "chain_error_mrad": {
            "end": round(1000 * chain_err[-1], 2) if chain_err else None,
            "max": round(1000 * max(chain_err), 2) if chain_err else None,
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trial", default="sim_traj1_L015_p0")
    ap.add_argument("--sizes", default="640x480,960x540")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--pair-models", default="rotation", help="comma-separated: rotation, essential")
    a = ap.parse_args(argv)
    load_before = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory(prefix="bench_rotation_") as tmp:
        results = []
        for size in a.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            for pair_model in a.pair_models.split(","):
                results.append(run(a.trial, w, h, a.repeat, Path(tmp), pair_model))
    doc = {
        "benchmark": "rotation odometry",
        "cpus": os.cpu_count(),
        "load_avg_before": load_before,
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "results": results,
    }
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
