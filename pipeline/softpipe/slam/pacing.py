"""How fast frames are fed to a SLAM system that maps in threads of its own.

ORB-SLAM3's monocular tracker inserts a keyframe only while its local-mapping thread is idle
(``Tracking::NeedNewKeyFrame``). Fed faster than local mapping keeps up, the map stops growing and
the track is lost once the view leaves it; fed at a fixed rate slow enough for the busiest stretch,
the tracker waits through the frames between keyframes too, where local mapping has nothing to do.

:class:`MapperPacer` feeds each frame as soon as the threads the SLAM system started are idle.
pyorbslam3 exposes no call for local mapping's state, so it is read from the operating system:
the threads are the ones that appear in ``/proc/self/task`` while the system is constructed, and
each one's CPU clock (``clock_gettime`` on the thread's CPU-time clock, nanoseconds) and scheduler
state tell whether it has been working. Written here because no library reads another library's
threads: psutil's per-thread times have the kernel's clock-tick resolution (10 ms), longer than a
whole frame's tracking. Linux only; elsewhere :func:`make_pacer` falls back to a fixed rate.

:class:`RatePacer` is the fixed rate (wall clock, as ORB-SLAM3's own example programs pace frames),
:class:`NoPacer` feeds as fast as the tracker returns.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar

T = TypeVar("T")

_TASKS = Path("/proc/self/task")
#: ORB-SLAM3's local mapping polls its keyframe queue every 3 ms and loop closing every 5 ms
#: (``usleep(3000)``, ``usleep(5000)`` in their Run loops); a keyframe queued by the tracker is
#: picked up within 3 ms. Idle means: no watched thread ran for longer than this window.
IDLE_WINDOW_S = 0.0035
#: CPU time the watched threads may use in a window and still count as idle (their polling).
IDLE_CPU_NS = 200_000
#: How often the threads are sampled while waiting.
POLL_S = 0.0005


def thread_ids() -> set[int]:
    """Kernel ids of this process's threads (empty where ``/proc/self/task`` does not exist)."""
    try:
        return {int(name) for name in os.listdir(_TASKS)}
    except OSError:
        return set()


def thread_cpu_clock(tid: int) -> int:
    """The clock id of the CPU-time clock of thread ``tid`` of this process.

    Linux encodes a thread's CPU clock as ``(~tid << 3) | CPUCLOCK_PERTHREAD_MASK |
    CPUCLOCK_SCHED`` (include/linux/posix-timers.h); ``time.pthread_getcpuclockid`` gives the same
    clock, but only for threads Python knows by their pthread handle.
    """
    return ((~tid) << 3) | 4 | 2


class ThreadWatch:
    """CPU time and scheduler state of a set of this process's threads (by kernel id)."""

    def __init__(self, tids: set[int] | list[int]) -> None:
        self.tids = sorted(tids)
        self._clocks = [thread_cpu_clock(t) for t in self.tids]

    @classmethod
    def started_by(cls, start: Callable[[], T]) -> tuple[T, ThreadWatch]:
        """Call ``start`` and watch the threads that appeared meanwhile."""
        before = thread_ids()
        result = start()
        return result, cls(thread_ids() - before)

    def cpu_ns(self) -> int:
        """CPU time the watched threads have used, ns (a thread that has ended counts 0 from then)."""
        total = 0
        for clock in self._clocks:
            try:
                total += time.clock_gettime_ns(clock)
            except OSError:  # the thread has ended: it uses no more CPU
                continue
        return total

    def alive(self) -> list[int]:
        """The watched threads that have not ended (a thread's entry in /proc goes when it ends)."""
        now = thread_ids()
        return [t for t in self.tids if t in now]

    def wait_ended(self, timeout_s: float, poll_s: float = POLL_S) -> bool:
        """Wait up to ``timeout_s`` for every watched thread to end; True when they all have."""
        deadline = time.monotonic() + timeout_s
        while self.alive():
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return True

    def running(self) -> bool:
        """True when a watched thread is running or waiting for a CPU (state R)."""
        for tid in self.tids:
            try:
                stat = (_TASKS / str(tid) / "stat").read_bytes()
            except OSError:
                continue
            # "pid (comm) S ...": the state follows the last ')' (comm may hold any character)
            at = stat.rindex(b")") + 2
            if stat[at : at + 1] == b"R":
                return True
        return False


class Pacer(Protocol):
    """Called around each frame fed to the SLAM system."""

    mode: str

    def before(self) -> None:
        """Wait, if need be, before the next frame is fed."""

    def after(self, points: int | None = None) -> None:
        """The frame has been tracked (with ``points`` map points, where the tracker says)."""

    def info(self) -> dict[str, Any]:
        """What the pacing did (for estimate.json)."""


class NoPacer:
    """Feeds every frame as soon as the tracker has returned."""

    mode = "none"

    def before(self) -> None:
        return None

    def after(self, points: int | None = None) -> None:
        return None

    def info(self) -> dict[str, Any]:
        return {"mode": self.mode}


class RatePacer:
    """At most ``fps`` frames a second, on the wall clock from the first frame."""

    mode = "rate"

    def __init__(self, fps: float, note: str = "") -> None:
        self.fps = float(fps)
        self.note = note
        self._t0: float | None = None
        self._n = 0
        self._waited = 0.0

    def before(self) -> None:
        now = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        wait = self._t0 + self._n / self.fps - now
        if wait > 0:
            time.sleep(wait)
            self._waited += wait
        self._n += 1

    def after(self, points: int | None = None) -> None:
        return None

    def info(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mode": self.mode, "fps": self.fps, "wait_s": self._waited}
        if self.note:
            out["note"] = self.note
        return out


class MapperPacer:
    """Feeds a frame once the watched threads are idle, or ``max_interval_s`` after the last one.

    Idle: the threads used at most ``cpu_ns`` of CPU over the last ``window_s``, counted from when
    the last frame was tracked (so that a keyframe it queued has been picked up) and started again
    whenever they worked, and none of them is running or runnable at its end (a thread waiting for
    a CPU uses none but is not idle). With ``max_interval_s`` = 1 / fps the frames come no slower
    than :class:`RatePacer` would feed them, and sooner wherever the threads have nothing to do.

    With ``overlap`` r > 0 a frame is also fed at once while the threads work, when the last frame
    tracked at least r times the map points of the frame that set them working (the keyframe
    they are mapping): ORB-SLAM3's monocular tracker asks for a keyframe only once it tracks fewer
    than 0.9 of its reference keyframe's points (``Tracking::NeedNewKeyFrame``), so such a frame
    would not have been made a keyframe even by idle threads, and waiting for them gains nothing.
    At most ``overlap_frames`` frames in a row are fed so; then, or once the points fall below r
    of the keyframe's, the pacer waits as without overlap. 0: every frame waits (as before).
    ``overlap_fall`` (a fraction, or None: not checked): nor does a frame go at once when the last
    frame tracked more than this fraction fewer points than the frame before it: where the view
    leaves the map (a fast bend) the points fall every frame, and the next frame is likely to be
    one the tracker wants as a keyframe.
    """

    mode = "mapper"

    def __init__(
        self,
        watch: ThreadWatch,
        max_interval_s: float,
        window_s: float = IDLE_WINDOW_S,
        cpu_ns: int = IDLE_CPU_NS,
        poll_s: float = POLL_S,
        overlap: float = 0.0,
        overlap_frames: int = 3,
        overlap_fall: float | None = None,
    ) -> None:
        self.watch = watch
        self.overlap = float(overlap)
        self.overlap_frames = int(overlap_frames)
        self.overlap_fall = overlap_fall
        self.max_interval_s = float(max_interval_s)
        self.window_s = float(window_s)
        self.cpu_ns = int(cpu_ns)
        self.poll_s = float(poll_s)
        self._ref: tuple[float, int] | None = None
        self._fed: float | None = None
        self._cpu0 = watch.cpu_ns()
        self._waited = 0.0
        self._on_interval = 0
        self._busy = 0
        self._frames = 0
        self._points: int | None = None  # map points the last frame tracked
        self._points_before: int | None = None  # ... and the frame before it
        self._fed_idle = True  # the last frame was fed to idle threads
        self._kf_points: int | None = None  # points of the frame whose keyframe the threads map
        self._run = 0  # frames fed in a row while the threads worked
        self._overlapped = 0

    def after(self, points: int | None = None) -> None:
        self._ref = (time.perf_counter(), self.watch.cpu_ns())
        self._points_before, self._points = self._points, points

    def _may_overlap(self) -> bool:
        """Whether the next frame may go at once now that the threads work (see the class)."""
        if self.overlap <= 0.0 or self._points is None or self._run >= self.overlap_frames:
            return False
        if self._fed_idle:  # the last frame went to idle threads, which then began: its keyframe
            self._kf_points = self._points
        if (
            self.overlap_fall is not None
            and self._points_before is not None
            and self._points < (1.0 - self.overlap_fall) * self._points_before
        ):
            return False
        return self._kf_points is not None and self._points >= self.overlap * self._kf_points

    def before(self) -> None:
        self._frames += 1
        t_start = time.perf_counter()
        if self._ref is None or self._fed is None:  # the first frame: nothing queued yet
            self._fed = t_start
            return
        t_ref, cpu_ref = self._ref
        busy = idle = overlapped = False
        while True:
            now, cpu = time.perf_counter(), self.watch.cpu_ns()
            if cpu - cpu_ref > self.cpu_ns:
                t_ref, cpu_ref = now, cpu  # they worked: a fresh window from here
                busy = True
                if self._may_overlap():
                    overlapped = True
                    break
            elif now - t_ref >= self.window_s and not self.watch.running():
                idle = True
                break
            if now - self._fed >= self.max_interval_s:
                self._on_interval += 1
                break
            time.sleep(self.poll_s)
        self._busy += busy and not overlapped
        self._overlapped += overlapped
        self._fed_idle = idle
        self._run = 0 if idle else self._run + 1
        self._fed = time.perf_counter()
        self._waited += self._fed - t_start

    def info(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "threads": len(self.watch.tids),
            "max_interval_s": self.max_interval_s,
            "frames": self._frames,
            "wait_s": self._waited,
            "busy_frames": self._busy,  # frames that waited while the threads worked
            "interval_frames": self._on_interval,  # ... and were fed at max_interval_s, still busy
            "overlap": self.overlap,
            "overlap_fall": self.overlap_fall,
            "overlap_frames": self._overlapped,  # fed at once while the threads worked (overlap > 0)
            "threads_cpu_s": (self.watch.cpu_ns() - self._cpu0) / 1e9,
        }


#: Longest wait for idle threads when no frame rate bounds it (pace "mapper" with fps 0).
MAX_IDLE_WAIT_S = 1.0


PACE_MODES = ("mapper", "rate", "none")


def make_pacer(
    mode: str, fps: float, watch: ThreadWatch | None, overlap: float = 0.0, overlap_fall: float | None = None
) -> Pacer:
    """The pacer for ``mode`` ("mapper", "rate" or "none"); "rate" with ``fps`` 0 is "none".

    "mapper" feeds no slower than ``fps`` (with 0: waits for idle threads up to
    :data:`MAX_IDLE_WAIT_S` a frame). It needs the threads the SLAM system started (``watch``, see
    :meth:`ThreadWatch.started_by`) and their CPU clocks; without them it paces at ``fps`` and says
    why in its info.
    """
    if mode not in PACE_MODES:
        raise ValueError(f"pace: found {mode!r}; expected one of {', '.join(PACE_MODES)}")
    if mode == "mapper":
        why = ""
        if watch is None or not watch.tids:
            why = "no threads of the SLAM system found in /proc/self/task"
        else:
            try:
                time.clock_gettime_ns(thread_cpu_clock(watch.tids[0]))
            except OSError as err:
                why = f"the threads' CPU clocks cannot be read ({err})"
        if not why:
            assert watch is not None
            return MapperPacer(
                watch, 1.0 / fps if fps > 0 else MAX_IDLE_WAIT_S, overlap=overlap, overlap_fall=overlap_fall
            )
        if fps > 0:
            return RatePacer(fps, note=f"pace mapper not available: {why}; paced at {fps:g} frames/s")
        return NoPacer()
    if mode == "rate" and fps > 0:
        return RatePacer(fps)
    return NoPacer()
