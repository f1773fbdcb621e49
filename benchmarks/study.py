"""Acceptance studies: simulate a study, run the whole pipeline on it, print one JSON document.

    python benchmarks/study.py --study paper-sim --backend orbslam3 --out benchmarks/results/sim \
        [--only 'traj1.*L015'] [--jobs 1] [--seed 0] [--reuse-raw OTHER_OUT/raw]

Folders under ``--out`` (resumable: a rerun simulates only missing trials, and the batch runner
skips every stage whose inputs, parameters and code did not change)::

    raw/<trial>                       simulated trial folders (shared by every backend)
    interim/<trial>                   ingest
    <backend>/processed/<trial>       estimate with that backend
    <backend>/trials/<trial>          evaluate
    <backend>/report/                 the report stage (index.html, summary.csv, aggregates.csv)
    <backend>/params.yaml             the params the batch stages read (estimate.backend)

The batch stages run over every trial present under ``raw/`` (so an earlier, larger selection
stays up to date rather than being removed); the JSON describes the trials selected by
``--only`` (a regular expression searched in the trial name). ``--reuse-raw`` hard-links the
selected trials from another study folder's ``raw/`` instead of rendering them again (the same
seed renders the same bytes, so this only saves time).

JSON (stdout): ``trials`` (per trial and camera: e_t [%], e_R, e_θz [rad] for SLAM alone and
after projection, tracked fraction, scale and its source, warnings, failure reason), ``cells``
(Tables II/III style per (trajectory, length): mean ± std (min, max) over start poses via
softpipe.stages.report.aggregate_rows, plus the fraction of trials whose every camera tracked
>= 95 % of its frames), ``paper`` (the seed paper's means for the same cells, where it has
them), ``timings_s`` (wall time of each stage, summed over the trials it ran, and the machine's
CPU shares over it: busy, idle, iowait, steal) and ``machine`` (benchmarks/machine_info.py).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from machine_info import CpuShare, describe
from softpipe.errors import ConfigError, SoftpipeError
from softpipe.sim.presets import STUDIES, TrialPlan, study_plans
from softpipe.stages.batch import TrialOutcome, run_stage_batch
from softpipe.stages.report import (
    ReportParams,
    aggregate_rows,
    load_results,
    run_report,
    summary_rows,
)
from softpipe.stages.simulate import add_map_videos, run_simulate

BACKENDS = ("orbslam3", "colmap")
TRACKED_OK = 0.95
CELL_KEYS = ("trajectory", "length")

# The seed paper's means (Table II e_t [%], Table III e_R and e_θz [rad]) per (trajectory, L0 [m]),
# as (before projection, after projection); Table IV (lab, L0 = 0.11 m) averaged over two runs.
PAPER_SIM: dict[tuple[str, float], dict[str, tuple[float, float]]] = {
    ("traj1", 0.15): {"e_t": (9, 0.4), "e_R": (0.010, 0.007), "e_tz": (0.005, 0.005)},
    ("traj1", 0.30): {"e_t": (7, 2), "e_R": (0.016, 0.012), "e_tz": (0.009, 0.008)},
    ("traj1", 1.00): {"e_t": (3, 1.0), "e_R": (0.027, 0.027), "e_tz": (0.02, 0.02)},
    ("traj2", 0.15): {"e_t": (9, 0.7), "e_R": (0.02, 0.02), "e_tz": (0.01, 0.01)},
    ("traj2", 0.30): {"e_t": (6, 0.7), "e_R": (0.011, 0.016), "e_tz": (0.006, 0.005)},
    ("traj2", 1.00): {"e_t": (1.9, 0.6), "e_R": (0.015, 0.019), "e_tz": (0.009, 0.013)},
    ("traj3", 0.15): {"e_t": (6, 2), "e_R": (0.1, 0.1), "e_tz": (0.1, 0.1)},
    ("traj3", 0.30): {"e_t": (2.6, 0.5), "e_R": (0.010, 0.02), "e_tz": (0.006, 0.005)},
    ("traj3", 1.00): {"e_t": (6, 2), "e_R": (0.2, 0.2), "e_tz": (0.1, 0.1)},
}
PAPER_LAB: dict[tuple[str, float], dict[str, tuple[float, float]]] = {
    ("traj1", 0.11): {"e_t": (20.3, 9.1), "e_R": (0.145, 0.130), "e_tz": (0.079, 0.080)},
    ("traj2", 0.11): {"e_t": (14.2, 8.9), "e_R": (0.103, 0.099), "e_tz": (0.068, 0.067)},
    ("traj3", 0.11): {"e_t": (9.1, 5.0), "e_R": (0.126, 0.120), "e_tz": (0.084, 0.084)},
}


def select_plans(study: str, seed: int, only: str | None) -> list[TrialPlan]:
    """The study's trial plans whose name matches the regular expression ``only`` (all when None)."""
    plans = study_plans(study, seed)
    if only is None:
        return plans
    try:
        pattern = re.compile(only)
    except re.error as err:
        raise ConfigError(f"--only: {only!r} is not a regular expression: {err}") from err
    chosen = [p for p in plans if pattern.search(p.name)]
    if not chosen:
        names = ", ".join(p.name for p in plans[:4])
        raise ConfigError(
            f"--only: {only!r} matches none of the {len(plans)} trials of {study} ({names}, ...)"
        )
    return chosen


def _num(v: Any) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    doc = json.loads(path.read_text(encoding="utf-8"))
    return doc if isinstance(doc, dict) else {}


def plan_tags(plan: TrialPlan) -> dict[str, Any]:
    """A plan's tags as the report reads them from trial.yaml (failed trials carry no metrics.json)."""
    return dict(plan.tags)


def trial_records(
    plans: list[TrialPlan], interim: Path, processed: Path, trials: Path
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Per trial and camera: the report's summary row joined with estimate.json's camera entry.

    Returns (records for the JSON, rows for aggregate_rows). A failed trial gives one record with
    its reason (from the first stage that failed) and the plan's tags, so it still counts in the
    tracked-fraction denominator of its cell.
    """
    wanted = {p.name: p for p in plans}
    results = [r for r in load_results(trials) if r.name in wanted] if trials.is_dir() else []
    by_trial: dict[str, list[dict[str, Any]]] = {}
    for row in summary_rows(results):
        by_trial.setdefault(row["trial"], []).append(row)
    records: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    for name, plan in wanted.items():
        tags = plan_tags(plan)
        est = _read_json(processed / name / "estimate.json")
        ingest = _read_json(interim / name / "ingest.json")
        trial_rows = by_trial.get(name)
        if not trial_rows:
            reason = "not run"
            for folder in (interim / name, processed / name, trials / name):
                failed = _read_json(folder / "failed.json")
                if failed:
                    reason = f"{failed.get('stage', '?')}: {failed.get('reason', '')}"
                    break
            trial_rows = [{"trial": name, "status": "failed", "camera": "", "reason": reason}]
        for row in trial_rows:
            # The plan's tags win over the report's (identical for simulated trials; present for failures).
            row = {**row, **{f"tag:{k}": v for k, v in tags.items()}}
            rows.append(row)
            cam = row.get("camera", "")
            ecam = (est.get("cameras") or {}).get(cam, {}) if cam else {}
            rec: dict[str, Any] = {
                "trial": name,
                "camera": cam,
                "status": row["status"],
                "reason": row.get("reason", ""),
                "tags": tags,
            }
            if row["status"] == "ok" and cam:
                for short in ("e_t", "e_R", "e_tz"):
                    for part in ("slam", "projected"):
                        rec[f"{short}_{part}"] = _num(row.get(f"{short}_{part}"))
                rec["tracked_fraction"] = _num(row.get("tracked_fraction"))
                rec["frames_evaluated"] = row.get("frames_evaluated")
                rec["frames_total"] = row.get("frames_total")
            rec["scale_source"] = ecam.get("scale_source")
            rec["scale"] = _num(ecam.get("scale"))
            if "tracked_fraction" not in rec and ecam:
                rec["tracked_fraction"] = _num(ecam.get("tracked_fraction"))
            # SLAM-posed or bridged by rotation odometry (estimate stages before the bridge: posed only).
            rec["covered_fraction"] = _num(ecam.get("covered_fraction", ecam.get("posed_fraction")))
            rec["bridged_fraction"] = _num(ecam.get("bridged_fraction", 0.0)) if ecam else None
            rec["sync_offset_s"] = _num((ingest.get("sync") or {}).get("offset_s"))
            rec["warnings"] = list(est.get("warnings") or [])
            rec["estimate_s"] = _num((est.get("timings_s") or {}).get("total"))
            runs = ((ecam.get("backend_info") or {}).get("runs") or {}) if ecam else {}
            rec["slam_runs"] = runs.get("count")  # ORB-SLAM3: runs + retries (None: other backends)
            # The estimate stage's kinematic retry: None (not needed), "first" or "retry" (the run kept).
            rec["kinematic_retry"] = ((ecam.get("kinematic_retry") or {}) if ecam else {}).get("kept")
            records.append(rec)
    return records, rows


def _cell_key(record: dict[str, Any]) -> tuple[str, float]:
    return str(record["tags"].get("trajectory")), float(record["tags"].get("length", math.nan))


def cell_table(
    rows: list[dict[str, Any]], records: list[dict[str, Any]], paper: dict[tuple[str, float], Any]
) -> list[dict[str, Any]]:
    """Tables II/III style cells per (trajectory, length), with the tracked >= 95 % fraction.

    Statistics come from report.aggregate_rows (failed trials are left out of mean ± std, as the
    report does); ``n_trials`` counts every selected trial of the cell, ``tracked_95`` the fraction
    of them whose every camera tracked at least 95 % of its frames (a failed trial counts as not).
    """
    aggs = [a for a in aggregate_rows(rows, CELL_KEYS) if a["group"] == " × ".join(CELL_KEYS)]
    cells = []
    for a in aggs:
        traj, length = a["value"].split(" / ")
        members = [r for r in records if _cell_key(r) == (traj, float(length))]
        per_trial = tracked_per_trial(members)
        cell: dict[str, Any] = {
            "trajectory": traj,
            "length": float(length),
            "n_rows": a["n"],
            "n_trials": len(per_trial),
            "n_failed": sum(1 for r in members if r["status"] != "ok"),
            "tracked_95": (sum(per_trial.values()) / len(per_trial)) if per_trial else None,
            "covered_95": (
                sum(covered.values()) / len(covered)
                if (covered := tracked_per_trial(members, "covered_fraction"))
                else None
            ),
        }
        for short in ("e_t", "e_R", "e_tz"):
            for part in ("slam", "projected"):
                col = f"{short}_{part}"
                cell[col] = {s: _num(a[f"{col}_{s}"]) for s in ("mean", "std", "min", "max")}
        ref = paper.get((traj, round(float(length), 2)))
        if ref is not None:
            cell["paper"] = {
                f"{k}_{part}": v[i] for k, v in ref.items() for i, part in enumerate(("slam", "projected"))
            }
        cells.append(cell)
    # aggregate_rows only sees evaluated rows; a cell whose trials all failed is listed here too.
    seen = {(c["trajectory"], c["length"]) for c in cells}
    for r in records:
        key = _cell_key(r)
        if key not in seen:
            seen.add(key)
            n = len({m["trial"] for m in records if _cell_key(m) == key})
            cells.append(
                {"trajectory": key[0], "length": key[1], "n_rows": 0, "n_trials": n, "n_failed": n}
                | {"tracked_95": 0.0, "covered_95": 0.0}
            )
    return sorted(cells, key=lambda c: (c["trajectory"], c["length"]))


def rows_from_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records back into the report's summary-row shape (``tag:<key>`` columns) for aggregate_rows."""
    return [
        {**{k: v for k, v in r.items() if k != "tags"}, **{f"tag:{k}": v for k, v in r["tags"].items()}}
        for r in records
    ]


def tracked_cells(records: list[dict[str, Any]], paper: dict[tuple[str, float], Any]) -> list[dict[str, Any]]:
    """The cells over only the trials whose every camera tracked >= 95 % of its frames.

    Separates what the projection does with a SLAM track that held from how often the track held.
    """
    good = tracked_per_trial(records)
    kept = [r for r in records if good[r["trial"]]]
    return cell_table(rows_from_records(kept), kept, paper) if kept else []


def _outcomes(outs: list[TrialOutcome], wanted: set[str]) -> dict[str, Any]:
    mine = [o for o in outs if o.trial in wanted]
    return {
        "done": sum(o.status == "done" for o in mine),
        "skipped": sum(o.status == "skipped" for o in mine),
        "failed": sum(o.status == "failed" for o in mine),
        "seconds": round(sum(o.seconds for o in mine), 2),
    }


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_study(
    study: str,
    backend: str,
    out: Path,
    only: str | None = None,
    jobs: int = 1,
    seed: int = 0,
    reuse_raw: Path | None = None,
    report: bool = True,
    estimate_overrides: dict[str, Any] | None = None,
    map_frames: int = 0,
) -> dict[str, Any]:
    """Simulate the selected trials (missing ones only), run ingest/estimate/evaluate/report, summarise.

    ``estimate_overrides``: extra keys of the ``estimate`` params group (nested dicts merged), e.g.
    ``{"orbslam3": {"pace": "none"}}``.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: found {backend!r}; expected one of {list(BACKENDS)}")
    plans = select_plans(study, seed, only)
    raw, interim = out / "raw", out / "interim"
    bdir = out / backend
    processed, trials, report_dir = bdir / "processed", bdir / "trials", bdir / "report"
    bdir.mkdir(parents=True, exist_ok=True)
    params_path = bdir / "params.yaml"
    estimate: dict[str, Any] = {"backend": backend}
    for key, value in (estimate_overrides or {}).items():
        if isinstance(value, dict) and isinstance(estimate.get(key), dict):
            estimate[key] = {**estimate[key], **value}
        else:
            estimate[key] = value
    params_path.write_text(yaml.safe_dump({"estimate": estimate}), encoding="utf-8")
    timings: dict[str, Any] = {}
    machine = describe()

    if map_frames:
        plans = [dataclasses.replace(p, map_frames=map_frames) for p in plans]
    todo = [p for p in plans if not (raw / p.name / "trial.yaml").is_file()]
    if reuse_raw is not None:
        for p in list(todo):
            src = reuse_raw / p.name
            if (src / "trial.yaml").is_file():
                # Hard links: the same seed renders the same bytes, so a copy would only cost time.
                shutil.copytree(src, raw / p.name, copy_function=os.link)
                todo.remove(p)
    t0 = time.perf_counter()
    if todo:
        _log(f"[simulate] {len(todo)} trial(s)")
        run_simulate(study, raw, seed=seed, jobs=jobs, plans=todo)
    # Reused trial folders without map videos get them here (trial.yaml is replaced, not written
    # through the hard link), ``jobs`` at a time.
    need = [
        p
        for p in (plans if map_frames else [])
        if not all((raw / p.name / f"{c.name}_map.mp4").is_file() for c in p.cameras)
    ]
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        for p, _ in zip(need, pool.map(add_map_videos, need, [raw / p.name for p in need]), strict=True):
            _log(f"[simulate] {p.name}: map video")
    mapped = len(need)
    timings["simulate"] = {
        "trials": len(todo),
        "map_videos_added": mapped,
        "seconds": round(time.perf_counter() - t0, 2),
    }

    wanted = {p.name for p in plans}
    stages = (
        ("ingest", raw, interim, None),
        ("estimate", interim, processed, None),
        ("evaluate", processed, trials, interim),
    )
    for stage, src, dst, interim_root in stages:
        t0 = time.perf_counter()
        with CpuShare() as cpu:
            outs = run_stage_batch(stage, src, dst, params_path, interim_root=interim_root, progress=_log)
        timings[stage] = {
            **_outcomes(outs, wanted),
            "wall_s_all_trials": round(time.perf_counter() - t0, 2),
            "cpu_percent": cpu.result,  # busy / idle / iowait / steal over the stage, whole machine
        }
    if report:
        t0 = time.perf_counter()
        res = run_report(trials, ReportParams.model_validate({"pdf": False}), report_dir)
        timings["report"] = {"seconds": round(time.perf_counter() - t0, 2), "trials": res.trials}

    records, rows = trial_records(plans, interim, processed, trials)
    paper = PAPER_LAB if study == "paper-lab" else PAPER_SIM if study == "paper-sim" else {}
    return {
        "study": study,
        "backend": backend,
        "seed": seed,
        "only": only,
        "out": str(out),
        "n_trials": len(plans),
        "n_failed": len({r["trial"] for r in records if r["status"] != "ok"}),
        "tracked_95_all": _tracked_all(records),
        "covered_95_all": _tracked_all(records, "covered_fraction"),
        "cells": cell_table(rows, records, paper),
        "cells_tracked_95": tracked_cells(records, paper),
        "trials": records,
        "timings_s": timings,
        "machine": machine,
    }


def tracked_per_trial(records: list[dict[str, Any]], key: str = "tracked_fraction") -> dict[str, bool]:
    """Trial -> whether it was evaluated and every camera's ``key`` fraction is >= TRACKED_OK."""
    per: dict[str, bool] = {}
    for r in records:
        tf = r.get(key)
        good = r["status"] == "ok" and tf is not None and tf >= TRACKED_OK
        per[r["trial"]] = per.get(r["trial"], True) and good
    return per


def _tracked_all(records: list[dict[str, Any]], key: str = "tracked_fraction") -> float | None:
    per = tracked_per_trial(records, key)
    return sum(per.values()) / len(per) if per else None


def _stat(d: dict[str, float | None] | None, digits: int = 2) -> str:
    if not d or d.get("mean") is None:
        return "—"
    g = f"{{:.{digits}g}}"
    return f"{g.format(d['mean'])} ± {g.format(d['std'])} ({g.format(d['min'])}, {g.format(d['max'])})"


def markdown(doc: dict[str, Any]) -> str:
    """The cells (Tables II/III style, with the paper's means) and the per-trial rows as Markdown."""
    out = [
        f"{doc['study']}, {doc['backend']}: {doc['n_trials']} trials, {doc['n_failed']} failed, "
        f"tracked by SLAM >= 95 % in {_pct(doc['tracked_95_all'])} of the trials, covered (SLAM + "
        f"rotation-odometry bridge) >= 95 % in {_pct(doc.get('covered_95_all'))}",
        "",
        *_cells_markdown(doc["cells"]),
    ]
    paper = PAPER_LAB if doc["study"] == "paper-lab" else PAPER_SIM if doc["study"] == "paper-sim" else {}
    tracked = tracked_cells(doc["trials"], paper)
    if tracked:
        out += ["", "Only the trials tracked >= 95 %:", "", *_cells_markdown(tracked)]
    out += ["", *_trials_markdown(doc)]
    return "\n".join(out) + "\n"


def _cells_markdown(cells: list[dict[str, Any]]) -> list[str]:
    out = [
        "| trajectory | L0 [m] | ok/n | tracked >= 95 % | covered >= 95 % | e_t SLAM [%] | e_t projected [%] "
        "| paper SLAM / projected | e_R projected | e_θz projected [rad] | paper e_R / e_θz projected |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        paper = c.get("paper") or {}
        out.append(
            f"| {c['trajectory']} | {c['length']:.2f} | {c['n_trials'] - c['n_failed']}/{c['n_trials']} "
            f"| {_pct(c['tracked_95'])} | {_pct(c.get('covered_95'))} "
            f"| {_stat(c.get('e_t_slam'))} | {_stat(c.get('e_t_projected'))} "
            f"| {paper.get('e_t_slam', '—')} / {paper.get('e_t_projected', '—')} "
            f"| {_stat(c.get('e_R_projected'))} | {_stat(c.get('e_tz_projected'))} "
            f"| {paper.get('e_R_projected', '—')} / {paper.get('e_tz_projected', '—')} |"
        )
    return out


def _trials_markdown(doc: dict[str, Any]) -> list[str]:
    out = [
        "| trial | camera | status | e_t SLAM [%] | e_t proj. [%] | e_R SLAM / proj. "
        "| e_θz SLAM / proj. [rad] | tracked | bridged | scale [m/unit] | scale from | est. [s] "
        "| reason / warnings |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["trials"]:

        def f(k: str, r: dict[str, Any] = r) -> str:
            return "—" if r.get(k) is None else f"{r[k]:.3g}"

        note = r.get("reason") or "; ".join(r.get("warnings") or [])
        out.append(
            f"| {r['trial']} | {r['camera'] or '—'} | {r['status']} | {f('e_t_slam')} | {f('e_t_projected')} "
            f"| {f('e_R_slam')} / {f('e_R_projected')} | {f('e_tz_slam')} / {f('e_tz_projected')} "
            f"| {_pct(r.get('tracked_fraction'))} | {_pct(r.get('bridged_fraction'))} | {f('scale')} "
            f"| {r.get('scale_source') or '—'} "
            f"| {f('estimate_s')} | {note.replace('|', '/')[:160]} |"
        )
    return out


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f} %"


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``["orbslam3.pace=none", "lambda_R=0.5"]`` -> nested dict of estimate params (YAML values)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set: found {item!r}; expected KEY=VALUE, e.g. orbslam3.pace=none")
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(text)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", required=True, choices=STUDIES)
    ap.add_argument("--backend", default="orbslam3", choices=BACKENDS)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--only", default=None, help="regular expression searched in the trial names")
    ap.add_argument("--jobs", type=int, default=1, help="simulation worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an estimate parameter for this study, e.g. orbslam3.pace=rate (repeatable)",
    )
    ap.add_argument("--reuse-raw", type=Path, default=None, help="another study folder's raw/ to link from")
    ap.add_argument(
        "--map-frames",
        type=int,
        default=0,
        help="give every trial a scene-mapping video of this many frames per camera (rendered into "
        "reused trial folders too); estimate feeds it to ORB-SLAM3 first (estimate.use_map_video)",
    )
    ap.add_argument("--no-report", action="store_true", help="skip the report stage")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the tables as Markdown here")
    ap.add_argument(
        "--from-json", type=Path, default=None, help="only turn an earlier run's JSON into --markdown tables"
    )
    a = ap.parse_args(argv)
    if a.from_json is not None:
        doc = json.loads(a.from_json.read_text(encoding="utf-8"))
    else:
        try:
            doc = run_study(
                a.study,
                a.backend,
                a.out,
                a.only,
                a.jobs,
                a.seed,
                a.reuse_raw,
                not a.no_report,
                estimate_overrides=parse_sets(a.set),
                map_frames=a.map_frames,
            )
        except SoftpipeError as err:  # bad arguments or a stage error outside the batch runner
            print(f"study.py: error: {err}", file=sys.stderr)
            return 2
        print(json.dumps(doc, indent=1, default=str))
    if a.markdown is not None:
        a.markdown.write_text(markdown(doc), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
