"""Run every benchmarks/bench_*.py in turn; each prints one JSON document on stdout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    status = 0
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"# {script.name}", file=sys.stderr, flush=True)
        res = subprocess.run([sys.executable, str(script)], check=False)
        status = status or res.returncode
    return status


if __name__ == "__main__":
    raise SystemExit(main())
