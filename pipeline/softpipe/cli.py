"""The ``softpipe`` command line: parses options, calls one stage, maps errors to exit codes.

Heavy imports happen inside the commands so that ``softpipe --help`` stays fast. Every
:class:`~softpipe.errors.SoftpipeError` becomes one line on stderr and exit code 1.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from softpipe import __version__
from softpipe.errors import SoftpipeError

app = typer.Typer(
    name="softpipe",
    help=(
        "Sense the shape of soft continuum robots with cameras: monocular SLAM projected onto "
        "Piecewise Constant Curvature kinematics, evaluated against motion capture.\n\n"
        "Stages (what `dvc repro` chains): ingest -> estimate -> evaluate -> report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
vocab_app = typer.Typer(help="Build and inspect ORB vocabularies (DBoW2 text format) for ORB-SLAM3.")
schemas_app = typer.Typer(help="Export the JSON schemas of softpipe's tables and files.")
app.add_typer(vocab_app, name="vocab")
app.add_typer(schemas_app, name="schemas")

STAGES = "Pipeline stages"
TOOLS = "Tools"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"softpipe {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """softpipe command line."""


# ----------------------------------------------------------------------------- stages


@app.command(rich_help_panel=STAGES)
def ingest(
    trial_dir: Annotated[Path, typer.Argument(help="Raw trial folder (holds trial.yaml).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder, e.g. datasets/interim/<trial>.")],
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (the 'ingest' group is read).")
    ] = None,
) -> None:
    """Validate a trial folder and write time-synchronised Parquet tables.

    Example: softpipe ingest datasets/raw/demo --out datasets/interim/demo
    """
    from softpipe.params import load_params
    from softpipe.stages.ingest import IngestParams, run_ingest

    res = run_ingest(trial_dir, load_params(IngestParams, params, "ingest"), out)
    typer.echo(res.summary())


@app.command(rich_help_panel=STAGES)
def estimate(
    interim_dir: Annotated[Path, typer.Argument(help="Ingested trial folder (output of ingest).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder, e.g. datasets/processed/<trial>.")],
    backend: Annotated[
        str | None, typer.Option("--backend", help="SLAM backend: orbslam3, colmap or replay.")
    ] = None,
    replay: Annotated[
        list[str] | None,
        typer.Option("--replay", help="<camera>=<trajectory file> (TUM or EuRoC) for the replay backend."),
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (the 'estimate' group is read).")
    ] = None,
) -> None:
    """Run SLAM per camera, align into the robot base frame S0, project onto PCC kinematics.

    Example: softpipe estimate datasets/interim/demo --out datasets/processed/demo
    """
    from softpipe.params import load_group, parse_params
    from softpipe.stages.estimate import EstimateParams, run_estimate

    values = load_group(params, "estimate")
    if backend is not None:
        values["backend"] = backend
    if replay:
        pairs = {}
        for item in replay:
            cam, sep, path = item.partition("=")
            if not sep or not cam or not path:
                raise typer.BadParameter(
                    f"expected <camera>=<trajectory file>, found {item!r}", param_hint="--replay"
                )
            pairs[cam] = str(Path(path).resolve())
        values["replay"] = pairs
        values.setdefault("backend", "replay")
    est_params = parse_params(EstimateParams, values, f"{params or 'defaults'} [estimate]")
    res = run_estimate(interim_dir, est_params, out)
    for name, info in res.cameras.items():
        bridged = info.get("bridged_fraction", 0.0)
        ratio = (info.get("parallax") or {}).get("median_ratio")
        typer.echo(
            f"{name}: tracked {100 * info['tracked_fraction']:.1f} %"
            + (f", bridged by rotation odometry {100 * bridged:.1f} %" if bridged else "")
            + f", scale {info['scale']:.4g} ({info['scale_source']})"
            + (f", baseline {100 * ratio:.1f} % of the scene depth" if ratio is not None else "")
        )
    for w in res.warnings:
        typer.echo(f"warning: {w}", err=True)
    typer.echo(f"estimate: {res.frames} trajectory frames -> {res.out_dir} ({res.seconds:.1f} s)")


@app.command(rich_help_panel=STAGES)
def evaluate(
    processed_dir: Annotated[Path, typer.Argument(help="Estimated trial folder (output of estimate).")],
    interim: Annotated[Path, typer.Option("--interim", help="The trial's ingested folder (ground truth).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder, e.g. reports/<trial>.")],
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (the 'evaluate' group is read).")
    ] = None,
) -> None:
    """Compute the paper's metrics (Table IV), APE/RPE and plots' data for one trial.

    Example: softpipe evaluate datasets/processed/demo --interim datasets/interim/demo --out reports/demo
    """
    from softpipe.params import load_params
    from softpipe.stages.evaluate import EvaluateParams, run_evaluate

    res = run_evaluate(processed_dir, interim, load_params(EvaluateParams, params, "evaluate"), out)
    if res.status != "ok":
        typer.echo(f"evaluate: {processed_dir}: status {res.status}: {res.reason} -> {out / 'metrics.json'}")
        return
    for cam, doc in res.cameras.items():
        if doc["status"] != "ok":
            typer.echo(f"evaluate: camera {cam}: {doc['reason']}")
            continue
        slam, proj, total = doc["slam"], doc["projected"], doc["frames_total"]
        slam_text = (
            f"SLAM e_t {slam['e_t_percent']:.3g} %, e_theta_z {slam['e_theta_z_rad']:.3g} rad "
            f"on {doc['frames_evaluated']}/{total} frames"
            if slam
            else f"SLAM posed {doc['frames_slam_posed']}/{total} frames (too few to score)"
        )
        typer.echo(
            f"evaluate: camera {cam}: {slam_text}; projected e_t {proj['e_t_percent']:.3g} %, "
            f"e_theta_z {proj['e_theta_z_rad']:.3g} rad on {doc['frames_evaluated_projected']}/{total} frames"
        )
    typer.echo(f"evaluate: wrote {', '.join(p.name for p in res.files)} to {out} ({res.seconds:.1f} s)")


@app.command(rich_help_panel=STAGES)
def report(
    reports_dir: Annotated[Path, typer.Argument(help="Folder holding one evaluated folder per trial.")],
    out: Annotated[Path, typer.Option("--out", help="Where index.html and report.pdf go.")],
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (the 'report' group is read).")
    ] = None,
) -> None:
    """Write reports/index.html and reports/report.pdf over all evaluated trials.

    Example: softpipe report reports/trials --out reports
    """
    from softpipe.params import load_params
    from softpipe.stages.report import ReportParams, run_report

    res = run_report(reports_dir, load_params(ReportParams, params, "report"), out)
    typer.echo(
        f"report: {res.trials} trial(s), {res.failed} failed -> {res.html}"
        + (f", {res.pdf}" if res.pdf else "")
        + f" ({res.seconds:.1f} s)"
    )


@app.command(rich_help_panel=STAGES)
def simulate(
    study: Annotated[
        str, typer.Option("--study", help="Study preset: paper-sim, paper-lab, demo, multi-segment.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder that receives one trial folder per trial.")],
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Trials rendered in parallel.")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="Random seed of the study.")] = 0,
    map_frames: Annotated[
        int,
        typer.Option(
            "--map-frames",
            min=0,
            help="Also render a scene-mapping video of this many frames per camera (trial.yaml "
            "map_video; 0: none).",
        ),
    ] = 0,
) -> None:
    """Write synthetic trials in the lab's raw format (video, Motive CSV, trial.yaml) plus truth.

    Example: softpipe simulate --study demo --out datasets/raw
    """
    import dataclasses

    from softpipe.sim.presets import study_plans
    from softpipe.stages.simulate import run_simulate

    plans = study_plans(study, seed)  # an unknown study fails here, before anything is shown or written
    if map_frames:
        plans = [dataclasses.replace(p, map_frames=map_frames) for p in plans]
    try:
        from tqdm import tqdm
    except ImportError:  # the progress bar is a convenience; run without it
        result = run_simulate(study, out, seed=seed, jobs=jobs, plans=plans)
    else:
        with tqdm(total=len(plans), desc=f"simulate {study}", unit="trial", file=sys.stderr) as bar:

            def progress(done: int, total: int, trial: str) -> None:
                bar.total = total
                bar.set_postfix_str(trial)
                bar.update(done - bar.n)

            result = run_simulate(study, out, seed=seed, jobs=jobs, plans=plans, progress=progress)
    for path in result.trial_dirs:
        typer.echo(str(path))


@app.command(rich_help_panel=STAGES)
def batch(
    stage: Annotated[str, typer.Argument(help="Stage to run: ingest, estimate or evaluate.")],
    in_root: Annotated[Path, typer.Argument(help="Folder holding one input folder per trial.")],
    out: Annotated[Path, typer.Option("--out", help="Folder receiving one output folder per trial.")],
    interim: Annotated[
        Path | None, typer.Option("--interim", help="For evaluate: the folder of ingested trials.")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (the stage's group is read).")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Recompute trials that are up to date.")] = False,
) -> None:
    """Run one stage over every trial folder, recomputing only new or changed trials (what dvc.yaml calls).

    A trial that fails gets failed.json with the reason and the others go on; outputs of removed trials
    are removed. Exit code 0 even when some trials failed (the report shows them).

    Example: softpipe batch ingest datasets/raw --out datasets/interim --params params.yaml
    """
    from softpipe.stages.batch import run_stage_batch

    outcomes = run_stage_batch(stage, in_root, out, params, interim_root=interim, force=force)
    counts = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed", "removed")}
    typer.echo(f"{stage}: " + ", ".join(f"{n} {s}" for s, n in counts.items()))


# ----------------------------------------------------------------------------- tools


@app.command(rich_help_panel=TOOLS)
def metrics(
    ref: Annotated[Path, typer.Argument(help="Reference (ground-truth) trajectory file.")],
    est: Annotated[Path, typer.Argument(help="Estimated trajectory file.")],
    fmt: Annotated[
        str | None,
        typer.Option("--format", help="File format: tum, euroc or kitti (default: detected per file)."),
    ] = None,
    align: Annotated[
        str, typer.Option("--align", help="Alignment: none, se3, sim3, scale or origin (evo's options).")
    ] = "none",
    max_dt: Annotated[
        float, typer.Option("--max-dt", help="Largest timestamp difference for a pair, s.")
    ] = 0.01,
    delta: Annotated[int, typer.Option("--delta", help="RPE step, frames.")] = 1,
    kitti_rate: Annotated[
        float, typer.Option("--kitti-rate", help="Frame rate that stamps KITTI poses, Hz.")
    ] = 10.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Compare two trajectory files: e_t, e_R, e_theta_z and APE/RPE (evo-compatible).

    Poses are paired by nearest timestamp within --max-dt (evo's rule); the estimate is aligned
    first when --align is given; e_t is in % of the reference's path length.

    Example: softpipe metrics gt.tum est.tum --align sim3 --json
    """
    import json

    from softpipe.errors import ConfigError
    from softpipe.metrics import ALIGN_METHODS, compare_trajectories
    from softpipe.sources.trajectory import FORMATS, read_trajectory

    if fmt is not None and fmt.lower() not in FORMATS:
        raise ConfigError(f"--format: expected one of {', '.join(FORMATS)}, found {fmt!r}")
    if align not in ALIGN_METHODS:
        raise ConfigError(f"--align: expected one of {', '.join(ALIGN_METHODS)}, found {align!r}")
    if delta < 1:
        raise ConfigError(f"--delta: expected a positive number of frames, found {delta}")
    traj_ref = read_trajectory(ref, fmt, kitti_rate_hz=kitti_rate)
    traj_est = read_trajectory(est, fmt, kitti_rate_hz=kitti_rate)
    res = compare_trajectories(
        traj_ref, traj_est, align=align, max_dt_s=max_dt, delta=delta, ref_name=str(ref), est_name=str(est)
    )
    if as_json:
        typer.echo(json.dumps(res, sort_keys=True, allow_nan=False))
        return
    lines = [
        f"{est} vs {ref}",
        f"  pairs {res['pairs']} (of {res['est_poses']} / {res['ref_poses']} poses, max dt {max_dt} s), "
        f"align {align}"
        + (f", Sim(3) scale {res['sim3_scale']:.6g}" if res["sim3_scale"] is not None else ""),
        f"  reference path length {res['path_length_m']:.6g} m",
        "",
        f"  {'e_t':<22}{res['e_t_percent']:>14.6g} %",
        f"  {'e_R':<22}{res['e_R']:>14.6g}",
        f"  {'e_theta_z':<22}{res['e_theta_z_rad']:>14.6g} rad",
        "",
        f"  {'':<26}" + "".join(f"{k:>12}" for k in ("rmse", "mean", "median", "std", "min", "max", "sse")),
    ]
    rows = [
        ("APE translation [m]", "ape_translation_m"),
        ("APE rotation [rad]", "ape_rotation_rad"),
        (f"RPE translation [m] d={res['rpe_delta_frames']}", "rpe_translation_m"),
        (f"RPE rotation [rad] d={res['rpe_delta_frames']}", "rpe_rotation_rad"),
    ]
    for label, key in rows:
        stats = res[key]
        lines.append(
            f"  {label:<26}"
            + "".join(f"{stats[k]:>12.6g}" for k in ("rmse", "mean", "median", "std", "min", "max", "sse"))
        )
    typer.echo("\n".join(lines))


@app.command(rich_help_panel=TOOLS)
def calibrate(
    video: Annotated[Path, typer.Argument(help="Video of a checkerboard moved in front of the camera.")],
    board: Annotated[str, typer.Option("--board", help="Inner corners as COLSxROWS, e.g. 9x6.")] = "9x6",
    square: Annotated[float, typer.Option("--square", help="Square size, m.")] = 0.025,
    out: Annotated[Path, typer.Option("--out", help="intrinsics.yaml to write.")] = Path("intrinsics.yaml"),
    max_rms: Annotated[
        float, typer.Option("--max-rms", help="Refuse when the reprojection RMSE exceeds this, px.")
    ] = 1.0,
    max_views: Annotated[int, typer.Option("--max-views", min=3, help="Cap on views used.")] = 40,
    min_views: Annotated[int, typer.Option("--min-views", min=3, help="Refuse with fewer views.")] = 10,
    stride: Annotated[
        int | None, typer.Option("--stride", min=1, help="Examine every n-th frame (default: ~300 frames).")
    ] = None,
) -> None:
    """Calibrate camera intrinsics from a checkerboard video (OpenCV).

    Example: softpipe calibrate board.mp4 --board 9x6 --square 0.025 --out intrinsics.yaml
    """
    from softpipe.calibrate import calibrate_video, parse_board
    from softpipe.sources.intrinsics import write_intrinsics

    result = calibrate_video(
        video,
        parse_board(board),
        square,
        max_views=max_views,
        min_views=min_views,
        max_rms_px=max_rms,
        stride=stride,
    )
    extra = {
        "rms_px": result.rms_px,
        "views_used": len(result.frames_used),
        "frames_scanned": result.n_frames_scanned,
        "coverage": result.coverage,
    }
    write_intrinsics(out, result.intrinsics, extra)
    intr = result.intrinsics
    for note in result.warnings:
        typer.echo(f"softpipe: warning: {note}", err=True)
    typer.echo(
        f"{out}: {intr.width}x{intr.height} fx={intr.fx:.2f} fy={intr.fy:.2f} cx={intr.cx:.2f} "
        f"cy={intr.cy:.2f} rms={result.rms_px:.3f} px over {len(result.frames_used)} views (board in "
        f"{result.n_detected} of {result.n_frames_scanned} frames examined, coverage {result.coverage:.0%})"
    )


@vocab_app.command("build")
def vocab_build(
    inputs: Annotated[list[Path], typer.Argument(help="Videos and/or image folders to train on.")],
    out: Annotated[Path, typer.Option("--out", help="Vocabulary text file to write.")],
    k: Annotated[int, typer.Option("--k", help="Branching factor.")] = 5,
    levels: Annotated[
        int, typer.Option("--levels", help="Tree depth (ORB-SLAM3 needs more than 4, docs/slam-backends.md).")
    ] = 6,
) -> None:
    """Train a DBoW2 text vocabulary of ORB descriptors (k-majority tree, idf weights).

    The defaults (k 5, 6 levels) are those of the shipped vocabulary. Every 10th frame of a video
    is used. Example: softpipe vocab build lab_videos/ --out voc.txt
    """
    from softpipe.slam.vocab import SHALLOW_LEVELS, build_from_inputs, stderr_progress

    if levels <= SHALLOW_LEVELS:
        typer.echo(
            f"warning: --levels {levels}: ORB-SLAM3 matches features only within their vocabulary node "
            f"{SHALLOW_LEVELS} levels above the leaves, so a tree of {levels} levels puts every feature in "
            f"one group (slow, ambiguous matching, lost tracks); use --levels {SHALLOW_LEVELS + 1} or more",
            err=True,
        )
    voc = build_from_inputs(inputs, out, k=k, levels=levels, progress=stderr_progress)
    typer.echo(f"{out}: k={voc.k} L={voc.L} nodes={voc.n_nodes} words={voc.n_words}")


@vocab_app.command("info")
def vocab_info(
    path: Annotated[Path | None, typer.Argument(help="Vocabulary file (default: the shipped one).")] = None,
) -> None:
    """Print a DBoW2 text vocabulary's header, node and word counts and idf range as JSON.

    Example: softpipe vocab info voc.txt
    """
    import json

    from softpipe.slam.vocab import DEFAULT_VOCABULARY, read_text

    target = path or DEFAULT_VOCABULARY
    voc = read_text(target)
    w = voc.weights[voc.is_leaf]
    full = sum(voc.k**i for i in range(1, voc.L + 1))
    summary = {
        "path": str(target), "k": voc.k, "L": voc.L, "scoring": voc.scoring, "weighting": voc.weighting,
        "nodes": voc.n_nodes, "words": voc.n_words, "complete": voc.n_nodes == full,
        "idf_min": float(w.min()) if w.size else None, "idf_max": float(w.max()) if w.size else None,
        "bytes": target.stat().st_size,
    }  # fmt: skip
    typer.echo(json.dumps(summary))


@schemas_app.command("export")
def schemas_export(
    out: Annotated[Path, typer.Option("--out", help="Folder for the JSON schemas.")] = Path("schemas"),
) -> None:
    """Write schemas/*.json from the table and file schemas defined in code."""
    from softpipe.schemas import export_all

    for path in export_all(out):
        typer.echo(str(path))


def main() -> None:
    """Console entry point: run the app, turn softpipe errors into one line and exit 1."""
    try:
        app()  # standalone: usage errors print and exit 2, --help exits 0
    except SoftpipeError as err:
        typer.echo(f"softpipe: error: {err}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("softpipe: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
