"""Load a benchmarks/ script as a module for its tests (the scripts import their siblings, e.g.
study.py imports machine_info, so benchmarks/ is on sys.path while one loads)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def load_bench(script: str) -> ModuleType:
    """``load_bench("study")``: benchmarks/study.py as the module ``softpipe_bench_study``."""
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location(f"softpipe_bench_{script}", BENCH / f"{script}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up by name
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))
