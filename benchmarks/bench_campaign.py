#!/usr/bin/env python
"""Campaign speed-up on Dask: the same matrix on a LocalCluster of 1 and of 2 workers.

The matrix (8 MIL runs of the IPOPT NMPC, horizon 10: UDDS and US06 x V_max 24, 50 x lambda 1, 10,
whole cycles; a few seconds each) runs twice into fresh folders, once per cluster size; the
speed-up is wall(1 worker) / wall(2 workers), cluster start-up included (what a user
waits for).  Target on a 2-core host: >= 1.8x.  Printed with the machine's load and
written to JSON, never asserted (other processes on a shared machine take cores).

    .venv/bin/python benchmarks/bench_campaign.py [--json runs/bench_campaign.json] [--quick] [--repeat N]
    .venv/bin/python benchmarks/bench_campaign.py --json benchmarks/campaign_results.json   # the committed record
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from btms_hil.campaign import RESULTS, load_campaign, read_results, run_campaign  # noqa: E402

CAMPAIGN = """\
name: bench
base: udds_nmpc
set: {{duration_s: {duration}}}
matrix: {{cycle: [udds, us06], controller.v_max_mps: [24, 50], controller.lam: [1, 10]}}
"""


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def cluster_start_s(workers: int) -> float:
    """Wall time to start a LocalCluster of ``workers`` processes and a client on it, and close them."""
    from btms_hil.campaign import _client

    t0 = time.perf_counter()
    client, cluster = _client(None, workers)
    client.wait_for_workers(workers)
    client.close()
    cluster.close()
    return time.perf_counter() - t0


def import_s() -> float:
    """What a fresh worker pays before its first run: importing the MIL stack (median of 3)."""
    code = ("import time; t = time.perf_counter(); import btms_hil.mil, btms_hil.campaign, ecu_ctrl.nmpc, casadi; "
            "print(time.perf_counter() - t)")
    ts = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                               cwd=ROOT).stdout) for _ in range(3)]
    return sorted(ts)[1]


def where(rows: list[dict], wall: float, workers: int) -> dict:
    """Where a trial's wall time went: the busiest worker's runs (the critical path), the even
    share of all runs' wall time (perfect balance), and the rest (cluster start-up, scheduling,
    result hand-back)."""
    busy: dict = {}
    for r in rows:
        busy[r["worker_pid"]] = busy.get(r["worker_pid"], 0.0) + r["run_wall_s"]
    return {"workers_used": len(busy), "busiest_worker_s": max(busy.values()),
            "balanced_s": sum(busy.values()) / workers, "outside_runs_s": wall - max(busy.values())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="runs/bench_campaign.json", help="where the numbers are written")
    ap.add_argument("--quick", action="store_true", help="300 s of each cycle instead of the whole cycle")
    ap.add_argument("--repeat", type=int, default=2, help="trials per cluster size; the fastest counts")
    args = ap.parse_args(argv)
    result = {"host": platform.node(), "cpus": os.cpu_count(), "runs": 8,
              "duration_s": 300 if args.quick else 0, "repeat": args.repeat, "wall_s": {}, "trials": []}
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        tmp = Path(tmp)
        (tmp / "c.yaml").write_text(CAMPAIGN.format(duration=result["duration_s"]))
        camp = load_campaign(tmp / "c.yaml")
        for rep in range(args.repeat):          # interleaved, so a load change hits both sizes
            for workers in (1, 2):
                load = os.getloadavg()
                out = tmp / f"out{workers}_{rep}"
                t0 = time.perf_counter()
                stats = run_campaign(camp, out, workers=workers, progress=False)
                wall = time.perf_counter() - t0
                if stats["ran"] != len(camp.runs):
                    raise RuntimeError(f"{stats['ran']} of {len(camp.runs)} runs ran")
                rows = read_results(out / RESULTS)
                cpu, run_wall = sum(r["run_cpu_s"] for r in rows), sum(r["run_wall_s"] for r in rows)
                # a run's CPU time over its wall time: 1.0 = it had a core to itself
                w = where(rows, wall, workers)
                result["trials"].append({"workers": workers, "wall_s": wall, "runs_cpu_s": cpu,
                                         "runs_wall_s": run_wall, "cpu_share_per_run": cpu / run_wall,
                                         "load_before": load, **w})
                print(f"{workers} worker(s): {len(camp.runs)} runs in {wall:6.2f} s; runs' CPU {cpu:5.1f} s, "
                      f"CPU/wall per run {cpu / run_wall:.2f}; busiest worker {w['busiest_worker_s']:.1f} s of runs "
                      f"(even share {w['balanced_s']:.1f} s), outside the runs {w['outside_runs_s']:.1f} s "
                      f"(load average before: {', '.join(f'{x:.2f}' for x in load)})")
    result["cluster_start_s"] = {str(n): cluster_start_s(n) for n in (1, 2)}
    result["import_s"] = import_s()
    print(f"LocalCluster start + close: 1 worker {result['cluster_start_s']['1']:.2f} s, 2 workers "
          f"{result['cluster_start_s']['2']:.2f} s; a fresh process imports the MIL stack in "
          f"{result['import_s']:.2f} s")
    for workers in (1, 2):
        result["wall_s"][str(workers)] = min(t["wall_s"] for t in result["trials"] if t["workers"] == workers)
    result["speedup_2_over_1"] = result["wall_s"]["1"] / result["wall_s"]["2"]
    best = {n: min((t for t in result["trials"] if t["workers"] == n), key=lambda t: t["wall_s"]) for n in (1, 2)}
    # the runs alone (the busiest worker's run time): what is left of the speed-up without the
    # fixed costs outside the runs (cluster start-up, scheduling); and the bound those fixed costs
    # put on the whole speed-up even if each run kept a core to itself
    result["speedup_runs_only"] = best[1]["busiest_worker_s"] / best[2]["busiest_worker_s"]
    result["speedup_bound_fixed_costs"] = best[1]["wall_s"] / (best[1]["busiest_worker_s"] / 2
                                                                + best[2]["outside_runs_s"])
    print(f"runs alone (busiest worker): {result['speedup_runs_only']:.2f}x with CPU/wall per run "
          f"{best[1]['cpu_share_per_run']:.2f} (1 worker) vs {best[2]['cpu_share_per_run']:.2f} (2 workers); "
          f"fixed costs outside the runs ({best[1]['outside_runs_s']:.1f} s / {best[2]['outside_runs_s']:.1f} s) "
          f"alone cap the speed-up at {result['speedup_bound_fixed_costs']:.2f}x for this matrix")
    result["load_after"] = os.getloadavg()
    result["cpu_pressure"] = _read("/proc/pressure/cpu").splitlines()[:1]
    result["sched_autogroup"] = _read("/proc/sys/kernel/sched_autogroup_enabled").strip()
    print(f"speed-up of 2 workers over 1: {result['speedup_2_over_1']:.2f}x (target >= 1.8x on 2 idle cores; "
          f"load average now {', '.join(f'{x:.2f}' for x in result['load_after'])}, other processes "
          f"on the machine lower it)")
    if result["sched_autogroup"] == "1":
        # the kernel shares the CPU between sessions, not processes: while another session is
        # busy, all workers of this one together get about that session's share
        print(f"note: sched_autogroup is on; CPU pressure {result['cpu_pressure']}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
