"""The report stage: one HTML file and one PDF over every evaluated trial.

Input: a folder with one sub-folder per trial as written by evaluate (``metrics.json``,
``series.parquet``, ``snapshots.parquet``) or by a failed upstream stage (``failed.json``).
Output (atomically, each file): ``index.html`` (self-contained, figures embedded as PNG data
URIs, no network), ``report.pdf`` (the same content, printable), ``summary.csv`` /
``summary.md`` (Table IV style, one row per trial and camera), ``aggregates.csv`` /
``aggregates.md`` (Tables II/III style, mean ± std (min, max) grouped by trial tags) and
``summary.json`` (the figures DVC shows with ``dvc metrics show``).
"""

from __future__ import annotations

import base64
import io
import json
import math
import textwrap
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import groupby
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from softpipe import __version__
from softpipe.errors import ReportError, TableError
from softpipe.sources import tables
from softpipe.sources.tables import atomic_path, write_json

METRIC_KEYS: tuple[tuple[str, str, str], ...] = (
    # (key in metrics.json, short column name, display label)
    ("e_t_percent", "e_t", "e_t [%]"),
    ("e_R", "e_R", "e_R"),
    ("e_theta_z_rad", "e_tz", "e_θz [rad]"),
)


class ReportParams(BaseModel):
    """The ``report`` group of params.yaml."""

    model_config = ConfigDict(extra="forbid")
    title: str = "softpipe shape-sensing report"
    pdf: bool = True
    group_by: list[str] = Field(
        default_factory=lambda: ["trajectory", "length", "scene", "backend"],
        description="trial tags (trial.yaml `tags`, plus `backend`) the aggregate tables group by",
    )
    snapshots: int = Field(4, ge=1, le=12, description="instants drawn in the 3-D shape figure")
    dpi: int = Field(80, ge=40, le=300)
    jobs: int = Field(0, ge=0, le=64, description="processes drawing figures; 0: one per CPU")


@dataclass(frozen=True)
class TrialResult:
    name: str
    folder: Path
    status: str  # "ok" or "failed"
    reason: str
    metrics: dict[str, Any]


@dataclass(frozen=True)
class ReportResult:
    html: Path
    pdf: Path | None
    trials: int
    failed: int
    seconds: float
    files: list[Path] = field(default_factory=list)


# ----------------------------------------------------------------------------- loading


def load_results(trials_dir: Path) -> list[TrialResult]:
    """Every trial folder under ``trials_dir``: evaluated (metrics.json) or failed (failed.json)."""
    if not trials_dir.is_dir():
        raise ReportError(f"{trials_dir}: folder of evaluated trials not found")
    out = []
    for folder in sorted(p for p in trials_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        failed, metrics = folder / "failed.json", folder / "metrics.json"
        if failed.is_file():
            doc = _read_json(failed)
            reason = f"{doc.get('stage', '?')}: {doc.get('reason', 'unknown reason')}"
            out.append(TrialResult(folder.name, folder, "failed", reason, {}))
        elif metrics.is_file():
            doc = _read_json(metrics)
            status = str(doc.get("status", "ok"))
            out.append(TrialResult(folder.name, folder, status, str(doc.get("reason", "")), doc))
    return out


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: not readable JSON: {err}") from err
    if not isinstance(doc, dict):
        raise ReportError(f"{path}: expected a JSON object, found {type(doc).__name__}")
    return doc


def _cameras(m: dict[str, Any]) -> dict[str, dict[str, Any]]:
    cams = m.get("cameras", {})
    return cams if isinstance(cams, dict) else {}


def _tags(m: dict[str, Any]) -> dict[str, Any]:
    tags = dict(m.get("tags") or {})
    if "backend" not in tags and m.get("backend"):
        tags["backend"] = m["backend"]
    return tags


# ----------------------------------------------------------------------------- tables


def summary_rows(results: Iterable[TrialResult]) -> list[dict[str, Any]]:
    """Table IV style: one row per trial and camera (a failed trial gives one row with its reason)."""
    rows: list[dict[str, Any]] = []
    for r in results:
        tags = _tags(r.metrics)
        base = {"trial": r.name, "status": r.status, **{f"tag:{k}": v for k, v in tags.items()}}
        cams = _cameras(r.metrics)
        if r.status != "ok" or not cams:
            rows.append({**base, "camera": "", "reason": r.reason or "no cameras evaluated"})
            continue
        for cam, cm in cams.items():
            row = {**base, "camera": cam, "reason": ""}
            for key, short, _ in METRIC_KEYS:
                for part in ("slam", "projected"):
                    row[f"{short}_{part}"] = _num((cm.get(part) or {}).get(key))
                row[f"{short}_oracle_sim3"] = _num((cm.get("oracle_sim3") or {}).get(key))
            row["tracked_fraction"] = _num(cm.get("tracked_fraction"))
            row["covered_fraction"] = _num(cm.get("covered_fraction"))
            row["parallax_median_ratio"] = _num(cm.get("parallax_median_ratio"))
            row["frames_evaluated"] = cm.get("frames_evaluated")
            row["frames_evaluated_projected"] = cm.get("frames_evaluated_projected")
            row["frames_total"] = cm.get("frames_total")
            row["scale_source"] = cm.get("scale_source", "")
            rows.append(row)
    return rows


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def aggregate_rows(rows: Sequence[dict[str, Any]], group_by: Sequence[str]) -> list[dict[str, Any]]:
    """Tables II/III style: mean ± std (min, max) of each metric, grouped by the tags present.

    Groups: all evaluated rows together, each tag alone, and all present tags combined.
    """
    ok = [r for r in rows if r["status"] == "ok" and r.get("camera")]
    present = [k for k in group_by if any(f"tag:{k}" in r for r in ok)]
    groupings: list[tuple[str, ...]] = [()]
    groupings += [(k,) for k in present]
    if len(present) > 1:
        groupings.append(tuple(present))
    out: list[dict[str, Any]] = []
    for keys in groupings:

        def keyfun(r: dict[str, Any], keys: tuple[str, ...] = keys) -> tuple[str, ...]:
            return tuple(str(r.get(f"tag:{k}", "—")) for k in keys)

        for values, members in groupby(sorted(ok, key=keyfun), key=keyfun):
            group = list(members)
            row: dict[str, Any] = {
                "group": " × ".join(keys) if keys else "all",
                "value": " / ".join(values) if keys else "all trials",
                "n": len(group),
            }
            for _, short, _ in METRIC_KEYS:
                for part in ("slam", "projected"):
                    col = f"{short}_{part}"
                    arr = np.array([g[col] for g in group], dtype=float)
                    arr = arr[np.isfinite(arr)]
                    row[f"{col}_mean"] = float(arr.mean()) if arr.size else math.nan
                    row[f"{col}_std"] = (
                        float(arr.std(ddof=1)) if arr.size > 1 else (0.0 if arr.size else math.nan)
                    )
                    row[f"{col}_min"] = float(arr.min()) if arr.size else math.nan
                    row[f"{col}_max"] = float(arr.max()) if arr.size else math.nan
            out.append(row)
    return out


def fmt_stat(row: dict[str, Any], col: str, digits: int = 3) -> str:
    """'mean ± std (min, max)' with ``digits`` significant digits; '—' when absent."""
    mean = row.get(f"{col}_mean", math.nan)
    if not np.isfinite(mean):
        return "—"
    g = f"{{:.{digits}g}}"
    return (
        f"{g.format(mean)} ± {g.format(row[f'{col}_std'])} "
        f"({g.format(row[f'{col}_min'])}, {g.format(row[f'{col}_max'])})"
    )


def _json_num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


def fmt_num(v: Any, digits: int = 4) -> str:
    x = _num(v)
    return "—" if not np.isfinite(x) else f"{x:.{digits}g}"


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def summary_table(rows: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    header = ["trial", "camera", "status"]
    for _, _, label in METRIC_KEYS:
        header += [f"{label} SLAM", f"{label} projected"]
    header += [
        "tracked (SLAM)",
        "covered (SLAM + bridged)",
        "baseline / depth (SLAM maps from 2 %)",
        "frames SLAM / projected",
        "scale from",
    ]
    body = []
    for r in rows:
        if r["status"] != "ok" or not r.get("camera"):
            body.append(
                [r["trial"], r.get("camera", ""), f"failed: {r.get('reason', '')}"]
                + ["—"] * (len(header) - 3)
            )
            continue
        line = [r["trial"], r["camera"], "ok"]
        for _, short, _ in METRIC_KEYS:
            line += [fmt_num(r[f"{short}_slam"]), fmt_num(r[f"{short}_projected"])]
        tf = r.get("tracked_fraction", math.nan)
        cf = r.get("covered_fraction", math.nan)
        pr = r.get("parallax_median_ratio", math.nan)
        n_proj = r.get("frames_evaluated_projected")
        n_proj_text = "—" if n_proj is None else str(n_proj)
        line += [
            "—" if not np.isfinite(tf) else f"{100 * tf:.1f} %",
            "—" if not np.isfinite(cf) else f"{100 * cf:.1f} %",
            "—" if not np.isfinite(pr) else f"{100 * pr:.1f} %",
            f"{r.get('frames_evaluated')} / {n_proj_text} of {r.get('frames_total')}",
            str(r.get("scale_source", "")),
        ]
        body.append(line)
    return header, body


def aggregate_table(aggs: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    header = ["group", "value", "n"]
    for _, _, label in METRIC_KEYS:
        header += [f"{label} SLAM", f"{label} projected"]
    body = []
    for a in aggs:
        line = [a["group"], a["value"], str(a["n"])]
        for _, short, _ in METRIC_KEYS:
            line += [fmt_stat(a, f"{short}_slam"), fmt_stat(a, f"{short}_projected")]
        body.append(line)
    return header, body


# ----------------------------------------------------------------------------- figures


def _read_optional(path: Path, schema: tables.TableSchema) -> pd.DataFrame | None:
    if not path.is_file():
        return None
    try:
        df, _ = tables.read_table(path, schema)
    except TableError:
        return None
    return df


def trial_figures(r: TrialResult, params: ReportParams) -> tuple[list[tuple[str, Any]], list[pd.DataFrame]]:
    """(caption, matplotlib Figure) pairs for one evaluated trial, and per-frame error tables.

    Both are empty for failed trials.
    """
    from softpipe import plots

    figs: list[tuple[str, Any]] = []
    error_tables: list[pd.DataFrame] = []
    if r.status != "ok":
        return figs, error_tables
    series = _read_optional(r.folder / "series.parquet", tables.SERIES)
    pose_cols = ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
    if series is not None and len(series):
        t0 = int(series["t_ns"].min())
        for cam, cdf in series.groupby("camera", sort=True):
            by_kind: dict[str, dict[str, Any]] = {}
            for kind, kdf in cdf.groupby("kind"):
                kdf = kdf.sort_values("frame")
                pose = kdf[pose_cols].to_numpy(float, copy=True)
                pose[~kdf["valid"].to_numpy(bool)] = np.nan
                by_kind[str(kind)] = {
                    "t_s": (kdf["t_ns"].to_numpy() - t0) / 1e9,
                    "pose": pose,
                    "frame": kdf["frame"].to_numpy(),
                }
            ordered: dict[str, Any] = {
                k: by_kind[k] for k in ("groundtruth", "slam", "projected") if k in by_kind
            }
            figs.append(
                (
                    f"{r.name} / {cam}: camera pose over time (Fig. 5 style)",
                    plots.fig_trajectory(ordered, f"{r.name} — camera {cam}"),
                )
            )
            gt = by_kind.get("groundtruth")
            if gt is not None:
                errs = {}
                for kind in ("slam", "projected"):
                    if kind not in by_kind:
                        continue
                    est = by_kind[kind]
                    common, gi, ei = np.intersect1d(gt["frame"], est["frame"], return_indices=True)
                    if not common.size:
                        continue
                    g, e = gt["pose"][gi], est["pose"][ei]
                    from softpipe.plots import zaxis

                    dz = np.clip(np.sum(zaxis(g[:, 3:]) * zaxis(e[:, 3:]), axis=1), -1, 1)
                    errs[kind] = {
                        "t_s": gt["t_s"][gi],
                        "e_t_m": np.linalg.norm(g[:, :3] - e[:, :3], axis=1),
                        "e_theta_z_rad": np.arccos(dz),
                    }
                if errs:
                    table = pd.DataFrame(
                        {"trial": r.name, "camera": cam, "frame": gt["frame"], "t_s": gt["t_s"]}
                    )
                    for kind in ("slam", "projected"):
                        col = np.full(len(table), np.nan)
                        if kind in errs:
                            _, gi, _ = np.intersect1d(
                                gt["frame"], by_kind[kind]["frame"], return_indices=True
                            )
                            col[gi] = 1000 * errs[kind]["e_t_m"]
                        table[f"e_t_{kind}_mm"] = col
                    error_tables.append(table)
                    figs.append(
                        (
                            f"{r.name} / {cam}: error over time",
                            plots.fig_errors(errs, f"{r.name} — camera {cam}: error over time"),
                        )
                    )
    snaps = _read_optional(r.folder / "snapshots.parquet", tables.SNAPSHOTS)
    if snaps is not None and len(snaps):
        backbones: dict[str, dict[int, np.ndarray]] = {}
        for key, sdf in snaps.groupby(["kind", "frame"]):
            kind, frame = cast(tuple[str, int], key)
            backbones.setdefault(str(kind), {})[int(frame)] = sdf.sort_values("s")[["x", "y", "z"]].to_numpy(
                float
            )
        cams: dict[str, dict[int, np.ndarray]] = {}
        if series is not None:
            frames = sorted({f for per in backbones.values() for f in per})
            for kind in ("groundtruth", "projected"):
                kdf = series[(series["kind"] == kind) & series["frame"].isin(frames) & series["valid"]]
                for fkey, fdf in kdf.groupby("frame"):
                    cams.setdefault(kind, {})[int(cast(int, fkey))] = fdf[pose_cols].to_numpy(float)
        figs.append(
            (
                f"{r.name}: robot shape at a few instants (Fig. 2 style)",
                plots.fig_shape(backbones, cams, f"{r.name} — backbone in S0"),
            )
        )
    sync = r.metrics.get("sync") or {}
    if sync.get("lags_s") and sync.get("correlation"):
        figs.append(
            (
                f"{r.name}: clock synchronisation",
                plots.fig_sync(
                    sync["lags_s"],
                    sync["correlation"],
                    float(sync.get("offset_s", 0.0)),
                    f"{r.name} — camera/mocap cross-correlation",
                ),
            )
        )
    return figs, error_tables


def _png(fig: Any, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def render_trial(r: TrialResult, params: ReportParams) -> tuple[list[tuple[str, bytes]], list[pd.DataFrame]]:
    """One trial's figures as (caption, PNG bytes), and its per-frame error tables."""
    import matplotlib.pyplot as plt

    figs, error_tables = trial_figures(r, params)
    out = []
    for caption, fig in figs:
        out.append((caption, _png(fig, params.dpi)))
        plt.close(fig)
    return out, error_tables


def _render_all(
    results: Sequence[TrialResult], params: ReportParams
) -> list[tuple[list[tuple[str, bytes]], list[pd.DataFrame]]]:
    """:func:`render_trial` for every trial, in ``params.jobs`` processes when there are several."""
    import os

    jobs = params.jobs or (os.cpu_count() or 1)
    todo = [r for r in results if r.status == "ok"]
    if jobs <= 1 or len(todo) < 4:
        return [render_trial(r, params) for r in results]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: the parent has pyarrow's thread pools running
    with ProcessPoolExecutor(
        max_workers=min(jobs, len(todo)), mp_context=multiprocessing.get_context("spawn")
    ) as ex:
        futures = {r.name: ex.submit(render_trial, r, params) for r in todo}
        return [futures[r.name].result() if r.name in futures else ([], []) for r in results]


# ----------------------------------------------------------------------------- the stage


def run_report(trials_dir: Path, params: ReportParams, out_dir: Path) -> ReportResult:
    """Write index.html, report.pdf and the summary tables for every trial under ``trials_dir``."""
    import jinja2
    from matplotlib.backends.backend_pdf import PdfPages

    start = time.perf_counter()
    results = load_results(Path(trials_dir))
    rows = summary_rows(results)
    aggs = aggregate_rows(rows, params.group_by)
    s_head, s_body = summary_table(rows)
    a_head, a_body = aggregate_table(aggs)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    # Tables beside the HTML.
    for name, frame in (("summary.csv", pd.DataFrame(rows)), ("aggregates.csv", pd.DataFrame(aggs))):
        with atomic_path(out_dir / name) as tmp:
            frame.to_csv(tmp, index=False)
        written.append(out_dir / name)
    for name, (h, b) in (("summary.md", (s_head, s_body)), ("aggregates.md", (a_head, a_body))):
        with atomic_path(out_dir / name) as tmp:
            tmp.write_text(_markdown(h, b), encoding="utf-8")
        written.append(out_dir / name)
    dvc_metrics: dict[str, Any] = {"trials": len(results), "failed": sum(r.status != "ok" for r in results)}
    for row in rows:
        if row["status"] == "ok" and row.get("camera"):
            dvc_metrics[f"{row['trial']}/{row['camera']}"] = {
                f"{short}_{part}": (
                    None if not np.isfinite(row[f"{short}_{part}"]) else row[f"{short}_{part}"]
                )
                for _, short, _ in METRIC_KEYS
                for part in ("slam", "projected")
            }
    written.append(write_json(out_dir / "summary.json", dvc_metrics))

    # Figures: drawn once each, to PNG, in worker processes (matplotlib is single-threaded and
    # most of the stage's time); the HTML embeds the PNGs and the PDF pages show the same images.
    rendered = _render_all(results, params)
    sections = []
    pdf_path = out_dir / "report.pdf"
    with atomic_path(pdf_path, suffix=".pdf") as pdf_tmp:
        pdf = PdfPages(pdf_tmp) if params.pdf else None
        if pdf is not None:
            _pdf_table_pages(pdf, params.title, "Per trial and camera (Table IV style)", s_head, s_body)
            _pdf_table_pages(pdf, params.title, "Aggregates: mean ± std (min, max)", a_head, a_body)
        all_errors: list[pd.DataFrame] = []
        for r, (pngs, error_tables) in zip(results, rendered, strict=True):
            all_errors += error_tables
            figures = [
                {"caption": caption, "src": "data:image/png;base64," + base64.b64encode(png).decode("ascii")}
                for caption, png in pngs
            ]
            if pdf is not None:
                for caption, png in pngs:
                    _pdf_image_page(pdf, png, caption, params.dpi)
                if r.status != "ok":
                    _pdf_text_page(pdf, f"{r.name}: FAILED", r.reason)
            sections.append(
                {
                    "name": r.name,
                    "status": r.status,
                    "reason": r.reason,
                    "figures": figures,
                    "tags": _tags(r.metrics),
                    "rows": [b for b in s_body if b[0] == r.name],
                }
            )
        if pdf is not None:
            pdf.close()
        else:
            pdf_tmp.write_bytes(b"")
    if not params.pdf:
        pdf_path.unlink()
    else:
        written.append(pdf_path)

    plot_csv = out_dir / "plots" / "errors.csv"
    errors_df = (
        pd.concat(all_errors, ignore_index=True)
        if all_errors
        else pd.DataFrame(columns=["trial", "camera", "frame", "t_s", "e_t_slam_mm", "e_t_projected_mm"])
    )
    with atomic_path(plot_csv) as tmp:
        errors_df.to_csv(tmp, index=False, float_format="%.6g")
    written.append(plot_csv)

    env = jinja2.Environment(
        loader=jinja2.PackageLoader("softpipe", "templates"), autoescape=jinja2.select_autoescape(["html"])
    )
    html = env.get_template("report.html.j2").render(
        title=params.title,
        version=__version__,
        n_trials=len(results),
        n_failed=sum(r.status != "ok" for r in results),
        summary_head=s_head,
        summary_body=s_body,
        agg_head=a_head,
        agg_body=a_body,
        sections=sections,
    )
    html_path = out_dir / "index.html"
    with atomic_path(html_path, suffix=".html") as tmp:
        tmp.write_text(html, encoding="utf-8")
    written.append(html_path)
    return ReportResult(
        html_path,
        pdf_path if params.pdf else None,
        len(results),
        sum(r.status != "ok" for r in results),
        time.perf_counter() - start,
        written,
    )


def _pdf_table_pages(pdf: Any, title: str, subtitle: str, head: list[str], body: list[list[str]]) -> None:
    import matplotlib.pyplot as plt

    per_page = 28
    for page in range(max(1, math.ceil(len(body) / per_page))):
        chunk = body[page * per_page : (page + 1) * per_page] or [["—"] * len(head)]
        fig = plt.figure(figsize=(11.69, 8.27))
        fig.text(0.02, 0.97, title, fontsize=13, weight="bold", va="top")
        fig.text(
            0.02,
            0.93,
            subtitle + (f" (page {page + 1})" if len(body) > per_page else ""),
            fontsize=10,
            va="top",
        )
        ax = fig.add_axes((0.01, 0.02, 0.98, 0.88))
        ax.axis("off")
        # header labels wrapped onto lines of at most 14 characters, their row as tall as the most lines
        labels = [textwrap.fill(h, 14) for h in head]
        table = ax.table(
            cellText=[[c[:60] for c in row] for row in chunk],
            colLabels=labels,
            loc="upper center",
            cellLoc="center",
        )
        table.auto_set_font_size(False)
        table.set_fontsize(6)
        table.scale(1, 1.25)
        lines = max(label.count("\n") + 1 for label in labels)
        for j in range(len(labels)):
            cell = table[0, j]
            cell.set_height(cell.get_height() * (0.3 + 0.7 * lines))
        pdf.savefig(fig)
        plt.close(fig)


def _pdf_image_page(pdf: Any, png: bytes, caption: str, dpi: int) -> None:
    """A PDF page holding one rendered figure (the PNG embedded as is) and its caption."""
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    img = mpimg.imread(io.BytesIO(png), format="png")
    h, w = img.shape[:2]
    fig = plt.figure(figsize=(w / dpi, h / dpi + 0.35), dpi=dpi)
    fig.figimage(img, xo=0, yo=int(0.35 * dpi), origin="upper")
    fig.text(0.01, 0.01, caption, fontsize=7, va="bottom")
    pdf.savefig(fig, dpi=dpi)
    plt.close(fig)


def _pdf_text_page(pdf: Any, heading: str, text: str) -> None:
    import textwrap

    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11.69, 4))
    fig.text(0.03, 0.9, heading, fontsize=12, weight="bold", va="top")
    fig.text(0.03, 0.78, "\n".join(textwrap.wrap(text, 150)[:20]), fontsize=8, va="top", family="monospace")
    pdf.savefig(fig)
    plt.close(fig)
