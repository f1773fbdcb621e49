"""The baseline each simulated trial's path gives monocular SLAM, beside what ORB-SLAM3 tracked.

    python benchmarks/parallax_budget.py --study-dir benchmarks/results/sim111 \
        [--map-study-dir benchmarks/results/sim111map] [--backend orbslam3] [--only REGEX] \
        [--markdown FILE]

For every simulated trial under ``<study-dir>/raw`` (with its ``truth/`` folder) and each camera,
:func:`softpipe.slam.parallax.parallax_budget` (ORB-SLAM3's monocular mapper adds no point between
keyframes closer than 1 % of the scene depth) is measured twice:

- ``truth``: on the simulator's camera poses (``truth/camera_poses.parquet``) from the trajectory
  start (``truth.json`` ``t0_frame``; the calibration move before it serves as earlier views), at
  the median depth the renderer's rays meet in the view at the start
  (:meth:`softpipe.sim.render.Renderer.view_depths`, a 7 x 7 grid);
- ``estimate``: on what the estimate stage had (S0 poses before t0, PCC-projected poses after it,
  the scene depth it measured): ``estimate.json`` ``cameras[].parallax`` where the stage wrote one,
  else recomputed from ``slam.parquet``, ``shape.parquet`` and ``estimate.json`` as the stage does
  (:func:`softpipe.stages.estimate._parallax`), so that studies run before it can be read too.

Beside them: the camera's tracked fraction in the study and, with ``--map-study-dir``, in a run of
the same trials with map videos. Prints one JSON document: per trial, and per trial length and per
(trajectory, length) cell the mean budget of both, and the trials tracked >= 95 %.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from softpipe.geometry import invert_transform, transform_from_mount, transform_from_pose7
from softpipe.slam.parallax import parallax_budget, view_window_deg

POSE = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
TRIAL = re.compile(r"_traj(\d+)_L(\d+)_")


@cache
def _renderer(scene: str, scene_seed: int, camera: tuple[int, int, float, float, float, float]) -> Any:
    """A renderer of a simulated scene through a pinhole camera (width, height, fx, fy, cx, cy;
    distortion left out: depths only), built once per scene and camera."""
    from softpipe.sim.camera import PinholeCamera
    from softpipe.sim.render import Renderer, RenderOptions
    from softpipe.sim.scenes import cage_scene, room_scene

    world = room_scene(scene_seed) if scene == "room" else cage_scene(scene_seed)
    return Renderer(PinholeCamera(*camera), world, RenderOptions.clean(), seed=0)


def truth_budget(trial_dir: Path) -> dict[str, dict[str, Any]]:
    """Per camera: the budget of the simulator's poses at the depth the renderer's rays meet."""
    from softpipe.sim.presets import T_W_E
    from softpipe.sources.intrinsics import read_intrinsics
    from softpipe.sources.trial import load_trial

    truth = json.loads((trial_dir / "truth" / "truth.json").read_text())
    trial = load_trial(trial_dir)
    poses = pd.read_parquet(trial_dir / "truth" / "camera_poses.parquet")
    T_W_S0 = transform_from_mount(truth["T_W_S0"]["translation_m"], truth["T_W_S0"]["rotation_wxyz"])
    T_E_S0 = invert_transform(T_W_E) @ T_W_S0
    t0 = int(truth["t0_frame"])
    out = {}
    for c in trial.cameras:
        intr = read_intrinsics(c.intrinsics)
        K = intr.K
        camera = (intr.width, intr.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        renderer = _renderer(truth["scene"], int(truth["scene_seed"]), camera)
        window = view_window_deg(intr.width, intr.height, K[0, 0], K[1, 1])
        T = transform_from_pose7(poses[poses["camera"] == c.name].sort_values("frame")[POSE].to_numpy())
        depths = renderer.view_depths(T_E_S0 @ T[t0])
        depth = float(np.nanmedian(depths)) if np.isfinite(depths).any() else float("nan")
        out[c.name] = parallax_budget(T, t0, depth, window)
    return out


def estimate_budget(processed: Path, interim: Path, raw: Path) -> dict[str, dict[str, Any]]:
    """Per camera: estimate.json's budget, or the same recomputed from the stage's outputs."""
    from softpipe.sources.intrinsics import fit_to_video, read_intrinsics
    from softpipe.stages.estimate import _parallax
    from softpipe.stages.evaluate import _poses

    doc = json.loads((processed / "estimate.json").read_text())
    out = {}
    slam = shape = None
    for name, info in doc["cameras"].items():
        if info.get("parallax") is not None:
            out[name] = info["parallax"]
            continue
        if slam is None:
            slam = pd.read_parquet(processed / "slam.parquet")
            shape = pd.read_parquet(processed / "shape.parquet")
        assert shape is not None
        s = slam[slam["camera"] == name].sort_values("frame")
        T_s0 = _poses(s, "s0_")
        projected = _poses(shape[shape["camera"] == name].sort_values("frame"))
        size = json.loads((interim / "ingest.json").read_text())["cameras"][name]
        intr, _ = fit_to_video(
            read_intrinsics(raw / info["intrinsics"]),
            int(size["width"]),
            int(size["height"]),
        )
        window = view_window_deg(intr.width, intr.height, intr.K[0, 0], intr.K[1, 1])
        frames = s["frame"].to_numpy()
        out[name] = _parallax(info, (frames, frames, T_s0), projected, window)
    return out


def _tracked(study_dir: Path, backend: str) -> dict[tuple[str, str], float]:
    """(trial, camera) -> tracked fraction, from each estimate.json of a study folder."""
    found = {}
    for path in sorted((study_dir / backend / "processed").glob("*/estimate.json")):
        doc = json.loads(path.read_text())
        for name, info in (doc.get("cameras") or {}).items():
            found[(path.parent.name, name)] = float(info["tracked_fraction"])
    return found


def _mean(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return round(statistics.fmean(got), 4) if got else None


def summarise(rows: list[dict[str, Any]], key: str) -> list[dict[str, Any]]:
    """Rows grouped by ``key`` (``length_m`` or ``cell``): mean budgets, trials tracked >= 95 %."""
    groups: dict[Any, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r[key], []).append(r)
    out = []
    for k in sorted(groups, key=lambda x: (str(type(x)), x)):
        g = groups[k]
        entry: dict[str, Any] = {key: k, "cameras": len(g)}
        for side in ("truth", "estimate"):
            entry[f"{side}_fraction"] = _mean([r[side].get("fraction") for r in g])
            entry[f"{side}_median_ratio"] = _mean([r[side].get("median_ratio") for r in g])
            entry[f"{side}_scene_depth_m"] = _mean([r[side].get("scene_depth_m") for r in g])
        for run in ("tracked", "tracked_map_video"):
            have = [r[run] for r in g if r.get(run) is not None]
            entry[f"{run}_95"] = f"{sum(v >= 0.95 for v in have)}/{len(have)}" if have else None
        out.append(entry)
    return out


def _f(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(doc: dict[str, Any]) -> str:
    lines = [
        "| L0 [m] | cameras | share with a 2 % baseline: truth / estimate | median baseline / depth: truth / "
        "estimate | scene depth [m]: truth / estimate | tracked >= 95 %: without / with map video |",
        "|---|---|---|---|---|---|",
    ]
    for e in doc["by_length"]:
        lines.append(
            f"| {e['length_m']:.2f} | {e['cameras']} | {_f(e['truth_fraction'], 2)} / "
            f"{_f(e['estimate_fraction'], 2)} | {_f(e['truth_median_ratio'], 4)} / "
            f"{_f(e['estimate_median_ratio'], 4)} | {_f(e['truth_scene_depth_m'], 2)} / "
            f"{_f(e['estimate_scene_depth_m'], 2)} | {e['tracked_95']} / {e['tracked_map_video_95']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study-dir", type=Path, required=True, help="a study.py --out folder")
    ap.add_argument("--map-study-dir", type=Path, help="the same trials run with map videos")
    ap.add_argument("--backend", default="orbslam3")
    ap.add_argument("--only", help="regular expression searched in the trial names")
    ap.add_argument("--markdown", type=Path, help="also write the per-length table as Markdown here")
    args = ap.parse_args(argv)
    tracked = _tracked(args.study_dir, args.backend)
    mapped = _tracked(args.map_study_dir, args.backend) if args.map_study_dir else {}
    rows = []
    trials = sorted(p for p in (args.study_dir / "raw").iterdir() if (p / "truth" / "truth.json").is_file())
    for k, trial_dir in enumerate(trials):
        if args.only and not re.search(args.only, trial_dir.name):
            continue
        processed = args.study_dir / args.backend / "processed" / trial_dir.name
        if not (processed / "estimate.json").is_file():
            continue
        print(f"[{k + 1}/{len(trials)}] {trial_dir.name}", file=sys.stderr)
        truth = truth_budget(trial_dir)
        est = estimate_budget(processed, args.study_dir / "interim" / trial_dir.name, trial_dir)
        m = TRIAL.search(trial_dir.name)
        for cam, t in truth.items():
            rows.append(
                {
                    "trial": trial_dir.name,
                    "camera": cam,
                    "cell": f"traj{m.group(1)}_L{m.group(2)}" if m else None,
                    "length_m": int(m.group(2)) / 100 if m else None,
                    "truth": t,
                    "estimate": est.get(cam, {}),
                    "tracked": tracked.get((trial_dir.name, cam)),
                    "tracked_map_video": mapped.get((trial_dir.name, cam)),
                }
            )
    doc = {
        "benchmark": "parallax_budget",
        "study_dir": str(args.study_dir),
        "map_study_dir": str(args.map_study_dir) if args.map_study_dir else None,
        "trials": rows,
        "by_length": summarise([r for r in rows if r["length_m"] is not None], "length_m"),
        "by_cell": summarise([r for r in rows if r["cell"] is not None], "cell"),
    }
    if args.markdown:
        args.markdown.write_text(markdown(doc))
    json.dump(doc, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
