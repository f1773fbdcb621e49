"""The work the estimate stage runs in child processes: one camera's SLAM, the rotation odometry.

ORB-SLAM3 and COLMAP are native libraries that can end their process, so the estimate stage runs
them in children (softpipe.stages.estimate, ``isolate_backend``). The children come from a fork
server (:func:`context`): a fresh interpreter, started once per parent process, that has imported
this module and what the work needs (numpy, OpenCV, PyAV, the backends) and forks a child for each
job. A spawned interpreter would import all that again for every camera of every trial (0.4-0.7 s
each on a 2-core machine), and it would start with a copy of nothing of the parent's state either;
it is what :func:`start_child` falls back to where the fork server cannot start.

This module imports little itself (no pandas, pydantic or the estimate stage): whatever it
imports, every child has paid for before its work starts.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from softpipe.errors import SlamError

#: Imported by the fork server before it forks its first child (see :func:`context`).
PRELOAD = [
    "__main__",  # multiprocessing's own default: the children then do not import the main script again
    "softpipe.stages.workers",
    "softpipe.slam.orbslam3",
    "softpipe.slam.rotation",
    "softpipe.sources.video",
    "pyorbslam3",  # an optional extra: the server skips a module it cannot import
]


def context() -> Any:
    """The multiprocessing context the estimate stage's children come from.

    "forkserver" where the platform has it (Linux, macOS), with :data:`PRELOAD` imported by the
    server; "spawn" elsewhere. Either way a child shares no state with the parent process.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():  # Windows has spawn only
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)  # no effect once the server runs (it already has them)
    return ctx


#: The parent's main script, for the fork server to import once (see :func:`_import_parent_main`).
MAIN_ENV = "SOFTPIPE_FORKSERVER_MAIN"


@contextlib.contextmanager
def _main_for_fork_server(ctx: Any) -> Iterator[None]:
    """While a child starts from ``ctx``: the parent's main script named in :data:`MAIN_ENV`.

    A fork server started in the meantime inherits it and imports the script once (its
    ``'__main__'`` preload); a running server has it already and ignores it.
    """
    path = None
    if ctx.get_start_method() == "forkserver":
        from multiprocessing import spawn

        path = spawn.get_preparation_data("softpipe").get("init_main_from_path")
    if not path:  # run as a module (-m) or interactively: children do not import it again
        yield
        return
    before = os.environ.get(MAIN_ENV)
    os.environ[MAIN_ENV] = path
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(MAIN_ENV, None)
        else:
            os.environ[MAIN_ENV] = before


def _import_parent_main() -> None:
    """In the fork server, as it preloads this module: import the parent's main script once.

    Every child of a fork server whose ``__main__`` has no file runs the parent's main script
    again (multiprocessing's ``_fixup_main_from_path``) before its work starts: 0.07 s a child for
    the ``softpipe`` command (its CLI module), 0.3-0.45 s on a 2-core machine for a script that
    imports the estimate stage (benchmarks/study.py, bench_estimate.py); a SLAM child and an
    odometry child per camera. Preloading ``'__main__'``, which is meant to do it once in the
    server, is dead code before CPython's fix for gh-126631 / gh-137996 (the server is never told
    the path): this does what that preload does, on any version, and nothing where the server has
    imported the script already.
    """
    path = os.environ.get(MAIN_ENV)
    main = sys.modules.get("__main__")
    if not path or "multiprocessing.forkserver" not in sys.modules or getattr(main, "__file__", None):
        return
    from multiprocessing import process, spawn

    # The script's own folder first on the path, as `python script.py` has it, so that the script's
    # imports of its neighbours (benchmarks/study.py imports machine_info) resolve: the server was
    # started with `python -c`, and CPython before gh-126631's fix ignores the parent's sys.path.
    folder = os.path.dirname(os.path.realpath(path))
    if folder not in sys.path:
        sys.path.insert(0, folder)
    current = process.current_process()
    current._inheriting = True  # type: ignore[attr-defined]  # as forkserver.main sets it
    try:
        spawn.import_main_path(path)
    except Exception as err:  # the children then import it themselves, as without this
        print(f"softpipe: the fork server could not import {path}: {err}", file=sys.stderr)
    finally:
        del current._inheriting  # type: ignore[attr-defined]


def counter() -> Any:
    """A shared int64 (``.value``) to hand a child at its start: the SLAM heartbeat's frame count."""
    return multiprocessing.Value("q", 0, lock=False)


def start_child(target: Callable[[Any, tuple[Any, ...]], None], args: tuple[Any, ...]) -> tuple[Any, Any]:
    """Start ``target(conn, args)`` in a child process; returns (the process, the receiving end).

    From :func:`context`; where the fork server cannot be started (it needs a Unix socket in the
    temporary folder), from a spawned interpreter instead.
    """
    contexts = [context()]
    if contexts[0].get_start_method() != "spawn":
        contexts.append(multiprocessing.get_context("spawn"))
    failed: list[str] = []
    for ctx in contexts:
        receive, send = ctx.Pipe(duplex=False)
        child = ctx.Process(target=target, args=(send, args), daemon=True)
        try:
            with _main_for_fork_server(ctx):
                child.start()
        except OSError as err:
            receive.close()
            send.close()
            failed.append(f"{ctx.get_start_method()}: {err}")
            continue
        send.close()
        return child, receive
    raise SlamError(f"could not start a child process ({'; '.join(failed)})")


def frames(video: Path, size: tuple[int, int] | None = None) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """The video's frames, gray, at ``size`` (None: as decoded)."""
    from softpipe.sources.video import iter_frames

    yield from iter_frames(video, gray=True, scale=size)


def track(
    backend: str,
    video: str,
    intrinsics: Any,
    backend_params: dict[str, Any],
    size: tuple[int, int] | None = None,
    beats: Any = None,
) -> Any:
    """One camera's SLAM run: the backend's CameraTrack.

    ``beats``: a shared counter (``multiprocessing.Value``) the run adds 1 to for each frame tracked
    (softpipe.slam.base.heartbeat), for the parent to see that it still moves; None: not counted.
    """
    from softpipe.slam import get_backend
    from softpipe.slam.base import set_heartbeat

    def beat() -> None:
        beats.value += 1

    set_heartbeat(beat if beats is not None else None)
    try:
        return get_backend(backend).run(frames(Path(video), size), intrinsics, backend_params)
    finally:
        set_heartbeat(None)


def send_result(conn: Any, work: Callable[[], Any]) -> None:
    """In a child process: run ``work()`` and send ``("ok", result)`` or ``("error", exception)``."""
    try:
        result: tuple[str, Any] = ("ok", work())
    except BaseException as err:  # sent to the parent, which raises it there
        result = ("error", err)
    try:
        conn.send(result)
    except Exception as err:  # an exception that does not pickle: send its text
        conn.send(("error", SlamError(f"{type(result[1]).__name__}: {result[1]} ({err})")))
    finally:
        conn.close()


def slam_child(conn: Any, args: tuple[Any, ...]) -> None:
    """Body of a SLAM child process: :func:`track`, then the track or the error sent back.

    The child's standard output goes to its standard error: ORB-SLAM3's threads print (``*Loop
    detected``, from loop closing) also after the backend has put back the stdout it redirects
    while tracking, and the parent's stdout may be a JSON document (benchmarks/study.py).
    """
    with contextlib.suppress(OSError):
        sys.stdout.flush()
        os.dup2(2, 1)
    send_result(conn, lambda: track(*args))


def odometry(
    video: Path,
    size: tuple[int, int] | None,
    intr: Any,
    n: int,
    t0: int,
    bridge: dict[str, Any],
) -> tuple[NDArray[np.float64], dict[str, Any], list[Any]]:
    """Rotation-only odometry over the trajectory: (N, 3, 3) ``R_{C_k C_{k-1}}`` (NaN up to t0),
    an info dict, and each measured pair's inlier bearings (N, None elsewhere; for
    :func:`softpipe.slam.rotation.refine_on_baselines`).

    ``bridge``: ``max_corners``, ``min_inliers`` and ``pair_model`` of
    :func:`softpipe.slam.rotation.relative_rotations` (the estimate stage's ``bridge_*`` params).
    """
    from softpipe.slam.rotation import fill_short_gaps, relative_rotations

    images = (img for _, img in itertools.islice(frames(video, size), t0, None))
    rel = relative_rotations(
        images,
        intr.K,
        intr.dist,
        intr.model,
        max_corners=bridge["max_corners"],
        min_inliers=bridge["min_inliers"],
        pair_model=bridge["pair_model"],
        keep_bearings=True,
    )
    if len(rel.R) != n - t0:
        raise SlamError(f"{video}: decoded {len(rel.R) + t0} frames for rotation odometry, the index has {n}")
    relative = np.full((n, 3, 3), np.nan)
    filled_R, filled = fill_short_gaps(rel.R)
    relative[t0 + 1 :] = filled_R[1:]
    assert rel.bearings is not None  # keep_bearings
    bearings: list[Any] = [None] * (t0 + 1) + rel.bearings[1:]
    measured = rel.measured[1:]
    info = {
        "pairs": len(measured),
        "pairs_measured": int(measured.sum()),
        "pairs_filled": int(filled[1:].sum()),
        "pairs_measured_from_prediction": int(rel.predicted[1:].sum()) if rel.predicted is not None else 0,
        "pairs_essential": int(rel.essential[1:].sum()) if rel.essential is not None else 0,
        "median_inliers": float(np.median(rel.inliers[1:][measured])) if measured.any() else 0.0,
        "median_residual_rad": float(np.nanmedian(rel.residual_rad[1:])) if measured.any() else None,
    }
    return relative, info, bearings


def odometry_child(conn: Any, args: tuple[Any, ...]) -> None:
    """Body of the alongside odometry's child process: :func:`odometry` at the lowest priority."""
    with contextlib.suppress(OSError):
        os.nice(19)  # only the CPU time SLAM leaves idle

    def work() -> tuple[NDArray[np.float64], dict[str, Any], list[Any]]:
        t0 = time.perf_counter()
        relative, info, bearings = odometry(*args)
        info["alongside"] = True
        info["odometry_s"] = round(time.perf_counter() - t0, 3)
        return relative, info, bearings

    send_result(conn, work)


_import_parent_main()
