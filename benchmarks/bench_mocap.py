"""Throughput of the Motive CSV reader on a generated 5-rigid-body export, against its parse floor.

Writes a Motive 1.23 CSV (5 rigid bodies, quaternions, millimetres, 2 % occlusion) with
:func:`softpipe.sources.motive.write_motive_csv` into a temporary folder and reads it back
``--repeat`` times, interleaving three readers so that all see the same machine load:

- ``reader``: :func:`read_motive_csv`, the whole job (header, parse, checks, SI tracks);
- ``floor``: a bare ``pyarrow.csv.read_csv`` of the numeric block with the reader's column types and
  parse options, nothing else: what no reader built on pyarrow can beat on this machine;
- ``compare`` (with ``--compare FILE``): ``read_motive_csv`` of another copy of the module, e.g. an
  older revision (``git show REV:pipeline/softpipe/sources/motive.py > old.py``).

Prints one JSON object: rows, bytes, best, first and median wall time (the reader's first read is
the process's first), the reads of ``--fresh`` new interpreters (one read each: what ``softpipe
ingest`` pays), CPU time over all threads (less
sensitive than wall time to other load on the machine), rows/s and rows per CPU-second for each,
the reader's share of the floor, the 1,000,000 rows/s target, and the load averages before and
after. Usage: ``python benchmarks/bench_mocap.py [--rows N] [--repeat K] [--compare FILE]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
from scipy.spatial.transform import Rotation

from softpipe.sources.mocap import BodyTrack, MocapData
from softpipe.sources.motive import NULL_CELLS, read_motive_csv, write_motive_csv

TARGET_ROWS_PER_S = 1_000_000


def make_bodies(rows: int, n_bodies: int = 5, rate_hz: float = 240.0, seed: int = 0) -> dict[str, BodyTrack]:
    """Smooth random-walk poses (metres) with 2 % of samples occluded, on a shared frame grid."""
    rng = np.random.default_rng(seed)
    t_ns = np.rint(np.arange(rows) * (1e9 / rate_hz)).astype(np.int64)
    bodies = {}
    for b in range(n_bodies):
        pos = np.cumsum(rng.normal(0.0, 1e-4, (rows, 3)), axis=0) + rng.uniform(-1.0, 1.0, 3)
        rotvec = np.cumsum(rng.normal(0.0, 1e-3, (rows, 3)), axis=0)
        q = Rotation.from_rotvec(rotvec).as_quat()[:, [3, 0, 1, 2]]
        pose = np.concatenate([pos, q], axis=1)
        valid = rng.random(rows) > 0.02
        err = np.abs(rng.normal(2e-4, 5e-5, rows))
        bodies[f"body{b + 1}"] = BodyTrack(f"body{b + 1}", t_ns, pose, valid, mean_marker_error_m=err)
    return bodies


def bare_parse(path: Path) -> Callable[[], pa.Table]:
    """A call that parses the numeric block of ``path`` with pyarrow alone (Frame int64, rest float64)."""
    offset = 0
    with path.open("rb") as fh:
        for line in fh:
            if line.startswith(b"Frame,"):
                width = line.count(b",") + 1
                offset += len(line)
                break
            offset += len(line)
        else:
            raise RuntimeError(f"{path}: no 'Frame,' column header row")
    names = [f"c{j}" for j in range(width)]
    types = {name: pa.float64() for name in names}
    types["c0"] = pa.int64()
    read_opts = pacsv.ReadOptions(column_names=names)
    parse_opts = pacsv.ParseOptions(quote_char=False, double_quote=False)
    conv_opts = pacsv.ConvertOptions(column_types=types, null_values=NULL_CELLS)

    def parse() -> pa.Table:
        with pa.memory_map(str(path)) as source:
            source.seek(offset)
            return pacsv.read_csv(
                source, read_options=read_opts, parse_options=parse_opts, convert_options=conv_opts
            )

    return parse


def load_reader(module_file: Path) -> Callable[[Path], MocapData]:
    """``read_motive_csv`` of another copy of the module (it imports softpipe as installed)."""
    spec = importlib.util.spec_from_file_location("motive_compare", module_file)
    if spec is None or spec.loader is None:
        raise RuntimeError(f"{module_file}: cannot be loaded as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    reader: Callable[[Path], MocapData] = module.read_motive_csv
    return reader


#: Run in a fresh interpreter: one read of argv[1] by read_motive_csv (of argv[2] when given), its seconds.
_FRESH_READ = """
import sys, time
from pathlib import Path
if len(sys.argv) > 2:
    sys.path.insert(0, {bench_dir!r})
    from bench_mocap import load_reader
    read = load_reader(Path(sys.argv[2]))
else:
    from softpipe.sources.motive import read_motive_csv as read
t0 = time.perf_counter()
read(Path(sys.argv[1]))
print(time.perf_counter() - t0)
"""


def fresh_reads(path: Path, count: int, module_file: Path | None = None) -> list[float]:
    """Seconds of one read in each of ``count`` fresh interpreters: what ``softpipe ingest`` pays."""
    code = _FRESH_READ.format(bench_dir=str(Path(__file__).resolve().parent))
    extra = [] if module_file is None else [str(module_file)]
    times = []
    for _ in range(count):
        out = subprocess.run(
            [sys.executable, "-c", code, str(path), *extra], check=True, capture_output=True, text=True
        )
        times.append(round(float(out.stdout.strip().splitlines()[-1]), 4))
    return times


def summary(rows: int, size: int, wall: list[float], cpu: list[float]) -> dict[str, float]:
    best = min(wall)
    return {
        "best_s": round(best, 4),
        "first_s": round(wall[0], 4),
        "median_s": round(statistics.median(wall), 4),
        "rows_per_s": round(rows / best),
        "mb_per_s": round(size / best / 1e6, 1),
        "cpu_s": round(min(cpu), 4),
        "rows_per_cpu_s": round(rows / min(cpu)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", type=int, default=400_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--compare", type=Path, default=None, help="another motive.py to time alongside")
    ap.add_argument("--fresh", type=int, default=3, help="reads in fresh interpreters (one each)")
    args = ap.parse_args(argv)
    load_before = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench_5_bodies.csv"
        t0 = time.perf_counter()
        write_motive_csv(path, make_bodies(args.rows), rate_hz=240.0, length_unit="mm")
        write_s = time.perf_counter() - t0
        with path.open("rb") as fh:  # written back before the reads: no writeback beside them
            os.fsync(fh.fileno())
        size = path.stat().st_size
        runs: dict[str, Callable[[], object]] = {
            "reader": lambda: read_motive_csv(path),
            "floor": bare_parse(path),
        }
        if args.compare is not None:
            other = load_reader(args.compare)
            runs["compare"] = lambda: other(path)
        wall: dict[str, list[float]] = {k: [] for k in runs}
        cpu: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(args.repeat):
            for key, run in runs.items():
                t0, c0 = time.perf_counter(), time.process_time()
                result = run()
                wall[key].append(time.perf_counter() - t0)
                cpu[key].append(time.process_time() - c0)
                del result
        fresh = {"reader": fresh_reads(path, args.fresh)}
        if args.compare is not None:
            fresh["compare"] = fresh_reads(path, args.fresh, args.compare)
        data = read_motive_csv(path)
        if len(data.bodies) != 5 or len(data.bodies["body1"]) != args.rows:
            raise RuntimeError(f"read back {len(data.bodies)} bodies / {len(data.bodies['body1'])} rows")
    stats = {key: summary(args.rows, size, wall[key], cpu[key]) for key in runs}
    for key, times in fresh.items():
        stats[key]["fresh_s"] = times
        stats[key]["fresh_median_s"] = round(statistics.median(times), 4) if times else None
    reader = stats["reader"]
    out: dict[str, object] = {
        "benchmark": "read_motive_csv",
        "rows": args.rows,
        "rigid_bodies": 5,
        "bytes": size,
        "write_s": round(write_s, 3),
        # Flat keys of the reader, as earlier versions of this benchmark printed them.
        "read_best_s": reader["best_s"],
        "read_median_s": reader["median_s"],
        "rows_per_s": reader["rows_per_s"],
        "mb_per_s": reader["mb_per_s"],
        "read_cpu_s": reader["cpu_s"],
        "rows_per_cpu_s": reader["rows_per_cpu_s"],
        **stats,
        # Share of the bare-parse floor the reader reaches (1.0: no cost beyond pyarrow's parse).
        "reader_vs_floor_wall": round(stats["floor"]["best_s"] / reader["best_s"], 3),
        "reader_vs_floor_cpu": round(stats["floor"]["cpu_s"] / reader["cpu_s"], 3),
        "target_rows_per_s": TARGET_ROWS_PER_S,
        "meets_target": reader["rows_per_s"] >= TARGET_ROWS_PER_S,
        "cpu_count": os.cpu_count(),
        "load_avg_before": load_before,
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    if "compare" in stats:
        out["compare_file"] = str(args.compare)
        out["speedup_wall"] = round(stats["compare"]["best_s"] / reader["best_s"], 2)
        out["speedup_cpu"] = round(stats["compare"]["cpu_s"] / reader["cpu_s"], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
