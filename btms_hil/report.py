"""The HIL run's records and report: the nodes' CSVs on the MIL's sample grid, the MIL-vs-HIL
comparison, the plots, ``report.md``, ``summary.txt`` and ``hil.json`` (btms_hil.hil step 5).

The HIL record compared with MIL is taken on the MIL's sample grid t_k = k*sample_s:
module temperature at t_k (the plant's 100 ms rows hit t_k exactly), the fan as the
mean of the plant's applied fan over [t_k, t_k+1) (the command reaches the plant a
few plant steps into the sample), and the ECU's turnaround of sample k.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from btms_schema import RigError
from btms_schema.table import read_columns
from dbc import check_log, command_period_cycle_times
from dbc.node_runtime import write_json

from .mil import MilResult
from .results import RunRecord, shade_above_limit, summarize, summary_table, write_csv
from .scenario import Scenario
from .validity import hil_verdict, thermal_line, thermal_verdict

IN_PROCESS_NOTE = ("IN-PROCESS RUN: plant and ECU ran as two threads of one process on python-can's "
                   "`virtual` bus (no vcan0 on this host), not as two OS processes on SocketCAN.")
PROCESSES_NOTE = "Plant and ECU ran as two OS processes on {bus}."



def read_csv(path: Path) -> dict[str, np.ndarray]:
    """A node CSV as float columns (the one reader: btms_schema.table.read_columns)."""
    return read_columns(path)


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
    sample_s = scn.command_period_s
    rec = RunRecord(f"HIL {scn.name}", temp_limit_c=mil.temp_limit_c, temp_ref_c=mil.temp_ref_c,
                    meta={"scenario": scn.source})
    for t, h in zip(grid, dt):
        in_sample = (tp >= t - 1e-9) & (tp < t + h - 1e-9)
        j = by_step.get(int(round(t / sample_s)))
        ecu = dict.fromkeys(e, math.nan) if j is None else {col: e[col][j] for col in e}
        rec.append(time_s=t, module_temp_c=float(np.interp(t, tp, p["module_temp_c"])),
                   inlet_temp_c=float(np.interp(t, tp, p["inlet_temp_c"])),
                   current_a=float(np.interp(t, tp, p["current_a"])), soc=float(np.interp(t, tp, p["soc"])),
                   fan_velocity_mps=_mean(p["fan_velocity_mps"][in_sample]),
                   tempering_power_w=_mean(p["tempering_power_w"][in_sample]),
                   status=ecu["status"], iterations=ecu["iterations"], fallback=ecu["fallback"],
                   turnaround_s=ecu["turnaround_s"], cost=ecu["cost"], round_trip_s=ecu["round_trip_s"])
    return rec, fine


def node_summaries(out: Path) -> tuple[dict, dict]:
    """(plant_summary.json, ecu_summary.json) of a recorded run."""
    return (json.loads((out / "plant_summary.json").read_text()),
            json.loads((out / "ecu_summary.json").read_text()))


def _hil_summary(scn: Scenario, rec: RunRecord, fine: RunRecord, out: Path) -> dict:
    from ecu_ctrl.cost import closed_loop_cost

    temp = fine.column("module_temp_c")
    t_fine = fine.column("time_s")
    grid = rec.column("time_s")
    step = scn.command_period_s
    temp_next = np.interp(grid + step, t_fine, temp)
    j = math.nan if scn.platform == "ev" else closed_loop_cost(temp_next, rec.column("fan_velocity_mps"),
                                                               scn.score())
    s = summarize(rec, j)                       # on the MIL's grid, so both rows compare like for like
    plant, ecu = node_summaries(out)
    if ecu["sample_s"] != scn.command_period_s:
        raise RigError(f"the ECU ran every {ecu['sample_s']} s, the scenario's command period is "
                       f"{scn.command_period_s} s")
    s.update(round_trip_p50_ms=ecu["round_trip_p50_ms"], round_trip_p99_ms=ecu["round_trip_p99_ms"],
             round_trip_max_ms=ecu["round_trip_max_ms"], ecu_overruns=ecu["overruns"],
             fallback_samples=ecu["fallback_steps"], meas_invalid_steps=ecu["meas_invalid_steps"],
             meas_rejects=sum(sum(r.values()) for r in ecu["meas_rejects"].values()),
             plant_overruns=plant["overruns"], plant_steps=plant["steps"],
             plant_overrun_episodes=plant.get("overrun_episodes", math.nan),
             lateness_p50_ms=plant["lateness_p50_ms"], lateness_p99_ms=plant["lateness_p99_ms"],
             lateness_max_ms=plant["lateness_max_ms"], cmd_rejects=sum(plant["cmd_rejects"].values()),
             safe_fan_steps=plant["safe_fan_steps"], actuation_delay_p50_s=plant["actuation_delay_p50_s"],
             actuation_delay_max_s=plant["actuation_delay_max_s"], plant_finished=plant["finished"],
             safe_fan_s=plant["safe_fan_steps"] * plant["step_s"])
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
    ("safe_fan_s", "safe fan [s]", "{:.1f}"),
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
    scale = 1e-3 if ev else 1.0                      # the EV's tempering power in kW
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.3]})
    ax[0].plot(mil.column("time_s"), mil.column("module_temp_c"), lw=1.6, label="MIL")
    ax[0].plot(fine.column("time_s"), fine.column("module_temp_c"), lw=1.0, ls="--", label="HIL (CAN)")
    ax[0].axhline(mil.temp_limit_c, color="r", ls=":", lw=0.8, label="limit")
    shade_above_limit(ax[0], fine.column("time_s"), fine.column("module_temp_c"), mil.temp_limit_c)
    ax[1].step(mil.column("time_s"), mil.column(act) * scale, where="post", lw=1.4, label="MIL")
    ax[1].step(fine.column("time_s"), fine.column(act) * scale, where="post", lw=0.9, ls="--", label="HIL applied")
    # the plant's safe command (start-up before the ECU's first command, or a command timeout): shaded,
    # so a spike at t = 0 explains itself
    t_fine, safe = fine.column("time_s"), fine.column("safe_fan_active") > 0.5
    edges = np.flatnonzero(np.diff(np.concatenate(([0], safe.astype(int), [0]))))
    for k, (i0, i1) in enumerate(zip(edges[::2], edges[1::2])):
        t0, t1 = t_fine[i0], t_fine[min(i1, t_fine.size - 1)]
        t1 = max(t1, t0 + 0.006 * (t_fine[-1] - t_fine[0]))      # a 0.1 s start-up stays visible
        ax[1].axvspan(t0, t1, color="orange", alpha=0.35, lw=0,
                      label="plant's safe command (start-up or timeout)" if k == 0 else None)
    n = min(len(mil), len(hil))
    ax[2].plot(mil.column("time_s")[:n], hil.column("module_temp_c")[:n] - mil.column("module_temp_c")[:n],
               lw=1.0, color="k")
    ax[0].set_ylabel("module temperature [°C]")
    ax[1].set_ylabel("tempering power [kW]" if ev else "fan air velocity [m/s]")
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
    from matplotlib.ticker import FuncFormatter

    ax[0].yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))    # 0.1, 1, 10 -- not 10^-1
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


def bus_log_check(scn: Scenario, out: Path):
    """The recorded bus log decoded with the DBC, cycle rules as ``rig.validity`` says."""
    limits = scn.rig.validity
    return check_log(out / scn.rig.bus_log, realtime_factor=scn.rig.realtime_factor,
                     cycle_times_s=command_period_cycle_times(scn.command_period_s),
                     cycle_tolerance=limits.cycle_median_tolerance, max_gap_cycles=limits.cycle_max_gap_cycles,
                     p99_cycles=limits.cycle_p99_cycles)


def run_verdict(scn: Scenario, out: Path, run: dict, cmp: dict | None = None, log=None, *,
                mil_fallback_samples: int = 0):
    """The validity verdict of the run recorded in ``out`` (btms_hil.validity.hil_verdict on its
    records): for ``btms hil``'s report and ``btms test``'s cases alike.  Without ``log`` the bus
    log is checked here; without ``cmp`` (no MIL twin) the MIL rules have nothing to judge."""
    plant_s, ecu_s = node_summaries(out)
    if log is None and (out / scn.rig.bus_log).exists():
        log = bus_log_check(scn, out)
    return hil_verdict(plant_s, ecu_s, log, cmp or {}, scn.rig.validity, faults=bool(run.get("faults")),
                       mil_fallback_samples=mil_fallback_samples, realtime_factor=scn.rig.realtime_factor,
                       stopped=plant_s.get("stopped", "") or "")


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
    log = bus_log_check(scn, out)
    verdict = run_verdict(scn, out, run, cmp, log, mil_fallback_samples=s_mil.get("fallback_samples", 0))
    thermal = {"mil": thermal_verdict(s_mil, mil.temp_limit_c), "hil": thermal_verdict(s_hil, mil.temp_limit_c)}
    note = IN_PROCESS_NOTE if run["mode"] == "in-process" else PROCESSES_NOTE.format(bus=run["bus"])
    diff = (f"MIL vs HIL maximum |T_HIL - T_MIL| = {cmp['max_abs_temp_diff_k']:.4f} K at t = "
            f"{cmp['max_abs_temp_diff_at_s']:.0f} s (RMS {cmp['rms_temp_diff_k']:.4f} K, mean |dV| "
            f"{cmp['mean_abs_fan_diff_mps']:.3f} m/s over {cmp['samples']} samples)")
    thermal_lines = [f"{k.upper()} {thermal_line(t)}" for k, t in thermal.items()]
    summary_txt = "\n".join([note, table, "", diff, *thermal_lines, f"validity: {verdict.line()}"]) + "\n"
    (out / "summary.txt").write_text(summary_txt)
    title = f"{scn.name}: MIL vs HIL ({run['bus']}, {rtf:g}x real time)"
    plot_mil_vs_hil(mil, fine, hil, out / "mil_vs_hil.png", title, ev)
    plot_timing(out, out / "timing.png", f"{scn.name}: rig timing ({rtf:g}x real time)")
    timing = [
        ("controller", f"{mil_res.record.meta.get('controller', '?')}, sample {scn.command_period_s:g} s"),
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
        ("bus log", f"{log.frames} frames, " + ("; ".join(log.problems() + log.gap_problems())
                                                 or "all valid, cycle times as the DBC says")),
    ]
    md = [note, "", f"# HIL report: {scn.name}", "",
          f"Scenario `{scn.source}`, cycle {scn.cycle}"
          + (f" (first {scn.duration_s:g} s)" if scn.duration_s else "") + f", bus {run['bus']}.", "",
          f"**Validity: {verdict.line()}**", "", *thermal_lines, "",
          "## Validity", "", "Thresholds: `rig.validity` (btms_schema.scenario.ValidityLimits, each default says "
          "why)" + ("; faults were injected, so only real time judges, the rest is reported." if run.get("faults")
                    else "."), "", *verdict.table(), ""]
    if run.get("commands"):
        md += ["Processes:", "", "```", *run["commands"], "```", ""]
    if run.get("faults"):
        fl = run["faults"]
        md += ["## Faults injected", "",
               f"The fault insertion unit's gateway between the plant ({run['bus']}) and the ECU "
               f"({fl['ecu_bus']}); every injected fault with its time is in faults.csv.", "",
               "| kind | frames/actions |", "|---|---|",
               *[f"| {k} | {v} |" for k, v in sorted(fl["injected"].items())],
               *[f"| restart of the {r['node']} | stopped at {r['stopped_s']:.2f} s"
                 + (f", started at {r['started_s']:.2f} s" if "started_s" in r else "") + " |"
                 for r in fl.get("restarts", [])], ""]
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
              "bus_log_problems": log.problems(), "validity": verdict.to_dict(), "thermal": thermal}
    write_json(out / "hil.json", result)
    write_json(out / "summary.json", {"validity": verdict.to_dict(), "thermal": thermal, "mil": s_mil,
                                      "hil": s_hil, "comparison": cmp})
    print(summary_txt.rsplit("validity: ", 1)[0], end="")     # the verdict is the console's last line (btms_hil.hil)
    return result

