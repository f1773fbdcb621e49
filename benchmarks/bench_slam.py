"""SLAM backend throughput (JSON): frames/s per backend and resolution, decode excluded and included.

The sequence is the rendered bending-tip camera of tests/test_orbslam3.py (30 calibration + 120
bending frames). "decode excluded" feeds frames already in memory; "decode included" writes them
to an H.264 file once (softpipe.sources.video.write_video) and decodes it while the backend runs
(softpipe.sources.video.iter_frames), timed together. ORB-SLAM3 runs with its default pacing
(``pace: mapper``), at the fixed rate (``pace: rate``) and unpaced (``pace: none``, the tracker's
own speed). COLMAP is measured on
``--colmap-frames`` frames spread evenly over the sequence (offline SfM: about a second a frame).

    python benchmarks/bench_slam.py                 # all
    python benchmarks/bench_slam.py --backends orbslam3 --sizes 640x480
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.test_orbslam3 import bending_trajectory, intrinsics, sequence

from machine_info import CpuShare, describe
from softpipe.slam import get_backend
from softpipe.slam.orbslam3 import DEFAULTS as ORB_DEFAULTS
from softpipe.sources.video import iter_frames, write_video


def _measure(backend: str, frames, intr, params: dict) -> dict:  # type: ignore[no-untyped-def]
    with CpuShare() as cpu:
        t0 = time.perf_counter()
        tr = get_backend(backend).run(frames, intr, params)
        wall = time.perf_counter() - t0
    n = len(tr)
    return {
        "frames": n,
        "wall_s": wall,
        "frames_per_s": n / wall if wall > 0 else None,
        "tracked_fraction": tr.tracked_fraction,
        "backend_timings": {k: v for k, v in tr.info.get("timings", {}).items() if isinstance(v, float)},
        "cpu_percent": cpu.result,  # busy / idle / iowait / steal over the run, whole machine
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="orbslam3,colmap")
    ap.add_argument("--sizes", default="640x480,960x540")
    ap.add_argument("--colmap-frames", type=int, default=20)
    args = ap.parse_args()
    machine = describe()
    poses = bending_trajectory(n_calib=30, n_traj=120)
    rows = []
    for size in args.sizes.split(","):
        w, h = map(int, size.split("x"))
        intr = intrinsics(w, h)
        frames = sequence(poses, intr)
        with tempfile.TemporaryDirectory() as tmp:
            video = Path(tmp) / "seq.mp4"
            write_video(video, [f for _, f in frames], np.arange(len(frames)) * 33_333_333, crf=16)
            for backend in args.backends.split(","):
                variants: list[tuple[str, dict]] = []
                subset = frames
                if backend == "orbslam3":
                    variants = [(f"pace={ORB_DEFAULTS['pace']}", {"trajectory_start": 30}),
                                ("pace=rate", {"trajectory_start": 30, "pace": "rate"}),
                                ("pace=none", {"trajectory_start": 30, "pace": "none"})]  # fmt: skip
                elif backend == "colmap":
                    step = max(1, len(frames) // args.colmap_frames)
                    subset = frames[::step][: args.colmap_frames]  # spans the whole motion
                    variants = [("default", {})]
                for label, params in variants:
                    row = {"backend": backend, "size": size, "variant": label, "cpu_count": os.cpu_count()}
                    row["decode_excluded"] = _measure(backend, subset, intr, params)
                    keep = {i for i, _ in subset}
                    decoded = ((i, img) for i, img in iter_frames(video, gray=True) if i in keep)
                    row["decode_included"] = _measure(backend, decoded, intr, params)
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr)
    print(json.dumps({"sequence_frames": len(poses), "machine": machine, "results": rows}, indent=1))


if __name__ == "__main__":
    main()
