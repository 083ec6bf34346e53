#!/usr/bin/env python
"""Side-by-side NMPC benchmark: our structure-exploiting solvers vs CasADi and do-mpc.

All solvers minimise the same discrete problem (ecu_ctrl/nmpc_config.py) in the same
process and run, on the same closed loops (plant = the control model, eq. 3.19, so every
converged solver must produce the same trajectory):

    ours     fast (projected Newton + Riccati, C kernel), rti (one iteration/sample),
             cgmres (Ohtsuka's C/GMRES), fast-py (the pure-Python fallback kernel)
    CasADi   ecu_ctrl.nmpc.Nmpc: IPOPT single / multiple shooting, SQP (sqpmethod + qrqp)
             single / multiple shooting
    do-mpc   a discrete do-mpc model with the same cost and bounds (IPOPT, full discretisation)

Scenarios: UDDS and 4xUS06 cell currents (plant_sim's Prius PHV powertrain when it imports,
else a road-load model on the EPA speed traces), V_max 24 and 50 m/s, lambda 10, gamma 0.001,
start at 30 degC; with these currents the fan is saturated nearly all the time, so
udds_v24_g1 (gamma 1, a thesis Table 5.1 row) adds the case where it modulates.  Per cell (scenario, N_p) every solver runs the same window of samples;
the table gives the per-step turnaround (each controller's own Command.turnaround_s: the
solver call for CasADi, the whole step for ours; make_step wall time for do-mpc) over the
active samples, the window's closed-loop cost, and ratios to our converged solver.

    .venv/bin/python benchmarks/bench_nmpc.py --quick    # CI: N_p 10, 20, short windows (< 2 min)
    .venv/bin/python benchmarks/bench_nmpc.py            # full table: N_p 10 ... 400
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ecu_ctrl.control_model import ControlModelParams, casadi_temp_rate, step_euler  # noqa: E402
from ecu_ctrl.controller import Command, Measurement, Preview, SolverStatus  # noqa: E402
from ecu_ctrl.cost import casadi_stage_cost, closed_loop_cost  # noqa: E402
from ecu_ctrl.fast_nmpc import FastNmpc  # noqa: E402
from ecu_ctrl.nmpc_config import NmpcConfig  # noqa: E402

PARAMS = ControlModelParams()
T_IN = 25.0
TEMP0 = 30.0


# ------------------------------------------------------------------ scenario currents
def _road_load_current(speed):
    """Fallback: Prius-PHV-like cell current in electric mode (as tests/test_fast_nmpc.py)."""
    a = np.gradient(speed)
    p = (1530.0 * a + 0.009 * 1530.0 * 9.81 * (speed > 0) + 0.5 * 1.2 * 0.54 * speed ** 2) * speed
    p = np.where(p > 0, p / 0.85, p * 0.6)
    return np.clip(p, -25e3, 38e3) / 207.0


def load_currents():
    """{'udds': I, 'us06x4': I} (A, 1 Hz) and a description of where they come from."""
    try:
        from plant_sim.drive_cycles import DriveCycle
        from plant_sim.vehicle import Powertrain
        pt = Powertrain()
        out = {name: np.abs(pt.current_profile(DriveCycle.load(name), 0.9, 25.0).current_a)
               for name in ("udds", "4xus06")}
        return {"udds": out["udds"], "us06x4": out["4xus06"]}, \
            "plant_sim.vehicle.Powertrain (Prius PHV, CD then CS, SOC0 0.9, 25 degC)"
    except Exception as exc:  # noqa: BLE001 - any plant_sim problem: use the self-contained model
        cyc = ROOT / "plant_sim" / "data" / "cycles"
        sp = {n: np.loadtxt(cyc / f"{n}.csv", delimiter=",", skiprows=1)[:, 1] for n in ("udds", "us06")}
        return {"udds": np.abs(_road_load_current(sp["udds"])),
                "us06x4": np.abs(_road_load_current(np.tile(sp["us06"], 4)))}, \
            f"road-load model on EPA speed traces (plant_sim unavailable: {exc})"


def parse_scenario(name: str):
    """'udds_v24' -> ('udds', 24.0, 0.001); 'udds_v24_g1' -> gamma 1 (thesis Table 5.1 row)."""
    parts = name.split("_")
    try:
        cyc, vmax = parts[0], float(parts[1][1:])
        gam = float(parts[2][1:]) if len(parts) > 2 else 0.001
    except (IndexError, ValueError):
        raise SystemExit(f"scenario {name!r}: expected <udds|us06x4>_v<V_max>[_g<gamma>]") from None
    if cyc not in ("udds", "us06x4"):
        raise SystemExit(f"scenario {name!r}: cycle must be udds or us06x4")
    return cyc, vmax, gam


# ------------------------------------------------------------------ do-mpc controller
class DoMpcController:
    """do-mpc MPC on a discrete model with our model, cost and bounds.

    do-mpc's objective is sum_k lterm(x_k, u_k) + mterm(x_N); with lterm = q(T) + gam V^2 and
    mterm = q(T) it equals our sum_j l(T_{j+1}, u_j) plus the constant q(T_0): same minimiser.
    The soft state box is in q (the same fmax penalty as ecu_ctrl.cost)."""

    def __init__(self, cfg: NmpcConfig, params: ControlModelParams):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc
        import casadi as ca
        try:   # do-mpc calls numpy on casadi values; keep CasADi's legacy behaviour, quietly
            ca.GlobalOptions.setNumpyMode(-1)
        except AttributeError:
            pass
        self.cfg = cfg
        n = cfg.horizon
        model = do_mpc.model.Model("discrete", "SX")
        temp = model.set_variable("_x", "T")
        vel = model.set_variable("_u", "V")
        cur = model.set_variable("_tvp", "I")
        t_in = model.set_variable("_tvp", "T_in")
        model.set_rhs("T", temp + cfg.sample_s * casadi_temp_rate(temp, vel, cur, t_in, params))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = n
        mpc.settings.t_step = cfg.sample_s
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                    "ipopt.tol": cfg.tol, "ipopt.max_iter": cfg.max_iter}
        q = casadi_stage_cost(temp, 0.0, cfg)
        mpc.set_objective(lterm=q + cfg.gam * vel ** 2, mterm=q)
        mpc.bounds["lower", "_u", "V"] = cfg.v_min_mps
        mpc.bounds["upper", "_u", "V"] = cfg.v_max_mps
        self._tvp = mpc.get_tvp_template()
        self._cur = np.zeros(n)
        self._t_in = T_IN

        def tvp_fun(_t_now):
            for j in range(n + 1):
                self._tvp["_tvp", j, "I"] = self._cur[min(j, n - 1)]
                self._tvp["_tvp", j, "T_in"] = self._t_in
            return self._tvp

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        mpc.x0 = np.array([TEMP0])
        mpc.u0 = np.array([0.5 * (cfg.v_min_mps + cfg.v_max_mps)])
        mpc.set_initial_guess()
        self._mpc = mpc

    def step(self, meas: Measurement, preview: Preview) -> Command:
        cfg = self.cfg
        if meas.module_temp_c < cfg.temp_act_c:
            return Command(fan_velocity_mps=0.0, status=SolverStatus.INACTIVE)
        cur = np.asarray(preview.current_a, dtype=float)
        m = min(cur.size, cfg.horizon)
        self._cur[:m] = cur[:m]
        self._cur[m:] = cur[m - 1]
        self._t_in = meas.inlet_temp_c
        t0 = time.perf_counter()
        u = self._mpc.make_step(np.array([[meas.module_temp_c]]))
        dt = time.perf_counter() - t0
        ok = bool(self._mpc.solver_stats.get("success", False))
        return Command(fan_velocity_mps=float(u[0, 0]), status=SolverStatus.OK if ok else SolverStatus.FAILED,
                       iterations=int(self._mpc.solver_stats.get("iter_count", 0)), turnaround_s=dt)


# ------------------------------------------------------------------ stderr capture
class CaptureStderr:
    """Redirect file descriptor 2 (CasADi's C++ warnings go there, e.g. SQP's 'NaN detected'
    when a trial step leaves the model's domain) and count the warning lines."""

    def __enter__(self):
        import tempfile
        sys.stderr.flush()
        self._tmp = tempfile.TemporaryFile(mode="w+b")
        self._saved = os.dup(2)
        os.dup2(self._tmp.fileno(), 2)
        self.warnings = 0
        return self

    def __exit__(self, *exc):
        sys.stderr.flush()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._tmp.seek(0)
        text = self._tmp.read().decode(errors="replace")
        self._tmp.close()
        self.warnings = sum("WARNING" in line for line in text.splitlines())
        other = [line for line in text.splitlines() if line.strip() and "WARNING" not in line]
        if other:                                  # anything unexpected is shown, not swallowed
            print("\n".join(other[:20]), file=sys.stderr)
        return False


# ------------------------------------------------------------------ solvers and loops
OURS = ("fast", "rti", "cgmres", "cgmres-raw", "fast-py")
CASADI = ("ipopt-ss", "ipopt-ms", "sqp-ss", "sqp-ms")


def make(name: str, cfg: NmpcConfig):
    if name in ("fast", "rti", "cgmres"):
        return FastNmpc(dataclasses.replace(cfg, solver=name), PARAMS, backend="c")
    if name == "cgmres-raw":                     # C/GMRES without the re-initialisation safeguard
        return FastNmpc(dataclasses.replace(cfg, solver="cgmres"), PARAMS, backend="c", cg_reinit_rel=None)
    if name == "fast-py":
        return FastNmpc(dataclasses.replace(cfg, solver="fast"), PARAMS, backend="python")
    if name in CASADI:
        from ecu_ctrl.nmpc import Nmpc
        solver, sh = name.split("-")
        return Nmpc(dataclasses.replace(cfg, solver=solver, shooting={"ss": "single", "ms": "multiple"}[sh]), PARAMS)
    if name == "do-mpc":
        return DoMpcController(cfg, PARAMS)
    raise ValueError(f"unknown solver {name!r}")


def closed_loop(ctrl, current, steps, temp0=TEMP0, budget_s=math.inf):
    """Returns T_{k+1}, V_k, turnaround (s) and thread CPU time (s) of the active steps, statuses.

    The CPU time of the whole ``step`` call (time.thread_time) excludes time the process
    was preempted, so it separates the solver's cost from interference by other
    processes on the machine; the turnaround is wall time, as the thesis defines it.
    The loop stops early once the steps have taken ``budget_s`` of wall time (the arrays
    are then shorter than ``steps``)."""
    n = ctrl.cfg.horizon
    temp = temp0
    temps, vs, turn, cpu, status = np.empty(steps), np.empty(steps), [], [], []
    clock = time.thread_time
    spent = 0.0
    for k in range(steps):
        if spent > budget_s:
            temps, vs = temps[:k], vs[:k]
            break
        meas = Measurement(time_s=float(k), module_temp_c=temp, inlet_temp_c=T_IN)
        prev = Preview(current_a=current[k:k + n])
        c0, w0 = clock(), time.perf_counter()
        cmd = ctrl.step(meas, prev)
        c1 = clock()
        spent += time.perf_counter() - w0
        temp = float(step_euler(temp, cmd.fan_velocity_mps, current[k], T_IN, PARAMS, 1.0))
        temps[k], vs[k] = temp, cmd.fan_velocity_mps
        status.append(cmd.status)
        if cmd.status != SolverStatus.INACTIVE:
            turn.append(cmd.turnaround_s)
            cpu.append(c1 - c0)
    return temps, vs, np.array(turn), np.array(cpu), status


def stats(turn):
    if turn.size == 0:
        return math.nan, math.nan, math.nan
    return float(np.median(turn)), float(np.percentile(turn, 99)), float(np.max(turn))


def fmt_ms(x):
    if not math.isfinite(x):
        return "-"
    return f"{x * 1e3:.4f}" if x < 1e-2 else (f"{x * 1e3:.2f}" if x < 1.0 else f"{x * 1e3:.0f}")


# ------------------------------------------------------------------ main
def main(argv=None) -> int:
    warnings.filterwarnings("ignore", module="do_mpc")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI: N_p 10 and 20, short windows, two scenarios")
    ap.add_argument("--horizons", type=str, default=None, help="comma list of N_p (default 10,20,50,200,400)")
    ap.add_argument("--solvers", type=str, default=None, help="comma list (default: all available)")
    ap.add_argument("--scenarios", type=str, default=None,
                    help="comma list of <udds|us06x4>_v<V_max>[_g<gamma>], e.g. udds_v24,us06x4_v50,udds_v24_g1")
    ap.add_argument("--steps", type=int, default=None, help="window length for every N_p (overrides defaults)")
    ap.add_argument("--budget", type=float, default=None,
                    help="wall-time budget (s) per solver and cell; a solver over it stops early and is compared "
                         "with fast on the same samples (default 30 quick, 180 full)")
    args = ap.parse_args(argv)

    horizons = [10, 20] if args.quick else [10, 20, 50, 200, 400]
    if args.horizons:
        horizons = [int(x) for x in args.horizons.split(",")]
    scen_names = (["udds_v24_g1", "us06x4_v50"] if args.quick else
                  ["udds_v24", "udds_v50", "us06x4_v24", "us06x4_v50", "udds_v24_g1"])
    if args.scenarios:
        scen_names = args.scenarios.split(",")
    solvers = list(OURS) + list(CASADI) + ["do-mpc"]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    except ImportError:
        solvers.remove("do-mpc")
        print("do-mpc not installed (pip install do-mpc): its rows are skipped")
    if args.solvers:
        solvers = args.solvers.split(",")
    if "fast" not in solvers:
        solvers.insert(0, "fast")

    def window(n):
        if args.steps:
            return args.steps
        if args.quick:
            return 30
        return {10: 300, 20: 300, 50: 300, 200: 120, 400: 60}.get(n, 60)

    budget = args.budget if args.budget is not None else (30.0 if args.quick else 180.0)
    currents, source = load_currents()
    print(f"# NMPC benchmark  ({platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
          f"python {platform.python_version()}, numpy {np.__version__}); load average at start "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"# currents: {source}; UDDS rms {np.sqrt(np.mean(currents['udds'] ** 2)):.1f} A, "
          f"4xUS06 rms {np.sqrt(np.mean(currents['us06x4'] ** 2)):.1f} A")
    print(f"# lambda 10, gamma 0.001, T_ref 25, X = [25, 40] soft (rho 1e4), T_act 25, eps 0.1 m/s, "
          f"start {TEMP0} degC, T_in {T_IN} degC, plant = control model")
    print("# turnaround in ms over the active samples of the window; dJ = J/J_fast - 1; "
          "x = ratio of p99 (median) to fast's")
    print(f"# steps marked * : the solver exceeded the {budget:g} s budget of the cell and stopped early "
          f"(J and dJ then cover those samples only)")
    hdr = (f"{'scenario':<11} {'N':>4} {'steps':>5} {'solver':<9} {'setup_s':>7} {'med_ms':>8} {'p99_ms':>8} "
           f"{'max_ms':>8} {'cpu_p99':>8} {'J':>12} {'dJ':>9} {'x p99':>7} {'x med':>7} {'x cpu':>7} "
           f"{'maxit':>5} {'fail':>4} {'warn':>4} {'reinit':>6}")
    print(hdr)
    print("-" * len(hdr))
    results = []
    t_all = time.perf_counter()
    for sc in scen_names:
        cyc, vmax, gam = parse_scenario(sc)
        cur = currents[cyc]
        for n in horizons:
            cfg = NmpcConfig(horizon=n, lam=10.0, gam=gam, v_max_mps=vmax)
            steps = min(window(n), cur.size)
            base = None
            for name in solvers:
                with CaptureStderr() as cap:
                    t0 = time.perf_counter()
                    ctrl = make(name, cfg)
                    setup = time.perf_counter() - t0
                    temps, vs, turn, cpu, status = closed_loop(ctrl, cur, steps,
                                                               budget_s=math.inf if name == "fast" else budget)
                done = temps.size
                J = closed_loop_cost(temps, vs, cfg)
                med, p99, mx = stats(turn)
                cpu99 = stats(cpu)[1]
                maxit = sum(s == SolverStatus.MAX_ITER for s in status)
                fail = sum(s in (SolverStatus.FAILED, SolverStatus.INFEASIBLE) for s in status)
                row = dict(scenario=sc, n=n, steps=steps, solver=name, setup=setup, med=med, p99=p99, max=mx,
                           cpu99=cpu99, J=J, temps=temps, vs=vs, maxit=maxit, fail=fail)
                if name == "fast":
                    base = row
                # compared on the same samples (a solver over budget stopped early)
                j_base = base["J"] if done == steps else closed_loop_cost(base["temps"][:done], base["vs"][:done], cfg)
                row["dJ"] = J / j_base - 1.0
                row["dT"] = float(np.max(np.abs(temps - base["temps"][:done])))
                row["xp99"], row["xmed"] = p99 / base["p99"], med / base["med"]
                row["xcpu"] = cpu99 / base["cpu99"]
                row["warn"] = cap.warnings
                reinit = getattr(ctrl, "cg_reinit_count", None) if name.startswith("cgmres") else None
                results.append(row)
                shown = f"{done}*" if done < steps else f"{steps}"
                print(f"{sc:<11} {n:>4} {shown:>5} {name:<9} {setup:>7.2f} {fmt_ms(med):>8} {fmt_ms(p99):>8} "
                      f"{fmt_ms(mx):>8} {fmt_ms(cpu99):>8} {J:>12.6g} {row['dJ']:>9.1e} {row['xp99']:>7.1f} "
                      f"{row['xmed']:>7.1f} {row['xcpu']:>7.1f} {maxit:>5} {fail:>4} {cap.warnings:>4} "
                      f"{'-' if reinit is None else reinit:>6}", flush=True)

    # whole-trip runs of our solvers: every sample of the cycle, the wall time of the loop
    print()
    print("# whole closed-loop runs (every sample of the cycle; wall = the whole loop incl. the plant step)")
    hdr2 = (f"{'scenario':<11} {'N':>4} {'steps':>5} {'solver':<9} {'wall_s':>7} {'med_ms':>8} {'p99_ms':>8} "
            f"{'max_ms':>8} {'cpu_p99':>8} {'J':>12} {'dJ':>9} {'reinit':>6}")
    print(hdr2)
    print("-" * len(hdr2))
    whole = []
    runs = [("us06x4_v24", 400), ("us06x4_v50", 400), ("udds_v24", 400), ("udds_v24_g1", 400)]
    if not args.quick:
        runs += [("us06x4_v50", 50), ("udds_v24", 20), ("udds_v24_g1", 20)]
    for sc, n in runs:
        cyc, vmax, gam = parse_scenario(sc)
        cur = currents[cyc]
        cfg = NmpcConfig(horizon=n, lam=10.0, gam=gam, v_max_mps=vmax)
        for name in ("fast", "rti", "cgmres"):
            ctrl = make(name, cfg)
            t0 = time.perf_counter()
            temps, vs, turn, cpu, _ = closed_loop(ctrl, cur, cur.size)
            wall = time.perf_counter() - t0
            med, p99, mx = stats(turn)
            cpu99 = stats(cpu)[1]
            J = closed_loop_cost(temps, vs, cfg)
            if name == "fast":
                j_fast = J
            whole.append(dict(scenario=sc, n=n, solver=name, wall=wall, p99=p99, cpu99=cpu99, steps=cur.size, J=J))
            reinit = ctrl.cg_reinit_count if name == "cgmres" else "-"
            print(f"{sc:<11} {n:>4} {cur.size:>5} {name:<9} {wall:>7.3f} {fmt_ms(med):>8} {fmt_ms(p99):>8} "
                  f"{fmt_ms(mx):>8} {fmt_ms(cpu99):>8} {J:>12.6g} {J / j_fast - 1:>9.1e} {reinit:>6}", flush=True)

    dp_lines = []
    try:
        from ecu_ctrl.dp import dynamic_programming        # the other helper's DP, when present
    except ImportError:
        dp_lines.append("DP: ecu_ctrl.dp not present")
    else:
        for sc in ("us06x4_v24", "us06x4_v50", "udds_v24", "udds_v24_g1"):
            cyc, vmax, gam = parse_scenario(sc)
            cfg = NmpcConfig(lam=10.0, gam=gam, v_max_mps=vmax)
            t0 = time.perf_counter()
            res = dynamic_programming(currents[cyc], T_IN, TEMP0, cfg, PARAMS)
            wall = time.perf_counter() - t0
            ref = [x for x in whole if x["scenario"] == sc and x["n"] == 400 and x["solver"] == "fast"]
            rel = f", fast N_p=400 closed loop J/J_DP - 1 = {ref[0]['J'] / res.cost - 1:+.2e}" if ref else ""
            dp_lines.append(f"DP over {sc} ({currents[cyc].size} samples, {res.velocity_set_mps.size} fan levels, "
                            f"default grid): {wall:.2f} s (target <= 5 s for 4xUS06), J_DP {res.cost:.6g}{rel}")

    print()
    print("# targets")
    for line in check_targets(results, whole, horizons):
        print(line)
    for line in dp_lines:
        print(line)
    print(f"# total benchmark wall time {time.perf_counter() - t_all:.0f} s; load average at the end "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} (other processes on the machine inflate wall-clock "
          f"percentiles; cpu_p99 is the step's thread CPU time)")
    return 0


def check_targets(results, whole, horizons):
    """The issue's targets.  Wall-clock p99 on a shared machine includes preemption by other
    processes (a 4 ms scheduler slice hits ~1 % of samples when the 2 cores are
    oversubscribed), so the thread CPU time p99 is given next to it."""
    out = []

    def rows(solver, n):
        return [r for r in results if r["solver"] == solver and r["n"] == n]

    for n in sorted({400, horizons[-1]}):
        for solver, target in (("fast", "1 ms"), ("rti", "0.2 ms")):
            for label, sel in (("whole runs", [x for x in whole if x["solver"] == solver and x["n"] == n]),
                               ("windows", rows(solver, n))):
                if sel:
                    out.append(f"{solver:<5} p99 at N_p={n} ({label}, worst scenario): wall "
                               f"{fmt_ms(max(r['p99'] for r in sel))} ms, cpu {fmt_ms(max(r['cpu99'] for r in sel))} ms "
                               f"(target <= {target} at N_p=400)")
    for other, need in (("do-mpc", 20.0), ("ipopt-ss", 10.0), ("ipopt-ms", 10.0), ("sqp-ss", None),
                        ("sqp-ms", None)):
        for n in [n for n in horizons if n >= 200]:
            rs = rows(other, n)
            if not rs:
                continue
            wp, wm, wc = (min(r[k] for r in rs) for k in ("xp99", "xmed", "xcpu"))
            eq = max(abs(r["dJ"]) for r in rs)
            verdict = "" if need is None else (
                f" (target >= {need:.0f}x at equal cost: {'met' if min(wp, wc) >= need and eq <= 1e-3 else 'NOT met'})")
            out.append(f"{other:<8} / fast at N_p={n}: slower by >= {wp:.0f}x (p99 wall), {wm:.0f}x (median), "
                       f"{wc:.0f}x (p99 cpu); |dJ| <= {eq:.1e}{verdict}")
    for x in whole:
        if x["scenario"].startswith("us06x4") and x["n"] == 400:
            out.append(f"whole 4xUS06 run ({x['steps']} steps) N_p=400 {x['solver']:<6} {x['scenario']}: "
                       f"{x['wall']:.2f} s (target <= 2 s)")
    return out


if __name__ == "__main__":
    sys.exit(main())
