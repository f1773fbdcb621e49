"""A SLAM backend that crashes or hangs fails its trial with a clear error, not the pipeline."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from softpipe.errors import SlamError
from softpipe.stages.estimate import _run_backend


def crashing_child(conn: Any, args: tuple[Any, ...]) -> None:
    os._exit(139)  # what a segmentation fault in native code looks like from outside


def hanging_child(conn: Any, args: tuple[Any, ...]) -> None:
    time.sleep(60)


def answering_child(conn: Any, args: tuple[Any, ...]) -> None:
    conn.send(("ok", {"backend": args[0], "video": Path(args[1]).name}))
    conn.close()


def raising_child(conn: Any, args: tuple[Any, ...]) -> None:
    conn.send(("error", SlamError("camera never initialised")))
    conn.close()


def _run(child: Any, timeout_s: float = 30.0, retries: int = 1, stall_s: float = 0.0) -> Any:
    return _run_backend(
        "orbslam3",
        Path("tip.mp4"),
        None,
        {},
        isolate=True,
        retries=retries,
        timeout_s=timeout_s,
        child_main=child,
        stall_s=stall_s,
    )


def test_result_comes_back_from_the_child() -> None:
    assert _run(answering_child) == {"backend": "orbslam3", "video": "tip.mp4"}


def test_backend_error_is_raised_in_the_parent() -> None:
    with pytest.raises(SlamError, match="never initialised"):
        _run(raising_child)


def test_crash_is_retried_then_reported() -> None:
    with pytest.raises(SlamError, match=r"failed on tip.mp4 2 time\(s\): crashed \(exit code 139\); crashed"):
        _run(crashing_child, retries=1)


def test_hang_is_stopped_after_the_time_limit() -> None:
    start = time.monotonic()
    with pytest.raises(SlamError, match=r"1 time\(s\): no result after 2 s"):
        _run(hanging_child, timeout_s=2.0, retries=0)
    assert time.monotonic() - start < 30


def test_a_child_that_stops_beating_is_stopped_as_stalled() -> None:
    from tests._children import stalling_child

    start = time.monotonic()
    with pytest.raises(SlamError, match=r"1 time\(s\): stalled: no frame tracked for 2 s after 3 frames"):
        _run(stalling_child, timeout_s=100.0, retries=0, stall_s=2.0)
    assert time.monotonic() - start < 20  # not the 100 s time limit


def test_a_child_that_never_beats_is_not_stalled() -> None:
    # COLMAP calls no heartbeat: only the time limit stops it.
    with pytest.raises(SlamError, match=r"no result after 3 s"):
        _run(hanging_child, timeout_s=3.0, retries=0, stall_s=1.0)


def test_calibration_moves_that_cannot_set_the_scale_are_named() -> None:
    from softpipe.stages.estimate import _implausible_move

    assert _implausible_move({"straightness": 0.25, "rotation_change_rad": 0.02}) is None
    assert "barely moves" in str(_implausible_move({"straightness": 8.5e-7, "rotation_change_rad": 0.0}))
    assert "turns the camera by 0.60 rad" in str(
        _implausible_move({"straightness": 0.9, "rotation_change_rad": 0.6})
    )
    assert "barely moves" in str(_implausible_move({"straightness": float("nan")}))


@pytest.mark.skipif(sys.platform != "linux", reason="the fork server is measured where CI runs it")
def test_children_come_from_a_fork_server_with_the_work_imported_and_nothing_of_the_parent() -> None:
    """Two children: forked by the same server (not by this process), which has imported the
    workers' modules; neither has pandas, which this process (the test session) has imported."""
    import pandas  # noqa: F401  (in this process, so that its absence in the children means something)

    from softpipe.stages.workers import PRELOAD, context
    from tests._children import modules_child

    assert context().get_start_method() == "forkserver"
    first, second = _run(modules_child), _run(modules_child)
    assert first[1] == second[1] != os.getpid()  # the same parent, the fork server
    for _, _, modules in (first, second):
        assert {"softpipe.stages.workers", "softpipe.slam.orbslam3", "softpipe.sources.video"} <= set(modules)
        assert "pandas" not in modules and "softpipe.stages.estimate" not in modules
    assert "softpipe.stages.workers" in PRELOAD


_MAIN_SCRIPT = """
import json, os, sys
sys.path.insert(0, {root!r})
if __name__ == "__mp_main__":  # imported by multiprocessing, not run
    with open({log!r}, "a") as fh:
        fh.write(f"{{os.getpid()}}\\n")
import script_neighbour  # a module beside the script, found through the script's own folder
from softpipe.stages import workers
from tests._children import modules_child

if __name__ == "__main__":
    answers = []
    for _ in range(3):
        child, receive = workers.start_child(modules_child, ())
        answers.append(receive.recv()[1][:2])
        child.join()
    print(json.dumps({{"answers": answers, "env": os.environ.get("SOFTPIPE_FORKSERVER_MAIN")}}))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="the fork server is measured where CI runs it")
def test_the_fork_server_imports_the_main_script_once_for_all_its_children(tmp_path: Path) -> None:
    """A parent run as a script: the script is imported once, by the fork server, not by each
    child (each of which would otherwise run it again before its work starts)."""
    import json
    import subprocess

    log = tmp_path / "imported_by.txt"
    script = tmp_path / "main_script.py"
    root = str(Path(__file__).resolve().parents[1])
    script.write_text(_MAIN_SCRIPT.format(root=root, log=str(log)))
    (tmp_path / "script_neighbour.py").write_text("VALUE = 1\n")
    env = {k: v for k, v in os.environ.items() if k != "SOFTPIPE_FORKSERVER_MAIN"}
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True, env=env
    )
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    servers = {ppid for _, ppid in doc["answers"]}
    assert len(servers) == 1 and len({pid for pid, _ in doc["answers"]}) == 3
    assert log.read_text().split() == [str(servers.pop())]  # the server, once; no child
    assert doc["env"] is None  # the parent's environment is as it was
    assert "could not import" not in out.stderr, out.stderr


def test_a_fork_server_that_cannot_start_gives_way_to_spawn(monkeypatch: pytest.MonkeyPatch) -> None:
    """No Unix socket for the fork server (a sandbox): the child is spawned instead, and works."""
    import multiprocessing

    from softpipe.stages import workers

    class NoServer:
        def __init__(self) -> None:
            self._real = multiprocessing.get_context("spawn")

        def get_start_method(self) -> str:
            return "forkserver"

        def Pipe(self, duplex: bool = True) -> Any:
            return self._real.Pipe(duplex)

        def Process(self, **kw: Any) -> Any:
            child = self._real.Process(**kw)

            def refuse() -> None:
                raise OSError("AF_UNIX socket: permission denied")

            child.start = refuse  # type: ignore[method-assign]
            return child

    monkeypatch.setattr(workers, "context", NoServer)
    assert _run(answering_child) == {"backend": "orbslam3", "video": "tip.mp4"}

    class NothingStarts(NoServer):
        def get_start_method(self) -> str:
            return "spawn"

    monkeypatch.setattr(workers, "context", NothingStarts)
    with pytest.raises(SlamError, match=r"could not start a child process \(spawn: AF_UNIX socket"):
        _run(answering_child)


def _poses_along(p: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, 3] = p
    return T


def test_translation_glitches_need_a_spike_and_a_translation_the_kinematics_cannot_fit() -> None:
    from softpipe.stages.estimate import _translation_glitches

    rng = np.random.default_rng(0)
    a = np.linspace(0.0, 3.0, 80)  # a tight arc (0.04 rad a frame) with 1 % jitter
    p = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)]) * 0.2 + rng.normal(0, 8e-5, (80, 3))
    f_t = np.abs(rng.normal(1e-4, 3e-5, 80))
    assert not _translation_glitches(_poses_along(p), f_t).any()
    still = rng.normal(0, 1e-4, (80, 3))  # standing still: jitter only
    assert not _translation_glitches(_poses_along(still), f_t).any()
    spiked = p.copy()
    spiked[40] += [0.03, -0.02, 0.05]
    assert not _translation_glitches(_poses_along(spiked), f_t).any()  # the kinematics fit it well
    bad = f_t.copy()
    bad[40] = 50 * np.median(f_t)
    assert np.flatnonzero(_translation_glitches(_poses_along(spiked), bad)).tolist() == [40]
    T = _poses_along(spiked)
    T[41, :3, 3] = np.nan  # a neighbour without translation: not judged
    assert not _translation_glitches(T, bad).any()


def test_a_glitch_frame_takes_the_pose_halfway_between_its_neighbours() -> None:
    from scipy.spatial.transform import Rotation

    from softpipe.stages.estimate import _midway_poses

    angles = np.array([0.1, 0.2, 1.5, 0.4, 0.5])
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(angles, [0.0, 0.0, 1.0])).as_matrix()
    T[:, :3, 3] = np.column_stack([angles, -angles, 0 * angles])
    out = _midway_poses(T, np.array([False, False, True, False, False]))
    assert Rotation.from_matrix(out[2, :3, :3]).as_euler("xyz")[2] == pytest.approx(0.3)
    np.testing.assert_allclose(out[2, :3, 3], [0.3, -0.3, 0.0])
    np.testing.assert_array_equal(np.delete(out, 2, axis=0), np.delete(T, 2, axis=0))
