"""FastNmpc (fast | rti | cgmres) against CasADi/IPOPT on the same discrete problem.

Reference: ecu_ctrl.nmpc.Nmpc with IPOPT (a general-purpose interior-point solver on
the CasADi expression graph of the same model and cost), single shooting up to N = 200.
Load profiles: EPA UDDS and US06 speed traces (plant_sim/data/cycles, a synthetic
stop-and-go trace if absent) turned into a Prius-PHV-like cell current by a road-load
model, so the tests need nothing outside the repository.  Plant = the control model
itself, so the converged fast solver must reproduce IPOPT's closed loop.
"""
from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from btms_schema import ConfigError
from ecu_ctrl.control_model import ControlModelParams, step_euler
from ecu_ctrl.controller import Measurement, Preview, SolverStatus
from ecu_ctrl.cost import closed_loop_cost
from ecu_ctrl.fast_nmpc import FastNmpc, conv_coeff
from ecu_ctrl.nmpc import Nmpc, horizon_cost
from ecu_ctrl.nmpc_config import NmpcConfig

PARAMS = ControlModelParams()
CYCLES = Path(__file__).resolve().parents[1] / "plant_sim" / "data" / "cycles"
T_IN = 25.0
HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc", "clang"))
BACKENDS = ["c", "python"] if HAVE_CC else ["python"]


# ------------------------------------------------------------------ load profiles
def _speed(name: str) -> np.ndarray:
    f = CYCLES / f"{name}.csv"
    if f.is_file():
        return np.loadtxt(f, delimiter=",", skiprows=1)[:, 1]
    # synthetic stand-in: trapezoidal micro-trips (UDDS-like: 25 m/s peak; US06-like: 36 m/s)
    peak, n = (25.0, 1370) if name == "udds" else (36.0, 600)
    t = np.arange(n)
    trip = np.clip(np.minimum(t % 200, 200 - t % 200) * 0.9, 0.0, peak)
    return trip * (0.6 + 0.4 * np.sin(t / 97.0) ** 2)


def cell_current(speed_mps: np.ndarray) -> np.ndarray:
    """Cell current (A) of a Prius-PHV-like car in electric mode: road load
    F = m a + C_r m g + rho/2 C_d A v^2 (m 1530 kg, C_r 0.009, C_d A 0.54 m^2), traction
    efficiency 0.85, regeneration 0.6, pack limits -25/+38 kW, 207 V (56 cells)."""
    v = np.asarray(speed_mps, dtype=float)
    a = np.gradient(v)
    p = (1530.0 * a + 0.009 * 1530.0 * 9.81 * (v > 0) + 0.5 * 1.2 * 0.54 * v * v) * v
    p = np.where(p > 0, p / 0.85, p * 0.6)
    return np.clip(p, -25e3, 38e3) / 207.0


UDDS = cell_current(_speed("udds"))
US06X4 = cell_current(np.tile(_speed("us06"), 4))


def cfg_of(**kw) -> NmpcConfig:
    base = dict(horizon=20, lam=10.0, gam=0.001, v_max_mps=24.0, solver="fast")
    base.update(kw)
    return NmpcConfig(**base)


def ipopt_of(cfg: NmpcConfig) -> Nmpc:
    """IPOPT reference; multiple shooting above N = 200 (same NLP: single shooting's dense
    Hessian graph takes ~20 s to build at N = 400)."""
    return Nmpc(dataclasses.replace(cfg, solver="ipopt", shooting="single" if cfg.horizon <= 200 else "multiple"),
                PARAMS)


def closed_loop(ctrl, current, steps, temp0=25.0):
    """Plant = control model; returns T_{k+1}, V_k, commands."""
    n = ctrl.cfg.horizon
    temp, temps, vs, cmds = temp0, [], [], []
    for k in range(steps):
        cmd = ctrl.step(Measurement(time_s=float(k), module_temp_c=temp, inlet_temp_c=T_IN),
                        Preview(current_a=current[k:k + n]))
        temp = float(step_euler(temp, cmd.fan_velocity_mps, current[k], T_IN, PARAMS, 1.0))
        temps.append(temp)
        vs.append(cmd.fan_velocity_mps)
        cmds.append(cmd)
    return np.array(temps), np.array(vs), cmds


# ------------------------------------------------------------------ building blocks
def test_c_kernel_builds_when_a_compiler_exists():
    if not HAVE_CC:
        pytest.skip("no C compiler: the pure-Python kernel is the only backend here")
    assert FastNmpc(cfg_of(), PARAMS, backend="c").backend == "c"


def test_convection_coefficient_and_derivatives():
    """c(V) reproduces control_model.temp_rate; c', c'' agree with central differences."""
    v = np.array([0.1, 0.5, 3.0, 24.0, 50.0, 0.004])        # last one: a = -A3/V > 1 branch
    c, c1, c2 = conv_coeff(v, PARAMS)
    from ecu_ctrl.control_model import temp_rate
    rate = temp_rate(35.0, v, 0.0, 25.0, PARAMS)
    np.testing.assert_allclose(-c * 10.0, rate, rtol=1e-13)
    h = 1e-5 * v
    cp, cm = conv_coeff(v + h, PARAMS, 0)[0], conv_coeff(v - h, PARAMS, 0)[0]
    np.testing.assert_allclose(c1, (cp - cm) / (2 * h), rtol=1e-7)
    c1p, c1m = conv_coeff(v + h, PARAMS, 1)[1], conv_coeff(v - h, PARAMS, 1)[1]
    np.testing.assert_allclose(c2, (c1p - c1m) / (2 * h), rtol=1e-6)


def _open_loop_cases():
    """(name, cfg, T0, preview): thesis-like windows and the edge cases of the box."""
    return [
        ("udds_N20_interior", cfg_of(horizon=20), 26.0, UDDS[300:320]),
        ("udds_N200", cfg_of(horizon=200), 30.0, UDDS[100:300]),
        ("udds_N50_gam1", cfg_of(horizon=50, gam=1.0), 27.0, UDDS[500:550]),
        ("us06x4_N50_V50", cfg_of(horizon=50, v_max_mps=50.0), 36.0, US06X4[200:250]),
        ("us06x4_N400_V24", cfg_of(horizon=400, gam=1.0), 26.5, US06X4[1000:1400] * 0.5),
        ("adaptive_N100", cfg_of(horizon=100, cost="adaptive", adaptive_a=0.01, adaptive_b=0.01), 25.5,
         UDDS[600:700]),
        ("adaptive_default_ab", cfg_of(horizon=30, cost="adaptive"), 27.0, UDDS[600:630]),
        ("control_horizon_Nc10", cfg_of(horizon=200, control_horizon=10, gam=1.0), 35.0, US06X4[0:200] * 0.5),
        ("control_horizon_Nc1", cfg_of(horizon=60, control_horizon=1, gam=0.1), 30.0, UDDS[200:260]),
    ]


@pytest.mark.parametrize("case", _open_loop_cases(), ids=lambda c: c[0])
def test_open_loop_matches_ipopt(case):
    name, cfg, temp0, cur = case
    ref = ipopt_of(cfg).solve(temp0, T_IN, cur)
    assert ref.status == SolverStatus.OK
    for backend in BACKENDS:
        sol = FastNmpc(cfg, PARAMS, backend=backend).solve(temp0, T_IN, cur)
        assert sol.status == SolverStatus.OK, (backend, sol.status)
        assert abs(sol.cost - ref.cost) <= 1e-3 * abs(ref.cost)          # the 0.1 %
        assert np.max(np.abs(sol.temp_pred_c - ref.temp_pred_c)) < 0.01   # and 0.01 degC
        # a converged Newton point is at least as good as IPOPT's (interior-point iterates stay
        # a hair inside the box), and agrees with it to solver precision
        assert sol.cost <= ref.cost * (1 + 1e-9) + 1e-9
        assert abs(sol.cost - ref.cost) <= 1e-7 * abs(ref.cost)
        assert np.all(sol.u_plan >= cfg.v_min_mps) and np.all(sol.u_plan <= cfg.v_max_mps)
        if cfg.n_c < cfg.horizon:
            assert np.all(sol.u_plan[cfg.n_c - 1:] == sol.u_plan[cfg.n_c - 1])
        # the reported J and T are the numpy model's (independent evaluation)
        j_np, t_np = horizon_cost(temp0, T_IN, cur, sol.u_plan, PARAMS, cfg)
        assert sol.cost == pytest.approx(j_np, rel=1e-12)
        np.testing.assert_allclose(sol.temp_pred_c, t_np, rtol=0, atol=1e-10)


def test_c_and_python_kernels_agree():
    if not HAVE_CC:
        pytest.skip("no C compiler")
    for name, cfg, temp0, cur in _open_loop_cases():
        a = FastNmpc(cfg, PARAMS, backend="c").solve(temp0, T_IN, cur)
        b = FastNmpc(cfg, PARAMS, backend="python").solve(temp0, T_IN, cur)
        assert a.cost == pytest.approx(b.cost, rel=1e-12), name
        np.testing.assert_allclose(a.u_plan, b.u_plan, rtol=0, atol=1e-6, err_msg=name)


def test_c_and_python_cgmres_steps_agree():
    if not HAVE_CC:
        pytest.skip("no C compiler")
    cfg = cfg_of(horizon=60, solver="cgmres")
    a, b = FastNmpc(cfg, PARAMS, backend="c"), FastNmpc(cfg, PARAMS, backend="python")
    start = a.solve(28.0, T_IN, UDDS[300:360]).u_plan
    sa = a.solve(28.0, T_IN, UDDS[301:361], start)
    sb = b.solve(28.0, T_IN, UDDS[301:361], start)
    assert sa.iterations == sb.iterations == a.gmres_kmax
    np.testing.assert_allclose(sa.u_plan, sb.u_plan, rtol=0, atol=1e-6)
    assert sa.cost == pytest.approx(sb.cost, rel=1e-9)


def test_without_a_compiler_auto_falls_back_to_python(monkeypatch, tmp_path):
    import ecu_ctrl._fastnmpc as fk
    monkeypatch.setattr(fk, "_lib", None)                       # forget the loaded library
    monkeypatch.setattr(fk, "_cache_dirs", lambda: iter([tmp_path]))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))                   # no cc/gcc/clang on PATH
    monkeypatch.delenv("BTMS_FASTNMPC_BACKEND", raising=False)
    with pytest.warns(RuntimeWarning, match="pure-Python kernel"):
        ctrl = FastNmpc(cfg_of(), PARAMS)
    assert ctrl.backend == "python"
    assert ctrl.solve(30.0, T_IN, UDDS[300:320]).status == SolverStatus.OK
    with pytest.raises(ConfigError, match="backend 'c' is unavailable"):
        FastNmpc(cfg_of(), PARAMS, backend="c")


# ------------------------------------------------------------------ constraints at the bounds
def test_fan_saturated_at_vmax_under_big_current():
    cfg = cfg_of(horizon=50)
    cur = np.full(50, 150.0)
    sol = FastNmpc(cfg, PARAMS).solve(36.0, T_IN, cur)
    ref = ipopt_of(cfg).solve(36.0, T_IN, cur)
    assert sol.status == SolverStatus.OK
    assert np.all(sol.u_plan == cfg.v_max_mps)              # exactly on the bound (projection)
    np.testing.assert_allclose(ref.u_plan, cfg.v_max_mps, atol=1e-5)
    assert np.max(np.abs(sol.temp_pred_c - ref.temp_pred_c)) < 1e-6
    assert sol.temp_pred_c[-1] > cfg.temp_max_c           # even V_max cannot hold 40 degC here


def test_fan_at_eps_with_small_current_just_above_activation():
    cfg = cfg_of(horizon=40)
    cur = np.full(40, 3.0)
    sol = FastNmpc(cfg, PARAMS).solve(25.01, T_IN, cur)
    ref = ipopt_of(cfg).solve(25.01, T_IN, cur)
    assert sol.status == SolverStatus.OK
    assert sol.u_plan[0] == cfg.v_min_mps and np.all(sol.u_plan <= cfg.v_min_mps + 1e-12)
    np.testing.assert_allclose(ref.u_plan, cfg.v_min_mps, atol=1e-4)    # IPOPT: a barrier's hair inside
    assert sol.cost <= ref.cost and abs(sol.cost - ref.cost) <= 1e-5 * ref.cost


def test_temperature_pressing_the_40C_soft_bound():
    """Cheap tracking, expensive fan, a load the fan can hold below V_max: the plan is shaped
    by the soft bound -- T is driven up to 40 degC and held there by an interior fan."""
    cfg = cfg_of(horizon=100, lam=0.01, gam=1.0)
    cur = np.full(100, 30.0)
    sol = FastNmpc(cfg, PARAMS).solve(39.5, T_IN, cur)
    ref = ipopt_of(cfg).solve(39.5, T_IN, cur)
    assert sol.status == SolverStatus.OK
    t = sol.temp_pred_c
    assert 40.0 < t.max() < 40.1                          # the penalty holds T a hair above 40
    assert np.all((sol.u_plan > cfg.v_min_mps + 1.0) & (sol.u_plan < cfg.v_max_mps - 1.0))
    assert abs(sol.cost - ref.cost) <= 1e-9 * ref.cost
    assert np.max(np.abs(t - ref.temp_pred_c)) < 1e-6
    # without the soft bound the same fan budget lets T run well above 40 degC
    free = FastNmpc(dataclasses.replace(cfg, soft_bound_weight=0.0), PARAMS).solve(39.5, T_IN, cur)
    assert free.temp_pred_c.max() > 40.5
    assert np.all(free.u_plan < sol.u_plan)


def test_short_preview_holds_last_value():
    cfg = cfg_of(horizon=30)
    ctrl = FastNmpc(cfg, PARAMS)
    short = ctrl.solve(30.0, T_IN, UDDS[400:410])
    padded = ctrl.solve(30.0, T_IN, np.concatenate([UDDS[400:410], np.full(20, UDDS[409])]))
    assert short.cost == padded.cost
    with pytest.raises(ValueError, match="current_a is empty"):
        ctrl.solve(30.0, T_IN, np.zeros(0))


# ------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("scenario", [
    ("udds", UDDS, cfg_of(horizon=20), 0, 360),
    ("us06x4_V50", US06X4, cfg_of(horizon=50, v_max_mps=50.0), 0, 150),
    ("udds_adaptive", UDDS, cfg_of(horizon=30, cost="adaptive", adaptive_a=0.01, adaptive_b=0.01), 0, 200),
], ids=lambda s: s[0])
@pytest.mark.slow
def test_closed_loop_matches_ipopt(scenario):
    name, cur, cfg, k0, steps = scenario
    t_ref, v_ref, c_ref = closed_loop(ipopt_of(cfg), cur[k0:], steps)
    t_f, v_f, c_f = closed_loop(FastNmpc(cfg, PARAMS), cur[k0:], steps)
    assert all(c.status in (SolverStatus.OK, SolverStatus.INACTIVE) for c in c_ref)
    assert all(c.status in (SolverStatus.OK, SolverStatus.INACTIVE) for c in c_f)
    assert [c.status for c in c_f] == [c.status for c in c_ref]          # same activation pattern
    j_ref, j_f = closed_loop_cost(t_ref, v_ref, cfg), closed_loop_cost(t_f, v_f, cfg)
    assert abs(j_f - j_ref) <= 1e-3 * j_ref
    assert np.max(np.abs(t_f - t_ref)) < 0.01
    assert np.max(np.abs(v_f - v_ref)) < 1e-3                          # same commands, too
    assert any(c.status == SolverStatus.OK for c in c_f)              # the solver actually ran


def test_rti_converges_to_the_solution_on_a_constant_problem():
    """Repeated real-time iterations on the same problem reach the converged solution."""
    cfg = cfg_of(horizon=100, gam=1.0)
    cur = np.full(100, 30.0)
    exact = FastNmpc(cfg, PARAMS).solve(27.0, T_IN, cur)
    rti = FastNmpc(dataclasses.replace(cfg, solver="rti"), PARAMS)
    u = None
    gaps = []
    for _ in range(8):
        sol = rti.solve(27.0, T_IN, cur, u)
        assert sol.iterations == 1
        u = sol.u_plan
        gaps.append(np.max(np.abs(u - exact.u_plan)))
    assert gaps[0] > 1e-2                           # the cold start is far away ...
    assert gaps[5] < 1e-8                           # ... a few iterations later it is the solution
    assert sol.status == SolverStatus.OK and sol.cost == pytest.approx(exact.cost, rel=1e-12)


def test_rti_closed_loop_tracks_the_converged_controller():
    cfg = cfg_of(horizon=50)
    t_f, v_f, _ = closed_loop(FastNmpc(cfg, PARAMS), UDDS, 400)
    t_r, v_r, c_r = closed_loop(FastNmpc(dataclasses.replace(cfg, solver="rti"), PARAMS), UDDS, 400)
    assert all(c.iterations <= 1 or c.status != SolverStatus.MAX_ITER for c in c_r)
    j_f, j_r = closed_loop_cost(t_f, v_f, cfg), closed_loop_cost(t_r, v_r, cfg)
    assert j_f <= j_r * (1 + 1e-9)                  # RTI is an approximation of the converged loop
    assert abs(j_r - j_f) <= 1e-4 * j_f
    assert np.max(np.abs(t_r - t_f)) < 0.01


def test_cgmres_closed_loop_accuracy():
    """C/GMRES is an approximation (dummy-input bias, k_max GMRES iterations): it stays
    within 0.1 % of the converged closed-loop cost on the UDDS window."""
    cfg = cfg_of(horizon=20)
    t_f, v_f, _ = closed_loop(FastNmpc(cfg, PARAMS), UDDS, 360)
    t_c, v_c, c_c = closed_loop(FastNmpc(dataclasses.replace(cfg, solver="cgmres"), PARAMS), UDDS, 360)
    assert not any(c.status == SolverStatus.FAILED for c in c_c)
    assert all(cfg.v_min_mps <= v <= cfg.v_max_mps for v, c in zip(v_c, c_c) if c.status != SolverStatus.INACTIVE)
    j_f, j_c = closed_loop_cost(t_f, v_f, cfg), closed_loop_cost(t_c, v_c, cfg)
    assert j_f <= j_c
    assert (j_c - j_f) <= 1e-3 * j_f
    assert np.max(np.abs(t_c - t_f)) < 0.02


def test_cgmres_safeguard_above_the_soft_bound():
    """With gamma = 1 the fan modulates while T runs above 40 degC (the soft bound's kink,
    rho = 1e4): one undamped Newton step per sample lets raw C/GMRES drift off (25 % worse
    here), the re-initialisation safeguard keeps it on the converged loop."""
    cfg = cfg_of(horizon=50, gam=1.0)
    t_f, v_f, _ = closed_loop(FastNmpc(cfg, PARAMS), UDDS, 800, temp0=30.0)
    assert t_f.max() > 40.0                                   # the case: above the soft bound
    safe = FastNmpc(dataclasses.replace(cfg, solver="cgmres"), PARAMS)
    t_s, v_s, _ = closed_loop(safe, UDDS, 800, temp0=30.0)
    raw = FastNmpc(dataclasses.replace(cfg, solver="cgmres"), PARAMS, cg_reinit_rel=None)
    t_r, v_r, _ = closed_loop(raw, UDDS, 800, temp0=30.0)
    j_f, j_s, j_r = (closed_loop_cost(t, v, cfg) for t, v in ((t_f, v_f), (t_s, v_s), (t_r, v_r)))
    assert safe.cg_reinit_count > 0 and raw.cg_reinit_count == 0
    assert abs(j_s - j_f) <= 1e-3 * j_f and np.max(np.abs(t_s - t_f)) < 0.01
    assert j_r > 1.01 * j_s


# ------------------------------------------------------------------ controller behaviour
@pytest.mark.parametrize("solver", ["fast", "rti", "cgmres"])
def test_inactive_below_activation_and_fallback_on_failure(solver):
    cfg = cfg_of(horizon=20, solver=solver)
    ctrl = FastNmpc(cfg, PARAMS)
    cur = Preview(current_a=np.full(20, 40.0))
    cmd = ctrl.step(Measurement(0.0, 24.9, T_IN), cur)
    assert cmd.status == SolverStatus.INACTIVE and cmd.fan_velocity_mps == 0.0 and cmd.iterations == 0
    cmd = ctrl.step(Measurement(1.0, 30.0, T_IN), cur)
    assert cmd.status in (SolverStatus.OK, SolverStatus.MAX_ITER) and not cmd.fallback
    assert cmd.turnaround_s > 0 and math.isfinite(cmd.cost)
    cmd = ctrl.step(Measurement(2.0, 30.0, T_IN), Preview(current_a=np.array([40.0, np.nan])))
    assert cmd.status == SolverStatus.FAILED and cmd.fallback
    assert cmd.fan_velocity_mps == cfg.v_max_mps                        # above T_ref: cool
    cmd = ctrl.step(Measurement(3.0, float("nan"), T_IN), cur)
    assert cmd.status == SolverStatus.FAILED and cmd.fallback and cmd.fan_velocity_mps == cfg.v_max_mps
    cmd = ctrl.step(Measurement(4.0, 30.0, T_IN), cur)                  # recovers
    assert cmd.status in (SolverStatus.OK, SolverStatus.MAX_ITER) and not cmd.fallback


def test_failed_solve_returns_failed_solution_not_a_silent_plan():
    ctrl = FastNmpc(cfg_of(), PARAMS)
    sol = ctrl.solve(30.0, float("inf"), np.full(20, 40.0))
    assert sol.status == SolverStatus.FAILED and math.isnan(sol.cost) and np.all(np.isnan(sol.u_plan))


def test_bad_settings_are_rejected_with_the_allowed_range():
    with pytest.raises(ConfigError, match="nmpc.solver.*fast \\| rti \\| cgmres"):
        FastNmpc(cfg_of(solver="ipopt"), PARAMS)
    with pytest.raises(ConfigError, match="gmres_kmax"):
        FastNmpc(cfg_of(solver="cgmres"), PARAMS, gmres_kmax=0)
    with pytest.raises(ConfigError, match="backend"):
        FastNmpc(cfg_of(), PARAMS, backend="fortran")
    with pytest.raises(ConfigError, match="cg_reinit_rel"):
        FastNmpc(cfg_of(solver="cgmres"), PARAMS, cg_reinit_rel=-1.0)


@pytest.mark.parametrize("key, value", [("gmres_kmax", 0), ("gmres_kmax", 1001), ("dummy_weight", 0.0),
                                        ("zeta", -1.0), ("backend", "fortran")])
def test_a_fast_option_has_one_rule_for_the_scenario_and_for_code(key, value):
    """The scenario's controller section (registry) and a FastNmpc built in code reject a bad
    option with the same rule (ecu_ctrl.nmpc_config.FastSolverOptions): the same "allowed"."""
    from ecu_ctrl.registry import parse_controller_mapping

    with pytest.raises(ConfigError) as from_yaml:
        parse_controller_mapping({"type": "nmpc", "solver": "cgmres", key: value}, "s.yaml: controller", "phev", 1.0)
    with pytest.raises(ConfigError) as from_code:
        FastNmpc(cfg_of(solver="cgmres"), PARAMS, **{key: value})
    rule = [str(e.value).split(f"{key}: ", 1) for e in (from_yaml, from_code)]
    assert rule[0][1] == rule[1][1] and "allowed" in rule[0][1]
    assert rule[0][0].startswith("s.yaml: controller") and rule[1][0].startswith("fast_nmpc")
