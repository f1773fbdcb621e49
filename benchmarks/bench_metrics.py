"""Time of softpipe.metrics against evo on the same trajectories, and their largest disagreement.

Builds a random reference and a noisy, scaled estimate of ``--poses`` poses, associates them and
computes APE (translation, rotation angle) and RPE (delta 1) with each alignment, once with
:func:`softpipe.metrics.compare_trajectories` and once with evo (``sync.associate_trajectories``,
``main_ape.ape``, ``main_rpe.rpe``). Prints one JSON object per alignment: best-of-``--repeat``
seconds of each and the largest relative difference of the four RMSE figures.
Usage: ``python benchmarks/bench_metrics.py [--poses N] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from evo import main_ape, main_rpe
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core import trajectory as evo_trajectory
from scipy.spatial.transform import Rotation

from softpipe.metrics import compare_trajectories
from softpipe.sources.trajectory import Trajectory


def make_pair(n: int, seed: int = 0) -> tuple[Trajectory, Trajectory]:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    E = T.copy()
    E[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.02, size=(n, 3))).as_matrix() @ T[:, :3, :3]
    E[:, :3, 3] = 0.5 * T[:, :3, 3] + rng.normal(scale=0.002, size=(n, 3))
    t = np.arange(n, dtype=np.int64) * 33_333_333
    return Trajectory(t, T), Trajectory(t + 1_000_000, E)


def evo_rmse(ref: Trajectory, est: Trajectory, align: str) -> dict[str, float]:
    r = evo_trajectory.PoseTrajectory3D(poses_se3=list(ref.T), timestamps=ref.t_s)
    e = evo_trajectory.PoseTrajectory3D(poses_se3=list(est.T), timestamps=est.t_s)
    r, e = evo_sync.associate_trajectories(r, e, max_diff=0.01)
    kw = {"align": align != "none", "correct_scale": align == "sim3"}
    rel = evo_metrics.PoseRelation
    frames = evo_metrics.Unit.frames
    out = {
        "ape_translation_rmse_m": main_ape.ape(
            copy.deepcopy(r), copy.deepcopy(e), rel.translation_part, **kw
        ),
        "ape_rotation_rmse_rad": main_ape.ape(
            copy.deepcopy(r), copy.deepcopy(e), rel.rotation_angle_rad, **kw
        ),
        "rpe_translation_rmse_m": main_rpe.rpe(
            copy.deepcopy(r), copy.deepcopy(e), rel.translation_part, delta=1, delta_unit=frames, **kw
        ),
        "rpe_rotation_rmse_rad": main_rpe.rpe(
            copy.deepcopy(r), copy.deepcopy(e), rel.rotation_angle_rad, delta=1, delta_unit=frames, **kw
        ),
    }
    return {k: float(v.stats["rmse"]) for k, v in out.items()}


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, value = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - t)
    return best, value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    ref, est = make_pair(args.poses)
    for align in ("none", "se3", "sim3"):
        t_ours, ours = best_of(lambda a=align: compare_trajectories(ref, est, align=a), args.repeat)
        t_evo, theirs = best_of(lambda a=align: evo_rmse(ref, est, a), args.repeat)
        diff = max(abs(ours[k] - v) / max(abs(v), 1e-300) for k, v in theirs.items())
        row = {
            "poses": args.poses,
            "align": align,
            "softpipe_s": round(t_ours, 4),
            "evo_s": round(t_evo, 4),
            "speedup": round(t_evo / t_ours, 1),
            "max_rel_diff": diff,
        }
        sys.stdout.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
