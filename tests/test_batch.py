from __future__ import annotations

import json
from pathlib import Path

import pytest

from softpipe.errors import SoftpipeError
from softpipe.sources.tables import atomic_path
from softpipe.stages.batch import FAILED, STAMP, run_batch


def _make_inputs(root: Path, names: list[str]) -> dict[str, list[Path]]:
    trials = {}
    for n in names:
        d = root / n
        d.mkdir(parents=True, exist_ok=True)
        (d / "data.txt").write_text(f"content of {n}")
        trials[n] = [d]
    return trials


class Recorder:
    def __init__(self, fail: set[str] | None = None) -> None:
        self.calls: list[str] = []
        self.fail = fail or set()

    def __call__(self, trial: str, out_dir: Path) -> None:
        self.calls.append(trial)
        if trial in self.fail:
            raise SoftpipeError(f"{trial} is broken")
        with atomic_path(out_dir) as tmp:
            tmp.mkdir()
            (tmp / "result.txt").write_text(trial.upper())


def test_only_new_or_changed_trials_are_recomputed(tmp_path: Path) -> None:
    raw, out = tmp_path / "raw", tmp_path / "out"
    trials = _make_inputs(raw, ["a", "b"])
    rec = Recorder()
    run_batch("demo", trials, out, {"x": 1}, rec, progress=lambda m: None)
    assert rec.calls == ["a", "b"]
    trials = _make_inputs(raw, ["a", "b", "c"])
    rec2 = Recorder()
    outcomes = run_batch("demo", trials, out, {"x": 1}, rec2, progress=lambda m: None)
    assert rec2.calls == ["c"]
    assert {o.trial: o.status for o in outcomes} == {"a": "skipped", "b": "skipped", "c": "done"}
    (raw / "b" / "data.txt").write_text("changed")
    rec3 = Recorder()
    run_batch("demo", trials, out, {"x": 1}, rec3, progress=lambda m: None)
    assert rec3.calls == ["b"]
    rec4 = Recorder()
    run_batch("demo", trials, out, {"x": 2}, rec4, progress=lambda m: None)
    assert rec4.calls == ["a", "b", "c"], "a params change recomputes every trial"


def test_removed_trial_outputs_are_removed(tmp_path: Path) -> None:
    raw, out = tmp_path / "raw", tmp_path / "out"
    trials = _make_inputs(raw, ["a", "b"])
    run_batch("demo", trials, out, {}, Recorder(), progress=lambda m: None)
    (out / "user-notes").mkdir()  # not made by softpipe: must survive
    del trials["a"]
    outcomes = run_batch("demo", trials, out, {}, Recorder(), progress=lambda m: None)
    assert not (out / "a").exists()
    assert (out / "user-notes").is_dir()
    assert any(o.trial == "a" and o.status == "removed" for o in outcomes)


def test_failure_is_recorded_and_others_go_on(tmp_path: Path) -> None:
    raw, out = tmp_path / "raw", tmp_path / "out"
    trials = _make_inputs(raw, ["a", "b"])
    outcomes = run_batch("demo", trials, out, {}, Recorder(fail={"a"}), progress=lambda m: None)
    assert {o.trial: o.status for o in outcomes} == {"a": "failed", "b": "done"}
    doc = json.loads((out / "a" / FAILED).read_text())
    assert doc == {"status": "failed", "stage": "demo", "reason": "a is broken"}
    assert (out / "b" / "result.txt").read_text() == "B"
    # a downstream stage passes the failure on without calling the stage
    down = tmp_path / "down"
    rec = Recorder()
    outcomes = run_batch("next", trials, down, {}, rec, upstream=lambda t: out / t, progress=lambda m: None)
    assert rec.calls == ["b"]
    doc = json.loads((down / "a" / FAILED).read_text())
    assert doc["reason"] == "upstream demo: a is broken"
    assert (down / "a" / STAMP).is_file()


def test_internal_error_is_recorded_with_traceback(tmp_path: Path) -> None:
    raw, out = tmp_path / "raw", tmp_path / "out"
    trials = _make_inputs(raw, ["a"])

    def boom(trial: str, out_dir: Path) -> None:
        raise ZeroDivisionError("division by zero")

    outcomes = run_batch("demo", trials, out, {}, boom, progress=lambda m: None)
    assert outcomes[0].status == "failed"
    reason = json.loads((out / "a" / FAILED).read_text())["reason"]
    assert reason.startswith("internal error ZeroDivisionError: division by zero")
    assert "Traceback" in reason


def test_params_loader_errors_name_the_key(tmp_path: Path) -> None:
    from pydantic import BaseModel

    from softpipe.errors import ConfigError
    from softpipe.params import load_params

    class P(BaseModel):
        max_gap_s: float = 0.1

    f = tmp_path / "params.yaml"
    f.write_text("ingest:\n  max_gap_s: soon\n")
    with pytest.raises(ConfigError, match=r"params.yaml \[ingest\]: max_gap_s: .*'soon'"):
        load_params(P, f, "ingest")
    f.write_text("ingest:\n  max_gap_s: 0.25\n")
    assert load_params(P, f, "ingest").max_gap_s == 0.25
    assert load_params(P, None, "ingest").max_gap_s == 0.1
