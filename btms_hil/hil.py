"""HIL launcher and report: plant and ECU on the scenario's CAN bus, then MIL vs HIL.

    python -m btms_hil.hil SCENARIO --out runs/X               # two OS processes (socketcan, real CAN)
    python -m btms_hil.hil SCENARIO --out runs/X --in-process  # two threads on python-can's virtual bus

Steps (the thesis's HIL experiment, section 5.2.2, Figures 5.21-5.23):

1. write ``trip_prediction.csv`` -- the trip's load profile computed here with plant_sim,
   handed to the ECU as a file (like a navigation unit; the ECU never imports plant_sim);
2. start the bus recorder (a third bus connection; python-can's ``can.Logger`` ->
   candump ``bus.log``), the ECU (``python -m ecu_ctrl.node``, same python), wait for
   its first ECU_STATUS (``ecu.ready``), then the plant (``python -m plant_sim.node``);
3. wait for the plant to reach the end of the cycle, SIGINT the ECU (and anything
   still running), collect ``plant.csv``/``ecu.csv`` and their summaries;
4. run the SAME scenario model-in-the-loop (``mil/``) and write the report:
   ``report.md``, ``summary.txt``, ``mil_vs_hil.png``, ``timing.png``, ``hil_timeseries.csv``
   (the HIL run on the controller's sample grid) and ``hil.json``.

``launch_scripts/run-hil`` does steps 2-3 in bash with the phases ``--prepare``,
``--record-bus`` and ``--report`` of this module.

The HIL record compared with MIL is taken on the MIL's sample grid t_k = k*sample_s:
module temperature at t_k (the plant's 100 ms rows hit t_k exactly), the fan as the
mean of the plant's applied fan over [t_k, t_k+1) (the command reaches the plant a
few plant steps into the sample), and the ECU's turnaround of sample k.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from btms_schema import ConfigError
from dbc import check_log
from dbc.bus import EXIT_NO_BUS, BusUnavailable, open_bus

from .mil import MilResult, cost_config, load_cycle, run_mil
from .progress import Progress
from .results import RunRecord, summarize, summary_table, write_csv
from .scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
IN_PROCESS_NOTE = ("IN-PROCESS RUN: plant and ECU ran as two threads of one process on python-can's "
                   "`virtual` bus (no vcan0 on this host), not as two OS processes on SocketCAN.")
PROCESSES_NOTE = "Plant and ECU ran as two OS processes on {bus}."
READY_TIMEOUT_S = 300.0          # ECU start-up (imports, NLP build); the VM's python is ~20x slower
STOP_TIMEOUT_S = 30.0


def trip_prediction(scn: Scenario, out_dir: Path) -> Path:
    """Write the trip's load profile for the ECU's perfect preview (the navigation unit's job)."""
    from plant_sim.plant import build_plant

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "trip_prediction.csv"
    build_plant(scn.plant, load_cycle(scn)).trip_profile.to_csv(path)
    return path


def _sample_s(out: Path) -> float:
    """The ECU's controller sample time, as the ECU recorded it."""
    return float(json.loads((out / "ecu_summary.json").read_text())["sample_s"])


def _ecu_cycle_times(sample_s: float) -> dict:
    """The ECU's frames go out once per controller sample (the DBC says 1 s, the default)."""
    return {"ECU_FAN_COMMAND": sample_s, "ECU_STATUS": sample_s, "ECU_DIAG": sample_s}


# ------------------------------------------------------------------ in-process

def _node_scenarios(scn: Scenario, channel: str):
    """The two nodes' views of the scenario, moved onto a private virtual channel."""
    from ecu_ctrl.node import EcuNodeScenario
    from plant_sim.node import PlantNodeScenario

    rig = replace(scn.rig, interface="virtual", channel=channel)
    common = dict(name=scn.name, platform=scn.platform, cycle=scn.cycle, duration_s=scn.duration_s,
                  controller=dict(scn.controller), rig=rig, control_model=scn.control_model)
    pscn = PlantNodeScenario(plant=scn.plant, **common)
    escn = EcuNodeScenario(plant=asdict(scn.plant), **common)
    for s in (pscn, escn):
        object.__setattr__(s, "base_dir", scn.base_dir)
    return pscn, escn, rig


class _Thread(threading.Thread):
    """A node thread that keeps its exception for the launcher to re-raise."""

    def __init__(self, name, target, *args):
        super().__init__(name=name, daemon=True)
        self._target_fn, self._args, self.error = target, args, None

    def run(self):
        try:
            self._target_fn(*self._args)
        except BaseException as exc:       # noqa: BLE001 - re-raised by the launcher
            self.error = exc


def _ecu_priority(rt_priority: int) -> int:
    """The ECU one SCHED_FIFO level below the plant: the plant's deadlines come first."""
    return max(rt_priority - 1, 1) if rt_priority else 0


def run_in_process(scn: Scenario, out: Path, trip_csv: Path, *, progress: bool = True,
                   rt_priority: int = 0) -> dict:
    """Both nodes as threads on a private python-can ``virtual`` channel, plus the bus recorder."""
    import can

    from ecu_ctrl.node import EcuNode, build_controllers
    from plant_sim.node import build_node

    pscn, escn, rig = _node_scenarios(scn, f"btms-hil-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    ctrl, fallback = build_controllers(escn, trip_csv)
    buses = [open_bus(rig) for _ in range(3)]
    writer = can.Logger(str(out / "bus.log"))
    recorder = can.Notifier(buses[2], [writer], timeout=0.05)
    ecu = EcuNode(buses[1], ctrl, fallback=fallback, platform=scn.platform, realtime_factor=rig.realtime_factor,
                  timeout_cycles=rig.command_timeout_cycles, out_dir=out, keep_rows=False,
                  rt_priority=_ecu_priority(rt_priority))
    plant = build_node(pscn, buses[0], out_dir=out, command_cycle_s=ctrl.sample_s, keep_rows=False,
                       rt_priority=rt_priority)
    ecu_stop, plant_stop = threading.Event(), threading.Event()
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)   # the plant thread must get the GIL within a fraction of its step
    ecu_th = _Thread("ecu", ecu.run, ecu_stop)
    plant_th = _Thread("plant", plant.run, plant_stop)
    interrupted = False
    try:
        ecu_th.start()
        if not ecu.ready.wait(READY_TIMEOUT_S) or ecu_th.error:
            raise RuntimeError(f"the ECU did not start: {ecu_th.error!r}")
        plant_th.start()
        bar = Progress(plant.n_steps, f"HIL {scn.name} (in-process)", enabled=progress)
        try:
            while plant_th.is_alive():
                plant_th.join(0.5)
                bar.update(plant.stats.steps - bar.n)
                if ecu_th.error:
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    finally:
        plant_stop.set()
        if plant_th.ident:
            plant_th.join()
        ecu_stop.set()
        if ecu_th.ident:
            ecu_th.join(STOP_TIMEOUT_S)
        recorder.stop()
        writer.stop()
        for b in buses:
            b.shutdown()
        sys.setswitchinterval(old_switch)
    for th in (plant_th, ecu_th):
        if th.error:
            raise th.error
    if interrupted:
        raise KeyboardInterrupt
    return {"mode": "in-process", "bus": f"virtual:{rig.channel}"}


# ------------------------------------------------------------------ two processes

def _python_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _wait_file(path: Path, proc: subprocess.Popen, name: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        rc = proc.poll()
        if rc is not None:
            raise _NodeFailed(name, rc)
        if time.monotonic() > end:
            raise RuntimeError(f"the {name} process did not become ready within {timeout_s:.0f} s")
        time.sleep(0.05)


class _NodeFailed(RuntimeError):
    """A node process (plant, ecu, recorder) exited with an error; its log is <name>.log."""

    def __init__(self, name: str, rc: int):
        super().__init__(f"the {name} process exited with status {rc}")
        self.name, self.rc = name, rc


def _stop(proc: subprocess.Popen | None) -> int | None:
    """SIGINT one of our child processes; SIGKILL it if it does not stop in time."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _last_time_s(path: Path) -> float:
    """time_s of the last complete row of a node's CSV (progress display)."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(fh.tell() - 400, 0))
            lines = fh.read().decode(errors="replace").splitlines()
        return float(lines[-2 if len(lines) > 2 else -1].split(",")[0])
    except (OSError, ValueError, IndexError):
        return 0.0


def run_processes(scn: Scenario, out: Path, trip_csv: Path, *, progress: bool = True,
                  rt_priority: int = 0) -> dict:
    """Plant and ECU as two OS processes on the scenario's bus (same python executable)."""
    if scn.rig.interface == "virtual":
        raise ConfigError(f"{scn.source}: rig.interface virtual connects threads of one process only; "
                          f"use --in-process, or socketcan/a real CAN interface for two processes")
    open_bus(scn.rig).shutdown()          # a missing bus: one line now, before any process starts
    py, env = sys.executable, _python_env()
    ecu_cmd = [py, "-m", "ecu_ctrl.node", scn.source, "--trip-prediction", str(trip_csv), "--out", str(out)]
    plant_cmd = [py, "-m", "plant_sim.node", scn.source, "--out", str(out)]
    if rt_priority:
        ecu_cmd += ["--rt-priority", str(_ecu_priority(rt_priority))]
        plant_cmd += ["--rt-priority", str(rt_priority)]
    plant_cmd.append("--command-cycle")
    rec_cmd = [py, "-m", "btms_hil.hil", scn.source, "--out", str(out), "--record-bus"]
    procs: dict[str, subprocess.Popen] = {}
    logs = {n: (out / f"{n}.log").open("w") for n in ("recorder", "ecu", "plant")}
    for f in ("ecu.ready", "bus.ready"):
        (out / f).unlink(missing_ok=True)

    def start(name, cmd):
        procs[name] = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdin=subprocess.DEVNULL,
                                       stdout=logs[name], stderr=subprocess.STDOUT)
        return procs[name]

    interrupted = False
    try:
        _wait_file(out / "bus.ready", start("recorder", rec_cmd), "recorder", READY_TIMEOUT_S)
        _wait_file(out / "ecu.ready", start("ecu", ecu_cmd), "ecu", READY_TIMEOUT_S)
        plant_cmd.append((out / "ecu.ready").read_text().strip())      # the ECU's sample time
        plant = start("plant", plant_cmd)
        duration = load_cycle(scn).duration_s if not scn.duration_s else scn.duration_s
        bar = Progress(int(max(duration, 1)), f"HIL {scn.name} (2 processes)", enabled=progress)
        try:
            while plant.poll() is None:
                time.sleep(0.5)
                bar.update(int(_last_time_s(out / "plant.csv")) - bar.n)
                if procs["ecu"].poll() is not None:
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    finally:
        rcs = {name: _stop(procs.get(name)) for name in ("plant", "ecu", "recorder")}
        for fh in logs.values():
            fh.close()
    if interrupted:
        raise KeyboardInterrupt
    for name in ("plant", "ecu", "recorder"):
        rc = rcs[name]
        if rc not in (0, None):
            raise _NodeFailed(name, rc)
    return {"mode": "processes", "bus": f"{scn.rig.interface}:{scn.rig.channel}",
            "commands": [shlex.join(c) for c in (rec_cmd, ecu_cmd, plant_cmd)]}


def record_bus(scn: Scenario, out: Path) -> int:
    """The bus recorder process: candump-format bus.log until SIGINT/SIGTERM."""
    import can

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = open_bus(scn.rig)
    writer = can.Logger(str(out / "bus.log"))
    notifier = can.Notifier(bus, [writer], timeout=0.05)
    (out / "bus.ready").touch()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        notifier.stop()
        writer.stop()
        bus.shutdown()
    return 0


# ------------------------------------------------------------------ records and report

def read_csv(path: Path) -> dict[str, np.ndarray]:
    """A node CSV as float columns (non-numeric cells such as the mode name become NaN,
    the raw strings stay under '<column>:str')."""
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols: dict[str, np.ndarray] = {}
    for key in (rows[0].keys() if rows else []):
        raw = [r[key] for r in rows]
        vals = []
        for v in raw:
            try:
                vals.append(float(v))
            except ValueError:
                vals.append(math.nan)
        cols[key] = np.array(vals, dtype=float)
        cols[key + ":str"] = np.array(raw, dtype=object)
    return cols


def _mean(a: np.ndarray) -> float:
    return float(np.mean(a)) if a.size else math.nan


def hil_records(scn: Scenario, out: Path, mil: RunRecord) -> tuple[RunRecord, RunRecord]:
    """(HIL on the MIL's sample grid, HIL at the plant's 100 ms rows) from the nodes' CSVs."""
    p, e = read_csv(out / "plant.csv"), read_csv(out / "ecu.csv")
    tp = p["time_s"]
    fine = RunRecord(f"HIL {scn.name}", temp_limit_c=mil.temp_limit_c, temp_ref_c=mil.temp_ref_c)
    for i in range(tp.size):
        fine.append(time_s=tp[i], module_temp_c=p["module_temp_c"][i], fan_velocity_mps=p["fan_velocity_mps"][i],
                    tempering_power_w=p["tempering_power_w"][i], safe_fan_active=p["safe_fan_active"][i])
    grid = mil.column("time_s")
    grid = grid[grid <= tp[-1] + 1e-9]
    dt = np.diff(grid, append=grid[-1] + (grid[-1] - grid[-2] if grid.size > 1 else 1.0))
    by_step = {int(s): i for i, s in enumerate(e.get("step", [])) if e["meas_valid"][i] == 1}
    sample_s = _sample_s(out)
    rec = RunRecord(f"HIL {scn.name}", temp_limit_c=mil.temp_limit_c, temp_ref_c=mil.temp_ref_c,
                    meta={"scenario": scn.source})
    for t, h in zip(grid, dt):
        in_sample = (tp >= t - 1e-9) & (tp < t + h - 1e-9)
        j = by_step.get(int(round(t / sample_s)))
        ecu = (lambda col: e[col][j] if j is not None else math.nan)
        rec.append(time_s=t, module_temp_c=float(np.interp(t, tp, p["module_temp_c"])),
                   inlet_temp_c=float(np.interp(t, tp, p["inlet_temp_c"])),
                   current_a=float(np.interp(t, tp, p["current_a"])), soc=float(np.interp(t, tp, p["soc"])),
                   fan_velocity_mps=_mean(p["fan_velocity_mps"][in_sample]),
                   tempering_power_w=_mean(p["tempering_power_w"][in_sample]),
                   status=ecu("status"), iterations=ecu("iterations"), fallback=ecu("fallback"),
                   turnaround_s=ecu("turnaround_s"), cost=ecu("cost"), round_trip_s=ecu("round_trip_s"))
    return rec, fine


def _hil_summary(scn: Scenario, rec: RunRecord, fine: RunRecord, out: Path) -> dict:
    from ecu_ctrl.cost import closed_loop_cost

    temp = fine.column("module_temp_c")
    t_fine = fine.column("time_s")
    grid = rec.column("time_s")
    step = _sample_s(out)
    temp_next = np.interp(grid + step, t_fine, temp)
    j = math.nan if scn.platform == "ev" else closed_loop_cost(temp_next, rec.column("fan_velocity_mps"),
                                                               cost_config(scn))
    s = summarize(rec, j)                       # on the MIL's grid, so both rows compare like for like
    plant = json.loads((out / "plant_summary.json").read_text())
    ecu = json.loads((out / "ecu_summary.json").read_text())
    s.update(round_trip_p50_ms=ecu["round_trip_p50_ms"], round_trip_p99_ms=ecu["round_trip_p99_ms"],
             round_trip_max_ms=ecu["round_trip_max_ms"], ecu_overruns=ecu["overruns"],
             fallback_samples=ecu["fallback_steps"], meas_invalid_steps=ecu["meas_invalid_steps"],
             meas_rejects=sum(sum(r.values()) for r in ecu["meas_rejects"].values()),
             plant_overruns=plant["overruns"], plant_steps=plant["steps"],
             lateness_p50_ms=plant["lateness_p50_ms"], lateness_p99_ms=plant["lateness_p99_ms"],
             lateness_max_ms=plant["lateness_max_ms"], cmd_rejects=sum(plant["cmd_rejects"].values()),
             safe_fan_steps=plant["safe_fan_steps"], actuation_delay_p50_s=plant["actuation_delay_p50_s"],
             actuation_delay_max_s=plant["actuation_delay_max_s"], plant_finished=plant["finished"])
    return s


TABLE_COLUMNS = (
    ("label", "run", "{}"),
    ("peak_temp_c", "peak T [C]", "{:.2f}"),
    ("final_temp_c", "final T [C]", "{:.2f}"),
    ("fan_effort_m2ps", "intV^2 [m2/s]", "{:.4g}"),
    ("closed_loop_cost", "cost J", "{:.5g}"),
    ("turnaround_p50_ms", "TA p50 [ms]", "{:.3f}"),
    ("turnaround_p99_ms", "TA p99 [ms]", "{:.3f}"),
    ("turnaround_max_ms", "TA max [ms]", "{:.3f}"),
    ("round_trip_p50_ms", "RT p50 [ms]", "{:.3f}"),
    ("round_trip_p99_ms", "RT p99 [ms]", "{:.3f}"),
    ("plant_overruns", "plant overruns", "{:d}"),
    ("lateness_p99_ms", "jitter p99 [ms]", "{:.3f}"),
    ("lateness_max_ms", "jitter max [ms]", "{:.3f}"),
    ("ecu_overruns", "ECU overruns", "{:d}"),
    ("rejects", "rejects cmd/meas", "{}"),
    ("fallback_samples", "fallbacks", "{:d}"),
)


def comparison(mil: RunRecord, hil: RunRecord) -> dict:
    """MIL-vs-HIL differences on the common sample grid (HIL minus MIL)."""
    n = min(len(mil), len(hil))
    t = mil.column("time_s")[:n]
    dtemp = hil.column("module_temp_c")[:n] - mil.column("module_temp_c")[:n]
    dfan = hil.column("fan_velocity_mps")[:n] - mil.column("fan_velocity_mps")[:n]
    k = int(np.nanargmax(np.abs(dtemp))) if n else 0
    return {"samples": n, "max_abs_temp_diff_k": float(np.nanmax(np.abs(dtemp))) if n else math.nan,
            "max_abs_temp_diff_at_s": float(t[k]) if n else math.nan,
            "rms_temp_diff_k": float(np.sqrt(np.nanmean(dtemp ** 2))) if n else math.nan,
            "mean_abs_fan_diff_mps": float(np.nanmean(np.abs(dfan))) if n else math.nan}


def plot_mil_vs_hil(mil: RunRecord, fine: RunRecord, hil: RunRecord, path: Path, title: str, ev: bool) -> Path:
    """Temperature and actuator, MIL and HIL overlaid, and their temperature difference
    (the layout of the thesis's Figures 5.21-5.23 plus the difference panel)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    act = "tempering_power_w" if ev else "fan_velocity_mps"
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.3]})
    ax[0].plot(mil.column("time_s"), mil.column("module_temp_c"), lw=1.6, label="MIL")
    ax[0].plot(fine.column("time_s"), fine.column("module_temp_c"), lw=1.0, ls="--", label="HIL (CAN)")
    ax[0].axhline(mil.temp_limit_c, color="r", ls=":", lw=0.8, label="limit")
    ax[1].step(mil.column("time_s"), mil.column(act), where="post", lw=1.4, label="MIL")
    ax[1].step(fine.column("time_s"), fine.column(act), where="post", lw=0.9, ls="--", label="HIL applied")
    n = min(len(mil), len(hil))
    ax[2].plot(mil.column("time_s")[:n], hil.column("module_temp_c")[:n] - mil.column("module_temp_c")[:n],
               lw=1.0, color="k")
    ax[0].set_ylabel("module temperature [°C]")
    ax[1].set_ylabel("tempering power [W]" if ev else "fan air velocity [m/s]")
    ax[2].set_ylabel("T_HIL - T_MIL [K]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_timing(out: Path, path: Path, title: str) -> Path:
    """Turnaround and round trip per controller step; plant wake-up lateness per 100 ms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e, p = read_csv(out / "ecu.csv"), read_csv(out / "plant.csv")
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax[0].semilogy(e["plant_time_s"], e["turnaround_s"] * 1e3, ".", ms=2, label="turnaround (solver)")
    ax[0].semilogy(e["plant_time_s"], e["round_trip_s"] * 1e3, ".", ms=2, label="CAN round trip")
    ax[0].set_ylabel("ECU [ms]")
    ax[0].legend(fontsize=8)
    ax[1].plot(p["time_s"], p["lateness_max_ms"], lw=0.6)
    ax[1].set_ylabel("plant lateness, max per 100 ms [ms]")
    ax[1].set_xlabel("plant time [s]")
    for a in ax:
        a.grid(alpha=0.3, which="both")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def _p50_p99_max(s: dict, key: str, unit: str) -> str:
    return " / ".join(_fmt(s[f"{key}_{q}_{unit}"]) for q in ("p50", "p99", "max")) + f" {unit}"


def write_report(scn: Scenario, out: Path, mil_res: MilResult, run: dict) -> dict:
    """report.md, summary.txt, PNGs, hil_timeseries.csv and hil.json in the run folder."""
    mil = mil_res.record
    mil.label = f"MIL {scn.name}"
    hil, fine = hil_records(scn, out, mil)
    s_hil = _hil_summary(scn, hil, fine, out)
    s_hil["rejects"] = f"{s_hil['cmd_rejects']}/{s_hil['meas_rejects']}"
    s_mil = dict(mil_res.summary, label=mil.label)
    cmp = comparison(mil, hil)
    ev = scn.platform == "ev"
    write_csv(hil, out / "hil_timeseries.csv")
    table = summary_table([s_mil, s_hil], ev=ev, columns=TABLE_COLUMNS)
    rtf = scn.rig.realtime_factor
    log = check_log(out / "bus.log", realtime_factor=rtf, cycle_times_s=_ecu_cycle_times(_sample_s(out)))
    note = IN_PROCESS_NOTE if run["mode"] == "in-process" else PROCESSES_NOTE.format(bus=run["bus"])
    diff = (f"MIL vs HIL maximum |T_HIL - T_MIL| = {cmp['max_abs_temp_diff_k']:.4f} K at t = "
            f"{cmp['max_abs_temp_diff_at_s']:.0f} s (RMS {cmp['rms_temp_diff_k']:.4f} K, mean |dV| "
            f"{cmp['mean_abs_fan_diff_mps']:.3f} m/s over {cmp['samples']} samples)")
    summary_txt = "\n".join([note, table, "", diff]) + "\n"
    (out / "summary.txt").write_text(summary_txt)
    title = f"{scn.name}: MIL vs HIL ({run['bus']}, {rtf:g}x real time)"
    plot_mil_vs_hil(mil, fine, hil, out / "mil_vs_hil.png", title, ev)
    plot_timing(out, out / "timing.png", f"{scn.name}: rig timing ({rtf:g}x real time)")
    timing = [
        ("controller", f"{mil_res.record.meta.get('controller', '?')}, sample {_sample_s(out):g} s"),
        ("plant step / real-time factor", f"{scn.plant.step_s:g} s / {rtf:g}x "
                                          f"(wall step {scn.plant.step_s / rtf * 1e3:.3f} ms)"),
        ("plant steps, overruns", f"{s_hil['plant_steps']}, {s_hil['plant_overruns']}"),
        ("plant wake-up lateness p50 / p99 / max", _p50_p99_max(s_hil, "lateness", "ms")),
        ("turnaround p50 / p99 / max", _p50_p99_max(s_hil, "turnaround", "ms")),
        ("CAN round trip p50 / p99 / max", _p50_p99_max(s_hil, "round_trip", "ms")),
        ("actuation delay p50 / max (plant time)", f"{_fmt(s_hil['actuation_delay_p50_s'])} / "
                                                  f"{_fmt(s_hil['actuation_delay_max_s'])} s"),
        ("ECU overruns, fallback steps, invalid-measurement steps",
         f"{s_hil['ecu_overruns']}, {s_hil['fallback_samples']}, {s_hil['meas_invalid_steps']}"),
        ("rejected frames: commands at the plant / plant frames at the ECU",
         f"{s_hil['cmd_rejects']} / {s_hil['meas_rejects']}"),
        ("plant steps on the safe fan", f"{s_hil['safe_fan_steps']}"),
        ("scheduling", run.get("rt_priority", "see the node logs")),
        ("host load average (1 min)", run.get("host_load", f"{os.getloadavg()[0]:.1f} at report time "
                                                            f"({os.cpu_count()} CPUs)")),
        ("bus log", f"{log.frames} frames, " + ("all valid, cycle times as the DBC says" if log.ok
                                                 else "; ".join(log.problems()))),
    ]
    md = [note, "", f"# HIL report: {scn.name}", "",
          f"Scenario `{scn.source}`, cycle {scn.cycle}"
          + (f" (first {scn.duration_s:g} s)" if scn.duration_s else "") + f", bus {run['bus']}.", ""]
    if run.get("commands"):
        md += ["Processes:", "", "```", *run["commands"], "```", ""]
    md += ["## MIL vs HIL", "", "```", table, "```", "", diff + ".", "",
           "![MIL vs HIL](mil_vs_hil.png)", "", "## Rig timing", "",
           "| quantity | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in timing], "",
           "Turnaround: the solver wall time of a controller step (thesis section 5.1). CAN round trip: bus "
           "timestamp of the PLANT_STATUS frame that triggered the step to the return of the ECU's send of "
           "ECU_FAN_COMMAND. Actuation delay: plant time from a sample's start to the plant step that first "
           "applies its command. Lateness: how late the plant loop woke against its absolute deadline; an "
           "overrun is a step whose work ended after the next deadline.", "",
           "![timing](timing.png)", "", "## Bus log check", "", "```", log.summary(), "```", "",
           "Files: plant.csv, ecu.csv (per node), hil_timeseries.csv (HIL on the MIL sample grid), "
           "mil/timeseries.csv, bus.log (candump), trip_prediction.csv, plant_summary.json, "
           "ecu_summary.json, hil.json.", ""]
    (out / "report.md").write_text("\n".join(md))
    result = {"run": run, "mil": s_mil, "hil": s_hil, "comparison": cmp, "bus_log_ok": log.ok,
              "bus_log_problems": log.problems()}
    (out / "hil.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(summary_txt, end="")
    return result


# ------------------------------------------------------------------ CLI

@dataclass
class HilResult:
    out: Path
    report: dict = field(default_factory=dict)


def run_hil(scn: Scenario, out: str | Path, *, in_process: bool = False, progress: bool = True,
            rt_priority: int = 0) -> HilResult:
    """The whole HIL experiment for one scenario; returns the report's numbers."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trip_csv = trip_prediction(scn, out)
    load0 = os.getloadavg()[0]
    run = (run_in_process if in_process else run_processes)(scn, out, trip_csv, progress=progress,
                                                            rt_priority=rt_priority)
    run["rt_priority"] = (f"SCHED_FIFO {rt_priority} (plant), {_ecu_priority(rt_priority)} (ECU)" if rt_priority
                          else "normal (SCHED_OTHER)")
    run["host_load"] = f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end ({os.cpu_count()} CPUs)"
    mil_res = run_mil(scn, out / "mil", progress=progress)
    return HilResult(out, write_report(scn, out, mil_res, run))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m btms_hil.hil", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="scenario YAML file or packaged name")
    ap.add_argument("--out", help="run folder (default runs/<time>_hil_<name>)")
    ap.add_argument("--in-process", action="store_true",
                    help="both nodes as threads on python-can's virtual bus (hosts without vcan0)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="plant loop under SCHED_FIFO priority N, the ECU at N-1 (1..99; root or CAP_SYS_NICE)")
    phase = ap.add_mutually_exclusive_group()
    phase.add_argument("--prepare", action="store_true", help="(run-hil) validate and write trip_prediction.csv")
    phase.add_argument("--record-bus", action="store_true", help="(run-hil) record bus.log until SIGINT")
    phase.add_argument("--report", metavar="MODE", choices=("processes", "in-process"),
                       help="(run-hil) run MIL and write the report for a finished HIL run")
    args = ap.parse_args(argv)
    try:
        scn = load_scenario(args.scenario)
        out = Path(args.out) if args.out else Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}_hil_{scn.name}"
        out.mkdir(parents=True, exist_ok=True)
        if args.prepare:
            path = trip_prediction(scn, out)
            open_bus(scn.rig).shutdown()          # a missing bus is reported before anything starts
            print(path)
            return 0
        if args.record_bus:
            return record_bus(scn, out)
        if args.report:
            run = {"mode": args.report, "bus": f"{scn.rig.interface}:{scn.rig.channel}"}
            write_report(scn, out, run_mil(scn, out / "mil", progress=not args.quiet), run)
            return 0
        if args.rt_priority and not 1 <= args.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {args.rt_priority} is out of range (allowed: 1..99)")
        run_hil(scn, out, in_process=args.in_process, progress=not args.quiet, rt_priority=args.rt_priority)
        print(f"wrote {out}/report.md")
        return 0
    except ConfigError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    except BusUnavailable as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return EXIT_NO_BUS
    except _NodeFailed as exc:
        log = out / f"{exc.name}.log"
        tail = log.read_text().strip().splitlines()[-1:] if log.exists() else []
        print(f"hil: {exc}" + (f": {tail[0]}" if tail else ""), file=sys.stderr)
        return exc.rc if exc.rc in (2,) else 1
    except KeyboardInterrupt:
        print("hil: interrupted; what was recorded so far is on disk", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
