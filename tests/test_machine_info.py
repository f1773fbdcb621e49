"""benchmarks/machine_info.py: the CPU shares read from /proc/stat and the machine block."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests._bench import load_bench

mi = load_bench("machine_info")

STAT = "cpu  {0} 10 20 {1} 5 0 5 {2} 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\nintr 123\n"


def test_the_aggregate_cpu_line_is_read_field_by_field() -> None:
    ticks = mi.parse_cpu_ticks(STAT.format(100, 800, 60))
    assert ticks == {"user": 100, "nice": 10, "system": 20, "idle": 800, "iowait": 5, "irq": 0,
                     "softirq": 5, "steal": 60}  # fmt: skip
    # A kernel with only the first four fields: the rest count 0.
    assert mi.parse_cpu_ticks("cpu 1 2 3 4\n")["steal"] == 0
    with pytest.raises(ValueError, match="no aggregate 'cpu' line"):
        mi.parse_cpu_ticks("cpu0 1 2 3 4\n")
    with pytest.raises(ValueError, match="not an integer"):
        mi.parse_cpu_ticks("cpu 1 x 3 4\n")
    with pytest.raises(ValueError, match="expected >= 4"):
        mi.parse_cpu_ticks("cpu 1 2\n")


def test_shares_are_the_per_cent_of_the_ticks_between_two_readings() -> None:
    before = mi.parse_cpu_ticks(STAT.format(100, 800, 60))
    # 400 ticks later: 150 user, 200 idle, 50 steal (nice, system, iowait, softirq unchanged).
    after = mi.parse_cpu_ticks(STAT.format(250, 1000, 110))
    assert mi.shares(before, after) == {"busy": 37.5, "idle": 50.0, "iowait": 0.0, "steal": 12.5}
    assert mi.shares(before, before) == {"busy": 0.0, "idle": 0.0, "iowait": 0.0, "steal": 0.0}


def test_cpu_share_reads_the_counters_around_a_block(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    stat.write_text(STAT.format(100, 800, 60), encoding="ascii")
    with mi.CpuShare(stat) as cs:
        stat.write_text(STAT.format(250, 1000, 110), encoding="ascii")
    assert cs.result == {"busy": 37.5, "idle": 50.0, "iowait": 0.0, "steal": 12.5}
    with mi.CpuShare(tmp_path / "missing") as gone:  # not Linux: unknown, not zero
        pass
    assert gone.result is None


def test_the_machine_block_names_the_cpu_and_times_the_yardstick() -> None:
    block = mi.describe(yardstick=False)
    assert block["cpus"] >= 1 and block["cpu_model"] and "yardstick_orb_ms" not in block
    ms = mi.yardstick_ms(repeats=3)
    assert 0.0 < ms < 5000.0
