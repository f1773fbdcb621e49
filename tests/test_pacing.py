"""softpipe.slam.pacing: the threads' CPU clocks, idle detection and the fixed rate."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from softpipe.slam.pacing import (
    MapperPacer,
    NoPacer,
    RatePacer,
    ThreadWatch,
    make_pacer,
    thread_cpu_clock,
    thread_ids,
)

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and Linux CPU clocks")


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


class _Worker:
    """A thread that, on each ``go()``, works (spins) for ``busy_s`` of CPU, then sleeps again."""

    def __init__(self, busy_s: float) -> None:
        self.busy_s = busy_s
        self.go_event = threading.Event()
        self.stop = False
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        # Sleeps until woken, using no CPU while idle as ORB-SLAM3's local mapping does between
        # keyframes (its 3 ms usleep loop costs microseconds). A Python thread polling every 3 ms
        # instead takes the GIL on each wake-up and, on a loaded machine, can spend more than the
        # pacer's idle allowance in one window, which made idle threads look busy.
        while True:
            self.go_event.wait()
            self.go_event.clear()
            if self.stop:
                return
            _spin(self.busy_s)
            self.done.set()

    def go(self) -> None:
        self.done.clear()
        self.go_event.set()

    def end(self) -> None:
        self.stop = True
        self.go_event.set()


@contextlib.contextmanager
def _watched(busy_s: float) -> Iterator[tuple[_Worker, ThreadWatch]]:
    """A :class:`_Worker` started under a :class:`ThreadWatch`, stopped afterwards."""
    worker = _Worker(busy_s)
    _, watch = ThreadWatch.started_by(worker.thread.start)
    try:
        yield worker, watch
    finally:
        worker.end()
        worker.thread.join()


def _fed_after_work(pacer: MapperPacer, worker: _Worker) -> float:
    """Feed a first frame, set the worker going (a "keyframe"), time the wait for the next frame."""
    pacer.before()  # the first frame is fed at once
    pacer.after()
    worker.go()
    t0 = time.perf_counter()
    pacer.before()
    return time.perf_counter() - t0


@linux
def test_the_cpu_clock_of_a_thread_by_its_kernel_id_is_the_one_pthread_gives() -> None:
    box: dict[str, int] = {}
    ready, finish = threading.Event(), threading.Event()

    def work() -> None:
        box["tid"] = threading.get_native_id()
        _spin(0.05)
        ready.set()
        finish.wait()

    t = threading.Thread(target=work)
    t.start()
    ready.wait()
    ours = time.clock_gettime_ns(thread_cpu_clock(box["tid"]))
    theirs = time.clock_gettime_ns(time.pthread_getcpuclockid(t.ident))  # type: ignore[arg-type]
    alive = thread_ids()
    finish.set()
    t.join()
    assert ours >= 0.05e9
    assert abs(ours - theirs) < 5e6  # read one after the other: the same clock
    assert box["tid"] in alive  # a kernel id of this process


@linux
def test_started_by_watches_the_threads_started_meanwhile() -> None:
    with _watched(0.01) as (worker, watch):
        assert watch.tids == [worker.thread.native_id]
        before = watch.cpu_ns()
        worker.go()
        assert worker.done.wait(2.0)
        assert watch.cpu_ns() - before >= 0.01e9


@linux
def test_wait_ended_returns_once_the_watched_threads_have_ended_and_not_before() -> None:
    finish = threading.Event()

    def work() -> None:
        finish.wait()
        _spin(0.05)  # still working a while after it was asked to end, as ORB-SLAM3's mapper

    t = threading.Thread(target=work)
    _, watch = ThreadWatch.started_by(t.start)
    try:
        assert watch.alive() == watch.tids == [t.native_id]
        t0 = time.perf_counter()
        assert not watch.wait_ended(0.05)  # asked nothing: it does not end
        assert time.perf_counter() - t0 >= 0.05
        finish.set()
        assert watch.wait_ended(5.0)
        assert not t.is_alive() and watch.alive() == []
    finally:
        finish.set()
        t.join()


@linux
def test_the_mapper_pacer_waits_while_the_threads_work_and_not_after() -> None:
    with _watched(0.15) as (worker, watch):  # a "keyframe": 150 ms of work, picked up within 3 ms
        pacer = MapperPacer(watch, max_interval_s=2.0)
        waited = _fed_after_work(pacer, worker)
        assert worker.done.is_set()  # fed only once the work was done
        assert 0.14 <= waited < 1.0
        pacer.after()
        t0 = time.perf_counter()
        pacer.before()  # nothing to do: fed after one idle window
        assert time.perf_counter() - t0 < 0.05
        info = pacer.info()
        # The second frame waited on the work; the third may see the last of it (the worker sets
        # its event and goes back to sleep after the frame is tracked), but not wait on it.
        assert info["frames"] == 3 and 1 <= info["busy_frames"] <= 2 and info["interval_frames"] == 0
        assert info["threads_cpu_s"] >= 0.14


@linux
def test_the_mapper_pacer_feeds_no_later_than_its_interval() -> None:
    with _watched(1.0) as (worker, watch):
        pacer = MapperPacer(watch, max_interval_s=0.1)
        waited = _fed_after_work(pacer, worker)
        assert not worker.done.is_set()  # still working, fed on the interval
        assert 0.08 <= waited < 0.5
        assert pacer.info()["interval_frames"] == 1


def _timed_before(pacer: MapperPacer) -> float:
    t0 = time.perf_counter()
    pacer.before()
    return time.perf_counter() - t0


@linux
def test_with_overlap_frames_go_at_once_while_the_points_hold_then_wait() -> None:
    with _watched(0.4) as (worker, watch):  # a keyframe that takes 400 ms to map
        pacer = MapperPacer(watch, max_interval_s=2.0, overlap=0.9, overlap_frames=3)
        pacer.before()  # frame 0: fed at once
        pacer.after(200)  # ... tracked 200 points and queued a keyframe
        worker.go()
        assert _timed_before(pacer) < 0.2  # 200 >= 0.9 * 200: fed while the worker maps
        pacer.after(185)
        assert _timed_before(pacer) < 0.2  # 185 >= 180 (0.9 of the keyframe's 200)
        pacer.after(170)  # below 180: this frame would ask for a keyframe; wait for the worker
        waited = _timed_before(pacer)
        assert worker.done.is_set() and waited > 0.1
        info = pacer.info()
        assert info["overlap_frames"] == 2 and info["busy_frames"] == 1 and info["interval_frames"] == 0


@linux
def test_overlap_feeds_at_most_overlap_frames_in_a_row() -> None:
    with _watched(0.6) as (worker, watch):
        pacer = MapperPacer(watch, max_interval_s=2.0, overlap=0.9, overlap_frames=2)
        pacer.before()
        pacer.after(200)
        worker.go()
        for _ in range(2):
            assert _timed_before(pacer) < 0.25
            pacer.after(200)  # as many points as the keyframe: no keyframe wanted
        assert _timed_before(pacer) > 0.1  # the third in a row waits all the same
        assert worker.done.is_set()
        assert pacer.info()["overlap_frames"] == 2


@linux
def test_overlap_waits_after_a_frame_whose_points_fell_from_the_one_before() -> None:
    with _watched(0.4) as (worker, watch):
        pacer = MapperPacer(watch, max_interval_s=2.0, overlap=0.9, overlap_frames=3, overlap_fall=0.03)
        pacer.before()
        pacer.after(200)
        pacer.before()  # the threads idle: fed after one idle window
        pacer.after(196)  # 2 % fewer than the frame before, and the keyframe's frame
        worker.go()
        assert _timed_before(pacer) < 0.2  # a fall within 3 %: fed while the worker maps
        pacer.after(188)  # 4 % fewer than the frame before, still >= 0.9 of the keyframe's 196
        assert _timed_before(pacer) > 0.1  # the points fall: this frame waits
        assert worker.done.is_set() and pacer.info()["overlap_frames"] == 1


@linux
def test_without_overlap_or_points_every_frame_waits_for_the_threads() -> None:
    for overlap, points in [(0.0, 200), (0.9, None)]:
        with _watched(0.2) as (worker, watch):
            pacer = MapperPacer(watch, max_interval_s=2.0, overlap=overlap)
            pacer.before()
            pacer.after(points)
            worker.go()
            assert _timed_before(pacer) > 0.1
            assert worker.done.is_set() and pacer.info()["overlap_frames"] == 0


def test_the_rate_pacer_keeps_the_rate() -> None:
    pacer = RatePacer(50.0)
    t0 = time.perf_counter()
    for _ in range(6):
        pacer.before()
        pacer.after()
    assert time.perf_counter() - t0 >= 5 / 50.0 - 1e-3  # frame k no earlier than k / 50 s
    assert pacer.info()["mode"] == "rate"


def test_make_pacer_modes_and_fallback() -> None:
    assert isinstance(make_pacer("none", 20.0, None), NoPacer)
    assert isinstance(make_pacer("rate", 0.0, None), NoPacer)
    assert isinstance(make_pacer("rate", 20.0, None), RatePacer)
    fallback = make_pacer("mapper", 20.0, ThreadWatch([]))
    assert isinstance(fallback, RatePacer)
    assert "no threads of the SLAM system" in fallback.info()["note"]
    assert isinstance(make_pacer("mapper", 0.0, None), NoPacer)
    with pytest.raises(ValueError, match="pace: found 'fast'; expected one of mapper, rate, none"):
        make_pacer("fast", 20.0, None)
