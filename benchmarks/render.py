#!/usr/bin/env python
"""Tables of benchmarks/README.md and the headline paragraph of README.md, from JSON.

    .venv/bin/python benchmarks/render.py            # rewrite both READMEs from the committed JSON
    .venv/bin/python benchmarks/render.py --check    # exit 1 if a README differs from what the JSON renders

Inputs: benchmarks/results.json (``bench_nmpc.py --json``), benchmarks/hil_results.json
(``hil_numbers.py --json``), benchmarks/netns_results.json (``bench_netns.py --json``) and
benchmarks/hil_experiment.json (``hil_experiment.py --json``: README.md's block ``hil-experiment``) and
benchmarks/plant_results.json (``bench_plant.py --json``: benchmarks/README.md's block ``plant``).
Each README keeps its text; only the parts between
``<!-- bench:begin NAME -->`` and ``<!-- bench:end NAME -->`` are generated.  Nothing here
measures anything, so the output is a pure function of the JSON (tests/test_bench_numbers.py
checks the committed READMEs against it).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results.json"
HIL_RESULTS = HERE / "hil_results.json"
NETNS_RESULTS = HERE / "netns_results.json"
EXPERIMENT_RESULTS = HERE / "hil_experiment.json"
PLANT_RESULTS = HERE / "plant_results.json"
REALTIME_RESULTS = HERE / "realtime_results.json"
BENCH_README = HERE / "README.md"
MAIN_README = ROOT / "README.md"


# ------------------------------------------------------------------ formatting
def fmt_ms(x):
    """Seconds -> ms with 3-4 significant digits ('-' when not measured)."""
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x * 1e3:.4f}" if x < 1e-2 else (f"{x * 1e3:.2f}" if x < 1.0 else f"{x * 1e3:.0f}")


def ms3(x):
    """Seconds -> ms, 3 significant digits, for prose and condensed tables."""
    if x is None or not math.isfinite(x):
        return "-"
    v = x * 1e3
    return f"{v:.3g}" if v < 1000 else f"{v:.0f}"


def e1(x):
    return "-" if x is None else ("0" if x == 0 else f"{x:.1e}")


def _load(xs):
    return ", ".join(f"{x:.1f}" for x in xs)


def wrap(text: str) -> str:
    """Prose at the READMEs' line width (tables are left alone); a number keeps its unit
    on its line (no-break space: textwrap only breaks at ASCII whitespace)."""
    text = re.sub(r"(\d) (ms|s|K|%|µs|min|A)(?=[\s,.;:)]|$)", "\\1\u00a0\\2", text)
    return textwrap.fill(text, width=96, break_long_words=False, break_on_hyphens=False)


def _duration(s: float) -> str:
    return f"{s / 60:.0f} min" if s >= 120 else f"{s:.0f} s"


def _rows(data, solver=None, n=None, scenario=None, key="windows"):
    return [r for r in data[key] if (solver is None or r["solver"] == solver) and (n is None or r["n"] == n)
            and (scenario is None or r["scenario"] == scenario)]


# ------------------------------------------------------------------ targets (printed by the benchmark too)
def check_targets(data) -> list[str]:
    """The performance targets of issue 6.  Wall-clock p99 on a shared machine includes
    preemption by other processes (a scheduler slice hits ~1 % of the samples when the
    cores are oversubscribed), so the thread CPU time p99 is given next to it."""
    out = []
    horizons = data["settings"]["horizons"]
    whole = data["whole"]
    for n in sorted({400, horizons[-1]}):
        for solver, target in (("fast", "1 ms"), ("rti", "0.2 ms")):
            for label, sel in (("whole runs", [x for x in whole if x["solver"] == solver and x["n"] == n]),
                               ("windows", _rows(data, solver, n))):
                if sel:
                    out.append(f"{solver:<5} p99 at N_p={n} ({label}, worst scenario): wall "
                               f"{fmt_ms(max(r['p99_s'] for r in sel))} ms, cpu "
                               f"{fmt_ms(max(r['cpu_p99_s'] for r in sel))} ms (target <= {target} at N_p=400)")
    for other, need in (("do-mpc", 20.0), ("ipopt-ss", 10.0), ("ipopt-ms", 10.0), ("sqp-ss", None),
                        ("sqp-ms", None)):
        for n in [n for n in horizons if n >= 200]:
            rs = _rows(data, other, n)
            if not rs:
                continue
            wp, wm, wc = (min(r[k] for r in rs) for k in ("x_p99", "x_med", "x_cpu"))
            eq = max(abs(r["dJ"]) for r in rs)
            verdict = "" if need is None else (
                f" (target >= {need:.0f}x at equal cost: {'met' if min(wp, wc) >= need and eq <= 1e-3 else 'NOT met'})")
            out.append(f"{other:<8} / fast at N_p={n}: slower by >= {wp:.0f}x (p99 wall), {wm:.0f}x (median), "
                       f"{wc:.0f}x (p99 cpu); |dJ| <= {eq:.1e}{verdict}")
    for x in whole:
        if x["scenario"].startswith("us06x4") and x["n"] == 400:
            out.append(f"whole 4xUS06 run ({x['steps']} steps) N_p=400 {x['solver']:<6} {x['scenario']}: "
                       f"{x['wall_s']:.2f} s (target <= 2 s)")
    for d in data["dp"]:
        rel = "" if d["fast400_rel"] is None else f", fast N_p=400 closed loop J/J_DP - 1 = {d['fast400_rel']:+.2e}"
        out.append(f"DP over {d['scenario']} ({d['steps']} samples, {d['levels']} fan levels, default grid): "
                   f"{d['wall_s']:.2f} s (target <= 5 s for 4xUS06), J_DP {d['J_dp']:.6g}{rel}")
    return out


# ------------------------------------------------------------------ the benchmark's own table lines
WINDOW_HEADER = (f"{'scenario':<11} {'N':>4} {'steps':>5} {'solver':<9} {'setup_s':>7} {'med_ms':>8} {'p99_ms':>8} "
                 f"{'max_ms':>8} {'cpu_p99':>8} {'J':>12} {'dJ':>9} {'x p99':>7} {'x med':>7} {'x cpu':>7} "
                 f"{'maxit':>5} {'fail':>4} {'warn':>4} {'reinit':>6}")
WHOLE_HEADER = (f"{'scenario':<11} {'N':>4} {'steps':>5} {'solver':<9} {'wall_s':>7} {'med_ms':>8} {'p99_ms':>8} "
                f"{'max_ms':>8} {'cpu_p99':>8} {'J':>12} {'dJ':>9} {'reinit':>6} {'modul':>5}")


def _f(x, spec):
    return "-" if x is None else format(x, spec)


def window_line(r) -> str:
    shown = f"{r['done']}*" if r["done"] < r["steps"] else f"{r['steps']}"
    return (f"{r['scenario']:<11} {r['n']:>4} {shown:>5} {r['solver']:<9} {r['setup_s']:>7.2f} {fmt_ms(r['med_s']):>8} "
            f"{fmt_ms(r['p99_s']):>8} {fmt_ms(r['max_s']):>8} {fmt_ms(r['cpu_p99_s']):>8} {r['J']:>12.6g} "
            f"{r['dJ']:>9.1e} {_f(r['x_p99'], '>7.1f')} {_f(r['x_med'], '>7.1f')} {_f(r['x_cpu'], '>7.1f')} "
            f"{r['maxit']:>5} {r['fail']:>4} {r['warn']:>4} {'-' if r['reinit'] is None else r['reinit']:>6}")


def whole_line(x) -> str:
    return (f"{x['scenario']:<11} {x['n']:>4} {x['steps']:>5} {x['solver']:<9} {x['wall_s']:>7.3f} "
            f"{fmt_ms(x['med_s']):>8} {fmt_ms(x['p99_s']):>8} {fmt_ms(x['max_s']):>8} {fmt_ms(x['cpu_p99_s']):>8} "
            f"{x['J']:>12.6g} {x['dJ']:>9.1e} {'-' if x['reinit'] is None else x['reinit']:>6} "
            f"{_f(x['modulating'], '>5.2f')}")


# ------------------------------------------------------------------ generated README parts
SCEN_LABEL = {"udds_v24": "UDDS, V_max 24", "udds_v50": "UDDS, V_max 50", "us06x4_v24": "4×US06, V_max 24",
              "us06x4_v50": "4×US06, V_max 50", "udds_v24_g1": "UDDS γ 1"}


def _run_line(d) -> str:
    h = d["host"]
    commit = f"commit {h['commit']}" + (" with local changes" if h["dirty"] else "") if h["commit"] else "no git"
    return wrap(f"Run of {d['started']} (`{d['command']}`, {commit}) on {h['machine']}, {h['cpus']} CPUs, python "
            f"{h['python']}, numpy {h['numpy']}, CasADi {h['casadi']}, do-mpc {h['do_mpc']}. The machine is shared "
            f"with other sessions: load average {_load(d['load_start'])} at the start and {_load(d['load_end'])} at "
            f"the end of its {_duration(d['total_wall_s'])}, so wall-clock percentiles include other processes; "
            f"`cpu p99` is the step's own thread CPU time. Timings are reported, never asserted.")


def _one(rows, **kw):
    sel = [r for r in rows if all(r[k] == v for k, v in kw.items())]
    return sel[0] if sel else None


def block_scenarios(d) -> str:
    c = d["currents"]
    mod = [x for x in d["whole"] if x["n"] == 400 and x["solver"] == "fast"]
    parts = "; ".join(f"{SCEN_LABEL[x['scenario']]}: {100 * x['modulating']:.0f} %" for x in mod
                      if x["modulating"] is not None)
    return wrap(f"In the committed run the cell currents are UDDS {c['udds_rms_a']:.1f} A rms ({c['udds_steps']} "
            f"samples) and 4×US06 {c['us06x4_rms_a']:.1f} A rms ({c['us06x4_steps']} samples); the converged "
            f"fan at N_p 400 is strictly inside the box on this share of the active samples of the whole "
            f"trips: {parts}.")


def block_noise(d) -> str:
    z = d["noise"]
    return wrap(f"In the committed run, the same N_p = {z['n']} solve repeated {z['repeats']} times took "
            f"{fmt_ms(z['wall_med_s'])} ms median, {fmt_ms(z['wall_p99_s'])} ms p99 and {fmt_ms(z['wall_p999_s'])} ms "
            f"p99.9 of wall time ({fmt_ms(z['cpu_p99_s'])} ms p99 of CPU time) at a load average of "
            f"{_load(d['load_start'])} (start of the run).")


def _table(head, rows) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def block_results(d) -> str:
    out = [_run_line(d), ""]
    horizons = d["settings"]["horizons"]
    nmax = max(horizons)
    rows = [r for r in d["windows"] if r["scenario"] == "udds_v24_g1" and r["n"] == nmax]
    if rows:
        r0 = rows[0]
        out += [f"**udds_v24_g1 (γ = 1, the fan modulates), N_p = {nmax}, {r0['steps']} samples** (ms; "
                f"`dJ` vs `fast`)", ""]
        out += _table(["solver", "setup s", "median", "p99", "cpu p99", "dJ", "fail", "steps run"],
                      [[r["solver"] + (" (no compiler)" if r["solver"] == "fast-py" else ""), f"{r['setup_s']:.2f}",
                        ms3(r["med_s"]), ms3(r["p99_s"]), ms3(r["cpu_p99_s"]), e1(r["dJ"]), str(r["fail"]),
                        f"{r['done']}" + (" (budget)" if r["done"] < r["steps"] else "")] for r in rows])
        out += ["", wrap("(A negative dJ of RTI/C-GMRES is possible: the closed-loop cost of a window is not "
                         "what each horizon problem minimises.)"), ""]
    wh = [x for x in d["whole"] if x["n"] == 400]
    out += ["**Whole trips, N_p = 400** (every sample; wall = the whole loop incl. the plant step)", ""]
    out += _table(["scenario", "solver", "wall of the run", "median", "p99", "cpu p99", "dJ", "reinit"],
                  [[SCEN_LABEL[x["scenario"]], x["solver"], f"{x['wall_s']:.3g} s", ms3(x["med_s"]), ms3(x["p99_s"]),
                    ms3(x["cpu_p99_s"]), e1(x["dJ"]), "-" if x["reinit"] is None else str(x["reinit"])] for x in wh])
    out += ["", "**Targets** (issue 6), from the same run:", "", "```", *check_targets(d), "```", ""]
    # what the baselines did: failures and CasADi warnings, counted
    bad = [r for r in d["windows"] if r["fail"] or r["warn"]]
    if bad:
        out += ["Baseline failures and CasADi warnings in this run (cells with any):", ""]
        out += _table(["scenario", "N_p", "solver", "failed samples", "warnings", "dJ"],
                      [[r["scenario"], str(r["n"]), r["solver"], f"{r['fail']} of {r['done']}", str(r["warn"]),
                        e1(r["dJ"])] for r in bad])
        out += [""]
    else:
        out += ["No solver failed a sample or printed a CasADi warning in this run.", ""]
    over = [r for r in d["windows"] if r["done"] < r["steps"]]
    if over:
        out += [f"Cells stopped by the {d['settings']['budget_s']:g} s budget: "
                + ", ".join(f"{r['solver']} {r['scenario']} N_p {r['n']} ({r['done']} of {r['steps']})" for r in over)
                + ".", ""]
    full = [f"# windows (steps marked * : stopped by the {d['settings']['budget_s']:g} s budget)", WINDOW_HEADER,
            "-" * len(WINDOW_HEADER), *map(window_line, d["windows"]), "", "# whole closed-loop runs", WHOLE_HEADER,
            "-" * len(WHOLE_HEADER), *map(whole_line, d["whole"])]
    out += ["<details><summary>All rows of that run</summary>", "", "```", *full, "```", "</details>"]
    return "\n".join(out)


def block_profile(d) -> str:
    rows = d["profile"]
    out = [wrap(f"Thread CPU time of single calls (median of repeated calls, C kernel, N_p = {rows[0]['n']}, a UDDS "
           f"γ = 1 sample where {rows[0]['interior_inputs']} of the {rows[0]['n']} inputs are inside the box), "
           f"committed run:"), ""]
    out += _table(["call", "Newton iterations", "cpu median", "per stage and iteration"],
                  [[r["call"], str(r["iterations"]), f"{r['cpu_med_s'] * 1e6:.1f} µs",
                    f"{r['cpu_med_s'] * 1e9 / (r['n'] * max(1, r['iterations'])):.0f} ns"] for r in rows])
    return "\n".join(out)


def block_cgmres(d) -> str:
    cg = [r for r in d["windows"] if r["solver"] == "cgmres"]
    raw = [r for r in d["windows"] if r["solver"] == "cgmres-raw"]
    out = []
    if cg and raw:
        wr = max(raw, key=lambda r: r["dJ"])
        wc = max(cg, key=lambda r: abs(r["dJ"]))
        out += [wrap(f"In the committed run the worst window of raw C/GMRES (`cgmres-raw`) costs {wr['dJ']:+.1e} "
                f"relative to `fast` ({wr['scenario']}, N_p {wr['n']}); with the safeguard the largest |dJ| of "
                f"`cgmres` over all windows is {abs(wc['dJ']):.1e} ({wc['scenario']}, N_p {wc['n']}). Its median "
                f"turnaround is {min(r['x_med'] for r in cg):.1f}x to {max(r['x_med'] for r in cg):.1f}x `fast`'s "
                f"across the windows."), ""]
    sw = d["reinit_sweep"]
    if sw:
        rels = sorted({r["cg_reinit_rel"] for r in sw})
        cases = []
        for r in sw:
            if (r["scenario"], r["n"]) not in cases:
                cases.append((r["scenario"], r["n"]))
        out += ["Closed-loop `J/J_fast - 1` and re-initialisation count over whole trips, per `cg_reinit_rel`:", ""]
        body = []
        for sc, n in cases:
            cells = []
            for rel in rels:
                r = _one(sw, scenario=sc, n=n, cg_reinit_rel=rel)
                cells.append(f"{r['dJ']:+.1e}, {r['reinit']}")
            body.append([f"{SCEN_LABEL[sc]}, N_p {n}", *cells])
        out += _table(["case", *[f"{rel:.0e}" + (" (default)" if rel == 1e-6 else "") for rel in rels]], body)
    return "\n".join(out)


def block_headline(d, hil) -> str:
    nmax = max(d["settings"]["horizons"])
    g = {r["solver"]: r for r in d["windows"] if r["scenario"] == "udds_v24_g1" and r["n"] == nmax}

    def mp(name):
        r = g.get(name)
        return "-" if r is None else f"{ms3(r['med_s'])} / {ms3(r['p99_s'])} ms (CPU p99 {ms3(r['cpu_p99_s'])} ms)"

    us = [x for x in d["whole"] if x["scenario"].startswith("us06x4") and x["n"] == 400 and x["solver"] == "fast"]
    dp = [x for x in d["dp"] if x["scenario"].startswith("us06x4")]
    text = (f"Headline numbers of the full benchmark (`benchmarks/results.json`, {d['started']}; the "
            f"{d['host']['cpus']}-CPU host is shared, load average {_load(d['load_start'])} at the start and "
            f"{_load(d['load_end'])} at the end, so wall times include other processes; N_p = {nmax}, UDDS with "
            f"w2 = 1, same problem and equal cost for every solver), wall-clock median / p99 per step: "
            f"the converged fast "
            f"solver {mp('fast')}, RTI {mp('rti')}, CasADi IPOPT multiple shooting {mp('ipopt-ms')}, single "
            f"shooting {mp('ipopt-ss')}, do-mpc {mp('do-mpc')}")
    if us:
        text += f"; a whole 4×US06 closed loop at N_p 400 takes {max(x['wall_s'] for x in us):.2g} s"
    if dp:
        text += f", DP over 4×US06 {max(x['wall_s'] for x in dp):.2g} s"
    text += "."
    if hil is not None:
        h, c = hil["hil"], hil["comparison"]
        ctrl = hil["controller"]
        text += (f" In the HIL (`benchmarks/hil_results.json`: scenario {hil['scenario']}, {ctrl.get('type')} "
                 f"{ctrl.get('solver', '')} N_p {ctrl.get('horizon', '-')}, {hil['realtime_factor']:g}× real time, "
                 f"{hil['plant_step_s'] * 1e3:g} ms plant step, python-can `virtual`, load average "
                 f"{_load(hil['load_start'])}) the ECU's turnaround p99 was {h['turnaround_p99_ms']:.2f} ms, "
                 f"{h['plant_overruns']} of {h['plant_steps']} plant steps overran at that load, and the "
                 f"largest MIL-vs-HIL temperature difference was {c['max_abs_temp_diff_k']:.1e} K over "
                 f"{c['samples']} samples.")
    return wrap(text)


def _us(s) -> str:
    return "-" if s is None else f"{s * 1e6:.0f}\u00a0µs"


def block_netns(n) -> str:
    """The udp_multicast rig in a private network namespace against bare python-can (bench_netns.py)."""
    r, pp = n["rig"], {p["mode"]: p for p in n["ping_pong"]}
    bare, notif = pp["direct"], pp["notifier"]
    burst = next((p for m, p in pp.items() if m.startswith("notifier+burst")), None)
    text = (f"udp_multicast rig in a private network namespace (`benchmarks/netns_results.json`, "
            f"`{n['command']}`, {n['started']}, {n['host']['cpus']} CPUs shared with other sessions, load "
            f"average {_load(n['load_start'])} at the start and {_load(n['load_end'])} at the end): "
            f"{r['scenario']} ({r['plant_time_s']:.0f} s of {r['cycle'].upper()}, the rule-based thermostat, so "
            f"the solver turnaround is {_us(r['turnaround_p50_s'])} p50) with the {r['plant_step_s'] * 1e3:g} ms "
            f"plant step at {r['realtime_factor']:g}× real time ({r['achieved_factor']:.2f}× achieved"
            f"{', `btms hil --pin-cpus`: plant and ECU on a CPU each' if r.get('pin_cpus') else ''}): "
            f"{r['plant_overruns']} of {r['plant_steps']} plant steps overran (target 0); the ECU's round trip "
            f"(receive stamp of PLANT_STATUS to ECU_FAN_COMMAND sent) was {_us(r['round_trip_p50_s'])} p50, the "
            f"rig's own overhead (round trip minus turnaround, per sample) {_us(r['overhead_p50_s'])} p50 = "
            f"{n['overhead_over_ping_pong_p50']:.1f}× the bare python-can ping-pong round trip between two "
            f"processes on the same bus ({_us(bare['rtt_p50_s'])} p50; target within 3×).")
    st = r.get("stages")
    if st:
        e, p = st["ecu"], st["plant"]
        stage = lambda d, k: _us(d[k][0]) if d.get(k) else "-"     # noqa: E731
        text += (f" Per stage (`--stages`, p50): the ECU's receive of the sample's burst up to its "
                 f"PLANT_STATUS {stage(e, 'kernel stamp -> rx callback')}, its E2E check "
                 f"{stage(e, 'E2E check + decode')}, sampling rule and hand-over to the step "
                 f"{stage(e, 'sampling rule -> queue put')} + {stage(e, 'queue put -> main thread got')}, "
                 f"application {stage(e, 'application step')}, pack {stage(e, 'pack')}, send "
                 f"{stage(e, 'bus.send')}; the plant's steps that overran ({p['overrun steps']}) spent "
                 f"{stage(st['plant_overrun_steps'], 'frames (pack + send)')} sending the period's frames and "
                 f"woke {stage(st['plant_overrun_steps'], 'wake-up lateness')} late (all steps: "
                 f"{stage(p, 'wake-up lateness')}).")
    cold = r.get("pack_wall_s")
    if cold:
        text += (" Code that runs once per period runs out of cold caches here: one ECU_FAN_COMMAND pack "
                 "takes " + ", ".join(f"{_us(v)} {k}" for k, v in cold.items()) + " (wall, median).")
    if burst:
        text += (f" Where it goes, measured in the same run: handing each frame from a python-can Notifier "
                 f"thread to the main thread through a queue (how the ECU node received before it read the "
                 f"bus on its own loop) makes the bare round "
                 f"trip {_us(notif['rtt_p50_s'])}; with the rig's traffic around it (five frames before each "
                 f"trigger, a third process recording) {_us(burst['rtt_p50_s'])}; the application around the "
                 f"controller takes {_us(r['app_overhead_p50_s'])} p50, and the CPU time of the per-frame work "
                 f"is {_us(min(r['cpu_costs_s'].values()))}–{_us(max(r['cpu_costs_s'].values()))} per call, so "
                 f"the rest is waiting for a CPU and for thread and process wake-ups")
        if r.get("cpu_stall_share") is not None:
            text += (f" (during the rig run some task on the host waited for a CPU "
                     f"{100 * r['cpu_stall_share']:.0f} % of the time, /proc/pressure/cpu)")
        text += "."
    return wrap(text)


def blocks(bench, hil, netns=None) -> dict[Path, dict[str, str]]:
    main = {"headline": block_headline(bench, hil)}
    if netns is not None:
        main["netns"] = block_netns(netns)
    return {BENCH_README: {"scenarios": block_scenarios(bench), "noise": block_noise(bench),
                           "results": block_results(bench), "profile": block_profile(bench),
                           "cgmres": block_cgmres(bench)},
            MAIN_README: main}


def _marker(name):
    return (f"<!-- bench:begin {name} (generated by benchmarks/render.py from the JSON: do not edit) -->",
            f"<!-- bench:end {name} -->")


def replace_block(text: str, name: str, body: str, where: str) -> str:
    begin, end = _marker(name)
    pat = re.compile(re.escape(begin) + r"\n.*?\n?" + re.escape(end), re.S)
    if len(pat.findall(text)) != 1:
        raise SystemExit(f"{where}: expected one block '{name}' between {begin} and {end}")
    return pat.sub(lambda _m: f"{begin}\n{body}\n{end}", text)


def rendered(bench, hil, netns=None) -> dict[Path, str]:
    """Each README's full text as the JSON renders it (the netns block only with ``netns``)."""
    out = {}
    for path, parts in blocks(bench, hil, netns).items():
        text = path.read_text()
        for name, body in parts.items():
            text = replace_block(text, name, body, str(path))
        out[path] = text
    return out


# ------------------------------------------------------------------ the thesis's HIL experiment (hil_experiment.py)
_WHERE = {"vm": "VM, SocketCAN vcan0", "host": "host, udp_multicast (netns)"}


def _ms(x):
    return "-" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.0f}")


def block_hil_experiment(exp) -> str:
    """README.md's table of the thesis's HIL experiment, from benchmarks/hil_experiment.json."""
    if not exp or not exp.get("runs"):
        return "(not measured yet: run benchmarks/hil_experiment.py --json benchmarks/hil_experiment.json)"
    head1 = ["run", "where, bus", "cycle, span", "real time, plant step", "peak T HIL / MIL [°C]",
             "max abs T_HIL - T_MIL [K]", "fan effort ∫V²dt HIL / MIL [m²/s]"]
    head2 = ["run", "turnaround min / p50 / p99 / max [ms]", "round trip p50 / p99 [ms]", "overruns plant / ECU",
             "plant behind schedule, max [s]", "ECU samples without measurements", "bus log check",
             "load avg 1 min, start → end"]
    rows1, rows2 = [], []
    for r in exp["runs"]:
        h, m, c = r["hil"], r["mil"], r["comparison"]
        span = f"{r['cycle']}, {r['duration_s']:.0f} s" + (" (window)" if r.get("window_s") else "")
        qemu = r.get("qemu_running", 0)         # counted before and after our own VM: other VMs
        load = f"{r['load_start'][0]:.1f} → {r['load_end'][0]:.1f}" + (f", {qemu} other VM" if qemu > 0 else "")
        where = _WHERE[r["where"]] + (f", SCHED_FIFO {r['rt_priority']}" if r.get("rt_priority") else "")
        rows1.append([f"`{r['id']}`", where, span,
                      f"{r['realtime_factor']:g}×, {r['plant_step_s'] * 1e3:g} ms",
                      f"{h['peak_temp_c']:.2f} / {m['peak_temp_c']:.2f}", f"{c['max_abs_temp_diff_k']:.1e}",
                      f"{h['fan_effort_m2ps']:.4g} / {m['fan_effort_m2ps']:.4g}"])
        rows2.append([f"`{r['id']}`",
                      " / ".join(_ms(h[k]) for k in ("turnaround_min_ms", "turnaround_p50_ms", "turnaround_p99_ms",
                                                     "turnaround_max_ms")),
                      f"{_ms(h['round_trip_p50_ms'])} / {_ms(h['round_trip_p99_ms'])}",
                      f"{h['plant_overruns']} of {h['plant_steps']} / {h['ecu_overruns']}",
                      f"{h['plant_lag_max_s']:.2f}" if "plant_lag_max_s" in h else "-",
                      str(h.get("meas_invalid_steps", "-")),
                      "valid" if r["bus_log_ok"]
                      else f"not valid: {len(r['bus_log_problems'])} problems (JSON bus_log_problems)", load])
    th = exp["thesis_turnaround"]
    text = (f"The thesis, {th['where']}: \"{th['quote']}\" Turnaround here (the solver's wall time per "
            f"controller step, over the samples it solved):")
    for where, label in (("host", "on the host"), ("vm", "in the VM (TCG, 1 vCPU, python ~20× slower)")):
        rs = [r for r in exp["runs"] if r["where"] == where]
        if not rs:
            continue
        lo = min(r["hil"]["turnaround_min_ms"] for r in rs)
        hi = max(r["hil"]["turnaround_max_ms"] for r in rs)
        above = sum(r["hil"]["turnaround_above_1ms"] for r in rs)
        total = sum(r["hil"]["turnaround_samples"] for r in rs)
        ecu = sum(r["hil"]["ecu_overruns"] for r in rs)
        missed = [r["id"] for r in rs if r["hil"]["turnaround_max_ms"] >= 1e3 * r["sample_s"] / r["realtime_factor"]]
        verdict = (f"the solver missed its deadline (the wall sample period) in {', '.join(missed)}" if missed
                   else "every solve within its deadline (the wall sample period)")
        text += (f" {label} {lo:.3f} ms to {hi:.3f} ms, {above} of {total} steps above 1 ms, {verdict}, "
                 f"{ecu} ECU overruns;")
    text = text.rstrip(";") + " (an ECU overrun: a sample's command sent after the next sample began)."
    host = exp["host"]
    text += (f" Host: {host['cpus']} CPUs shared with other work, python {host['python']}; every run's "
             f"command is `{exp['runs'][0]['command'].split(' --only')[0]} --only ID --json "
             f"benchmarks/hil_experiment.json`.")
    return "\n".join(_table(head1, rows1)) + "\n\n" + "\n".join(_table(head2, rows2)) + "\n\n" + wrap(text)


def rendered_experiment(text: str, exp) -> str:
    """README.md with its ``hil-experiment`` block rendered from ``exp``."""
    return replace_block(text, "hil-experiment", block_hil_experiment(exp), str(MAIN_README))


# ------------------------------------------------------------------ plant step cost (bench_plant.py)
def block_plant(d) -> str:
    """benchmarks/README.md's table of the plant step, Python model vs compiled kernel."""
    if not d:
        return "(not measured yet: run benchmarks/bench_plant.py --json benchmarks/plant_results.json)"
    head = ["plant step", "warm p50 / p99 [µs]", "after 10 ms asleep p50 / p99 [µs]",
            "after 100 ms asleep p50 / p99 [µs]", f"whole {d['cycle'].upper()} at {d['step_s'] * 1e3:g} ms [s]"]
    names = {"python": "Python model (reference, fallback)", "c": "compiled kernel (`plant_sim/_plantkernel`)"}
    us = lambda c: f"{c['p50_s'] * 1e6:.1f} / {c['p99_s'] * 1e6:.1f}"          # noqa: E731
    rows = []
    for where, part in (("host", d), ("VM (qemu TCG, 1 vCPU)", d.get("vm"))):
        for r in (part or {}).get("rows", []):
            w = part["whole_cycle"].get(r["kernel"])
            rows.append([f"{where}: {names.get(r['kernel'], r['kernel'])}", us(r["warm"]), us(r["cold_10ms"]),
                         us(r["cold_100ms"]), f"{w['wall_s']:.2f} ({w['steps']} steps)" if w else "-"])
    by = {r["kernel"]: r for r in d["rows"]}
    text = (f"`{d['command']}`, {d['started']}, {d['host']['cpus']} CPUs shared with other sessions, python "
            f"{d['host']['python']}, load average {_load(d['load_start'])} at the start and "
            f"{_load(d['load_end'])} at the end; one `PhevPlant.step` as the plant node calls it, fan at "
            f"{d['fan_mps']:g} m/s.")
    if "python" in by and "c" in by:
        text += (f" The compiled step is {by['python']['warm']['p50_s'] / by['c']['warm']['p50_s']:.1f}× faster "
                 f"warm and {by['python']['cold_10ms']['p50_s'] / by['c']['cold_10ms']['p50_s']:.1f}× after "
                 f"10 ms asleep (p50); both give the same numbers bit for bit (tests/test_plant_kernel.py).")
    vm = {r["kernel"]: r for r in (d.get("vm") or {}).get("rows", [])}
    if "python" in vm and "c" in vm:
        share = lambda k: 100 * vm[k]["cold_10ms"]["p50_s"] / d["step_s"]      # noqa: E731
        text += (f" In the VM (`{d['vm']['command']}`, {d['vm']['started']}, guest load average "
                 f"{_load(d['vm']['load_start'])} → {_load(d['vm']['load_end'])}) the step after 10 ms asleep "
                 f"takes {share('python'):.1f} % of the {d['step_s'] * 1e3:g} ms step in Python and "
                 f"{share('c'):.1f} % compiled (p50).")
    return "\n".join(_table(head, rows)) + "\n\n" + wrap(text)


def rendered_plant(text: str, d) -> str:
    """benchmarks/README.md with its ``plant`` block rendered from ``d``."""
    return replace_block(text, "plant", block_plant(d), str(BENCH_README))


# ------------------------------------------------------------------ does the plant keep real time (bench_realtime.py)
#: issue 21's targets: overruns alone (load <= 1) and with the burners and SCHED_FIFO
REALTIME_TARGETS = {0: "0", 2: "≤ 0.1 %"}


def _floor_text(f) -> str:
    if not f["measured"]:
        return f"not measured ({f['why']})"
    return (f"{f['later_than_period']} of {f['wakeups']} wake-ups later than {f['period_s'] * 1e3:g} ms, max "
            f"{f['max_us'] / 1e3:.2f} ms (load {f['load'][0]:.1f}, steal {_steal(f)})")


def _steal(d) -> str:
    """The hypervisor's steal on the plant's CPU (bench_netns.steal_share), '-' where not recorded."""
    share = d.get("steal_share")
    return "-" if share is None else f"{100 * share:.1f} %"


def block_realtime(d, exp) -> str:
    """README.md's table: the plant's overruns at 1 kHz and at 10x, alone and beside CPU burners,
    with the machine's own wake-up floor (cyclictest) and the HIL experiment's 100x and VM rows."""
    if not d:
        return "(not measured yet: run benchmarks/bench_realtime.py --json benchmarks/realtime_results.json)"
    floor = {f["burners"]: f for f in d["floor"]}
    head = ["case", "plant step, real time", "span", "SCHED_FIFO, burners", "load avg, start → end",
            "plant steps overran", "target", "lateness p99 / max [ms]", "ECU samples without measurements",
            "bus log", "steal (plant's CPU)", "the machine's floor (cyclictest, same period and CPU)"]
    rows = []
    for c in d["cases"]:
        share = 100 * c["plant_overruns"] / max(c["plant_steps"], 1)
        span = "whole UDDS" if not c["window_s"] else f"{c['plant_time_s']:.0f} s of UDDS"
        target = REALTIME_TARGETS.get(c["burners"], "-") if (c["burners"] == 0 or c["rt_priority"]) else "-"
        rows.append([f"`{c['id']}`", f"{c['plant_step_s'] * 1e3:g} ms, {c['realtime_factor']:g}×", span,
                     f"{c['rt_priority'] or 'off'}, {c['burners']}",
                     f"{c['load'][0]:.1f} → {c['load_end'][0]:.1f}",
                     f"{c['plant_overruns']} of {c['plant_steps']} ({share:.3f} %)"
                     + (f", {c['plant_overrun_episodes']} episodes" if "plant_overrun_episodes" in c else ""), target,
                     f"{c['lateness_p99_ms']:.2f} / {c['lateness_max_ms']:.2f}",
                     str(c["samples_without_measurements"]), "valid" if c["bus_log_ok"] else "not valid", _steal(c),
                     _floor_text(floor[c["burners"]]) if c["burners"] in floor else "-"])
    for r in (exp or {}).get("runs", []):
        if r["id"] not in ("host_calgary_vancouver", "vm_us06"):
            continue
        h = r["hil"]
        share = 100 * h["plant_overruns"] / max(h["plant_steps"], 1)
        target = "≤ 1 %" if r["where"] == "vm" else "bus log valid, 0 samples without measurements"
        rows.append([f"`{r['id']}` (hil-experiment table)",
                     f"{r['plant_step_s'] * 1e3:g} ms, {r['realtime_factor']:g}×", f"whole {r['cycle']}",
                     f"{r.get('rt_priority') or 'off'}, 0", f"{r['load_start'][0]:.1f} → {r['load_end'][0]:.1f}",
                     f"{h['plant_overruns']} of {h['plant_steps']} ({share:.3f} %)", target,
                     f"{h['lateness_p99_ms']:.2f} / -", str(h.get("meas_invalid_steps", "-")),
                     "valid" if r["bus_log_ok"] else f"not valid ({len(r['bus_log_problems'])} problems)", "-", "-"])
    text = (f"`{d['command']}`, {d['started']}, commit {d['host'].get('commit')}, {d['host']['cpus']} CPUs, "
            f"kernel {d['host']['kernel']}; an overrun is a plant step finished more than one step after its "
            f"deadline (plant_sim/node.py). A wake-up of the machine's own C reference loop later than the "
            f"period is a step no software can finish in time here, so where the floor column is not 0 the "
            f"target 0 cannot be reached on this machine.")
    return "\n".join(_table(head, rows)) + "\n\n" + wrap(text)


def rendered_realtime(text: str, d, exp) -> str:
    """README.md with its ``realtime`` block rendered from ``d`` (and the experiment's rows)."""
    return replace_block(text, "realtime", block_realtime(d, exp), str(MAIN_README))


def load_json(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--hil", type=Path, default=HIL_RESULTS)
    ap.add_argument("--netns", type=Path, default=NETNS_RESULTS)
    ap.add_argument("--experiment", type=Path, default=EXPERIMENT_RESULTS)
    ap.add_argument("--plant", type=Path, default=PLANT_RESULTS)
    ap.add_argument("--realtime", type=Path, default=REALTIME_RESULTS)
    ap.add_argument("--check", action="store_true", help="exit 1 if a README is not what the JSON renders")
    args = ap.parse_args(argv)
    bench = load_json(args.results)
    if bench is None:
        raise SystemExit(f"{args.results}: missing (run benchmarks/bench_nmpc.py --json {args.results})")
    drift = []
    texts = rendered(bench, load_json(args.hil), load_json(args.netns))
    texts[MAIN_README] = rendered_experiment(texts[MAIN_README], load_json(args.experiment))
    texts[MAIN_README] = rendered_realtime(texts[MAIN_README], load_json(args.realtime), load_json(args.experiment))
    texts[BENCH_README] = rendered_plant(texts[BENCH_README], load_json(args.plant))
    for path, text in texts.items():
        if path.read_text() != text:
            drift.append(path)
            if not args.check:
                path.write_text(text)
                print(f"rewrote {path.relative_to(ROOT)}")
    if args.check and drift:
        print("not what the JSON renders: " + ", ".join(str(p.relative_to(ROOT)) for p in drift)
              + " (run benchmarks/render.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
