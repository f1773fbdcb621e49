"""Time of the evaluate and report stages over a full study's worth of trials (JSON on stdout).

    python benchmarks/bench_evaluate_report.py --processed P/<trial> --interim I/<trial> [--trials 63]
    python benchmarks/bench_evaluate_report.py            # estimates the demo trial first (~1 min)

One real estimated trial (its processed and interim folders) is copied ``--trials`` times under
fresh names, each with the tags of one paper-sim cell (3 trajectories x 3 lengths x 7 start poses)
written into its estimate.json, so that the report's aggregate tables have the study's shape.
The copies share the raw trial folder (ingest.json's ``trial_dir``), so evaluate reads the same
video-free inputs and, for a simulated trial, the same truth. Then ``run_stage_batch('evaluate')``
and ``run_report`` (HTML + PDF, every figure) are timed, each once. Target: under 2 minutes
together for 63 trials. Figures measured on a shared machine are provisional.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from softpipe.params import parse_params
from softpipe.stages.batch import run_stage_batch
from softpipe.stages.report import ReportParams, run_report

TRAJECTORIES = ("traj1", "traj2", "traj3")
LENGTHS = (0.15, 0.30, 1.00)


def _demo_trial(work: Path) -> tuple[Path, Path]:
    """Simulate, ingest and estimate (ORB-SLAM3) the demo trial; its processed and interim folders."""
    from softpipe.stages.estimate import EstimateParams, run_estimate
    from softpipe.stages.ingest import IngestParams, run_ingest
    from softpipe.stages.simulate import run_simulate

    raw = run_simulate("demo", work / "raw").trial_dirs[0]
    interim = work / "interim" / raw.name
    run_ingest(raw, parse_params(IngestParams, {}), interim)
    processed = work / "processed" / raw.name
    run_estimate(interim, parse_params(EstimateParams, {}), processed)
    return processed, interim


def _cell_tags(i: int) -> dict[str, Any]:
    traj = TRAJECTORIES[i // 21 % 3]
    length = LENGTHS[i // 7 % 3]
    return {"trajectory": traj, "length": length, "start_pose": i % 7}


def build_trials(processed: Path, interim: Path, root: Path, n: int) -> tuple[Path, Path]:
    """``n`` copies of one estimated trial under ``root/processed`` and ``root/interim``."""
    p_root, i_root = root / "processed", root / "interim"
    raw_dir = json.loads((interim / "ingest.json").read_text(encoding="utf-8"))["trial_dir"]
    raw_dir = str(Path(raw_dir) if Path(raw_dir).is_absolute() else (interim / raw_dir).resolve())
    for i in range(n):
        name = f"bench_{i:03d}"
        # Tables are hard-linked (read only by evaluate); the two JSON files are rewritten.
        shutil.copytree(processed, p_root / name, copy_function=os.link, ignore=shutil.ignore_patterns(".*"))
        shutil.copytree(interim, i_root / name, copy_function=os.link, ignore=shutil.ignore_patterns(".*"))
        for path, key in ((p_root / name / "estimate.json", "tags"), (i_root / name / "ingest.json", None)):
            doc = json.loads(path.read_text(encoding="utf-8"))
            path.unlink()  # break the hard link before writing
            if key:
                doc[key] = {**dict(doc.get(key) or {}), **_cell_tags(i)}
            doc["trial_dir"] = raw_dir
            path.write_text(json.dumps(doc), encoding="utf-8")
    return p_root, i_root


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--processed", type=Path, help="one estimated trial folder")
    ap.add_argument("--interim", type=Path, help="its ingested trial folder")
    ap.add_argument("--trials", type=int, default=63)
    ap.add_argument("--no-pdf", action="store_true", help="HTML and tables only")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_evrep_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        if a.processed is None or a.interim is None:
            processed, interim = _demo_trial(work / "src")
        else:
            processed, interim = a.processed, a.interim
        prepare_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        p_root, i_root = build_trials(processed, interim, work / "bench", a.trials)
        copy_s = time.perf_counter() - t0

        t0 = time.perf_counter()
        outs = run_stage_batch(
            "evaluate", p_root, work / "bench" / "trials", None, interim_root=i_root, progress=lambda m: None
        )
        evaluate_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        rep = run_report(
            work / "bench" / "trials",
            ReportParams.model_validate({"pdf": not a.no_pdf}),
            work / "bench" / "report",
        )
        report_s = time.perf_counter() - t0
        doc = {
            "benchmark": "evaluate+report",
            "source_trial": processed.name,
            "trials": a.trials,
            "evaluated": sum(o.status == "done" for o in outs),
            "failed": [f"{o.trial}: {o.reason}" for o in outs if o.status == "failed"][:3],
            "report_trials": rep.trials,
            "pdf": not a.no_pdf,
            "seconds": {
                "prepare_source": round(prepare_s, 2),
                "copy": round(copy_s, 2),
                "evaluate": round(evaluate_s, 2),
                "evaluate_per_trial": round(evaluate_s / max(a.trials, 1), 3),
                "report": round(report_s, 2),
                "evaluate_plus_report": round(evaluate_s + report_s, 2),
            },
            "target_s": 120,
            "meets_target": evaluate_s + report_s < 120,
            "cpus": os.cpu_count(),
        }
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
