"""Run one stage over every trial folder, recomputing only what changed.

DVC cannot iterate over the folders of ``datasets/raw`` by itself (``foreach`` needs a list
written in a file), so each DVC stage calls ``softpipe batch <stage> <in_root> --out
<out_root>``, whose output folder DVC keeps between runs (``persist: true``). This module
then decides per trial:

- a trial whose inputs, parameters and softpipe code are unchanged since its last run (same
  digest in its ``.stamp.json``) is skipped, so adding a trial folder processes that trial only;
- a trial whose stage fails gets a ``failed.json`` (stage, reason) instead of outputs, and the
  other trials go on; downstream stages pass such a failure on with its reason;
- an output folder whose input trial was removed is removed, so the report drops it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from softpipe import __version__
from softpipe.errors import ConfigError, SoftpipeError
from softpipe.sources.tables import atomic_path, write_json

STAMP = ".stamp.json"
FAILED = "failed.json"


@dataclass(frozen=True)
class TrialOutcome:
    """What happened to one trial in a batch run."""

    trial: str
    status: str  # "done", "skipped", "failed", "removed"
    reason: str = ""
    seconds: float = 0.0


def _digest_files(h: Any, root: Path, label: str) -> None:
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for path in files:
        rel = path.name if root.is_file() else path.relative_to(root).as_posix()
        if rel.startswith(".") or "/." in rel:
            continue  # temporaries and stamps
        h.update(f"{label}:{rel}:{path.stat().st_size}\n".encode())
        with path.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)


def code_digest() -> str:
    """Digest of softpipe's own source files, so that a code change recomputes every trial."""
    h = hashlib.sha256(__version__.encode())
    pkg = Path(__file__).resolve().parents[1]
    for path in sorted(pkg.rglob("*.py")):
        h.update(path.relative_to(pkg).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def input_digest(inputs: Iterable[Path], params: dict[str, Any], code: str) -> str:
    """Digest of the given input files/folders (contents), the stage params and the code digest."""
    h = hashlib.sha256()
    for i, root in enumerate(inputs):
        _digest_files(h, root, f"in{i}")
    h.update(json.dumps(params, sort_keys=True, default=str).encode())
    h.update(code.encode())
    return h.hexdigest()


def upstream_failure(folder: Path) -> str | None:
    """The reason recorded in ``folder/failed.json``, or None when the folder did not fail."""
    marker = folder / FAILED
    if not marker.is_file():
        return None
    try:
        doc = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return f"{marker}: unreadable failure marker"
    return f"{doc.get('stage', '?')}: {doc.get('reason', 'unknown reason')}"


def write_failure(out_dir: Path, stage: str, reason: str, digest: str) -> None:
    """Replace ``out_dir`` with a folder holding only failed.json and the stamp."""
    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        write_json(tmp / FAILED, {"status": "failed", "stage": stage, "reason": reason})
        write_json(tmp / STAMP, {"stage": stage, "digest": digest, "status": "failed"})


def run_batch(
    stage: str,
    trials: dict[str, list[Path]],
    out_root: Path,
    params: dict[str, Any],
    run_one: Callable[[str, Path], object],
    upstream: Callable[[str], Path | None] | None = None,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[TrialOutcome]:
    """Run ``run_one(trial, out_dir)`` for every trial whose inputs changed.

    ``trials`` maps a trial name to the input paths whose contents define it (digested);
    ``upstream(trial)`` returns the upstream folder whose ``failed.json`` (if any) should be
    passed on. ``run_one`` must write ``out_dir`` atomically (stages do). Outputs of trials
    that are no longer in ``trials`` are removed when they carry a softpipe stamp.
    """
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    out_root.mkdir(parents=True, exist_ok=True)
    code = code_digest()
    outcomes: list[TrialOutcome] = []
    for name in sorted(trials):
        out_dir = out_root / name
        digest = input_digest(trials[name], params, code)
        stamp = out_dir / STAMP
        if not force and stamp.is_file():
            try:
                if json.loads(stamp.read_text(encoding="utf-8")).get("digest") == digest:
                    outcomes.append(TrialOutcome(name, "skipped", "up to date"))
                    say(f"[{stage}] {name}: up to date")
                    continue
            except (OSError, json.JSONDecodeError):
                pass  # an unreadable stamp means: recompute
        start = time.perf_counter()
        failure = upstream_failure(up) if upstream and (up := upstream(name)) is not None else None
        if failure is not None:
            write_failure(out_dir, stage, f"upstream {failure}", digest)
            outcomes.append(TrialOutcome(name, "failed", f"upstream {failure}"))
            say(f"[{stage}] {name}: FAILED upstream ({failure})")
            continue
        say(f"[{stage}] {name}: running")
        try:
            run_one(name, out_dir)
        except SoftpipeError as err:
            reason = str(err)
        except Exception as err:  # a bug must not stop the other trials; it is recorded in full
            reason = f"internal error {type(err).__name__}: {err}\n{traceback.format_exc()}"
        else:
            write_json(stamp, {"stage": stage, "digest": digest, "status": "done"})
            secs = time.perf_counter() - start
            outcomes.append(TrialOutcome(name, "done", "", secs))
            say(f"[{stage}] {name}: done in {secs:.1f} s")
            continue
        write_failure(out_dir, stage, reason, digest)
        outcomes.append(TrialOutcome(name, "failed", reason.splitlines()[0], time.perf_counter() - start))
        say(f"[{stage}] {name}: FAILED: {reason.splitlines()[0]}")
    for child in sorted(out_root.iterdir()) if out_root.is_dir() else []:
        if child.is_dir() and child.name not in trials and (child / STAMP).is_file():
            shutil.rmtree(child)
            outcomes.append(TrialOutcome(child.name, "removed", "input trial no longer present"))
            say(f"[{stage}] {child.name}: removed (its input is gone)")
    return outcomes


def discover(root: Path, marker: str) -> list[str]:
    """Names of the sub-folders of ``root`` that hold ``marker`` (a file name)."""
    if not root.is_dir():
        raise ConfigError(f"{root}: folder of trials not found")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (p / marker).is_file())


# ----------------------------------------------------------------------------- the three stages

#: stage -> (marker file of a finished input folder, params group)
STAGE_INPUT_MARKER = {"ingest": "trial.yaml", "estimate": "ingest.json", "evaluate": "estimate.json"}


def _trial_dir_of(interim_dir: Path) -> Path | None:
    """The raw trial folder an ingested folder came from (its ingest.json names it)."""
    doc_path = interim_dir / "ingest.json"
    if not doc_path.is_file():
        return None
    try:
        value = json.loads(doc_path.read_text(encoding="utf-8")).get("trial_dir")
    except (OSError, json.JSONDecodeError):
        return None
    if not value:
        return None
    path = Path(value)
    return path if path.is_absolute() else (interim_dir / path).resolve()


def run_stage_batch(
    stage: str,
    in_root: Path,
    out_root: Path,
    params_path: Path | None,
    interim_root: Path | None = None,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[TrialOutcome]:
    """``softpipe batch <stage>``: run ingest, estimate or evaluate over every trial folder."""
    import importlib

    from softpipe.params import load_group, parse_params

    if stage not in STAGE_INPUT_MARKER:
        raise ConfigError(f"unknown stage '{stage}'; expected one of {sorted(STAGE_INPUT_MARKER)}")
    module = importlib.import_module(f"softpipe.stages.{stage}")
    model = getattr(module, f"{stage.capitalize()}Params")
    run = getattr(module, f"run_{stage}")
    group = load_group(params_path, stage)
    params = parse_params(model, group, source=f"{params_path or 'defaults'} [{stage}]")
    marker = STAGE_INPUT_MARKER[stage]
    if not in_root.is_dir():
        raise ConfigError(f"{in_root}: folder of trials not found")
    names = sorted(
        p.name
        for p in in_root.iterdir()
        if p.is_dir() and ((p / marker).is_file() or (stage != "ingest" and (p / FAILED).is_file()))
    )
    if stage == "evaluate" and interim_root is None:
        raise ConfigError("batch evaluate needs --interim (the folder of ingested trials)")
    trials: dict[str, list[Path]] = {}
    for name in names:
        inputs = [in_root / name]
        if stage == "estimate" and (raw := _trial_dir_of(in_root / name)) is not None and raw.is_dir():
            inputs.append(raw)  # the videos are read from the raw trial folder
        if stage == "evaluate" and interim_root is not None:
            inputs.append(interim_root / name)
        trials[name] = inputs

    def run_one(name: str, out_dir: Path) -> object:
        if stage == "evaluate":
            assert interim_root is not None
            return run(in_root / name, interim_root / name, params, out_dir)
        return run(in_root / name, params, out_dir)

    upstream = None if stage == "ingest" else (lambda name: in_root / name)
    return run_batch(
        stage, trials, out_root, group, run_one, upstream=upstream, force=force, progress=progress
    )
