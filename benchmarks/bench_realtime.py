#!/usr/bin/env python
"""Does the plant keep real time? Issue 21's cases side by side in one run, against the machine's own floor.

    .venv/bin/python benchmarks/bench_realtime.py --json benchmarks/realtime_results.json   # ~20 min
    .venv/bin/python benchmarks/bench_realtime.py --quick                                     # ~1 min
    .venv/bin/python benchmarks/render.py        # README.md's ``realtime`` block from the JSON

Each case is the udp_multicast rig of ``btms hil --netns`` (plant and ECU as two OS processes,
pinned to a CPU each, the rule-based thermostat so that the solver stays out of it;
``benchmarks/bench_netns.py``'s ``rig``), once alone and once with ``--burners`` CPU-bound
processes (``yes > /dev/null``) beside it:

* UDDS with the 1 ms plant step at 1× (a HIL plant's usual 1 kHz), for ``--window`` seconds;
* the whole UDDS with the 10 ms plant step at 10× (1 ms of wall time per step as well).

**The floor.** Before the rig cases, ``cyclictest`` (rt-tests, C: the Linux real-time community's
measurement of wake-up latency) runs on the plant's CPU with the same period (1 ms), priority and
span, alone and with the burners.  A wake-up later than one period is a step that software on
this machine cannot finish in time, whatever it does, so the floor says which target a run can
reach here: on a virtual machine the hypervisor takes the vCPU away now and then.  Without
``cyclictest`` (``apt-get install rt-tests``) the floor is recorded as not measured.

The Calgary-Vancouver route at 100× and the VM's US06 at 1× are the thesis's HIL experiment
(``benchmarks/hil_experiment.py``, ``benchmarks/hil_experiment.json``); the README's block shows
their plant figures in the same table.  Timings are printed with the machine's load; nothing is
asserted.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bench_netns  # noqa: E402  (benchmarks/ is not a package)

PLANT_CPU = bench_netns.plant_cpu()      # where btms hil --pin-cpus puts the plant
#: id -> (plant step [s], real-time factor)
CASES = {"udds_1ms_1x": (0.001, 1.0), "udds_10ms_10x": (0.01, 10.0)}
HIST_US = 20000        # cyclictest's histogram reaches 20 ms; later wake-ups count as overflows


def cyclictest(duration_s: float, period_s: float, priority: int, burners: int) -> dict:
    """The machine's wake-up latency on the plant's CPU: cyclictest's max and the number of
    wake-ups later than one period (each would be an overrun of a loop with that period)."""
    exe = shutil.which("cyclictest")
    base = {"tool": "cyclictest", "period_s": period_s, "duration_s": duration_s, "priority": priority,
            "cpu": PLANT_CPU, "burners": burners}
    if exe is None:
        return dict(base, measured=False, why="cyclictest is not installed (apt-get install rt-tests)")
    cmd = [exe, "-m", "-q", "-t", "1", "-a", str(PLANT_CPU), "-i", str(round(period_s * 1e6)),
           "-D", f"{max(1, round(duration_s))}", "-h", str(HIST_US), *(["-p", str(priority)] if priority else [])]
    burn = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(burners)]
    load, ticks0 = bench_netns._load(), bench_netns.cpu_jiffies()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 60)
    finally:
        for b in burn:
            b.kill()
            b.wait()
    if out.returncode != 0:
        return dict(base, measured=False, why=f"cyclictest exit {out.returncode}: {out.stderr.strip()[:200]}")
    counts = parse_cyclictest(out.stdout, period_s)
    steal = bench_netns.steal_share(ticks0, bench_netns.cpu_jiffies(), f"cpu{PLANT_CPU}")
    return dict(base, measured=True, command=" ".join(cmd[1:]), load=load, load_end=bench_netns._load(),
                steal_share=steal, **counts)


def parse_cyclictest(text: str, period_s: float) -> dict:
    """cyclictest -q -h N's output (histogram lines 'latency_us count', '# Max Latencies: ...'):
    its summary and the wake-ups later than one period (histogram bins from the period on plus
    the overflows beyond the histogram)."""
    hist, summary = {}, {}
    for line in text.splitlines():
        if m := re.fullmatch(r"(\d+) (\d+)", line.strip()):
            hist[int(m[1])] = int(m[2])
        elif m := re.fullmatch(r"# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows): (\d+)",
                               line.strip()):
            summary[m[1]] = int(m[2])
    late = sum(n for us, n in hist.items() if us >= period_s * 1e6) + summary.get("Histogram Overflows", 0)
    return dict(wakeups=summary.get("Total"), min_us=summary.get("Min Latencies"),
                avg_us=summary.get("Avg Latencies"), max_us=summary.get("Max Latencies"), later_than_period=late)


def case(case_id: str, span_s: float, rt_priority: int, burners: int, tmp: Path) -> dict:
    """One rig run of ``span_s`` seconds of UDDS (0: the whole cycle)."""
    step_s, factor = CASES[case_id]
    out = tmp / f"{case_id}-{burners}"
    out.mkdir()
    r = bench_netns.rig(span_s, out, True, step_s=step_s, factor=factor, rt_priority=rt_priority, burners=burners)
    keep = ("plant_steps", "plant_overruns", "plant_overrun_episodes", "lateness_p99_ms", "lateness_max_ms",
            "achieved_factor", "plant_finished", "safe_fan_steps", "samples", "samples_without_measurements",
            "bus_log_ok", "bus_log_problems", "round_trip_p50_s", "round_trip_p99_s", "cpu_stall_share", "steal_share",
            "load", "load_end", "plant_time_s", "wall_s", "cmd_rejects", "meas_rejects")
    return dict(id=case_id, plant_step_s=step_s, realtime_factor=factor, window_s=span_s, rt_priority=rt_priority,
                burners=burners, **{k: r[k] for k in keep})


def measure(quick: bool, window_s: float, rt_priority: int, burners: int) -> dict:
    data = {"schema": 1, "quick": quick, "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "host": bench_netns.host(), "load_start": bench_netns._load(), "floor": [], "cases": []}
    floor_s = 5.0 if quick else max(60.0, window_s / 2)
    for b in (0, burners):
        data["floor"].append(cyclictest(floor_s, 0.001, rt_priority, b))
        print(_floor_line(data["floor"][-1]), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        # quick: the 10x case on the window alone; full: 1x on the window, 10x on the whole cycle
        plan = [("udds_10ms_10x", window_s)] if quick else [("udds_1ms_1x", window_s), ("udds_10ms_10x", 0.0)]
        for case_id, span_s in plan:
            for b in ((0,) if quick else (0, burners)):
                c = case(case_id, span_s, rt_priority, b, Path(tmp))
                data["cases"].append(c)
                print(_case_line(c), flush=True)
    data["load_end"] = bench_netns._load()
    return data


def _floor_line(f: dict) -> str:
    if not f["measured"]:
        return f"floor: not measured ({f['why']})"
    return (f"floor: cyclictest {f['duration_s']:g} s, {f['period_s'] * 1e3:g} ms period, CPU {f['cpu']}, "
            f"SCHED_FIFO {f['priority'] or 'off'}, burners {f['burners']}, load {f['load'][0]:.2f}: max "
            f"{f['max_us']} µs, {f['later_than_period']} of {f['wakeups']} wake-ups later than the period, steal "
            f"{_pct(f.get('steal_share'))}")


def _case_line(c: dict) -> str:
    share = 100 * c["plant_overruns"] / max(c["plant_steps"], 1)
    return (f"{c['id']}: {c['plant_time_s']:.0f} s of UDDS, SCHED_FIFO {c['rt_priority'] or 'off'}, burners "
            f"{c['burners']}, load {c['load'][0]:.2f} -> {c['load_end'][0]:.2f}: plant overruns {c['plant_overruns']} "
            f"of {c['plant_steps']} ({share:.3f} %) in {c['plant_overrun_episodes']} episodes, lateness p99 "
            f"{c['lateness_p99_ms']:.2f} ms max "
            f"{c['lateness_max_ms']:.2f} ms, {c['achieved_factor']:.2f}x achieved, bus log ok {c['bus_log_ok']}, "
            f"ECU samples without measurements {c['samples_without_measurements']}, steal "
            f"{_pct(c.get('steal_share'))} of the plant's CPU")


def _pct(share) -> str:
    return "-" if share is None else f"{100 * share:.1f} %"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 5 s floor and 20 s of UDDS at 10x alone (CI smoke run)")
    ap.add_argument("--json", type=Path, help="write the numbers here (benchmarks/realtime_results.json: README)")
    ap.add_argument("--window", type=float, default=300.0, metavar="S",
                    help="seconds of UDDS for the 1 ms step at 1x (default 300; 1370 = the whole cycle, 23 min)")
    ap.add_argument("--rt-priority", type=int, default=20 if os.geteuid() == 0 else 0, metavar="N",
                    help="SCHED_FIFO priority of the plant (the ECU at N-1) and of cyclictest; 0 = normal "
                         "scheduling (default 20 as root, else 0)")
    ap.add_argument("--burners", type=int, default=2, metavar="N", help="CPU burners of the loaded runs (default 2)")
    args = ap.parse_args(argv)
    if args.quick:
        args.window = min(args.window, 20.0)
    rc = bench_netns.run_inside_netns(Path(__file__), argv, args.rt_priority)
    if rc is not None:
        return rc
    data = measure(args.quick, args.window, args.rt_priority, args.burners)
    data["command"] = " ".join(["benchmarks/bench_realtime.py", *(sys.argv[1:] if argv is None else argv)])
    bench_netns.write_results(args.json, data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
