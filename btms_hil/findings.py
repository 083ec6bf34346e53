"""The thesis's chapter-5 findings, each against a baseline that must behave differently.

``btms findings [--parameters thesis public] [--out DIR] [--workers N | --scheduler ADDRESS] [--readme README.md]``
(``--from-json FILE`` re-derives the verdicts and tables from the runs stored in an existing
findings.json, without running) runs every finding's
runs on Dask (the campaign's loop, ``btms_hil.campaign._run_on_dask``: a LocalCluster of
``--workers`` processes, default 2, or an existing cluster; ``--workers 1`` runs them here,
one after another) and writes ``findings.json`` and ``findings.md`` (thesis value,
ours, baseline, verdict).  A finding is *reproduced* only when our run shows the thesis's
behaviour and the baseline does not (e.g. "the fan always on at 24 m/s keeps 40 degC on
Calgary-Vancouver" needs the fan-off run to exceed 40 degC); otherwise the verdict says
what happened.  The README's findings table is generated from findings.json
(``--readme README.md`` rewrites the block between the findings markers).

Plant-only runs (no fan, thermostat, fan always on) step the plant open loop at 1 s with
the thesis's Prius thermostat (on at 35 degC, off at 33 degC) as a policy; controller
runs (DP, NMPC, PID) go through the MIL runner with the packaged scenarios and the
control model identified against the same parameter set.  A plant run whose module
passes 95 degC is stopped there (the air-property maps end at 100 degC; a Li-ion module
that hot is in thermal-runaway territory) and reported as ">= 95".
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
import time
from pathlib import Path

from btms_schema import BtmsError
from dbc.node_runtime import ArgumentParser

from .plant_runs import CV, LIMIT_C, STOP_C, energy_management_for, plant_run
from .runfolder import RunFolder, default_run_dir

#: "less fan effort" needs at least this relative saving (0.3 % less is the fan always on)
EFFORT_MARGIN = 0.05
SENSITIVITY_GRADES_PCT = (4, 7, 10)
SENSITIVITY_CABIN_C = (20.0, 25.0, 30.0)
MARK_BEGIN, MARK_END = "<!-- findings:begin -->", "<!-- findings:end -->"


# ------------------------------------------------------------------ runs (in worker processes)
def mil_run(parameters: str, scenario: str, duration_s: float = 0.0, controller: dict | None = None,
            plant: dict | None = None) -> dict:
    """A packaged scenario through the MIL runner on the given parameter set."""
    from .mil import run_mil
    from .scenario import load_scenario

    scn = load_scenario(scenario)
    if scn.platform == "phev":
        model = "control_model_thesis" if parameters == "thesis" else "control_model"    # packaged control models
        # every finding on the currents of the car as it drives: a scenario pinned to the earlier
        # powertrain rules for its benchmark (udds_nmpc) must not compare against one that is not
        scn = scn.replace(plant=dict(scn.mapping()["plant"], parameters=parameters, powertrain="owners_manual",
                                     **(plant or {})), control_model=model)
    if controller:
        scn = scn.replace(controller={**scn.controller, **controller})
    if duration_s:
        scn = scn.replace(duration_s=duration_s)
    res = run_mil(scn, None, progress=False)
    s = res.summary
    out = {k: s[k] for k in ("peak_temp_c", "time_above_limit_s", "fan_effort_m2ps", "final_temp_c",
                             "tempering_energy_wh", "final_soc", "fallback_samples")}
    v = res.record.column("fan_velocity_mps")
    t = res.record.column("time_s")
    out["first_fan_on_s"] = float(t[v > 2.0][0]) if (v > 2.0).any() else math.nan
    return out


def _run(job):
    kind, kwargs = job
    t0 = time.perf_counter()
    out = (plant_run if kind == "plant" else mil_run)(**kwargs)
    out["wall_s"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------ the findings
#: the powertrain's one open parameter (params.PRIUS_PHV_STRATEGY.power_scale_w, the HV SOC-return
#: gain), tuned on the 4xUS06 always-on 50 / 100 m/s contrast only; its sensitivity ladder
OPEN_PARAMETER = "power_scale_w"
OPEN_LADDER_W = (38e3, 76e3, 152e3, 304e3)
OPEN_DEFAULT_W = 152e3
FRAGILE_K = 0.5
SENS_POLICIES = (("off", 0.0), ("thermostat", 24.0), ("always", 24.0), ("always8", 8.0))
CV_VARIANTS = ((CV, "road grades (default)"), (f"{CV}_linear", "waypoints, straight lines (<= 2.5 %)"),
               *((f"{CV}_{g}pct", f"waypoints, climbs at {g} %") for g in SENSITIVITY_GRADES_PCT))
UDDS_NMPC_PROBES = {"udds_nmpc_tact35": {"temp_act_c": 35.0}, "udds_nmpc_tref33": {"temp_ref_c": 33.0},
                    "udds_nmpc_w2x1000": {"gam": 1.0}}
HORIZONS = (10, 50, 200, 400)


def _policy_kwargs(pol: str, v: float) -> dict:
    return {"policy": "always" if pol.startswith("always") else pol, "velocity_mps": v or 24.0}


def run_specs(parameters: str) -> dict[str, tuple[str, dict]]:
    p = parameters
    specs = {
        "cv_off": ("plant", dict(parameters=p, cycle=CV, policy="off")),
        "cv_thermostat": ("plant", dict(parameters=p, cycle=CV, policy="thermostat")),
        "cv_always24": ("plant", dict(parameters=p, cycle=CV, policy="always", velocity_mps=24.0)),
        "cv_always8": ("plant", dict(parameters=p, cycle=CV, policy="always", velocity_mps=8.0)),
        "cv_dp24": ("mil", dict(parameters=p, scenario="calgary_vancouver_rule_based",
                                controller={"type": "dp", "v_max_mps": 24.0, "lam": 1.0, "gam": 0.01})),
        "cv_dp8": ("mil", dict(parameters=p, scenario="calgary_vancouver_rule_based",
                               controller={"type": "dp", "v_max_mps": 8.0, "lam": 1.0, "gam": 0.01})),
        "cv_nmpc": ("mil", dict(parameters=p, scenario="calgary_vancouver_nmpc")),
        "cv_nmpc_n200": ("mil", dict(parameters=p, scenario="calgary_vancouver_nmpc", controller={"horizon": 200})),
        "us06_thermostat": ("plant", dict(parameters=p, cycle="4xus06", policy="thermostat")),
        "udds_off": ("plant", dict(parameters=p, cycle="udds", policy="off")),
        "udds_thermostat": ("plant", dict(parameters=p, cycle="udds", policy="thermostat")),
        "udds_rule_mil": ("mil", dict(parameters=p, scenario="udds_rule_based")),
        "udds_nmpc": ("mil", dict(parameters=p, scenario="udds_nmpc")),
        "us06_nmpc120": ("mil", dict(parameters=p, scenario="4xus06_nmpc_v50",
                                     controller={"v_max_mps": 120.0, "solver": "fast"})),
        "ev_nmpc": ("mil", dict(parameters=p, scenario="ftp75_ev_nmpc")),
        "ev_pid": ("mil", dict(parameters=p, scenario="ftp75_ev_pid")),
    }
    for key, ctrl in UDDS_NMPC_PROBES.items():
        specs[key] = ("mil", dict(parameters=p, scenario="udds_nmpc", controller=ctrl))
    hot = dict(cabin_temp_c=38.0, initial_temp_c=34.0)
    specs["hot_off"] = ("plant", dict(parameters=p, cycle="udds", policy="off", **hot))
    specs["hot_thermostat"] = ("mil", dict(parameters=p, scenario="udds_hot_cabin_rule_based"))
    specs["hot_inlet_aware"] = ("mil", dict(parameters=p, scenario="udds_hot_cabin_rule_based",
                                            controller={"inlet_margin_k": 1.0}))
    for v in (24, 50, 100, 120):
        specs[f"us06_always{v}"] = ("plant", dict(parameters=p, cycle="4xus06", policy="always", velocity_mps=float(v)))
    for n in HORIZONS:           # Figs. 5.16-5.17 with the thesis's settings: V_max 120, w1 10, w2 0
        specs[f"us06_nmpc120_n{n}"] = ("mil", dict(parameters=p, scenario="4xus06_nmpc_v50",
                                                   controller={"v_max_mps": 120.0, "solver": "fast", "gam": 0.0,
                                                               "horizon": n}))
    # sensitivity: the grade (road / straight / concentrated), the cabin air, the mode, the open parameter
    for cyc, _ in CV_VARIANTS[1:]:
        for pol, v in SENS_POLICIES[:3]:
            specs[f"sens_{cyc}_{pol}"] = ("plant", dict(parameters=p, cycle=cyc, **_policy_kwargs(pol, v)))
    for c in SENSITIVITY_CABIN_C:
        if c == 25.0:
            continue                     # the default row
        for pol, v in SENS_POLICIES[:3]:
            specs[f"sens_cabin{c:g}_{pol}"] = ("plant", dict(parameters=p, cycle=CV, cabin_temp_c=c,
                                                             **_policy_kwargs(pol, v)))
    for pol, v in SENS_POLICIES:
        specs[f"sens_cv_ev_start_{pol}"] = ("plant", dict(parameters=p, cycle=CV, energy_management="cd_then_cs",
                                                          **_policy_kwargs(pol, v)))
    for scale in OPEN_LADDER_W:
        if scale == OPEN_DEFAULT_W:
            continue                     # the default rows
        for v in (50, 100):
            specs[f"sens_open{scale / 1e3:g}k_us06_always{v}"] = (
                "plant", dict(parameters=p, cycle="4xus06", policy="always", velocity_mps=float(v),
                              strategy={OPEN_PARAMETER: scale}))
        specs[f"sens_open{scale / 1e3:g}k_cv_off"] = ("plant", dict(parameters=p, cycle=CV, policy="off",
                                                                    strategy={OPEN_PARAMETER: scale}))
    for v in (50, 100):
        specs[f"sens_us06_ev_mode_always{v}"] = ("plant", dict(parameters=p, cycle="4xus06", policy="always",
                                                               velocity_mps=float(v), energy_management="cd_then_cs"))
    return specs


def _peak(r):
    return f">= {STOP_C:g} degC (stopped)" if r.get("stopped_at_95c") else f"{r['peak_temp_c']:.1f} degC"


def _peak_above(r):
    return f"peak {_peak(r)}, {r['time_above_limit_s']:.0f} s above 40"


def _holds(r):
    return r["peak_temp_c"] <= LIMIT_C and not r.get("stopped_at_95c")


def _spare(r) -> float:
    """K to spare against 40 degC (positive: holds)."""
    return LIMIT_C - r["peak_temp_c"]


def _effort_pct(run, baseline) -> float:
    """run's fan effort relative to the baseline's, % (negative: less)."""
    b = baseline["fan_effort_m2ps"]
    return 100.0 * (run["fan_effort_m2ps"] / b - 1.0) if b > 0 else math.nan


def findings(runs: dict) -> list[dict]:
    """Each finding: the thesis's claim and value, ours, its baseline (the thesis's own contrast),
    verdict, and margins: ``margin_k`` = K by which our run shows the claimed side of 40 degC,
    ``baseline_margin_k`` = K by which the baseline shows the other side (both positive when
    reproduced); ``fragile`` when either is below 0.5 K.  ``group``: 'phev' (the thesis's 13
    PHEV findings, the tally), 'extra' (not a thesis finding), 'ev' (the RAV4 EV row)."""
    R = runs
    out = []

    def add(fid, group, figure, claim, thesis, ours, baseline, ours_ok, base_differs, margin_k=math.nan,
            baseline_margin_k=math.nan, effort_pct=math.nan, note=""):
        margins = [m for m in (margin_k, baseline_margin_k) if math.isfinite(m)]
        rep = bool(ours_ok and base_differs)
        out.append({"id": fid, "group": group, "figure": figure, "claim": claim, "thesis": thesis, "ours": ours,
                    "baseline": baseline, "ours_as_thesis": bool(ours_ok), "baseline_differs": bool(base_differs),
                    "reproduced": rep, "margin_k": margin_k, "baseline_margin_k": baseline_margin_k,
                    "effort_pct": effort_pct, "fragile": bool(rep and margins and min(margins) < FRAGILE_K),
                    "note": note})

    off, th, on24, on8 = R["cv_off"], R["cv_thermostat"], R["cv_always24"], R["cv_always8"]
    add("cv_no_fan_exceeds", "extra", "5.2-5.3 (not a thesis figure)", "Calgary-Vancouver: with no fan the module "
        "exceeds 40 degC", "(not in the thesis: Fig. 5.2 is the thermostat)", _peak_above(off),
        "fan always on 24 m/s: " + _peak_above(on24), not _holds(off), _holds(on24), -_spare(off), _spare(on24))
    add("cv_thermostat_exceeds", "phev", "5.2", "Calgary-Vancouver: the thermostat exceeds 40 degC",
        "exceeds 40", _peak_above(th), "fan always on 24 m/s (Fig. 5.3): " + _peak_above(on24),
        not _holds(th), _holds(on24), -_spare(th), _spare(on24))
    add("cv_always_on_holds", "phev", "5.3", "Calgary-Vancouver: the fan always on at 24 m/s stays below 40 degC "
        "where the thermostat does not", "below 40", _peak_above(on24), "thermostat (Fig. 5.2): " + _peak_above(th),
        _holds(on24), not _holds(th), _spare(on24), -_spare(th))
    for key, v in (("cv_dp24", 24), ("cv_dp8", 8)):
        d = R[key]
        add(f"{key}_holds", "phev", "5.4" if v == 24 else "5.5", f"Calgary-Vancouver: DP with V_max {v} m/s holds "
            "40 degC where the thermostat at 24 m/s fails" + (" (the fan can be downsized)" if v == 8 else ""),
            "holds 40", f"{_peak_above(d)}, effort {d['fan_effort_m2ps']:.3g} m^2/s ({_effort_pct(d, on24):+.0f} % "
            "vs always-on 24)", "thermostat: " + _peak_above(th), _holds(d), not _holds(th), _spare(d), -_spare(th),
            _effort_pct(d, on24), note=("always-on 8 m/s: " + _peak_above(on8)) if v == 8 else "")
    n, n2 = R["cv_nmpc"], R["cv_nmpc_n200"]
    add("cv_nmpc_table51", "phev", "5.20, Table 5.1", "Calgary-Vancouver: NMPC (N_p 800, w2 0) holds 40 degC "
        "where the thermostat fails", "holds 40", f"{_peak_above(n)}, effort {n['fan_effort_m2ps']:.3g} "
        f"({_effort_pct(n, on24):+.0f} % vs always-on 24)", "thermostat: " + _peak_above(th),
        _holds(n), not _holds(th), _spare(n), -_spare(th), _effort_pct(n, on24))
    dpk = n2["peak_temp_c"] - n["peak_temp_c"]
    add("cv_longer_horizon", "phev", "5.19", "Calgary-Vancouver: a longer NMPC horizon gives a lower temperature "
        "(N_p 800 vs 200)", "N_p 800 lower", f"N_p 800: {_peak_above(n)}", f"N_p 200: {_peak_above(n2)}",
        n["time_above_limit_s"] < n2["time_above_limit_s"] or dpk > 0.05, True, dpk,
        note="the baseline is the shorter horizon itself; margin = N_p 200 peak - N_p 800 peak")
    fails = {k: R[k] for k in ("us06_thermostat", "us06_always24", "us06_always50")}
    holds = {k: R[k] for k in ("us06_always100", "us06_always120")}
    add("us06_small_fans_fail", "phev", "5.1", "4xUS06: thermostat and always-on at 24 and 50 m/s exceed 40 degC",
        "exceed 40", "; ".join(f"{k.split('_')[1]}: {_peak(r)}" for k, r in fails.items()),
        "; ".join(f"{k.split('_')[1]}: {_peak(r)}" for k, r in holds.items()),
        all(not _holds(r) for r in fails.values()), any(_holds(r) for r in holds.values()),
        min(-_spare(r) for r in fails.values()), max(_spare(r) for r in holds.values()))
    a50 = R["us06_always50"]
    add("us06_big_fans_hold", "phev", "5.1", "4xUS06: the fan always on at 100 and 120 m/s holds 40 degC where "
        "50 m/s does not", "below 40", "; ".join(f"{k.split('_')[1]}: {_peak(r)}" for k, r in holds.items()),
        f"always on 50: {_peak(a50)}", all(_holds(r) for r in holds.values()), not _holds(a50),
        min(_spare(r) for r in holds.values()), -_spare(a50),
        note="the declared tuning contrast: the open parameter (HV SOC-return gain) was chosen on it")
    u, ut4 = R["us06_nmpc120"], R["us06_thermostat"]
    add("us06_nmpc_upsized", "phev", "5.15-5.18", "4xUS06: NMPC with the upsized fan (120 m/s) holds 40 degC "
        "where the thermostat fails", "holds 40", f"{_peak_above(u)}, effort {u['fan_effort_m2ps']:.3g} "
        f"({_effort_pct(u, R['us06_always120']):+.0f} % vs always-on 120)", "thermostat: " + _peak_above(ut4),
        _holds(u), not _holds(ut4), _spare(u), -_spare(ut4), _effort_pct(u, R["us06_always120"]))
    hs = [R[f"us06_nmpc120_n{k}"] for k in HORIZONS]
    on_s = [r["first_fan_on_s"] for r in hs]
    mono = all(b["peak_temp_c"] <= a["peak_temp_c"] + 0.05 for a, b in zip(hs, hs[1:]))
    add("horizon_effect", "phev", "5.11, 5.16-5.17", "4xUS06 (V_max 120, w1 10, w2 0): longer horizons start the "
        "fan earlier and lower the peak", "earlier, lower",
        ", ".join(f"N {k}: on {r['first_fan_on_s']:.0f} s, peak {r['peak_temp_c']:.2f}" for k, r in zip(HORIZONS, hs)),
        "N_p 10 (the shortest horizon)", mono and on_s[-1] < on_s[0] and hs[-1]["peak_temp_c"] < hs[0]["peak_temp_c"]
        - 0.2, True, hs[0]["peak_temp_c"] - hs[-1]["peak_temp_c"],
        note="the baseline is the shortest horizon; 'lower' needs > 0.2 K; with w2 = 0 and T_ref = T_act = the "
             "start temperature every horizon runs the fan at V_max from the first heat")
    uo, ut, un = R["udds_off"], R["udds_rule_mil"], R["udds_nmpc"]
    add("udds_thermostat_switches_on", "phev", "5.10", "UDDS from 25 degC: the thermostat switches on",
        "switches on", f"effort {ut['fan_effort_m2ps']:.3g} m^2/s, {_peak_above(ut)}",
        f"no fan: {_peak(uo)} (crosses the 35 degC switch-on)", ut["fan_effort_m2ps"] > 0, uo["peak_temp_c"] > 35.0,
        baseline_margin_k=uo["peak_temp_c"] - 35.0, note="margin: K the fan-off run passes the 35 degC switch-on")
    add("udds_city_thermostat_holds", "phev", "5.1.1, 5.2.1", "UDDS: the thermostat works well in city driving "
        "(holds 40 degC where no fan does not)", "holds 40", f"thermostat: {_peak_above(ut)}",
        f"no fan: {_peak_above(uo)}", _holds(ut), not _holds(uo), _spare(ut), -_spare(uo))
    ratio = un["fan_effort_m2ps"] / ut["fan_effort_m2ps"] if ut["fan_effort_m2ps"] > 0 else math.nan
    probes = "; ".join(f"{k.removeprefix('udds_nmpc_')}: effort {_effort_pct(R[k], ut):+.0f} %, peak "
                       f"{R[k]['peak_temp_c']:.1f}" for k in UDDS_NMPC_PROBES if k in R)
    add("udds_nmpc_vs_thermostat", "phev", "5.10, Table 5.1", "UDDS (N_p 10, w1 10, w2 0.001): NMPC ~80 % less fan "
        "than the thermostat, temperature slightly improved", "~80 % less effort, similar peak",
        f"NMPC effort {un['fan_effort_m2ps']:.3g}" + (f" ({100 * (ratio - 1):+.0f} %)" if math.isfinite(ratio)
                                                       else " (thermostat never on)")
        + f", peak {un['peak_temp_c']:.1f}", f"thermostat effort {ut['fan_effort_m2ps']:.3g}, peak "
        f"{ut['peak_temp_c']:.1f}", ratio < 0.5 and un["peak_temp_c"] <= ut["peak_temp_c"] + 0.5,
        ut["fan_effort_m2ps"] > 0, ut["peak_temp_c"] + 0.5 - un["peak_temp_c"], effort_pct=100 * (ratio - 1),
        note="probes (why): " + probes)
    ho, ht, hi = R["hot_off"], R["hot_thermostat"], R["hot_inlet_aware"]
    add("hot_cabin_thermostat", "extra", "issue 12 item 6", "Hot cabin (air 38 degC, pack 34 degC, UDDS): the "
        "thesis's thermostat blows hotter air into the pack", "(not in the thesis)",
        f"thermostat peak {ht['peak_temp_c']:.2f} degC ({ht['peak_temp_c'] - ho['peak_temp_c']:+.2f} K vs no fan)",
        f"no fan {ho['peak_temp_c']:.2f} degC; inlet-aware (margin 1 K) {hi['peak_temp_c']:.2f} degC, "
        f"effort {hi['fan_effort_m2ps']:.3g} vs {ht['fan_effort_m2ps']:.3g}",
        ht["peak_temp_c"] > ho["peak_temp_c"] + 0.01, hi["peak_temp_c"] < ht["peak_temp_c"] - 0.01,
        ht["peak_temp_c"] - ho["peak_temp_c"], ht["peak_temp_c"] - hi["peak_temp_c"],
        note="reproduced = the thermostat heats the pack against no fan and the inlet-aware one does not")
    en, ep = R["ev_nmpc"], R["ev_pid"]
    add("ev_nmpc_vs_pid", "ev", "5.24-5.25", "RAV4 EV FTP-75: NMPC reaches 25 degC with less tempering energy than "
        "PID", "less energy, more SOC", f"NMPC {en['tempering_energy_wh']:.1f} Wh, SOC {en['final_soc']:.4f}",
        f"PID {ep['tempering_energy_wh']:.1f} Wh, SOC {ep['final_soc']:.4f}",
        en["tempering_energy_wh"] < ep["tempering_energy_wh"] and en["final_soc"] > ep["final_soc"],
        en["final_temp_c"] >= 24.9 and ep["final_temp_c"] >= 24.9, note="the EV pack is the same on both sets")
    return out


def _sens_cell(r: dict) -> dict:
    return {"peak_temp_c": r["peak_temp_c"], "time_above_limit_s": r["time_above_limit_s"],
            "stopped_at_95c": r["stopped_at_95c"], "rms_current_a": r.get("rms_current_a", math.nan)}


def sensitivity(runs: dict) -> list[dict]:
    """Calgary-Vancouver under each policy: the route's grade, the cabin air, the EV-mode start,
    the open parameter; then 4xUS06 always-on 50/100 m/s under the open parameter and EV mode."""
    pols = [p for p, _ in SENS_POLICIES]

    def row(table, case, keys):
        return {"table": table, "case": case, **{pol: _sens_cell(runs[k]) for pol, k in keys.items() if k in runs}}

    rows = [row("cv", CV_VARIANTS[0][1] + ", HV mode, cabin 25 degC, open parameter 152 kW",
                dict(zip(pols, ("cv_off", "cv_thermostat", "cv_always24", "cv_always8"))))]
    rows += [row("cv", label, {pol: f"sens_{cyc}_{pol}" for pol in pols}) for cyc, label in CV_VARIANTS[1:]]
    rows += [row("cv", f"cabin {c:g} degC", {pol: f"sens_cabin{c:g}_{pol}" for pol in pols})
             for c in SENSITIVITY_CABIN_C if c != 25.0]
    rows.append(row("cv", "EV mode from SOC 0.85, then HV (cd_then_cs)", {pol: f"sens_cv_ev_start_{pol}"
                                                                         for pol in pols}))
    rows += [row("cv", f"open parameter {scale / 1e3:g} kW", {"off": f"sens_open{scale / 1e3:g}k_cv_off"})
             for scale in OPEN_LADDER_W if scale != OPEN_DEFAULT_W]
    for scale in OPEN_LADDER_W:
        keys = {f"always{v}": (f"us06_always{v}" if scale == OPEN_DEFAULT_W else
                               f"sens_open{scale / 1e3:g}k_us06_always{v}") for v in (50, 100)}
        rows.append(row("us06", f"open parameter {scale / 1e3:g} kW (HV)" + (" **(chosen)**" if scale ==
                                                                            OPEN_DEFAULT_W else ""), keys))
    rows.append(row("us06", "EV mode from SOC 0.85 (cd_then_cs)",
                    {f"always{v}": f"sens_us06_ev_mode_always{v}" for v in (50, 100)}))
    return rows


def current_table() -> list[dict]:
    """Cell RMS, peaks and the share of Joule heat above 100 A per cycle and energy management
    (the powertrain alone, 25 degC, SOC 0.85; the same on both parameter sets)."""
    import numpy as np

    from plant_sim.drive_cycles import DriveCycle
    from plant_sim.vehicle import Powertrain

    rows = []
    for cyc in ("udds", "4xus06", CV, f"{CV}_linear", f"{CV}_7pct"):
        for em in ("cd_then_cs", "charge_sustaining"):
            pr = Powertrain(energy_management=em).current_profile(DriveCycle.load(cyc), 0.85, 25.0)
            i = pr.current_a
            heat = i * i
            rows.append({"cycle": cyc, "energy_management": em, "packaged": em == energy_management_for(cyc),
                         "rms_current_a": pr.rms_current_a, "peak_discharge_a": float(i.max()),
                         "peak_charge_a": float(i.min()),
                         "heat_above_100a": float(heat[np.abs(i) > 100.0].sum() / heat.sum()),
                         "time_above_100a_s": float(np.sum(np.abs(i) > 100.0)),
                         "soc_range": [float(pr.soc.min()), float(pr.soc.max())], "final_soc": pr.final_soc,
                         "friction_brake_kwh": float(-pr.friction_brake_power_w.sum() / 3.6e6)})
    return rows


def run_all(parameters: str, workers: int = 2, only: list[str] | None = None, *, scheduler: str | None = None,
            progress: bool = False) -> dict:
    """Every run of one parameter set: on Dask (``scheduler``, or a LocalCluster of ``workers``
    processes) unless ``workers`` is 1 without a scheduler.  ``jobs`` in the result is the number
    of workers that ran them."""
    specs = run_specs(parameters)
    if only:
        specs = {k: v for k, v in specs.items() if k in only}
    t0 = time.perf_counter()
    keys = sorted(specs, key=lambda k: specs[k][0] != "mil")        # long MIL runs first
    if workers > 1 or scheduler:
        from .campaign import _run_on_dask

        done, used = {}, {"workers": workers}

        def count_workers(client):
            used["workers"] = len(client.scheduler_info()["workers"])

        _run_on_dask([((specs[k],), {}, k) for k in keys], done.__setitem__, scheduler=scheduler, workers=workers,
                     label=f"findings ({parameters})", progress=progress, on_client=count_workers, fn=_run)
        results = {k: done[k] for k in keys}          # the committed JSON's order, whatever finished first
        workers = used["workers"]
    else:
        results = {k: _run(specs[k]) for k in keys}
    wall = time.perf_counter() - t0
    return {"parameters": parameters, "runs": results, "wall_s": wall,
            "load_avg": list(os.getloadavg()), "jobs": workers}


def _fmt_k(x) -> str:
    return f"{x:+.1f} K" if isinstance(x, (int, float)) and math.isfinite(x) else "-"


def _verdict(f) -> str:
    if f["reproduced"]:
        return "reproduced" + (" (**fragile**)" if f["fragile"] else "")
    if not f["ours_as_thesis"]:
        return "**not reproduced**"
    return "**not discriminating** (baseline behaves the same)"


def _md_table(rows: list[dict], parameters: str) -> str:
    lines = [f"| finding (`{parameters}` set) | thesis | ours | baseline (the thesis's contrast) | margin ours / "
             "baseline | verdict |", "|---|---|---|---|---|---|"]
    for group, title in (("phev", None), ("extra", "extras (not thesis findings, outside the tally)"),
                         ("ev", "RAV4 EV (outside the PHEV tally)")):
        sel = [f for f in rows if f.get("group", "phev") == group]
        if title and sel:
            lines.append(f"| *{title}* | | | | | |")
        for f in sel:
            ref = f"Fig. {f['figure']}" if f["figure"][:1].isdigit() else f["figure"]
            m = f"{_fmt_k(f.get('margin_k'))} / {_fmt_k(f.get('baseline_margin_k'))}"
            e = f.get("effort_pct", math.nan)
            if isinstance(e, (int, float)) and math.isfinite(e):
                m += f"; effort {e:+.0f} %"
            lines.append(f"| {f['claim']} ({ref}) | {f['thesis']} | {f['ours']} | {f['baseline']} | {m} "
                         f"| {_verdict(f)} |")
    notes = [f"- `{f['id']}`: {f['note']}" for f in rows if f.get("note")]
    return "\n".join(lines + ([""] + notes if notes else []))


def _cell(r) -> str:
    return (f">= {STOP_C:g} (stopped)" if r["stopped_at_95c"] else f"{r['peak_temp_c']:.1f}") + \
        f" / {r['time_above_limit_s']:.0f} s"


def _md_sensitivity(rows: list[dict], parameters: str) -> str:
    lines = [f"| Calgary-Vancouver (`{parameters}`): peak degC / time above 40 | no fan | thermostat "
             "| always on 24 m/s | always on 8 m/s |", "|---|---|---|---|---|"]
    for r in rows:
        if r.get("table", "cv") == "cv":
            lines.append(f"| {r['case']} | " + " | ".join(_cell(r[p]) if p in r else "-" for p in
                                                        ("off", "thermostat", "always", "always8")) + " |")
    us = [r for r in rows if r.get("table") == "us06"]
    if us:
        lines += ["", f"| 4xUS06 (`{parameters}`): peak degC / time above 40 | always on 50 m/s | always on 100 m/s "
                  "| cell RMS |", "|---|---|---|---|"]
        lines += [f"| {r['case']} | {_cell(r['always50'])} | {_cell(r['always100'])} | "
                  f"{r['always50']['rms_current_a']:.1f} A |" for r in us]
    return "\n".join(lines)


def _md_currents(rows: list[dict]) -> str:
    names = {"cd_then_cs": "EV mode, then HV", "charge_sustaining": "HV (charge-sustaining)"}
    lines = ["| cycle | energy management | cell RMS | peak discharge / charge | time / heat above 100 A "
             "| SOC min-max | to friction/engine braking |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        em = names[r["energy_management"]] + (" **(packaged)**" if r["packaged"] else "")
        lines.append(f"| {r['cycle']} | {em} | {r['rms_current_a']:.1f} A | {r['peak_discharge_a']:.0f} / "
                     f"{r['peak_charge_a']:.0f} A | {r['time_above_100a_s']:.0f} s / "
                     f"{100 * r['heat_above_100a']:.0f} % "
                     f"| {r['soc_range'][0]:.2f}-{r['soc_range'][1]:.2f} | {r['friction_brake_kwh']:.2f} kWh |")
    return "\n".join(lines)


def _tally(rep: dict) -> tuple[int, int, int]:
    phev = [f for f in rep["findings"] if f.get("group", "phev") == "phev"]
    return sum(f["reproduced"] for f in phev), len(phev), sum(f["reproduced"] and f["fragile"] for f in phev)


def _md_side_by_side(report: dict) -> str:
    sets = list(report["sets"])
    lines = ["| finding | " + " | ".join(f"`{s}`: margin ours / baseline, verdict" for s in sets) + " |",
             "|---|" + "---|" * len(sets)]
    first = report["sets"][sets[0]]["findings"]
    for i, f in enumerate(first):
        cells = []
        for s in sets:
            g = report["sets"][s]["findings"][i]
            cells.append(f"{_fmt_k(g.get('margin_k'))} / {_fmt_k(g.get('baseline_margin_k'))}, {_verdict(g)}")
        lines.append(f"| {f['id']} ({f.get('group', 'phev')}) | " + " | ".join(cells) + " |")
    lines.append("| **PHEV thesis findings reproduced** | " + " | ".join(
        "**{} of {}** ({} fragile)".format(*_tally(report["sets"][s])) for s in sets) + " |")
    return "\n".join(lines)


def _by_id(rep: dict) -> dict:
    return {f["id"]: f for f in rep["findings"]}


def _said(ok: bool, yes: str, no: str) -> str:
    return yes if ok else no


def discussion(report: dict) -> str:
    """'What the tables say' for the thesis set: the README's prose under the tables, its every
    number taken from the report (so the drift test of the block covers the prose too)."""
    from plant_sim.params import PRIUS_PHV_PACK

    rep = report["sets"].get("thesis")
    if rep is None:
        return ""
    R, F = rep["runs"], _by_id(rep)
    cur = {(r["cycle"], r["packaged"]): r for r in report.get("currents", [])}
    rms = {c: cur[(c, True)]["rms_current_a"] for c in ("4xus06", "udds") if (c, True) in cur}
    em = {"charge_sustaining": "HV mode", "cd_then_cs": "EV mode, then HV"}
    open_rows = {k: R.get(f"sens_open{k / 1e3:g}k_us06_always50") for k in OPEN_LADDER_W if k < OPEN_DEFAULT_W}
    held50 = [f"{k / 1e3:g}" for k, r in open_rows.items() if r and _holds(r)]
    ut, un = R["udds_rule_mil"], R["udds_nmpc"]
    un_pct = _effort_pct(un, ut)
    probe = {k.removeprefix("udds_nmpc_"): (_effort_pct(R[k], ut), R[k]["peak_temp_c"]) for k in UDDS_NMPC_PROBES}
    us06_ok = F["us06_small_fans_fail"]["reproduced"] and F["us06_big_fans_hold"]["reproduced"]
    udds_ok = F["udds_city_thermostat_holds"]["reproduced"]
    cv_ids = [i for i in F if i.startswith("cv_") and F[i]["group"] == "phev"]
    cv_rep = sum(F[i]["reproduced"] for i in cv_ids)
    lines = ["What the tables say (the thesis set; the currents are the same on both sets, which differ in the "
             "thermal scale only; generated from the JSON like the tables):", ""]
    lines.append(
        f"* **4×US06 ({em[energy_management_for('4xus06')]}, cell RMS {rms.get('4xus06', math.nan):.0f} A, "
        f"{PRIUS_PHV_PACK.discharge_power_limit_w / 1e3:.0f} kW pack)**: "
        + _said(us06_ok, "the thesis's Fig. 5.1 holds: the thermostat and always-on 24 and 50 m/s exceed 40 °C, "
                         "100 and 120 m/s hold.", "the thesis's Fig. 5.1 does not hold (see its rows).")
        + " The 50/100 m/s pair is the one declared tuning contrast (the open parameter was chosen on it"
        + (f": at {' and '.join(held50)} kW 50 m/s holds, see the sensitivity table" if held50 else "")
        + "), so it is not independent evidence; the thermostat/24 m/s rows and the NMPC with the upsized fan are.")
    lines.append(
        f"* **UDDS ({em[energy_management_for('udds')]}, RMS {rms.get('udds', math.nan):.0f} A)**: "
        + _said(udds_ok, "the thermostat switches on and holds 40 °C where no fan exceeds it (the thesis's \"works "
                         f"well in city driving\"), {F['udds_city_thermostat_holds']['margin_k']:.1f} K to spare.",
                "the thermostat does not hold 40 °C where no fan exceeds it (see its row).")
        + " The NMPC row " + _said(F["udds_nmpc_vs_thermostat"]["reproduced"], "reproduces.",
                                   "does not reproduce, and the probes measure why")
        + f": at N_p 10, w1 10, w2 0.001 and T_ref = T_act = 25 °C the NMPC spends {un_pct:+.0f} % fan against "
        f"the thermostat (peak {un['peak_temp_c']:.1f} vs {ut['peak_temp_c']:.1f} °C); T_act 35 °C gives "
        f"{probe['tact35'][0]:+.0f} %, T_ref 33 °C {probe['tref33'][0]:+.0f} %, a w2 1000× larger "
        f"{probe['w2x1000'][0]:+.0f} % with a peak of {probe['w2x1000'][1]:.1f} °C: the thesis's \"~80 % less fan, "
        "temperature slightly improved\" needs both at once.")
    lines.append(
        f"* **Calgary–Vancouver: {cv_rep} of its {len(cv_ids)} findings reproduce, and the current-scale table "
        "measures why.** Each of the thesis's open-loop contrasts is a threshold on a scale k of the trip's cell "
        "current (eq. 3.21's heat goes with k²; `btms_hil.current_scale` bisects the plant runs); the three "
        "Calgary–Vancouver contrasts (the thermostat exceeds 40 °C, the fan always on at 24 and at 8 m/s holds it) "
        "can hold together only inside that table's window of k. Where k = 1, the car as it drives, lies "
        "outside it, no controller on this plant can show the thesis's contrast: the gap is the currents', "
        f"not the controllers'. In HV mode (packaged) the engine carries the cruise and the climbs as a gen-3 "
        f"hybrid does; with no fan the module peaks at {R['cv_off']['peak_temp_c']:.1f} °C, below the "
        "thermostat's 35 °C, so the thermostat never acts and every CV contrast (always-on, DP 24/8, NMPC "
        "against the thermostat; the longer horizon) has nothing to discriminate. Starting in EV mode instead, "
        f"the fan always on at 24 m/s peaks at {R['sens_cv_ev_start_always']['peak_temp_c']:.1f} °C. The grade, "
        "the cabin air and the open parameter do not close the gap (sensitivity table). We did not scale the "
        "currents to the finding: the table is a measurement, not a calibration.")
    lines.append(
        "* The horizon row at the thesis's settings (w2 = 0) " + _said(
            F["horizon_effect"]["reproduced"], "reproduces.",
            "does not reproduce: with no price on the fan and T_ref = T_act = the start temperature every "
            "horizon runs the fan at V_max from the first heat."))
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """The findings tables of one or more parameter sets (report: {'sets': {name: {...}}})."""
    parts = []
    if len(report["sets"]) > 1:
        parts += [_md_side_by_side(report), ""]
    if report.get("currents"):
        parts += ["Cell currents of the powertrain (25 degC, SOC 0.85; the same on both sets):", "",
                  _md_currents(report["currents"]), ""]
    if report.get("current_scale"):
        from . import current_scale

        parts += [current_scale.markdown(report["current_scale"]), ""]
    for name, rep in report["sets"].items():
        parts.append(_md_table(rep["findings"], name))
        parts.append("")
        parts.append(_md_sensitivity(rep["sensitivity"], name))
        parts.append("")
        n, total, fragile = _tally(rep)
        parts.append(f"`{name}`: {n} of {total} PHEV thesis findings reproduced ({fragile} fragile, margin < "
                     f"{FRAGILE_K:g} K); extras and the EV row apart (wall {rep['wall_s']:.0f} s with {rep['jobs']} "
                     f"workers, load {rep['load_avg'][0]:.1f}).")
        parts.append("")
    text = discussion(report)
    if text:
        parts += [text, ""]
    return "\n".join(parts).rstrip() + "\n"


def readme_block(report: dict) -> str:
    return (f"{MARK_BEGIN}\n<!-- generated by `btms findings --parameters thesis public --readme README.md` "
            f"from findings.json; do not edit -->\n" + markdown(report) + MARK_END)


def update_readme(path: Path, report: dict) -> None:
    text = path.read_text()
    pat = re.compile(re.escape(MARK_BEGIN) + ".*?" + re.escape(MARK_END), re.S)
    if not pat.search(text):
        raise SystemExit(f"{path}: no {MARK_BEGIN} ... {MARK_END} block to replace")
    path.write_text(pat.sub(lambda _: readme_block(report), text))


def _current_scale(report: dict) -> dict | None:
    """The current-scale windows of the thesis contrasts (on the ``thesis`` set, when it ran)."""
    from . import current_scale

    return current_scale.probe("thesis") if "thesis" in report["sets"] else None


COMMITTED_JSON = Path(__file__).resolve().parent / "data" / "findings.json"


def main(argv=None) -> int:
    ap = ArgumentParser(prog="btms findings", description=__doc__.splitlines()[0])
    ap.add_argument("--parameters", nargs="+", default=["thesis"], choices=("thesis", "public"),
                    help="parameter set(s) to run (default thesis)")
    ap.add_argument("--out", help="run folder for findings.json and findings.md (default runs/<time>_findings)")
    ap.add_argument("--force", action="store_true", help="replace an existing run folder")
    ap.add_argument("--workers", "--jobs", type=int, default=2, dest="workers",
                    help="Dask LocalCluster worker processes (default 2; 1: run here, one after another)")
    ap.add_argument("--scheduler", help="run on an existing Dask cluster (tcp://HOST:8786) instead")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--readme", help="rewrite the findings block of this README from the results")
    ap.add_argument("--from-json", metavar="FILE",
                    help="render the tables (and --readme) from an existing findings.json instead of running")
    args = ap.parse_args(argv)
    if args.from_json:
        path = Path(args.from_json)
        report = json.loads(path.read_text())
        for rep in report["sets"].values():          # verdicts from the stored runs, current rules
            rep["findings"] = findings(rep["runs"])
            rep["sensitivity"] = sensitivity(rep["runs"])
        report["currents"] = current_table()
        report["current_scale"] = _current_scale(report)
        path.write_text(json.dumps(report, indent=1, default=float) + "\n")
        path.with_suffix(".md").write_text(markdown(report))
        print(markdown(report))
        if args.readme:
            update_readme(Path(args.readme), report)
            print(f"rewrote the findings block of {args.readme}")
        return 0
    if args.workers < 1:
        print(f"btms findings: --workers (--jobs): must be >= 1 (got {args.workers})", file=sys.stderr)
        return 2
    folder = RunFolder(args.out or default_run_dir("findings"), force=args.force)   # refused now, not after the runs
    report = {"sets": {}, "currents": current_table()}
    for p in args.parameters:
        try:
            rep = run_all(p, args.workers, scheduler=args.scheduler, progress=not args.quiet)
        except BtmsError as exc:          # e.g. no dask installed, an unreachable scheduler
            print(f"btms findings: {exc}", file=sys.stderr)
            return 2
        rep["findings"] = findings(rep["runs"])
        rep["sensitivity"] = sensitivity(rep["runs"])
        report["sets"][p] = rep
        print(f"{p}: {len(rep['runs'])} runs in {rep['wall_s']:.0f} s (load {rep['load_avg'][0]:.1f})", flush=True)
    report["current_scale"] = _current_scale(report)
    with folder:
        out = folder.path
        (out / "findings.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
        md = markdown(report)
        (out / "findings.md").write_text(md)
    print(md)
    if args.readme:
        update_readme(Path(args.readme), report)
        print(f"rewrote the findings block of {args.readme}")
    print(f"wrote {out}/findings.json, findings.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
