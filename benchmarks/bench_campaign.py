#!/usr/bin/env python
"""Campaign speed-up on Dask: the same matrix on a LocalCluster of 1 and of 2 workers.

The matrix (8 MIL runs of the IPOPT NMPC, horizon 10: UDDS and US06 x V_max 24, 50 x lambda 1, 10,
whole cycles; a few seconds each) runs twice into fresh folders, once per cluster size; the
speed-up is wall(1 worker) / wall(2 workers), cluster start-up included (what a user
waits for).  Target on a 2-core host: >= 1.8x.  Printed with the machine's load and
written to JSON, never asserted (other processes on a shared machine take cores).

    .venv/bin/python benchmarks/bench_campaign.py [--json runs/bench_campaign.json] [--quick] [--repeat N]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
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
                result["trials"].append({"workers": workers, "wall_s": wall, "runs_cpu_s": cpu,
                                         "cpu_share_per_run": cpu / run_wall, "load_before": load})
                print(f"{workers} worker(s): {len(camp.runs)} runs in {wall:6.2f} s; runs' CPU {cpu:5.1f} s, "
                      f"CPU/wall per run {cpu / run_wall:.2f} (load average before: "
                      f"{', '.join(f'{x:.2f}' for x in load)})")
    for workers in (1, 2):
        result["wall_s"][str(workers)] = min(t["wall_s"] for t in result["trials"] if t["workers"] == workers)
    result["speedup_2_over_1"] = result["wall_s"]["1"] / result["wall_s"]["2"]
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
