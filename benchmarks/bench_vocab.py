"""What vocabulary shape does to ORB-SLAM3: file size, load time, tracked fraction, speed (JSON).

Each candidate (k, L) is trained on softpipe's default training set (scikit-image photographs and
their warped views), or read from ``--vocab-dir`` when already built there, then ORB-SLAM3 tracks
the rendered bending-tip sequence of tests/test_orbslam3.py ``--runs`` times.

    python benchmarks/bench_vocab.py --vocab-dir /tmp/vocabs --runs 3 --width 640
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.test_orbslam3 import bending_trajectory, intrinsics, sequence, umeyama_sim3_rmse

from softpipe.slam import vocab as V
from softpipe.slam.orbslam3 import OrbSlam3Backend

CANDIDATES = ((10, 4), (6, 5), (5, 6), (4, 7), (3, 8))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vocab-dir", type=Path, default=Path("/tmp/softpipe-vocabs"))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--pace-fps", type=float, default=0.0)
    ap.add_argument("--only", default="", help="comma-separated kxL, e.g. 10x4,4x7")
    args = ap.parse_args()
    args.vocab_dir.mkdir(parents=True, exist_ok=True)
    cands = [tuple(map(int, c.split("x"))) for c in args.only.split(",") if c] or list(CANDIDATES)
    intr = intrinsics(args.width, args.width * 3 // 4)
    n_calib = 30
    poses = bending_trajectory(n_calib=n_calib, n_traj=120)
    frames = sequence(poses, intr)
    sets = None
    results = []
    for k, L in cands:
        path = args.vocab_dir / f"orb_vocab_k{k}_L{L}.txt"
        build_s = None
        if not path.is_file():
            if sets is None:
                sets = V.descriptors_of(V.default_training_images())
            t0 = time.perf_counter()
            V.write_text(V.build_vocabulary(sets, k, L), path)
            build_s = time.perf_counter() - t0
        voc = V.read_text(path)
        params = {"vocabulary": path, "pace": "rate", "pace_fps": args.pace_fps, "trajectory_start": n_calib}
        load = OrbSlam3Backend().run([], intr, params).info["timings"]["load_s"]
        runs = []
        for _ in range(args.runs):
            tr = OrbSlam3Backend().run(frames, intr, params)
            ok = tr.state == "ok"
            rmse = umeyama_sim3_rmse(tr.T_slam_C[ok, :3, 3], poses[ok, :3, 3])[0] if ok.sum() > 3 else None
            runs.append({
                "tracked_fraction": float(ok.mean()),
                "tracked_fraction_bending": float(ok[n_calib:].mean()),
                "rmse_sim3_m": rmse,
                "frames_per_s": tr.info["timings"]["frames_per_s"],
                "map_segments": tr.info["map_segments"],
            })  # fmt: skip
        bend = [r["tracked_fraction_bending"] for r in runs]
        results.append({
            "k": k, "L": L, "nodes": voc.n_nodes, "words": voc.n_words,
            "direct_index_nodes": k ** max(L - 4, 0),  # ORB-SLAM3 matches inside level L-4 nodes
            "bytes": path.stat().st_size, "build_s": build_s, "load_s": load,
            "tracked_fraction_bending_mean": float(np.mean(bend)),
            "tracked_fraction_bending_min": float(np.min(bend)),
            "frames_per_s_mean": float(np.mean([r["frames_per_s"] for r in runs])), "runs": runs,
        })  # fmt: skip
    report = {"width": args.width, "pace_fps": args.pace_fps, "frames": len(frames), "results": results}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
