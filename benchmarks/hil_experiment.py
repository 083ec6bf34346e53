#!/usr/bin/env python
"""The thesis's HIL experiment (section 5.2.2, Figs. 5.21-5.23), measured: HIL against MIL, as JSON.

    .venv/bin/python benchmarks/hil_experiment.py --json benchmarks/hil_experiment.json
    .venv/bin/python benchmarks/hil_experiment.py --only vm_us06 --json benchmarks/hil_experiment.json
    .venv/bin/python benchmarks/render.py          # the README's table from the JSON

The three packaged ``hil_*_adaptive_cgmres`` scenarios (adaptive cost eqs. 4.27-4.28, the
C/GMRES real-time solver) as HIL runs, each against its MIL twin (the same scenario through
the same ECU application without a bus):

* ``vm_*``: plant and ECU as two OS processes on a real SocketCAN ``vcan0`` inside the
  throw-away qemu VM (``launch_scripts/vcan-vm``, TCG, 1 vCPU: python is ~20x slower there),
  at 1x real time - US06 whole and a UDDS window.  The VM records (``--no-report``); MIL and
  the report run here afterwards (``--report-only``), as ``make demo`` does.
* ``host_*``: the whole cycles on this host at speed, two OS processes on python-can's
  ``udp_multicast`` in a private network namespace (``btms hil --netns``; this kernel has no
  CAN), at the real-time factor given per run.

Every run keeps its folder under ``runs/hil_experiment/`` (inside the project: the VM shares
only that folder read-write).  With ``--only``, the named runs replace theirs in an existing
JSON and the others stay.  The machine is shared: the host's load average before and after
each run and the number of qemu processes running beside it are recorded with the timings;
timings are never asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(Path(__file__).resolve().parent) not in sys.path:      # bench_netns (benchmarks/ is not a package)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_netns import cpu_jiffies, steal_share  # noqa: E402

RUNS = ROOT / "runs" / "hil_experiment"
VM = ROOT / "launch_scripts" / "vcan-vm"
RUN_HIL = ROOT / "launch_scripts" / "run-hil"
#: the thesis, section 5.2.2 (and the abstract and chapter 6 say the same)
THESIS_TURNAROUND = dict(min_ms=0.01, max_ms=1.0,
                         where="section 5.2.2 HIL Results, the paragraph that introduces Figs. 5.21-5.23 (the "
                               "abstract and chapter 6 repeat it; the thesis's text here has no page numbers)",
                         quote="The observed turnaround time, varying between 10μs to 1ms, verifies the "
                               "performance of the predictive controller.")
#: id -> (packaged scenario, where, real-time factor, duration_s (0 = whole), plant step (None = scenario's))
RUNS_PLAN = {
    "vm_us06": ("hil_us06_adaptive_cgmres", "vm", 1.0, 0.0, None),
    "vm_udds_window": ("hil_udds_adaptive_cgmres", "vm", 1.0, 360.0, None),
    "host_udds": ("hil_udds_adaptive_cgmres", "host", 10.0, 0.0, None),
    "host_us06": ("hil_us06_adaptive_cgmres", "host", 10.0, 0.0, None),
    "host_calgary_vancouver": ("hil_calgary_vancouver_adaptive_cgmres", "host", 100.0, 0.0, 0.1),
    "host_calgary_vancouver_50x": ("hil_calgary_vancouver_adaptive_cgmres", "host", 50.0, 0.0, 0.1),
}
KEEP_HIL = ("peak_temp_c", "fan_effort_m2ps", "time_above_limit_s", "closed_loop_cost", "turnaround_mean_ms",
            "turnaround_p50_ms", "turnaround_p99_ms", "turnaround_max_ms", "round_trip_p50_ms", "round_trip_p99_ms",
            "round_trip_max_ms", "lateness_p99_ms", "plant_overruns", "plant_steps", "ecu_overruns",
            "fallback_samples", "meas_invalid_steps", "safe_fan_steps", "samples")
KEEP_MIL = ("peak_temp_c", "fan_effort_m2ps", "time_above_limit_s", "closed_loop_cost", "turnaround_mean_ms",
            "turnaround_p50_ms", "turnaround_p99_ms", "turnaround_max_ms", "samples")
VM_RETRIES = 3          # a guest that failed before the command ran (exit 125) is booted again


class RunFailed(RuntimeError):
    """One experiment did not produce a report (the others still run)."""


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _qemu_count() -> int:
    """qemu processes on this machine right now (another VM run shares the cores)."""
    r = subprocess.run(["pgrep", "-c", "-x", "qemu-system-x86"], capture_output=True, text=True)
    try:
        return int(r.stdout.strip() or 0)
    except ValueError:
        return 0


def experiment_scenario(run_id: str):
    """The packaged scenario of a run with the run's real-time factor, span and plant step."""
    from btms_hil.scenario import load_scenario

    name, _where, rtf, duration_s, step_s = RUNS_PLAN[run_id]
    scn = load_scenario(name)
    rig = dict(scn.mapping()["rig"], realtime_factor=rtf)
    plant = dict(scn.mapping()["plant"], **({"step_s": step_s} if step_s else {}))
    return scn.replace(name=f"{name}_{run_id}", rig=rig, plant=plant, duration_s=duration_s)


def scenario_file(run_id: str) -> tuple[Path, object]:
    """The run's scenario as a YAML file inside the project (the VM reads it)."""
    import yaml

    name = RUNS_PLAN[run_id][0]
    scn = experiment_scenario(run_id)
    RUNS.mkdir(parents=True, exist_ok=True)
    path = RUNS / f"{run_id}.yaml"
    path.write_text(f"# written by benchmarks/hil_experiment.py from the packaged {name}\n"
                    + yaml.safe_dump(scn.mapping(), sort_keys=False))
    return path, scn


def _run(cmd: list[str]) -> int:
    print("+ " + " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], cwd=ROOT)


def _rt(rt_priority: int) -> list[str]:
    return ["--rt-priority", str(rt_priority)] if rt_priority else []


def record_in_vm(yaml_path: Path, out: Path, timeout_s: int, rt_priority: int = 0) -> dict:
    """Plant + ECU on the guest's vcan0; retried when the guest fails before the command runs."""
    _prebuild_fast_nmpc()
    for attempt in range(1, VM_RETRIES + 1):
        rc = _run([VM, "--timeout", str(timeout_s), "--", RUN_HIL, yaml_path, "--out", out, "--force",
                   "--no-report", "--quiet", *_rt(rt_priority)])
        if rc == 0:
            return {"vm_attempts": attempt}
        if rc != 125:
            raise RunFailed(f"the VM run of {yaml_path.name} failed (exit {rc}); see above")
        print(f"hil_experiment: the guest failed before the command ran (attempt {attempt}); retrying in 30 s",
              flush=True)
        time.sleep(30)
    raise RunFailed(f"the VM did not start the run of {yaml_path.name} in {VM_RETRIES} attempts")


def _prebuild_fast_nmpc() -> None:
    """The C kernel is compiled on the host (the guest sees the host's cache read-only)."""
    from ecu_ctrl._fastnmpc import build

    build()


def turnaround_extremes_ms(out: Path) -> dict:
    """Smallest turnaround and its 1st percentile from the ECU's own record (the thesis gives a
    range), over the samples the controller solved (a measurement timeout skips the solver)."""
    from btms_hil.hil import read_csv

    e = read_csv(out / "ecu.csv")
    ta = e["turnaround_s"][(e["meas_valid"] == 1) & np.isfinite(e["turnaround_s"])]
    return {"turnaround_min_ms": float(ta.min() * 1e3), "turnaround_p1_ms": float(np.percentile(ta, 1) * 1e3),
            "turnaround_samples": int(ta.size),
            "turnaround_above_1ms": int(np.sum(ta > 1e-3))}


def plant_lag_s(out: Path, rtf: float) -> dict:
    """How far the plant fell behind its schedule (wall time of a row minus its plant time / rtf,
    from the first row): a plant that overruns catches up by running its steps back to back."""
    from btms_hil.hil import read_csv

    p = read_csv(out / "plant.csv")
    lag = p["wall_s"] - p["time_s"] / rtf
    lag = lag - lag[0]
    return {"plant_lag_max_s": float(lag.max()), "plant_lag_final_s": float(lag[-1])}


def record(run_id: str, vm_timeout_s: int, rt_priority: int = 0) -> dict:
    """Run one experiment into its folder; its timing and load go to ``experiment_run.json`` there."""
    yaml_path, _scn = scenario_file(run_id)
    where = RUNS_PLAN[run_id][1]
    out = RUNS / run_id
    py = sys.executable
    load_start, qemu_before, ticks0 = _load(), _qemu_count(), cpu_jiffies()
    t0 = time.perf_counter()
    extra = {}
    if where == "vm":
        # the throw-away guest runs as root: its plant under SCHED_FIFO, as make demo
        from btms_hil.demo import GUEST_RT_PRIORITY

        rt_priority = rt_priority or GUEST_RT_PRIORITY
        extra = record_in_vm(yaml_path, out, vm_timeout_s, rt_priority)
        extra["wall_record_s"] = time.perf_counter() - t0
        load_mid, qemu_after = _load(), _qemu_count()
        rc = _run([py, "-m", "btms_hil.cli", "hil", yaml_path, "--out", out, "--report-only", "--quiet"])
    else:
        rc = _run([py, "-m", "btms_hil.cli", "hil", yaml_path, "--netns", "--out", out, "--force", "--quiet",
                   *_rt(rt_priority)])
        load_mid, qemu_after = _load(), _qemu_count()
    if rc not in (0, 4):                     # 4: complete, its verdict INVALID (in hil.json's validity)
        raise RunFailed(f"{run_id} failed (exit {rc}); the run folder is {out}")
    meta = dict(wall_s=time.perf_counter() - t0, rt_priority=rt_priority, load_start=load_start,
                load_after_record=load_mid,
                load_end=_load(), qemu_running=max(qemu_before, qemu_after),
                # the hypervisor's steal over all CPUs during the run (a VM run's qemu uses either)
                steal_share=steal_share(ticks0, cpu_jiffies()),
                measured_utc=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), **extra)
    (out / "experiment_run.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def extract(run_id: str) -> dict:
    """The numbers of one recorded experiment from its run folder."""
    name, where, rtf, duration_s, _step_s = RUNS_PLAN[run_id]
    scn = experiment_scenario(run_id)
    out = RUNS / run_id
    meta = json.loads((out / "experiment_run.json").read_text())
    rep = json.loads((out / "hil.json").read_text())
    run = json.loads((out / "run.json").read_text())
    cmd = (f"benchmarks/hil_experiment.py --only {run_id} --json benchmarks/hil_experiment.json"
           + (f" --rt-priority {meta['rt_priority']}" if meta.get("rt_priority") else ""))
    return dict(id=run_id, scenario=name, where=where, command=cmd, cycle=scn.cycle,
                duration_s=float(rep["hil"]["duration_s"]), window_s=duration_s, realtime_factor=rtf,
                plant_step_s=scn.plant.step_s, sample_s=scn.command_period_s, bus=rep["run"]["bus"],
                mode=rep["run"]["mode"], controller=dict(scn.controller),
                guest_load=run.get("host_load") if where == "vm" else None, **meta,
                hil={**{k: rep["hil"].get(k) for k in KEEP_HIL}, **turnaround_extremes_ms(out),
                     **plant_lag_s(out, rtf)},
                mil={k: rep["mil"].get(k) for k in KEEP_MIL}, comparison=rep["comparison"],
                bus_log_ok=rep["bus_log_ok"], bus_log_problems=rep.get("bus_log_problems", []))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=list(RUNS_PLAN), help="these runs (default: all)")
    ap.add_argument("--json", type=Path, default=None, help="write (merge) the numbers into this file")
    ap.add_argument("--reuse", action="store_true",
                    help="do not run: re-read the numbers of runs already recorded in runs/hil_experiment/")
    ap.add_argument("--vm-timeout", type=int, default=1500, help="time budget of one VM run (s)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="btms hil --rt-priority N on the host runs: the plant under SCHED_FIFO N, the ECU at "
                         "N-1 (the VM runs always use the guest's, as make demo: btms_hil.demo.GUEST_RT_PRIORITY)")
    args = ap.parse_args(argv)
    ids = args.only or list(RUNS_PLAN)
    data = json.loads(args.json.read_text()) if args.json and args.json.is_file() else {}
    data.update(schema=1, thesis_turnaround=THESIS_TURNAROUND,
                host=dict(machine=platform.machine(), cpus=os.cpu_count(), python=platform.python_version()))
    runs = {r["id"]: r for r in data.get("runs", [])}
    failed = []
    for run_id in ids:
        try:
            if not args.reuse:
                record(run_id, args.vm_timeout, args.rt_priority)
        except RunFailed as exc:
            print(f"hil_experiment: {exc}", file=sys.stderr, flush=True)
            failed.append(run_id)
            continue
        r = extract(run_id)
        runs[run_id] = r
        h, m, c = r["hil"], r["mil"], r["comparison"]
        print(f"# {run_id}: {r['cycle']} {r['duration_s']:.0f} s, {r['realtime_factor']:g}x, {r['bus']} "
              f"({r['mode']}); load {r['load_start']} -> {r['load_end']}, qemu running {r['qemu_running']}, steal "
              f"{100 * (r.get('steal_share') or float('nan')):.1f} %")
        print(f"  peak HIL {h['peak_temp_c']:.3f} / MIL {m['peak_temp_c']:.3f} degC, max |dT| "
              f"{c['max_abs_temp_diff_k']:.2e} K; fan effort HIL {h['fan_effort_m2ps']:.4g} / MIL "
              f"{m['fan_effort_m2ps']:.4g} m^2/s")
        print(f"  turnaround min/p50/p99/max {h['turnaround_min_ms']:.3f}/{h['turnaround_p50_ms']:.3f}/"
              f"{h['turnaround_p99_ms']:.3f}/{h['turnaround_max_ms']:.3f} ms; round trip p50/p99 "
              f"{h['round_trip_p50_ms']:.3f}/{h['round_trip_p99_ms']:.3f} ms; overruns plant "
              f"{h['plant_overruns']}/{h['plant_steps']}, ECU {h['ecu_overruns']}", flush=True)
        data["runs"] = [runs[k] for k in RUNS_PLAN if k in runs]
        if args.json:       # after every run: a later failure keeps what was measured
            args.json.write_text(json.dumps(data, indent=1, sort_keys=True, allow_nan=False, default=str) + "\n")
    if args.json:
        print(f"# written to {args.json}")
    if failed:
        print(f"hil_experiment: failed: {', '.join(failed)} (their previous numbers, if any, are kept)",
              file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
