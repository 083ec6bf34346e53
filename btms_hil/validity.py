"""Whether a run's result can be trusted: the validity verdict, and the thermal verdict.

:func:`hil_verdict` is the one function that judges a HIL run, from the run's own records (the
plant's and the ECU's summaries, the bus-log check, the MIL-vs-HIL comparison, the run record)
against :class:`btms_schema.scenario.ValidityLimits` (``rig.validity:``, where every default says
why).  ``VALID`` or ``INVALID: reasons``; an invalid run exits with :data:`EXIT_INVALID`.  The
rules:

- real time kept: share of plant steps overrun, worst wake-up lateness and how far behind
  schedule the plant ended (plant time);
- every message's cycle time against its DBC GenMsgCycleTime: median, p99 gap and largest gap
  (the bus log's cycle-time rule, dbc.codec.LogReport.cycle_problems);
- plant time on the safe fan, ECU samples degraded or in fallback beyond the MIL twin's, and why;
- E2E rejects and lost frames at either node;
- MIL vs HIL: the largest temperature difference and the mean fan difference.

With ``faults:`` the bus is disturbed on purpose: the cycle, safe-fan, fallback, E2E and MIL rules
are reported (their effect is what the test case's ``expect:`` judges) and only real time judges.

:func:`thermal_verdict` is the controller's result against the 40 degC limit (peak, time above,
margin), stated by mil, hil and test; :func:`range_verdict` a run that left its plant model's
validity range (it stops there, its data kept).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

#: exit status of a run whose result cannot be trusted (INVALID), next to 2 (bad input) and 3
#: (a plant that never got a command)
EXIT_INVALID = 4


@dataclass
class Check:
    rule: str
    ok: bool
    value: str                   # what was measured, with its unit
    limit: str                   # what was allowed
    judged: bool = True          # False: reported only (faults injected on purpose)
    why: str = ""


@dataclass
class Verdict:
    checks: list[Check] = field(default_factory=list)
    stopped: str = ""            # the plant left its model's range: what and when

    @property
    def valid(self) -> bool:
        return not self.stopped and all(c.ok for c in self.checks if c.judged)

    @property
    def reasons(self) -> list[str]:
        out = [self.stopped] if self.stopped else []
        return out + [f"{c.rule}: {c.value} (limit {c.limit})" + (f", {c.why}" if c.why else "")
                      for c in self.checks if c.judged and not c.ok]

    def line(self) -> str:
        return "VALID" if self.valid else "INVALID: " + "; ".join(self.reasons)

    def to_dict(self) -> dict:
        return {"valid": self.valid, "verdict": self.line(), "reasons": self.reasons,
                "stopped": self.stopped, "checks": [asdict(c) for c in self.checks]}

    def table(self) -> list[str]:
        """Markdown rows of every check."""
        rows = ["| rule | value | limit | result |", "|---|---|---|---|"]
        for c in self.checks:
            res = ("ok" if c.ok else "FAIL") if c.judged else ("ok" if c.ok else "over (faults injected: reported)")
            rows.append(f"| {c.rule} | {c.value}" + (f" ({c.why})" if c.why and not c.ok else "")
                        + f" | {c.limit} | {res} |")
        return rows


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _within(value: float, limit: float) -> bool:
    """A NaN value (nothing measured) passes only where nothing was to be measured -- callers say."""
    return not (value > limit)


def hil_verdict(plant: dict, ecu: dict, log, cmp: dict, limits, *, faults: bool = False,
                mil_fallback_samples: int = 0, realtime_factor: float = 1.0, stopped: str = "") -> Verdict:
    """The validity verdict of one HIL run.  ``plant``/``ecu``: the nodes' summaries
    (``plant_summary.json``, ``ecu_summary.json``); ``log``: the bus log's check
    (dbc.check_log, with ``limits``' cycle rules) or None; ``cmp``: report.comparison."""
    v = Verdict(stopped=stopped)
    add = v.checks.append
    rtf = float(realtime_factor)
    steps = int(plant.get("steps") or 0)
    over = int(plant.get("overruns") or 0)
    share = over / steps if steps else (1.0 if over else 0.0)
    episodes = plant.get("overrun_episodes")        # runs of consecutive late steps (older summaries: none)
    add(Check("plant overruns", _within(share, limits.overrun_share_max),
              f"{share:.2%} ({over} of {steps} steps" + (f" in {episodes} episodes)" if over and episodes else ")"),
              f"{limits.overrun_share_max:.2%}"))
    late_s = _num(plant.get("lateness_max_ms")) * 1e-3 * rtf          # wall ms -> plant s
    add(Check("worst plant lateness", _within(late_s, limits.lateness_max_s),
              f"{late_s:.3f} s plant time" if math.isfinite(late_s) else "not measured",
              f"{limits.lateness_max_s:g} s"))
    wall, t_plant = _num(plant.get("wall_s")), _num(plant.get("plant_time_s"))
    behind = wall * rtf - t_plant if math.isfinite(wall) and math.isfinite(t_plant) else math.nan
    add(Check("plant behind schedule at its end", _within(behind, limits.lateness_max_s),
              f"{behind:.3f} s plant time" if math.isfinite(behind) else "not measured",
              f"{limits.lateness_max_s:g} s"))
    if plant.get("finished") is False:
        add(Check("plant reached the end of its cycle", False, f"stopped at {t_plant:.1f} s", "the whole cycle"))
    judged = not faults
    if log is not None:
        add(_cycle_check(log, limits, judged))
    step_s = _num(plant.get("step_s"))
    safe_s = int(plant.get("safe_fan_steps") or 0) * (step_s if math.isfinite(step_s) else 0.0)
    first = _num(plant.get("first_command_time_s"))
    add(Check("plant time on the safe fan", _within(safe_s, limits.safe_fan_max_s), f"{safe_s:.2f} s",
              f"{limits.safe_fan_max_s:g} s", judged,
              why=("no valid ECU_FAN_COMMAND for command_timeout_cycles"
                   + (f"; first command at {first:.2f} s" if math.isfinite(first) else "; no command ever"))))
    degraded = int(ecu.get("degraded_steps") or 0)
    extra_fb = max(int(ecu.get("fallback_steps") or 0) - int(mil_fallback_samples or 0), 0)
    reasons = ecu.get("degraded_reasons") or {}
    add(Check("ECU samples degraded or in fallback beyond MIL", degraded + extra_fb <= limits.fallback_max_samples,
              f"{degraded} degraded + {extra_fb} fallback", f"{limits.fallback_max_samples}", judged,
              why=", ".join(f"{k} x{n}" for k, n in sorted(reasons.items()))))
    rej_cmd = sum((plant.get("cmd_rejects") or {}).values())
    rej_meas = sum(sum(r.values()) for r in (ecu.get("meas_rejects") or {}).values())
    lost = sum(int(((node.get("receive") or {}).get("totals") or {}).get("lost", 0)) for node in (plant, ecu))
    n_e2e = rej_cmd + rej_meas + lost
    add(Check("E2E rejects and lost frames", n_e2e <= limits.e2e_rejects_max,
              f"{rej_cmd} at the plant, {rej_meas} at the ECU, {lost} lost", f"{limits.e2e_rejects_max}", judged))
    if not cmp:                  # no MIL twin (btms test without a MIL assertion): nothing to compare
        return v
    dt = _num(cmp.get("max_abs_temp_diff_k"))
    add(Check("MIL vs HIL largest temperature difference", _within(dt, limits.mil_temp_diff_max_k),
              f"{dt:.4f} K" + (f" at {cmp['max_abs_temp_diff_at_s']:.0f} s" if "max_abs_temp_diff_at_s" in cmp else ""),
              f"{limits.mil_temp_diff_max_k:g} K", judged))
    dv = _num(cmp.get("mean_abs_fan_diff_mps"))
    add(Check("MIL vs HIL mean fan difference", _within(dv, limits.mil_fan_diff_max_mps), f"{dv:.3f} m/s",
              f"{limits.mil_fan_diff_max_mps:g} m/s", judged))
    return v


def _cycle_check(log, limits, judged: bool) -> Check:
    """Every message's gaps against its GenMsgCycleTime (the bus log's cycle rule); the value names
    how many messages are off and the worst one, the report's bus-log section lists them all."""
    problems = log.cycle_problems()
    off = sorted({p.split(":")[0] for p in problems})
    worst, ratio = "", 0.0
    for m in log.messages.values():
        if m.cycle_max_s is not None and m.cycle_max_s / m.expected_cycle_s > ratio:
            ratio = m.cycle_max_s / m.expected_cycle_s
            p99 = (m.cycle_p99_s or 0.0) / m.expected_cycle_s
            worst = f"{m.name} largest gap {m.cycle_max_s * 1e3:.1f} ms = {ratio:.1f} cycles, p99 {p99:.2f} cycles"
    value = (f"{len(off)} of {len(log.messages)} messages off" if off else f"{len(log.messages)} messages within") \
        + (f"; worst {worst}" if worst else "")
    return Check("cycle times vs GenMsgCycleTime", not problems, value,
                 f"median +-{log.cycle_tolerance:.0%}, p99 {limits.cycle_p99_cycles:g}, "
                 f"largest {limits.cycle_max_gap_cycles:g} cycles", judged)


# ------------------------------------------------------------------ thermal

def thermal_verdict(summary: dict, limit_c: float = 40.0) -> dict:
    """The controller's result against the module limit: peak, time above, margin (limit - peak)."""
    peak = _num(summary.get("peak_temp_c"))
    above = _num(summary.get("time_above_limit_s"))
    margin = limit_c - peak
    return {"limit_c": limit_c, "peak_temp_c": peak, "time_above_limit_s": above, "margin_k": margin,
            "kept": bool(above == 0 and margin >= 0)}


def thermal_line(t: dict) -> str:
    if not math.isfinite(t["peak_temp_c"]):
        return f"{t['limit_c']:g} C limit: no samples"
    head = "kept" if t["kept"] else "EXCEEDED"
    return (f"{t['limit_c']:g} C limit {head}: peak {t['peak_temp_c']:.2f} C, {t['time_above_limit_s']:.0f} s above, "
            f"margin {t['margin_k']:+.2f} K")


def range_verdict(exc: BaseException, time_s: float) -> str:
    """The verdict of a run that stopped where its plant left the model's validity range."""
    return f"plant left its model's validity range at t = {time_s:.1f} s: {exc}"
