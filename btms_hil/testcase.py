"""Test cases with verdicts: a scenario, its faults and assertions, run on the rig.

    btms test CASE.yaml [CASE.yaml ...] [--out DIR] [--realtime-factor K] [--duration S]
    btms test --suite                  # the packaged fault suite (btms_hil/testcases/*.yaml)

A case file::

    name: loss_20pct
    description: 20 % of the frames lost each way
    scenario: us06_hot_rule_based       # packaged name, or a path relative to the case file
    changes: {duration_s: 120}          # top-level scenario keys replaced, a section's keys merged
    faults: [{kind: loss, probability: 0.2}]      # btms_hil.faults
    expect:                             # metric: {min: .., max: ..} (either end may be left out)
      safe_fan_s: {max: 5}

Every case and every assertion is validated before the first case runs.  Each case is a HIL
run (in-process: both nodes as threads, the fault gateway between them) in DIR/<name>/; the
metrics are read from the run folder (plant.csv, the nodes' summaries, faults.csv); MIL runs
only when a case asserts on ``mil_hil_max_temp_diff_k``.  Written to DIR: ``junit.xml`` (one
testcase per case, a failure per broken assertion), ``report.md`` and ``results.json`` (every
metric of every case; the README's table is generated from it).  Each case carries the run's
validity verdict (btms_hil.validity, the one of ``btms hil``): PASS, FAIL or INVALID.  Exit status
0 when every case passes, 1 when one fails, 4 when a run was INVALID, 2 for bad input.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from btms_schema import BtmsError, ConfigError, from_mapping, load_yaml, spec
from btms_schema.table import read_rows
from dbc.node_runtime import EXIT_USAGE, ArgumentParser, write_json
from ecu_ctrl.diagnostics import DTCS, confirmed_dtcs

from .runfolder import RunFolder, default_run_dir
from .validity import EXIT_INVALID, thermal_line, thermal_verdict

PACKAGED_DIR = Path(__file__).resolve().parent / "testcases"
ROW_S = 0.1          # plant.csv has one row per PLANT_MEASUREMENTS cycle

METRICS = {
    "peak_temp_c": "highest module temperature [C]",
    "time_above_40_s": "plant time with the module above 40 C [s]",
    "safe_fan_s": "plant time on the safe command after the first applied command [s]",
    "safe_within_cycles": "command periods from the first fault's start to the plant's safe state",
    "cmd_rejects": "command frames rejected as errors at the plant (crc, dlc, range, sequence, conflict, held)",
    "meas_rejects": "plant frames rejected as errors at the ECU",
    "cmd_repeats": "repeated command frames at the plant (not errors)",
    "meas_repeats": "repeated plant frames at the ECU (not errors)",
    "frames_lost": "counter gaps at both receivers (frames that never arrived)",
    "ecu_overruns": "controller samples the ECU missed or answered late",
    "plant_overruns": "plant steps whose work ended after the next deadline",
    "command_availability": "fraction of controller samples whose command the plant applied",
    "degraded_samples": "ECU samples commanded in degraded mode",
    "fan_mismatch_samples": "ECU samples whose FanVelocityApplied differed from the command",
    "cmd_conflicts": "sequence conflicts on ECU_FAN_COMMAND at the plant",
    "conflict_detect_s": "from the first spoofed frame to the plant's conflict flag [s, bus time x real-time factor]",
    "foreign_command_s": "plant time applying a command the ECU did not send (a spoofed one) [s]",
    "restart_first_frame_accepted": "1 if the plant's receiver accepted the restarted ECU's first command frame",
    "mil_hil_max_temp_diff_k": "max |T_HIL - T_MIL| on the controller's sample grid [K]",
    "dtcs_confirmed": "confirmed DTCs in the ECU's fault memory at the end (ecu_dtc.json, docs/diagnostics.md)",
}
METRICS.update({f"dtc_{_d.name}": f"1 if DTC {_d.name} is confirmed at the end" for _d in DTCS})
_REJECT_KEYS = ("dlc", "crc", "range", "wrong_sequence", "conflict", "held")
for _r in _REJECT_KEYS:                  # rejects by reason
    METRICS[f"cmd_rejects_{_r}"] = f"command frames rejected at the plant for {_r}"
    METRICS[f"meas_rejects_{_r}"] = f"plant frames rejected at the ECU for {_r}"


@dataclass(frozen=True)
class Bound:
    min: float | None = spec(None)
    max: float | None = spec(None)

    def check(self) -> None:
        if self.min is None and self.max is None:
            raise ConfigError("expected min and/or max (allowed: {min: X}, {max: Y}, {min: X, max: Y})")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ConfigError(f"min {self.min:g} is above max {self.max:g}: no value can pass (allowed: min <= max)")

    def holds(self, value: float) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return (self.min is None or value >= self.min - 1e-12) and (self.max is None or value <= self.max + 1e-12)

    def text(self) -> str:
        if self.min is not None and self.max is not None:
            return f"{self.min:g} <= x <= {self.max:g}" if self.min != self.max else f"= {self.min:g}"
        return f">= {self.min:g}" if self.min is not None else f"<= {self.max:g}"


@dataclass(frozen=True)
class TestCase:
    __test__ = False            # not a pytest class

    name: str = spec(doc="the case's name (its run folder)")
    scenario: str = spec(doc="packaged scenario name or a path relative to the case file")
    description: str = spec("")
    changes: dict = spec(default_factory=dict, doc="top-level scenario keys replaced")
    faults: list[dict] = spec(default_factory=list)
    expect: dict = spec(default_factory=dict, doc="metric: {min, max}")
    source: str = spec("<case>", internal=True)
    base_dir: str = spec(".", internal=True)

    def bounds(self) -> dict[str, Bound]:
        out = {}
        for key, value in self.expect.items():
            if key not in METRICS:
                raise ConfigError(f"{self.source}: expect.{str(key)[:40]}: unknown metric (allowed: "
                                  f"{', '.join(METRICS)})")
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                value = {"min": value, "max": value}
            out[key] = from_mapping(Bound, value, f"{self.source}: expect.{key}")
        return out


def load_case(path: str | Path):
    """(TestCase, its Scenario) -- both validated (faults too)."""
    from .perturb import refuse_outside_mil
    from .scenario import PACKAGED_DIR as SCN_DIR
    from .scenario import load_scenario

    path = Path(path)
    if not path.exists() and not path.suffix and "/" not in str(path):        # a packaged case by name
        if not (PACKAGED_DIR / f"{path}.yaml").exists():
            raise ConfigError(f"{path}: no such case file or packaged case (allowed: a YAML path or one of "
                              f"{', '.join(p.stem for p in packaged_cases())})")
        path = PACKAGED_DIR / f"{path}.yaml"
    case = from_mapping(TestCase, load_yaml(path), str(path), source=str(path), base_dir=str(path.resolve().parent))
    case.bounds()
    scn_path = Path(case.scenario)
    if not scn_path.is_absolute() and (Path(case.base_dir) / scn_path).exists():
        scn_path = Path(case.base_dir) / scn_path
    elif not scn_path.exists() and (SCN_DIR / f"{case.scenario}.yaml").exists():
        scn_path = SCN_DIR / f"{case.scenario}.yaml"
    try:
        scn = load_scenario(scn_path)
        base = scn.mapping()
        changes = {k: (dict(base[k], **v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v)
                   for k, v in case.changes.items()}          # a section's keys merge into the base's
        scn = scn.replace(**dict(changes, faults=list(case.faults), name=case.name))
        refuse_outside_mil(scn, "btms test")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return case, scn


def packaged_cases() -> list[Path]:
    return sorted(PACKAGED_DIR.glob("*.yaml"))


# ------------------------------------------------------------------------ metrics

def _read(out: Path, name: str) -> dict:
    p = out / name
    return json.loads(p.read_text()) if p.exists() else {}


def metrics(scn, out: Path, run: dict) -> dict:
    """Every metric of a recorded run folder (NaN where it does not apply)."""
    from .faults import RestartFault, SpoofFault
    from .hil import read_csv

    p = read_csv(out / "plant.csv")
    ps, es = _read(out, "plant_summary.json"), _read(out, "ecu_summary.json")
    t, temp, safe = p["time_s"], p["module_temp_c"], p["safe_fan_active"] == 1
    first_cmd = ps.get("first_command_time_s")
    first_cmd = math.inf if first_cmd is None else first_cmd
    period = scn.command_period_s
    m = {k: math.nan for k in METRICS}
    m["peak_temp_c"] = float(np.nanmax(temp))
    m["time_above_40_s"] = float(np.sum(temp[:-1] > 40.0) * ROW_S)
    m["safe_fan_s"] = float(np.sum(safe[:-1] & (t[:-1] >= first_cmd)) * ROW_S)
    faults = scn.faults
    if faults:
        t0 = min(f.start_s for f in faults)
        after = t[(t >= t0) & safe]
        m["safe_within_cycles"] = float((after[0] - t0) / period) if after.size else math.inf
    prx = ps.get("receive", {}).get("totals", {})
    erx = es.get("receive", {}).get("totals", {})
    m["cmd_rejects"] = float(sum(prx.get(k, 0) for k in _REJECT_KEYS))
    m["meas_rejects"] = float(sum(erx.get(k, 0) for k in _REJECT_KEYS))
    for r in _REJECT_KEYS:
        m[f"cmd_rejects_{r}"], m[f"meas_rejects_{r}"] = float(prx.get(r, 0)), float(erx.get(r, 0))
    m["cmd_repeats"], m["meas_repeats"] = float(prx.get("repeated", 0)), float(erx.get("repeated", 0))
    m["frames_lost"] = float(prx.get("lost", 0) + erx.get("lost", 0))
    m["ecu_overruns"] = float(es.get("overruns", math.nan))
    m["plant_overruns"] = float(ps.get("overruns", math.nan))
    steps = p["cmd_step"][np.isfinite(p["cmd_step"]) & (p["cmd_step"] >= 0)]
    n_samples = int(math.floor(t[-1] / period + 1e-9)) if t.size else 0
    m["command_availability"] = len(set(steps.astype(int).tolist())) / n_samples if n_samples else math.nan
    m["degraded_samples"] = float(es.get("degraded_steps", math.nan))
    m["fan_mismatch_samples"] = float(es.get("fan_mismatch_samples", math.nan))
    m["cmd_conflicts"] = float(ps.get("cmd_conflicts", 0))
    spoofs = [f for f in faults if isinstance(f, SpoofFault)]
    if spoofs:
        # both in bus time (the two clocks of plant time can differ under load), scaled to plant s
        fc = ps.get("first_conflict_bus_s")
        first_spoof = _first_fault_time(out, "spoof")
        m["conflict_detect_s"] = ((fc - first_spoof) * scn.rig.realtime_factor
                                  if fc is not None and first_spoof is not None else math.inf)
    e = read_csv(out / "ecu.csv") if (out / "ecu.csv").exists() else {}
    if e.get("step") is not None and e["step"].size:
        ecu_fan = dict(zip(e["step"].astype(int).tolist(), e["fan_velocity_mps"].tolist()))
        cs = p["cmd_step"]
        foreign = [(not safe[i]) and cs[i] >= 0 and int(cs[i]) in ecu_fan
                   and abs(p["fan_velocity_mps"][i] - ecu_fan[int(cs[i])]) > 0.05 for i in range(t.size - 1)]
        m["foreign_command_s"] = float(sum(foreign) * ROW_S)
    restarts = run.get("faults", {}).get("restarts", [])
    ecu_restarts = [f for f in faults if isinstance(f, RestartFault) and f.node == "ecu"]
    if ecu_restarts and restarts and "started_s" in restarts[-1]:
        m["restart_first_frame_accepted"] = _first_command_accepted(out, ecu_restarts[0].start_s)
    if (out / "ecu_dtc.json").exists():          # the ECU's fault memory (UDS, docs/diagnostics.md)
        confirmed = confirmed_dtcs(_read(out, "ecu_dtc.json"))
        m["dtcs_confirmed"] = float(len(confirmed))
        m.update({f"dtc_{x.name}": float(x.name in confirmed) for x in DTCS})
    cmp = _read(out, "hil.json").get("comparison", {})
    if cmp:
        m["mil_hil_max_temp_diff_k"] = float(cmp["max_abs_temp_diff_k"])
    return m


def _first_command_accepted(out: Path, kill_s: float) -> float:
    """1.0 if the plant's receiver took the restarted ECU's first ECU_FAN_COMMAND (its counter
    starts at 0) as the message's re-initialisation after the timeout -- its first E2E transition
    after the kill at plant time ``kill_s`` -- rather than checking it against the dead ECU's
    counter (issue 13: rejected, a resynchronisation one frame later).  Judged on the receiver's
    own log (plant_events.csv), not on the command the plant applied: the plant applies the newest
    valid command at each step, so a first command that reaches it a whole sample late, just
    before the next one, is accepted and at once superseded (seen in the VM beside two CPU
    burners: first command step 14, first applied 15)."""
    path = out / "plant_events.csv"
    if not path.exists():
        return math.nan
    _, rows = read_rows(path)
    after = [r for r in rows if r["source"] == "ECU_FAN_COMMAND" and float(r["plant_time_s"]) >= kill_s
             and r["event"] in ("initial", "reinit", "resync")]
    return float(bool(after) and after[0]["event"] == "reinit" and after[0]["detail"].startswith("counter 0 "))


def _first_fault_time(out: Path, kind: str) -> float | None:
    _, rows = read_rows(out / "faults.csv")
    return next((float(r["bus_time_s"]) for r in rows if r["kind"] == kind), None)


# ------------------------------------------------------------------------ running

@dataclass
class CaseResult:
    name: str
    description: str
    passed: bool
    metrics: dict
    checks: list = field(default_factory=list)      # (metric, bound text, value, ok)
    wall_s: float = 0.0
    error: str = ""
    run: dict = field(default_factory=dict)
    validity: dict = field(default_factory=dict)    # btms_hil.validity.Verdict.to_dict() of the run

    @property
    def valid(self) -> bool:
        return bool(self.validity.get("valid", True))          # a run that did not complete: FAIL

    @property
    def verdict(self) -> str:
        """PASS, FAIL (an assertion broke) or INVALID (the run itself cannot be trusted)."""
        return "INVALID" if not self.valid else "PASS" if self.passed else "FAIL"


def run_case(case: TestCase, scn, out: Path, *, progress: bool = False, processes: bool = False) -> CaseResult:
    from .hil import record_hil, report_hil
    from .report import run_verdict
    from .runfolder import RunFolder

    w0 = time.monotonic()
    bounds = case.bounds()
    with RunFolder(out, force=True) as folder:
        run = record_hil(scn, folder.path, in_process=not processes, progress=progress)
        if "mil_hil_max_temp_diff_k" in bounds:
            verdict = report_hil(scn, folder.path, progress=progress)["validity"]
        else:                                    # the same verdict, without the MIL twin
            verdict = run_verdict(scn, folder.path, run).to_dict()
        m = metrics(scn, folder.path, run)
    checks = [(k, b.text(), m[k], b.holds(m[k])) for k, b in bounds.items()]
    return CaseResult(case.name, case.description, all(c[3] for c in checks), m, checks,
                      time.monotonic() - w0, run=run, validity=verdict)


def _thermal(m: dict) -> dict:
    """The 40 C limit's result from a case's metrics (peak_temp_c, time_above_40_s)."""
    return thermal_verdict({"peak_temp_c": m.get("peak_temp_c"), "time_above_limit_s": m.get("time_above_40_s")})


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_junit(results: list[CaseResult], path: Path, suite: str = "btms-faults") -> Path:
    root = ET.Element("testsuites")
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(results)),
                       failures=str(sum(not r.passed for r in results)),
                       errors=str(sum(not r.valid for r in results)),
                       time=f"{sum(r.wall_s for r in results):.3f}")
    for r in results:
        tc = ET.SubElement(ts, "testcase", classname=suite, name=r.name, time=f"{r.wall_s:.3f}")
        for metric, bound, value, ok in r.checks:
            if not ok:
                ET.SubElement(tc, "failure", message=f"{metric} = {_fmt(value)}, expected {bound}",
                              type="AssertionError").text = METRICS[metric]
        if not r.valid and r.validity:
            ET.SubElement(tc, "error", message=r.validity.get("verdict", "INVALID"), type="InvalidRun").text = \
                "the run's validity verdict (btms_hil.validity): its result cannot be trusted"
        props = ET.SubElement(tc, "properties")
        for k, v in r.metrics.items():
            ET.SubElement(props, "property", name=k, value=_fmt(v))
    ET.indent(root)
    path.write_text(ET.tostring(root, encoding="unicode") + "\n")
    return path


def write_markdown(results: list[CaseResult], path: Path, header: str) -> Path:
    lines = [f"# Fault suite: {sum(r.passed for r in results)}/{len(results)} cases pass", "", header, "",
             "| case | verdict | assertions | 40 C limit | validity | description |", "|---|---|---|---|---|---|"]
    for r in results:
        checks = "; ".join(f"{'' if ok else '**'}{k} = {_fmt(v)} ({b}){'' if ok else '**'}"
                           for k, b, v, ok in r.checks)
        thermal = thermal_line(_thermal(r.metrics)) if r.metrics else "-"
        lines.append(f"| {r.name} | {r.verdict} | {checks} | {thermal} | {r.validity.get('verdict', '-')} | "
                     f"{r.description} |")
    lines += ["", "Metrics: " + "; ".join(f"`{k}`: {v}" for k, v in METRICS.items()) + ".", ""]
    path.write_text("\n".join(lines))
    return path


README_BEGIN, README_END = "<!-- faults:begin -->", "<!-- faults:end -->"
README_COLUMNS = (("safe_fan_s", "safe fan [s]"), ("cmd_rejects", "cmd rejects"), ("meas_rejects", "meas rejects"),
                  ("meas_repeats", "meas repeats"), ("frames_lost", "frames lost"), ("ecu_overruns", "ECU overruns"),
                  ("degraded_samples", "degraded samples"), ("command_availability", "cmd availability"),
                  ("conflict_detect_s", "conflict flagged after [s]"),
                  ("foreign_command_s", "spoofed cmd applied [s]"),
                  ("restart_first_frame_accepted", "restart: 1st frame accepted"))


def readme_section(results: dict, source: str) -> str:
    """The README's fault-suite section, generated from a results.json (``btms test`` output)."""
    head = "| case | verdict | " + " | ".join(h for _, h in README_COLUMNS) + " |"
    rows = [head, "|" + "---|" * (len(README_COLUMNS) + 2)]
    for c in results["cases"]:
        m = c["metrics"]
        rows.append(f"| {c['name']} | {'PASS' if c['passed'] else 'FAIL'} | "
                    + " | ".join(_fmt(m.get(k)) for k, _ in README_COLUMNS) + " |")
    return "\n".join([README_BEGIN, "## Fault insertion and verdicts", "",
                      f"The packaged fault suite (`btms_hil/testcases/*.yaml`, a hot 120 s US06 window), each case "
                      f"with its verdict; generated from `{source}` by "
                      f"`python -m btms_hil.testcase --readme {source}`. "
                      + results["header"], "", *rows, "", README_END])


def update_readme(results_path: Path, readme: Path) -> None:
    text = readme.read_text()
    section = readme_section(json.loads(results_path.read_text()), str(results_path))
    if README_BEGIN in text:
        a, b = text.index(README_BEGIN), text.index(README_END) + len(README_END)
        text = text[:a] + section + text[b:]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    readme.write_text(text)


def main(argv=None, prog: str = "btms test") -> int:
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if argv_list[:1] == ["--readme"] and len(argv_list) == 2:
        update_readme(Path(argv_list[1]), Path(__file__).resolve().parents[1] / "README.md")
        return 0
    ap = ArgumentParser(prog=prog, description="Run test cases (scenario + faults + assertions) with verdicts.")
    ap.add_argument("cases", nargs="*", help="case YAML files or packaged case names (e.g. loss_20pct)")
    ap.add_argument("--suite", action="store_true", help="the packaged fault suite (btms_hil/testcases)")
    ap.add_argument("--out", help="folder (default runs/<time>_test)")
    ap.add_argument("--force", action="store_true", help="replace an existing --out folder")
    ap.add_argument("--realtime-factor", type=float, metavar="K", help="override rig.realtime_factor of every case")
    ap.add_argument("--duration", type=float, metavar="S", help="override duration_s of every case")
    ap.add_argument("-k", metavar="NAME", action="append", help="only cases whose name contains NAME")
    ap.add_argument("--processes", action="store_true",
                    help="plant and ECU as two processes on the scenario's SocketCAN bus, the gateway to the next "
                         "channel (vcan0 <-> vcan1); default in-process")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    paths = [Path(c) for c in args.cases] + (packaged_cases() if args.suite else [])
    if not paths:
        ap.error("no case given (allowed: CASE.yaml ... or --suite)")
    try:
        loaded = []
        for p in paths:
            case, scn = load_case(p)
            if args.k and not any(k in case.name for k in args.k):
                continue
            changes = {}
            if args.realtime_factor is not None:        # 0 or a negative one: refused by the rig's range
                changes["rig"] = dict(scn.mapping()["rig"], realtime_factor=args.realtime_factor)
            if args.duration is not None:
                changes["duration_s"] = args.duration
            if changes:
                try:
                    scn = scn.replace(**changes)
                except ConfigError as exc:                  # the option's value, named as the option
                    opts = " ".join(f"--{o.replace('_', '-')} {getattr(args, o):g}"
                                    for o in ("realtime_factor", "duration") if getattr(args, o) is not None)
                    raise ConfigError(f"{opts}: {exc}") from None
            loaded.append((case, scn))
        names = [c.name for c, _ in loaded]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"name: {dup[0]!r} is given twice (allowed: distinct case names)")
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    top = Path(args.out) if args.out else default_run_dir("test")
    try:
        RunFolder(top, force=args.force)       # --out: writable, not an existing run unless --force
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    top.mkdir(parents=True, exist_ok=True)
    results = []
    load0 = os.getloadavg()[0]
    for case, scn in loaded:
        try:
            r = run_case(case, scn, top / case.name, progress=not args.quiet, processes=args.processes)
        except BtmsError as exc:
            r = CaseResult(case.name, case.description, False, {}, [("run", "completes", math.nan, False)],
                           error=str(exc))
        results.append(r)
        print(f"{prog}: {r.name}: {r.verdict} ({r.wall_s:.1f} s) "
              + "; ".join(f"{k} = {_fmt(v)} ({b})" for k, b, v, ok in r.checks)
              + (f"; {thermal_line(_thermal(r.metrics))}" if r.metrics else "")
              + ("" if r.valid or r.error else f"; {r.validity.get('verdict', '')}"), file=sys.stderr, flush=True)
    rtf = {s.rig.realtime_factor for _, s in loaded}
    header = (("Two processes on SocketCAN (the fault gateway between vcan0 and vcan1)" if args.processes else
               "In-process rig (plant and ECU threads on python-can `virtual`, the fault gateway between them)")
              + f", real-time factor {', '.join(f'{x:g}' for x in sorted(rtf))}; host load "
              f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end ({os.cpu_count()} CPUs).  "
              f"Command: `{prog} {' '.join(argv if argv is not None else sys.argv[1:])}`.")
    write_junit(results, top / "junit.xml")
    write_markdown(results, top / "report.md", header)
    write_json(top / "results.json", {"header": header, "cases": [
        {"name": r.name, "description": r.description, "passed": r.passed, "metrics": r.metrics,
         "checks": [{"metric": k, "bound": b, "value": v, "ok": ok} for k, b, v, ok in r.checks],
         "wall_s": r.wall_s, "error": r.error, "faults_injected": r.run.get("faults", {}).get("injected", {}),
         "validity": r.validity, "thermal": _thermal(r.metrics) if r.metrics else {}}
        for r in results]})
    invalid = [r.name for r in results if not r.valid and not r.error]
    print(f"wrote {top}/ (junit.xml, report.md, results.json): {sum(r.passed for r in results)}/{len(results)} pass"
          + (f"; INVALID runs: {', '.join(invalid)}" if invalid else ""))
    # an invalid run's assertions cannot be trusted either way: 4 before 1
    return EXIT_INVALID if invalid else 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main(prog="python -m btms_hil.testcase"))
