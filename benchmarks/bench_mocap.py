"""Throughput of the Motive CSV reader on a generated 5-rigid-body export.

Writes a Motive 1.23 CSV (5 rigid bodies, quaternions, millimetres, 2 % occlusion) with
:func:`softpipe.sources.motive.write_motive_csv` into a temporary folder, reads it back with
:func:`read_motive_csv` a few times and prints one JSON object: rows, bytes, best and median
read time, rows/s and MB/s. Usage: ``python benchmarks/bench_mocap.py [--rows N] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from softpipe.sources.mocap import BodyTrack
from softpipe.sources.motive import read_motive_csv, write_motive_csv


def make_bodies(rows: int, n_bodies: int = 5, rate_hz: float = 240.0, seed: int = 0) -> dict[str, BodyTrack]:
    """Smooth random-walk poses (metres) with 2 % of samples occluded, on a shared frame grid."""
    rng = np.random.default_rng(seed)
    t_ns = np.rint(np.arange(rows) * (1e9 / rate_hz)).astype(np.int64)
    bodies = {}
    for b in range(n_bodies):
        pos = np.cumsum(rng.normal(0.0, 1e-4, (rows, 3)), axis=0) + rng.uniform(-1.0, 1.0, 3)
        rotvec = np.cumsum(rng.normal(0.0, 1e-3, (rows, 3)), axis=0)
        q = Rotation.from_rotvec(rotvec).as_quat()[:, [3, 0, 1, 2]]
        pose = np.concatenate([pos, q], axis=1)
        valid = rng.random(rows) > 0.02
        err = np.abs(rng.normal(2e-4, 5e-5, rows))
        bodies[f"body{b + 1}"] = BodyTrack(f"body{b + 1}", t_ns, pose, valid, mean_marker_error_m=err)
    return bodies


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", type=int, default=400_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench_5_bodies.csv"
        t0 = time.perf_counter()
        write_motive_csv(path, make_bodies(args.rows), rate_hz=240.0, length_unit="mm")
        write_s = time.perf_counter() - t0
        size = path.stat().st_size
        times, cpu = [], []
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            data = read_motive_csv(path)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        if len(data.bodies) != 5 or len(data.bodies["body1"]) != args.rows:
            raise RuntimeError(f"read back {len(data.bodies)} bodies / {len(data.bodies['body1'])} rows")
    best = min(times)
    print(
        json.dumps(
            {
                "benchmark": "read_motive_csv",
                "rows": args.rows,
                "rigid_bodies": 5,
                "bytes": size,
                "write_s": round(write_s, 3),
                "read_best_s": round(best, 4),
                "read_median_s": round(statistics.median(times), 4),
                "rows_per_s": round(args.rows / best),
                "mb_per_s": round(size / best / 1e6, 1),
                # CPU seconds over all threads: less sensitive than wall time to other load on the machine.
                "read_cpu_s": round(min(cpu), 4),
                "rows_per_cpu_s": round(args.rows / min(cpu)),
                "cpu_count": os.cpu_count(),
                "load_avg_1min": round(os.getloadavg()[0], 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
