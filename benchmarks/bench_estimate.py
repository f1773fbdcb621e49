"""Throughput of the whole estimate stage (JSON on stdout): frames/s per backend and resolution.

    python benchmarks/bench_estimate.py [--backends orbslam3,colmap] [--variant stride=1,pace=none ...]
        [--repeat N] [--colmap-frames 40] [--keep DIR]

Clips: the paper-sim trial sim_traj2_L030_p0 (60 calibration + 120 trajectory frames, room scene)
rendered at 640x480 (the preset) and at 960x540 (same 61.9 degree field of view), written as
trial folders and ingested; then ``run_estimate`` is timed, which decodes the H.264 video, runs
SLAM (in its child process, as in production), aligns to S0 and projects onto the PCC model.
frames/s = frames in the video / wall time of run_estimate, decode and process start included.
With ``--repeat N`` each variant is timed N times, interleaved, in one process (so from the second
run on the fork server of softpipe.stages.workers is already up, as in a batch of trials); a row
gives the median run, with every run's frames/s, tracked fraction and ORB-SLAM3 run count.

ORB-SLAM3 is run with its defaults (every frame, fed as soon as its own threads are idle and at
least 20 a second, ``estimate.orbslam3.pace: mapper``, see softpipe.slam.pacing) and with each
``--variant`` (``estimate.orbslam3`` keys, comma-separated ``key=value``, and the estimate group's
own keys as ``estimate.key=value``; by default the fixed rate
of 20 a second, ``pace=rate``, unpaced, ``pace=none``, and every second frame, ``stride=2``).
COLMAP runs on a short clip (``--colmap-frames`` frames: 2/3 calibration move, 1/3 trajectory) at
640x480 only: it is offline SfM at about a second a frame.
Targets for ORB-SLAM3 on a 2-core machine: >= 30 frames/s at 640x480 and >= 15 at 960x540.
Figures measured on a shared machine are provisional: the JSON's ``machine`` block (CPU model, load,
a fixed ORB-extraction yardstick; benchmarks/machine_info.py) and each run's ``cpu_percent``
(the host's ``steal`` among them) say what the machine gave.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from machine_info import CpuShare, describe
from softpipe.params import parse_params
from softpipe.sim.presets import TrialPlan, study_plans
from softpipe.stages.estimate import EstimateParams, run_estimate
from softpipe.stages.ingest import IngestParams, run_ingest
from softpipe.stages.simulate import write_trial

TRIAL = "sim_traj2_L030_p0"
TARGETS = {"640x480": 30.0, "960x540": 15.0}


def _plan(width: int, height: int, frames: int | None) -> TrialPlan:
    plan = next(p for p in study_plans("paper-sim", 0) if p.name == TRIAL)
    cam = plan.camera.resized(width, height)
    motion = plan.motion
    if frames is not None:
        calib = max(2 * frames // 3, 2)
        motion = dataclasses.replace(motion, calib_frames=calib, n_t=max(frames - calib, 2))
    return dataclasses.replace(
        plan, name=f"{TRIAL}_{width}x{height}_{frames or 'all'}", camera=cam, motion=motion
    )


def _prepare(work: Path, width: int, height: int, frames: int | None) -> Path:
    raw = write_trial(_plan(width, height, frames), work / "raw")
    interim = work / "interim" / raw.name
    run_ingest(raw, parse_params(IngestParams, {}), interim)
    return interim


def _time_estimate(interim: Path, out: Path, values: dict[str, Any]) -> dict[str, Any]:
    params = parse_params(EstimateParams, values)
    with CpuShare() as cpu:
        t0 = time.perf_counter()
        res = run_estimate(interim, params, out)
        wall = time.perf_counter() - t0
    doc = json.loads((out / "estimate.json").read_text(encoding="utf-8"))
    cams = doc["cameras"]
    frames = int(next(iter(cams.values()))["frames_total"])
    return {
        "frames": frames,
        "seconds": round(wall, 2),
        "frames_per_s": round(frames / wall, 1),
        "slam_s": {k: v for k, v in doc["timings_s"].items() if k.startswith("slam_")},
        "tracked_fraction": {c: round(v["tracked_fraction"], 3) for c, v in cams.items()},
        "slam_runs": {
            c: int(((v.get("backend_info") or {}).get("runs") or {}).get("count", 1)) for c, v in cams.items()
        },
        "scale_source": {c: v["scale_source"] for c, v in cams.items()},
        "warnings": len(res.warnings),
        "cpu_percent": cpu.result,  # busy / idle / iowait / steal over the run, whole machine
    }


def _summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from ``--repeat`` runs of a variant: the median run's figures, and every run's."""
    order = sorted(range(len(runs)), key=lambda i: runs[i]["frames_per_s"])
    row = dict(runs[order[len(order) // 2]])
    row["repeats"] = len(runs)
    row["frames_per_s_runs"] = [r["frames_per_s"] for r in runs]
    row["tracked_fraction_runs"] = [r["tracked_fraction"] for r in runs]
    row["slam_runs_runs"] = [r["slam_runs"] for r in runs]
    row["steal_percent_runs"] = [(r["cpu_percent"] or {}).get("steal") for r in runs]
    return row


def _variant(text: str) -> dict[str, Any]:
    """``'stride=1,pace=rate,pace_overlap_fall=null'`` -> ``{'stride': 1, 'pace': 'rate',
    'pace_overlap_fall': None}`` (each value read as YAML, as params.yaml would give it)."""
    out: dict[str, Any] = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"--variant {text!r}: expected comma-separated key=value items, found {item!r}")
        try:
            out[key.strip()] = yaml.safe_load(value.strip())
        except yaml.YAMLError as err:
            raise SystemExit(f"--variant {text!r}: {key.strip()}: {value!r} is not YAML ({err})") from err
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backends", default="orbslam3,colmap")
    ap.add_argument("--sizes", default="640x480,960x540", help="ORB-SLAM3 resolutions")
    ap.add_argument(
        "--variant",
        action="append",
        default=None,
        help="ORB-SLAM3 parameters to time beside the defaults, e.g. 'stride=2' or 'stride=2,pace=none', "
        "and estimate keys as 'estimate.KEY=VALUE', e.g. 'estimate.slam_max_width=960' "
        "(repeatable; default: pace=rate, pace=none and stride=2)",
    )
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="time each ORB-SLAM3 variant this many times, interleaved (rows give the median run)",
    )
    ap.add_argument("--colmap-frames", type=int, default=40)
    ap.add_argument("--keep", type=Path, default=None, help="keep the clips and outputs in this folder")
    a = ap.parse_args(argv)
    backends = a.backends.split(",")
    variants = [{}] + [_variant(v) for v in (a.variant or ["pace=rate", "pace=none", "stride=2"])]
    machine = describe()
    with tempfile.TemporaryDirectory(prefix="bench_estimate_") as tmp:
        work = a.keep or Path(tmp)
        results: list[dict[str, Any]] = []
        if "orbslam3" in backends:
            for size in a.sizes.split(","):
                w, h = (int(v) for v in size.split("x"))
                t0 = time.perf_counter()
                interim = _prepare(work, w, h, None)
                prep = round(time.perf_counter() - t0, 1)
                timed: list[list[dict[str, Any]]] = [[] for _ in variants]
                for rep in range(max(1, a.repeat)):  # interleaved: the machine's load hits every variant
                    for k, variant in enumerate(variants):
                        # "estimate.KEY" items set the estimate group's own keys, the rest its orbslam3 group.
                        top = {
                            k.removeprefix("estimate."): v
                            for k, v in variant.items()
                            if k.startswith("estimate.")
                        }
                        group = {k: v for k, v in variant.items() if not k.startswith("estimate.")}
                        values = {"backend": "orbslam3", "orbslam3": group, **top}
                        out = work / "processed" / f"{interim.name}_{k}_{rep}"
                        timed[k].append(_time_estimate(interim, out, values))
                for variant, runs in zip(variants, timed, strict=True):
                    row = {
                        "backend": "orbslam3",
                        "size": size,
                        "orbslam3": variant or "defaults",
                        "prepare_s": prep,
                    }
                    row |= _summarise(runs)
                    row["target_frames_per_s"] = TARGETS.get(size)
                    row["meets_target"] = row["frames_per_s"] >= TARGETS.get(size, 0.0)
                    results.append(row)
        if "colmap" in backends:
            interim = _prepare(work, 640, 480, a.colmap_frames)
            out = work / "processed" / f"{interim.name}_colmap"
            results.append(
                {"backend": "colmap", "size": "640x480"} | _time_estimate(interim, out, {"backend": "colmap"})
            )
    print(
        json.dumps(
            {
                "benchmark": "estimate stage",
                "trial": TRIAL,
                "cpus": os.cpu_count(),
                "machine": machine,
                "results": results,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
