"""Throughput of the Algorithm-1 projection: batched Levenberg–Marquardt against the scipy reference.

For 1 and 3 extensible segments (random camera mounts, cameras at 60 % of the proximal segments
and at the tip of the last) it builds a trial-like trajectory of N frames (sinusoidal Δx, Δy,
δL), computes the exact camera poses, adds SLAM-like noise (default 1 mm, 0.01 rad), and times
``project(..., method="batched")`` on all N frames (best of ``--repeat``) and
``method="scipy"`` on the first ``--scipy-frames`` frames (reported per frame). It prints one
JSON object: frames/s of each path (frames, and segment-frames = frames x segments), speedup,
max |Δq| between the paths on the common frames, wall and CPU seconds (and rates per CPU second),
and whether the targets (batched >= 50,000 frames/s per segment, >= 30x scipy, max |Δq| < 1e-8 m)
are met, judged on CPU time (wall time on a shared machine counts other processes too).

numpy runs on one thread (set before numpy is imported). Usage:
``python benchmarks/bench_projection.py [--frames N] [--scipy-frames M] [--repeat K]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from softpipe.kinematics import Camera, Robot, Segment, camera_poses  # noqa: E402
from softpipe.projection import project  # noqa: E402

TARGET_SEGMENT_FRAMES_PER_S = 50_000.0
TARGET_SPEEDUP = 30.0
TARGET_MAX_DQ_M = 1e-8


def make_robot(n_segments: int, seed: int = 0) -> Robot:
    rng = np.random.default_rng(seed)
    segs = tuple(Segment(f"s{i}", 0.11 + 0.03 * i, 0.021 - 0.002 * i) for i in range(n_segments))
    cams = []
    for i, seg in enumerate(segs):
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        M[:3, 3] = rng.normal(0, 0.01, 3)
        cams.append(Camera(f"c{i}", i, seg.length_m * (1.0 if i == n_segments - 1 else 0.6), M))
    return Robot(segs, tuple(cams))


def trajectory(robot: Robot, n: int) -> np.ndarray:
    """q (n, nS, 3): several periods of sinusoids, θ up to ~1.2 rad, δL up to 10 % of L0."""
    k = np.arange(n) / n
    q = np.zeros((n, robot.n_segments, 3))
    for i, seg in enumerate(robot.segments):
        q[:, i, 0] = 1.2 * seg.delta_radius_m * np.sin(2 * math.pi * 20 * (1 + i) * k)
        q[:, i, 1] = 0.8 * seg.delta_radius_m * np.sin(2 * math.pi * 20 * (0.5 + i) * k + 0.3)
        q[:, i, 2] = 0.1 * seg.length_m * np.sin(2 * math.pi * 10 * k) ** 2
    return q


def noisy(T: np.ndarray, sigma_t: float, sigma_r: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = T.copy()
    shape = T.shape[:-2]
    dR = Rotation.from_rotvec(rng.normal(0, sigma_r, (math.prod(shape), 3))).as_matrix().reshape(*shape, 3, 3)
    out[..., :3, :3] = dR @ T[..., :3, :3]
    out[..., :3, 3] += rng.normal(0, sigma_t, (*shape, 3))
    return out


def timed(fn: Any, repeat: int) -> tuple[Any, float, float]:
    """Result, best wall seconds, CPU seconds of that run."""
    best_wall, best_cpu, result = math.inf, math.inf, None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if wall < best_wall:
            best_wall, best_cpu = wall, cpu
    return result, best_wall, best_cpu


def run_case(
    n_segments: int, frames: int, scipy_frames: int, repeat: int, sigma_t: float, sigma_r: float
) -> dict:
    robot = make_robot(n_segments)
    q = trajectory(robot, frames)
    T = noisy(camera_poses(q, robot), sigma_t, sigma_r)
    project(T[:100], robot)  # warm-up (imports, caches)
    batched, b_wall, b_cpu = timed(lambda: project(T, robot, method="batched"), repeat)
    m = min(scipy_frames, frames)
    ref, s_wall, s_cpu = timed(lambda: project(T[:m], robot, method="scipy"), 1)
    b_fps = frames / b_wall
    s_fps = m / s_wall
    return {
        "segments": n_segments,
        "batched": {
            "frames": frames,
            "seconds": b_wall,
            "cpu_seconds": b_cpu,
            "frames_per_s": b_fps,
            "segment_frames_per_s": b_fps * n_segments,
            "frames_per_cpu_s": frames / b_cpu,
            "segment_frames_per_cpu_s": frames / b_cpu * n_segments,
            "mean_iterations": float(batched.iterations.mean()),
            "max_iterations": int(batched.iterations.max()),
            "converged_fraction": float(batched.converged.mean()),
        },
        "scipy": {
            "frames": m,
            "seconds": s_wall,
            "cpu_seconds": s_cpu,
            "frames_per_s": s_fps,
            "segment_frames_per_s": s_fps * n_segments,
            "frames_per_cpu_s": m / s_cpu,
            "mean_residual_evaluations": float(ref.iterations.mean()),
            "converged_fraction": float(ref.converged.mean()),
        },
        "speedup": b_fps / s_fps,
        "speedup_cpu": (frames / b_cpu) / (m / s_cpu),
        "max_abs_dq_m": float(np.abs(batched.q[:m] - ref.q).max()),
        "rms_q_error_vs_truth_m": float(np.sqrt(np.mean((batched.q - q) ** 2))),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--scipy-frames", type=int, default=500)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--noise-t", type=float, default=1e-3, help="translation noise std, m")
    parser.add_argument("--noise-r", type=float, default=1e-2, help="rotation noise std, rad")
    args = parser.parse_args(argv)
    cases = [
        run_case(n, args.frames, args.scipy_frames, args.repeat, args.noise_t, args.noise_r) for n in (1, 3)
    ]
    # Judged on CPU time: the process runs on one core, and wall time also counts the time other
    # processes on a shared machine take the core away.
    meets = all(
        c["batched"]["segment_frames_per_cpu_s"] >= TARGET_SEGMENT_FRAMES_PER_S
        and c["speedup_cpu"] >= TARGET_SPEEDUP
        and c["max_abs_dq_m"] < TARGET_MAX_DQ_M
        for c in cases
    )
    out = {
        "benchmark": "projection",
        "numpy_threads": 1,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "noise": {"translation_m": args.noise_t, "rotation_rad": args.noise_r},
        "cases": cases,
        "targets": {
            "batched_segment_frames_per_s": TARGET_SEGMENT_FRAMES_PER_S,
            "speedup": TARGET_SPEEDUP,
            "max_abs_dq_m": TARGET_MAX_DQ_M,
        },
        "targets_judged_on": "cpu_seconds",
        "meets_targets": meets,
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
