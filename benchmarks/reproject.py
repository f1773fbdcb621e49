"""Re-project a finished study's SLAM poses with other estimate settings, without running SLAM again.

    python benchmarks/reproject.py --study-dir benchmarks/results/sim12 --out /tmp/reproject \
        --variant lambda_R=0.4 --variant lambda_R=auto [--backend orbslam3] [--only REGEX] \
        [--jobs 2] [--markdown FILE]

For every trial of ``<study-dir>/<backend>/processed/`` the frames its SLAM run tracked (state
``ok``, from slam.parquet) are written as one TUM file per camera, stamped with the camera clock
(frames.parquet ``t_camera_ns``, the times the estimate stage hands the replay backend), and each
``--variant`` (estimate parameters ``KEY=VALUE[,KEY=VALUE...]``, values read as YAML, as
study.py's ``--set``) runs ``estimate`` with the replay backend, then ``evaluate``, into
``<out>/<trial>/<variant index>/``. Everything else the study's estimate did is redone: alignment,
scale, the rotation-odometry bridge of the frames not replayed, the projection. SLAM's
RECENTLY_LOST guesses are not replayed (the study's estimate used up to
``recently_lost_max_frames`` of them), so a variant with the study's own settings is the fair
baseline, and it reproduces the study's projected e_t exactly on trials tracked throughout.

Prints one JSON document: per trial and variant the projected and SLAM e_t [%] of each camera,
and for trials named like paper-sim's (``sim_traj<k>_L<cm>_p<j>``) the mean projected e_t per
(trajectory, length) cell for each variant beside the study's own figure and the seed paper's
Table II, with the number of cells no worse than the paper's.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from softpipe.errors import ConfigError
from softpipe.geometry import transform_from_pose7
from softpipe.stages.estimate import POSE
from study import PAPER_SIM, parse_sets  # benchmarks/ is on the path when this script runs

SLAM_POSE = [f"slam_{c}" for c in POSE]  # slam.parquet's pose in the SLAM frame


def write_replay_files(slam_parquet: Path, frames_parquet: Path, out: Path) -> dict[str, str]:
    """One TUM file per camera of the tracked (``ok``) frames; returns camera -> path."""
    from softpipe.sources.trajectory import Trajectory, write_tum

    slam = pd.read_parquet(slam_parquet)
    frames = pd.read_parquet(frames_parquet, columns=["camera", "frame", "t_camera_ns"])
    ok = slam[(slam["state"] == "ok") & np.isfinite(slam["slam_tx"])].merge(frames, on=["camera", "frame"])
    files = {}
    out.mkdir(parents=True, exist_ok=True)
    for cam, g in ok.groupby("camera"):
        path = out / f"{cam}.tum"
        write_tum(
            path, Trajectory(g["t_camera_ns"].to_numpy(), transform_from_pose7(g[SLAM_POSE].to_numpy()))
        )
        files[str(cam)] = str(path)
    return files


def _camera_errors(metrics: dict[str, Any]) -> dict[str, dict[str, float | None]]:
    """Per camera the projected and SLAM errors of a metrics.json (None where a kind has no frames
    to score, e.g. SLAM alone on a camera it kept for one frame)."""
    out = {}
    for cam, m in metrics.get("cameras", {}).items():
        projected, slam = m.get("projected") or {}, m.get("slam") or {}
        out[cam] = {
            "e_t_projected": projected.get("e_t_percent"),
            "e_t_slam": slam.get("e_t_percent"),
            "e_R_projected": projected.get("e_R"),
            "e_theta_z_projected": projected.get("e_theta_z_rad"),
            "tracked_fraction": m.get("tracked_fraction"),
        }
    return out


def reproject_trial(
    study_dir: Path, backend: str, trial: str, variants: list[dict[str, Any]], out: Path
) -> dict[str, Any]:
    """Every variant on one trial; a variant that fails records its error instead of errors."""
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.evaluate import EvaluateParams, run_evaluate

    interim = study_dir / "interim" / trial
    files = write_replay_files(
        study_dir / backend / "processed" / trial / "slam.parquet", interim / "frames.parquet", out / trial
    )
    as_run = json.loads((study_dir / backend / "trials" / trial / "metrics.json").read_text())
    record: dict[str, Any] = {"trial": trial, "study": _camera_errors(as_run), "variants": []}
    for k, variant in enumerate(variants):
        where = out / trial / str(k)
        try:
            params = EstimateParams(**{**variant, "backend": "replay", "replay": files})
            run_estimate(interim, params, where / "processed")
            run_evaluate(where / "processed", interim, EvaluateParams.model_validate({}), where / "trial")
            metrics = json.loads((where / "trial" / "metrics.json").read_text())
            record["variants"].append(_camera_errors(metrics))
        except Exception as err:  # recorded per variant: one bad trial must not stop the study
            record["variants"].append({"error": f"{type(err).__name__}: {err}"})
    return record


def _mean_projected(errors: dict[str, Any], key: str = "e_t_projected") -> float | None:
    values = [c[key] for c in errors.values() if isinstance(c, dict) and c.get(key) is not None]
    return float(np.mean(values)) if values else None


#: Table III's projected errors: this script's key, PAPER_SIM's.
TABLE3 = {"e_R_projected": "e_R", "e_theta_z_projected": "e_tz"}


def cells(records: list[dict[str, Any]], n_variants: int) -> list[dict[str, Any]]:
    """Mean projected e_t per paper-sim (trajectory, length) cell: the study's and each variant's;
    ``table3``: the same for the projected e_R and e_θz (absent from studies before they were
    recorded here: ``study`` None)."""
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in records:
        m = re.fullmatch(r"sim_(traj\d)_L(\d+)_p\d+", r["trial"])
        if m:
            groups.setdefault((m.group(1), int(m.group(2))), []).append(r)
    out = []
    for key in sorted(groups):
        rows = groups[key]

        def mean(values: list[float | None]) -> float | None:
            got = [v for v in values if v is not None]
            return float(np.mean(got)) if len(got) == len(values) else None

        paper = PAPER_SIM.get((key[0], key[1] / 100), {})
        out.append(
            {
                "trajectory": key[0],
                "length_m": key[1] / 100,
                "trials": len(rows),
                "paper": paper.get("e_t", (None, None))[1],
                "study": mean([_mean_projected(r["study"]) for r in rows]),
                "variants": [
                    mean([_mean_projected(r["variants"][k]) for r in rows]) for k in range(n_variants)
                ],
                "table3": {
                    name: {
                        "paper": paper.get(paper_key, (None, None))[1],
                        "variants": [
                            mean([_mean_projected(r["variants"][k], name) for r in rows])
                            for k in range(n_variants)
                        ],
                    }
                    for name, paper_key in TABLE3.items()
                },
            }
        )
    return out


def _cells_met(table: list[dict[str, Any]], get: Any) -> int:
    """Cells whose mean (``get(cell)``) is no worse than the paper's."""
    return sum(1 for c in table if c["paper"] is not None and get(c) is not None and get(c) <= c["paper"])


def markdown(doc: dict[str, Any]) -> str:
    names = [
        "study",
        *[", ".join(f"{k}={v}" for k, v in var.items()) or "defaults" for var in doc["variants"]],
    ]
    lines = [
        "| trajectory | L0 [m] | paper | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for c in doc["cells"]:
        vals = [c["study"], *c["variants"]]
        cell = [
            "—"
            if v is None
            else (f"**{v:.2f}**" if c["paper"] is not None and v <= c["paper"] else f"{v:.2f}")
            for v in vals
        ]
        lines.append(f"| {c['trajectory']} | {c['length_m']:.2f} | {c['paper']} | " + " | ".join(cell) + " |")
    parts = [f"{s['mean']:.3f} / {s['median']:.3f}" if s else "—" for s in doc["overall"]]
    lines.append("| mean / median over trials | | | " + " | ".join(parts) + " |")
    met = doc["cells_no_worse_than_paper"]
    lines.append("| cells no worse than Table II | | | " + " | ".join(str(v) for v in met) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--study-dir", required=True, type=Path, help="a study.py --out folder (interim/, <backend>/)"
    )
    ap.add_argument(
        "--backend", default="orbslam3", help="the study's backend folder whose SLAM poses are replayed"
    )
    ap.add_argument(
        "--out", required=True, type=Path, help="folder for the replay files and each variant's outputs"
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="estimate parameters of one variant (repeat for more; 'defaults' for none)",
    )
    ap.add_argument("--only", default=None, help="regular expression searched in the trial names")
    ap.add_argument("--jobs", type=int, default=1, help="trials re-projected at once (processes)")
    ap.add_argument(
        "--markdown", type=Path, default=None, help="also write the cells as a Markdown table here"
    )
    args = ap.parse_args(argv)
    processed = args.study_dir / args.backend / "processed"
    if not processed.is_dir():
        raise SystemExit(
            f"{processed}: not found; expected a study.py --out folder run with --backend {args.backend}"
        )
    try:
        variants = [parse_sets([] if v == "defaults" else v.split(",")) for v in args.variant or ["defaults"]]
    except ConfigError as err:
        raise SystemExit(f"--variant: {err}") from err
    trials = sorted(p.name for p in processed.iterdir() if (p / "slam.parquet").is_file())
    if args.only:
        trials = [t for t in trials if re.search(args.only, t)]
    if not trials:
        raise SystemExit(f"{processed}: no trial with a slam.parquet{' matches --only' if args.only else ''}")
    records = []
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        futures = [
            pool.submit(reproject_trial, args.study_dir, args.backend, t, variants, args.out) for t in trials
        ]
        for i, fut in enumerate(futures, 1):
            records.append(fut.result())
            print(f"[reproject] {i}/{len(trials)} {records[-1]['trial']}", file=sys.stderr, flush=True)

    def overall(get: Any) -> dict[str, float] | None:
        values = [v for v in (get(r) for r in records) if v is not None]
        return {"mean": float(np.mean(values)), "median": float(np.median(values))} if values else None

    table = cells(records, len(variants))
    doc = {
        "study_dir": str(args.study_dir),
        "backend": args.backend,
        "variants": variants,
        "trials": records,
        "cells": table,
        "overall": [overall(lambda r: _mean_projected(r["study"]))]
        + [overall(lambda r, k=k: _mean_projected(r["variants"][k])) for k in range(len(variants))],
        "cells_no_worse_than_paper": [
            _cells_met(table, lambda c: c["study"]),
            *[_cells_met(table, lambda c, k=k: c["variants"][k]) for k in range(len(variants))],
        ],
        "table3_cells_no_worse_than_paper": {
            name: [
                sum(
                    1
                    for c in table
                    if c["table3"][name]["paper"] is not None
                    and c["table3"][name]["variants"][k] is not None
                    and c["table3"][name]["variants"][k] <= c["table3"][name]["paper"]
                )
                for k in range(len(variants))
            ]
            for name in TABLE3
        },
    }
    json.dump(doc, sys.stdout, indent=1)
    sys.stdout.write("\n")
    if args.markdown:
        args.markdown.write_text(markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
