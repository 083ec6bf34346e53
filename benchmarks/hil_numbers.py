#!/usr/bin/env python
"""The README's HIL figures, measured: one in-process HIL run plus its MIL twin, as JSON.

    .venv/bin/python benchmarks/hil_numbers.py --json benchmarks/hil_results.json
    .venv/bin/python benchmarks/render.py          # puts them into README.md

Runs ``python -m btms_hil.hil SCENARIO --in-process`` (both nodes as threads on
python-can's ``virtual`` bus, so it needs no vcan) into a temporary folder and keeps the
numbers of the report's ``hil.json``: the ECU's turnaround and CAN round trip, plant
overruns, fallbacks, and the MIL-vs-HIL differences, with the host and its load average
(the machine is shared: timings are printed, never asserted).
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
KEEP_HIL = ("turnaround_p50_ms", "turnaround_p99_ms", "turnaround_max_ms", "round_trip_p50_ms",
            "round_trip_p99_ms", "round_trip_max_ms", "plant_overruns", "plant_steps", "ecu_overruns",
            "fallback_samples", "lateness_p99_ms", "peak_temp_c", "closed_loop_cost")
KEEP_MIL = ("peak_temp_c", "closed_loop_cost")


def measure(scenario: str, out: Path) -> dict:
    from btms_hil.scenario import load_scenario

    scn = load_scenario(scenario)
    load_start = [round(x, 2) for x in os.getloadavg()]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "btms_hil.hil", scenario, "--in-process", "--quiet", "--out", str(out)],
                   cwd=ROOT, check=True)
    wall = time.perf_counter() - t0
    rep = json.loads((out / "hil.json").read_text())
    return dict(schema=1, command=f"benchmarks/hil_numbers.py --scenario {scenario}", scenario=scn.name,
                cycle=scn.cycle, controller=dict(scn.controller),
                realtime_factor=scn.rig.realtime_factor, plant_step_s=scn.plant.step_s, bus=rep["run"]["bus"],
                mode=rep["run"]["mode"], wall_s=wall, load_start=load_start,
                load_end=[round(x, 2) for x in os.getloadavg()],
                host=dict(machine=platform.machine(), cpus=os.cpu_count(), python=platform.python_version()),
                hil={k: rep["hil"][k] for k in KEEP_HIL}, mil={k: rep["mil"][k] for k in KEEP_MIL},
                comparison=rep["comparison"], bus_log_ok=rep["bus_log_ok"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="udds_nmpc", help="packaged scenario name or YAML (default udds_nmpc)")
    ap.add_argument("--json", type=Path, default=None, help="write the numbers to this file")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="btms-hil-numbers-") as tmp:
        data = measure(args.scenario, Path(tmp))
    h, c = data["hil"], data["comparison"]
    print(f"# {data['scenario']}: {data['realtime_factor']:g}x real time, plant step {data['plant_step_s']:g} s, "
          f"{data['bus']}; load average {data['load_start']} -> {data['load_end']} ({data['host']['cpus']} cpus)")
    print(f"ECU turnaround p50 / p99 / max {h['turnaround_p50_ms']:.3f} / {h['turnaround_p99_ms']:.3f} / "
          f"{h['turnaround_max_ms']:.3f} ms; CAN round trip p99 {h['round_trip_p99_ms']:.3f} ms; "
          f"plant overruns {h['plant_overruns']} of {h['plant_steps']}; fallbacks {h['fallback_samples']}")
    print(f"MIL vs HIL: max |dT| {c['max_abs_temp_diff_k']:.2e} K (RMS {c['rms_temp_diff_k']:.2e} K), "
          f"mean |dV| {c['mean_abs_fan_diff_mps']:.2e} m/s over {c['samples']} samples")
    if args.json:
        args.json.write_text(json.dumps(data, indent=1, sort_keys=True, allow_nan=False, default=str) + "\n")
        print(f"# written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
