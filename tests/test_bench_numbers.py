"""The published figures: README tables are what the committed JSON renders, and the
JSON's non-timing numbers still come out of the code.

benchmarks/results.json (``bench_nmpc.py --json``), benchmarks/hil_results.json
(``hil_numbers.py --json``) and benchmarks/netns_results.json (``bench_netns.py --json``) are
the record of a measured run; benchmarks/render.py turns
them into the generated parts of README.md and benchmarks/README.md.  Two checks:

* drift: the committed READMEs equal what the committed JSON renders (exact);
* reproduction: a cheap subset of the deterministic numbers -- closed-loop costs of our
  solvers and of CasADi/IPOPT (their dJ against the converged solver), MAX_ITER and
  re-initialisation counts, DP cost, the C/GMRES trigger sweep -- recomputed here and
  compared with the JSON.  Tolerances: costs relative 1e-6 (the solvers converge to
  1e-8 and the C kernel is deterministic; this leaves room for another libm), dJ of a
  solver vs ``fast`` absolute 1e-6 (CasADi's ~1e-12..1e-8 included), counts +-2 samples
  (a sample whose step sits at the tolerance can flip).  Timings are never compared.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from _bench import bench_module

ROOT = Path(__file__).resolve().parents[1]
REL_J, ABS_DJ, COUNT = 1e-6, 1e-6, 2




render = bench_module("render")
RESULTS = render.load_json(render.RESULTS)
HIL = render.load_json(render.HIL_RESULTS)
NETNS = render.load_json(render.NETNS_RESULTS)


def test_committed_json_exists_and_is_a_full_run():
    assert RESULTS is not None and HIL is not None
    assert not RESULTS["quick"] and max(RESULTS["settings"]["horizons"]) == 400
    assert RESULTS["load_start"] and RESULTS["load_end"] and RESULTS["host"]["cpus"]


@pytest.mark.parametrize("readme", [render.BENCH_README, render.MAIN_README],
                         ids=lambda p: p.relative_to(ROOT).as_posix())
def test_committed_readme_is_what_the_committed_json_renders(readme):
    expected = render.rendered(RESULTS, HIL, NETNS)[readme]
    assert readme.read_text() == expected, (
        f"{readme.relative_to(ROOT)} drifted from the JSON: run .venv/bin/python benchmarks/render.py")


def test_render_reacts_to_the_json():
    """The drift check can fail: a changed number in the JSON changes the README text."""
    import copy
    changed = copy.deepcopy(RESULTS)
    row = next(r for r in changed["whole"] if r["solver"] == "fast" and r["n"] == 400)
    row["J"] *= 1.5
    assert render.rendered(changed, HIL)[render.BENCH_README] != render.rendered(RESULTS, HIL)[render.BENCH_README]


def test_netns_json_is_a_full_run_and_its_block_reacts_to_it():
    """The netns block comes from a whole-UDDS run of bench_netns.py (not --quick), and its
    ratio is what the JSON's own numbers give; a changed number changes the README."""
    import copy
    assert NETNS is not None and not NETNS["quick"] and NETNS["load_start"] and NETNS["load_end"]
    r = NETNS["rig"]
    assert r["plant_finished"] and r["plant_time_s"] >= 1369 and r["controller"] == "rule_based"
    bare = next(p for p in NETNS["ping_pong"] if p["mode"] == "direct")
    assert NETNS["overhead_over_ping_pong_p50"] == pytest.approx(r["overhead_p50_s"] / bare["rtt_p50_s"])
    changed = copy.deepcopy(NETNS)
    changed["rig"]["plant_overruns"] += 1
    assert render.rendered(RESULTS, HIL, changed)[render.MAIN_README] != \
        render.rendered(RESULTS, HIL, NETNS)[render.MAIN_README]


# ------------------------------------------------------------------ reproduction of the non-timing numbers
@pytest.fixture(scope="module")
def bench():
    return bench_module("bench_nmpc")


@pytest.fixture(scope="module")
def currents(bench):
    return bench.load_currents()


def _cfg(bench, sc, n):
    cyc, vmax, gam = bench.parse_scenario(sc)
    return cyc, bench.NmpcConfig(horizon=n, lam=10.0, gam=gam, v_max_mps=vmax)


def test_currents_are_the_committed_ones(currents):
    import numpy as np
    c = RESULTS["currents"]
    assert currents["udds"].size == c["udds_steps"] and currents["us06x4"].size == c["us06x4_steps"]
    assert math.sqrt(float(np.mean(currents["udds"] ** 2))) == pytest.approx(c["udds_rms_a"], rel=1e-9)
    assert math.sqrt(float(np.mean(currents["us06x4"] ** 2))) == pytest.approx(c["us06x4_rms_a"], rel=1e-9)


# windows at the two short horizons (cheap) for our C-kernel solvers and CasADi/IPOPT multiple shooting
WINDOW_CASES = [(sc, n) for sc in ("udds_v24_g1", "us06x4_v50") for n in (10, 20)]
WINDOW_SOLVERS = ("fast", "rti", "cgmres", "cgmres-raw", "ipopt-ms")


@pytest.mark.parametrize("case", WINDOW_CASES, ids=lambda c: f"{c[0]}-N{c[1]}")
def test_window_costs_and_counts_reproduce(bench, currents, case):
    sc, n = case
    cyc, cfg = _cfg(bench, sc, n)
    j_fast = None
    for name in WINDOW_SOLVERS:
        ref = render._one(RESULTS["windows"], scenario=sc, n=n, solver=name)
        assert ref is not None and ref["done"] == ref["steps"], (sc, n, name)
        ctrl = bench.make(name, cfg)
        temps, vs, _, _, status = bench.closed_loop(ctrl, currents[cyc], ref["steps"])
        J = bench.closed_loop_cost(temps, vs, cfg)
        j_fast = J if name == "fast" else j_fast
        assert J == pytest.approx(ref["J"], rel=REL_J), (sc, n, name)
        assert abs((J / j_fast - 1.0) - ref["dJ"]) <= ABS_DJ, (sc, n, name)
        maxit = sum(s == bench.SolverStatus.MAX_ITER for s in status)
        assert abs(maxit - ref["maxit"]) <= COUNT, (sc, n, name)
        assert ref["fail"] == sum(s == bench.SolverStatus.FAILED for s in status)
        if name.startswith("cgmres"):
            assert abs(ctrl.cg_reinit_count - ref["reinit"]) <= COUNT, (sc, n, name)


def test_whole_trip_udds_gamma1_at_400_reproduces(bench, currents):
    """The headline scenario: the converged loop's cost, RTI's and C/GMRES's excess over
    it, C/GMRES's re-initialisations and the modulating share."""
    cyc, cfg = _cfg(bench, "udds_v24_g1", 400)
    j_fast = None
    for name in ("fast", "rti", "cgmres"):
        ref = render._one(RESULTS["whole"], scenario="udds_v24_g1", n=400, solver=name)
        ctrl = bench.make(name, cfg)
        temps, vs, _, _, status = bench.closed_loop(ctrl, currents[cyc], currents[cyc].size)
        J = bench.closed_loop_cost(temps, vs, cfg)
        j_fast = J if name == "fast" else j_fast
        assert J == pytest.approx(ref["J"], rel=REL_J), name
        assert abs((J / j_fast - 1.0) - ref["dJ"]) <= ABS_DJ, name
        assert bench.modulating_fraction(vs, status, cfg) == pytest.approx(ref["modulating"], abs=COUNT / len(vs))
        if name == "cgmres":
            assert abs(ctrl.cg_reinit_count - ref["reinit"]) <= COUNT


def test_dp_cost_reproduces(bench, currents):
    from ecu_ctrl.dp import dynamic_programming
    ref = render._one(RESULTS["dp"], scenario="udds_v24")
    cyc, cfg = _cfg(bench, "udds_v24", 400)
    res = dynamic_programming(currents[cyc], bench.T_IN, bench.TEMP0, bench.NmpcConfig(lam=10.0, gam=cfg.gam,
                                                                                        v_max_mps=cfg.v_max_mps),
                              bench.PARAMS)
    assert res.cost == pytest.approx(ref["J_dp"], rel=REL_J)
    assert res.velocity_set_mps.size == ref["levels"]


def test_cgmres_trigger_sweep_entry_reproduces(bench, currents):
    sc, n, rel = "udds_v24_g1", 20, 1e-6
    ref = render._one(RESULTS["reinit_sweep"], scenario=sc, n=n, cg_reinit_rel=rel)
    cyc, cfg = _cfg(bench, sc, n)
    t, v, _, _, _ = bench.closed_loop(bench.make("fast", cfg), currents[cyc], currents[cyc].size)
    j_fast = bench.closed_loop_cost(t, v, cfg)
    ctrl = bench.FastNmpc(bench.dataclasses.replace(cfg, solver="cgmres"), bench.PARAMS, backend="c",
                          cg_reinit_rel=rel)
    t, v, _, _, _ = bench.closed_loop(ctrl, currents[cyc], currents[cyc].size)
    assert abs((bench.closed_loop_cost(t, v, cfg) / j_fast - 1.0) - ref["dJ"]) <= ABS_DJ
    assert abs(ctrl.cg_reinit_count - ref["reinit"]) <= COUNT


def test_hil_json_mil_twin_reproduces(tmp_path):
    """The HIL record's MIL twin (same scenario, same controller) is deterministic: its
    peak temperature and closed-loop cost come out again.  The HIL side itself (threads on
    a virtual bus at 10x real time, minutes of wall time) is not rerun here."""
    from btms_hil.mil import run_mil
    from btms_hil.scenario import load_scenario
    res = run_mil(load_scenario(HIL["scenario"]), tmp_path, progress=False)
    assert res.summary["peak_temp_c"] == pytest.approx(HIL["mil"]["peak_temp_c"], abs=1e-6)
    assert res.summary["closed_loop_cost"] == pytest.approx(HIL["mil"]["closed_loop_cost"], rel=REL_J)
    assert HIL["comparison"]["samples"] >= 0.99 * len(res.record)   # the comparison covered the whole trip
