#!/usr/bin/env python
"""Tables of benchmarks/README.md and the headline paragraph of README.md, from JSON.

    .venv/bin/python benchmarks/render.py            # rewrite both READMEs from the committed JSON
    .venv/bin/python benchmarks/render.py --check    # exit 1 if a README differs from what the JSON renders

Inputs: benchmarks/results.json (``bench_nmpc.py --json``) and benchmarks/hil_results.json
(``hil_numbers.py --json``).  Each README keeps its text; only the parts between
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
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results.json"
HIL_RESULTS = HERE / "hil_results.json"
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
