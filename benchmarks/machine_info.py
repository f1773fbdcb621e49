"""What a benchmark ran on, recorded in its JSON so that figures from different days compare.

The same code gave 27-29 frames/s one day and 40 the next on "the same" 2-core virtual machine:
its host shares the physical CPU, and how much it takes (steal time) or how fast its cores are
is not visible from the figures alone. Each benchmark therefore records

- ``describe()``: CPU model, logical CPUs, load average;
- ``CpuShare``: the share of CPU time over a stretch of work that the host took (``steal``) and
  that processes were waiting for I/O, from the kernel's counters (``/proc/stat``, Linux only;
  ``None`` elsewhere);
- ``yardstick_ms()``: a fixed single-threaded job (OpenCV ORB on a fixed 640x480 image, the
  feature extraction that dominates ORB-SLAM3's tracker), milliseconds per call: the same figure
  on two machines means the same speed for the work softpipe does.

Used by bench_estimate.py, bench_slam.py and study.py.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: Fields of a ``cpu`` line of /proc/stat, in order (proc(5)); guest time is already in user.
STAT_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def parse_cpu_ticks(text: str) -> dict[str, int]:
    """The aggregate ``cpu`` line of a /proc/stat text -> ticks per field of :data:`STAT_FIELDS`.

    Older kernels give fewer fields; the missing ones count 0."""
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "cpu":
            try:
                values = [int(v) for v in parts[1 : 1 + len(STAT_FIELDS)]]
            except ValueError as err:
                raise ValueError(
                    f"/proc/stat: the cpu line {line!r} has a field that is not an integer"
                ) from err
            if len(values) < 4:
                raise ValueError(f"/proc/stat: the cpu line {line!r} has {len(values)} fields; expected >= 4")
            return dict(zip(STAT_FIELDS, values + [0] * (len(STAT_FIELDS) - len(values)), strict=True))
    raise ValueError("/proc/stat: no aggregate 'cpu' line")


def shares(before: dict[str, int], after: dict[str, int]) -> dict[str, float]:
    """Per cent of all CPU ticks between two readings that went to each of busy (user, nice,
    system, irq, softirq), idle, iowait and steal."""
    d = {k: after[k] - before[k] for k in STAT_FIELDS}
    total = sum(d.values())
    if total <= 0:
        return {k: 0.0 for k in ("busy", "idle", "iowait", "steal")}
    busy = d["user"] + d["nice"] + d["system"] + d["irq"] + d["softirq"]
    return {
        "busy": round(100.0 * busy / total, 1),
        "idle": round(100.0 * d["idle"] / total, 1),
        "iowait": round(100.0 * d["iowait"] / total, 1),
        "steal": round(100.0 * d["steal"] / total, 1),
    }


def _read_ticks(stat: Path) -> dict[str, int] | None:
    try:
        return parse_cpu_ticks(stat.read_text(encoding="ascii"))
    except OSError:
        return None  # not Linux: the shares are not known, and the JSON says null


@dataclass
class CpuShare:
    """``with CpuShare() as cs: ...`` then ``cs.result``: :func:`shares` over the block (``None``
    where /proc/stat cannot be read)."""

    stat: Path = Path("/proc/stat")
    result: dict[str, float] | None = field(default=None, init=False)
    _before: dict[str, int] | None = field(default=None, init=False, repr=False)

    def __enter__(self) -> CpuShare:
        self._before = _read_ticks(self.stat)
        return self

    def __exit__(self, *exc: object) -> None:
        after = _read_ticks(self.stat)
        if self._before is not None and after is not None:
            self.result = shares(self._before, after)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass  # not Linux: platform's answer below
    return platform.processor() or platform.machine()


def yardstick_ms(repeats: int = 30) -> float:
    """Median milliseconds of one single-threaded OpenCV ORB extraction (1000 features, 8 levels)
    on a fixed 640x480 image (seeded noise, blurred, so that it has corners at every scale)."""
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    orb = cv2.ORB_create(nfeatures=1000, scaleFactor=1.2, nlevels=8, fastThreshold=20)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        orb.detectAndCompute(img, None)  # first call allocates
        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            orb.detectAndCompute(img, None)
            times.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    return round(1000.0 * statistics.median(times), 2)


def describe(yardstick: bool = True) -> dict[str, Any]:
    """The machine block of a benchmark's JSON."""
    out: dict[str, Any] = {
        "cpu_model": _cpu_model(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }
    if yardstick:
        with CpuShare() as cs:
            out["yardstick_orb_ms"] = yardstick_ms()
        out["yardstick_cpu_percent"] = cs.result
    return out
