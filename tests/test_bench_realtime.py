"""benchmarks/bench_realtime.py and README.md's ``realtime`` block: the block is what the committed
JSON renders, and the floor counts the wake-ups later than the period as cyclictest reports them
(timings are never asserted)."""
from __future__ import annotations

import copy

import pytest
from _bench import bench_module

render = bench_module("render")
bench = bench_module("bench_realtime")
REALTIME = render.load_json(render.REALTIME_RESULTS)
EXPERIMENT = render.load_json(render.EXPERIMENT_RESULTS)


def test_committed_realtime_block_is_what_the_committed_json_renders():
    assert REALTIME is not None and not REALTIME["quick"] and REALTIME["cases"] and REALTIME["floor"]
    text = render.MAIN_README.read_text()
    assert render.rendered_realtime(text, REALTIME, EXPERIMENT) == text, "run .venv/bin/python benchmarks/render.py"


def test_realtime_block_reacts_to_the_json():
    changed = copy.deepcopy(REALTIME)
    changed["cases"][0]["plant_overruns"] += 7
    text = render.MAIN_README.read_text()
    assert render.rendered_realtime(text, changed, EXPERIMENT) != render.rendered_realtime(text, REALTIME, EXPERIMENT)


def _cyclictest_output(hist: dict[int, int], overflows: int) -> str:
    """What ``cyclictest -q -h N`` prints: one 'latency_us count' line per bin, then its summary."""
    lines = ["# /dev/cpu_dma_latency set to 0us", "# Histogram"]
    lines += [f"{us:06d} {n:06d}" for us, n in sorted(hist.items())]
    total = sum(hist.values()) + overflows
    lines += [f"# Total: {total:09d}", "# Min Latencies: 00006", "# Avg Latencies: 00016",
              f"# Max Latencies: {max(hist) + 1 if not overflows else 25000:05d}",
              f"# Histogram Overflows: {overflows:05d}", "# Histogram Overflow at cycle number:", "# Thread 0: 3 9"]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("period_s, expected", [(0.001, 2 + 1 + 2), (0.002, 1 + 2), (0.0005, 4 + 2 + 1 + 2)])
def test_floor_counts_the_wakeups_later_than_the_period(period_s, expected):
    hist = {6: 100, 15: 50, 700: 4, 1000: 2, 2229: 1}        # bins: latency in µs -> wake-ups
    got = bench.parse_cyclictest(_cyclictest_output(hist, overflows=2), period_s)
    assert got["later_than_period"] == expected
    assert got["wakeups"] == sum(hist.values()) + 2 and got["max_us"] == 25000
