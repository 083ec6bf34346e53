"""The validity verdict (btms_hil.validity): every rule judged against hand-built run records
(each can pass and each can fail), the thresholds from the scenario's ``rig.validity``, the
thermal verdict, a MIL plant that leaves its model's range, the quiet event log, and one real
short in-process run through the CLI (verdict in report.md, summary.json, the last line, exit 4)."""
from __future__ import annotations

import copy
import json
import math

import pytest

from btms_hil.mil import run_mil
from btms_hil.results import RunRecord, summarize
from btms_hil.scenario import load_scenario
from btms_hil.validity import EXIT_INVALID, hil_verdict, thermal_line, thermal_verdict
from btms_schema import ConfigError
from btms_schema.scenario import ValidityLimits, scenario_from_mapping
from dbc.codec import LogReport, MessageLogStats
from dbc.node_runtime import EventLog

RTF = 10.0


def _msg(name: str, cycle_s: float, *, median: float = 1.0, p99: float = 1.1, largest: float = 1.4):
    """A message's log statistics with gaps given in cycle times (bus seconds = DBC cycle / RTF)."""
    c = cycle_s / RTF
    return MessageLogStats(name=name, frames=1000, accepted=1000, rejects={}, expected_cycle_s=c,
                           cycle_median_s=median * c, cycle_min_s=0.9 * c, cycle_max_s=largest * c,
                           cycle_p99_s=p99 * c)


def _log(**status):
    msgs = {"PLANT_STATUS": _msg("PLANT_STATUS", 0.1, **status), "ECU_FAN_COMMAND": _msg("ECU_FAN_COMMAND", 1.0)}
    return LogReport(path="bus.log", frames=2000, unknown_ids={}, ignored_frames=0, messages=msgs,
                     cycle_tolerance=0.1, max_gap_cycles=3.0, p99_cycles=1.5)


def _records():
    """A 100 s run at 10x that kept real time: 10 000 plant steps of 10 ms."""
    plant = {"steps": 10000, "plant_time_s": 100.0, "wall_s": 10.002, "step_s": 0.01, "overruns": 12,
             "lateness_max_ms": 2.0, "safe_fan_steps": 1, "first_command_time_s": 0.01, "finished": True,
             "cmd_rejects": {"crc": 0, "dlc": 0}, "receive": {"totals": {"lost": 0}}}
    ecu = {"degraded_steps": 0, "fallback_steps": 2, "degraded_reasons": {},
           "meas_rejects": {"PLANT_STATUS": {"crc": 0}}, "receive": {"totals": {"lost": 0}}}
    cmp = {"max_abs_temp_diff_k": 0.01, "max_abs_temp_diff_at_s": 50.0, "mean_abs_fan_diff_mps": 0.05}
    return plant, ecu, cmp


DEFAULTS = ValidityLimits()


def _judge(plant, ecu, cmp, log=None, limits=DEFAULTS, **kw):
    kw.setdefault("mil_fallback_samples", 2)
    return hil_verdict(plant, ecu, _log() if log is None else log, cmp, limits, realtime_factor=RTF, **kw)


def test_a_run_that_kept_every_rule_is_valid():
    v = _judge(*_records())
    assert v.valid and v.line() == "VALID" and v.reasons == []
    assert all(c.ok for c in v.checks) and len(v.checks) == 9


def _set(path: str, value):
    def change(recs):
        which, *keys = path.split(".")
        d = recs[("plant", "ecu", "cmp").index(which)]
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


# (change to the passing records, the rule that must fail); each a just-over-the-limit value
BREAKS = [
    (_set("plant.overruns", 101), "plant overruns"),                       # 1.01 % > 1 %
    (_set("plant.lateness_max_ms", 10.1), "worst plant lateness"),         # 10.1 ms wall x 10 = 0.101 s
    (_set("plant.wall_s", 10.011), "plant behind schedule at its end"),    # 100.11 s of plant time due
    (_set("plant.finished", False), "plant reached the end of its cycle"),
    (_set("plant.safe_fan_steps", 101), "plant time on the safe fan"),     # 1.01 s > 1 s
    (_set("ecu.degraded_steps", 1), "ECU samples degraded or in fallback beyond MIL"),
    (_set("ecu.fallback_steps", 3), "ECU samples degraded or in fallback beyond MIL"),   # MIL had 2
    (_set("plant.cmd_rejects.crc", 1), "E2E rejects and lost frames"),
    (_set("ecu.meas_rejects.PLANT_STATUS.crc", 1), "E2E rejects and lost frames"),
    (_set("ecu.receive.totals.lost", 1), "E2E rejects and lost frames"),
    (_set("cmp.max_abs_temp_diff_k", 0.26), "MIL vs HIL largest temperature difference"),
    (_set("cmp.mean_abs_fan_diff_mps", 0.51), "MIL vs HIL mean fan difference"),
]


@pytest.mark.parametrize("change, rule", BREAKS, ids=[f"{r}-{i}" for i, (_, r) in enumerate(BREAKS)])
def test_each_rule_fails_alone_just_over_its_limit(change, rule):
    recs = copy.deepcopy(_records())
    change(recs)
    v = _judge(*recs)
    assert not v.valid
    failed = [c.rule for c in v.checks if not c.ok]
    assert failed == [rule]
    assert v.line().startswith("INVALID: " + rule)


@pytest.mark.parametrize("gaps, what", [({"median": 1.11}, "median cycle"), ({"p99": 1.51}, "p99 gap"),
                                        ({"largest": 3.01}, "largest gap")])
def test_cycle_times_fail_on_the_median_the_p99_or_the_largest_gap(gaps, what):
    """The bus-log rule judges p99 and the largest gap, not only the median (issue 20: a 2.5 s gap
    of a 100 ms message passed the median check)."""
    v = _judge(*_records(), log=_log(**gaps))
    assert [c.rule for c in v.checks if not c.ok] == ["cycle times vs GenMsgCycleTime"]
    assert "1 of 2 messages off" in v.reasons[0]
    assert any(what in p and p.startswith("PLANT_STATUS") for p in _log(**gaps).cycle_problems())
    assert _log(largest=3.0).cycle_problems() == []          # at the limit: still within


def test_with_faults_only_real_time_judges():
    plant, ecu, cmp = _records()
    ecu["degraded_steps"], cmp["max_abs_temp_diff_k"] = 40, 3.0
    v = _judge(plant, ecu, cmp, faults=True)
    assert v.valid and sum(not c.ok for c in v.checks) == 2     # both reported, not judged
    plant["overruns"] = 5000
    assert _judge(plant, ecu, cmp, faults=True).reasons[0].startswith("plant overruns: 50.00% (5000 of 10000 steps)")
    plant["overrun_episodes"] = 3               # the reason says how many stalls made them
    assert _judge(plant, ecu, cmp, faults=True).reasons[0].startswith(
        "plant overruns: 50.00% (5000 of 10000 steps in 3 episodes)")


def test_a_plant_out_of_its_models_range_is_invalid_whatever_else():
    v = _judge(*_records(), stopped="plant left its model's validity range at t = 3.0 s: x")
    assert not v.valid and v.reasons == ["plant left its model's validity range at t = 3.0 s: x"]


def test_thresholds_come_from_rig_validity_and_are_validated():
    plant, ecu, cmp = _records()
    plant["overruns"] = 500                                             # 5 %
    scn = scenario_from_mapping({"rig": {"validity": {"overrun_share_max": 0.06}}}, "x.yaml")
    assert _judge(plant, ecu, cmp, limits=scn.rig.validity).valid
    assert not _judge(plant, ecu, cmp).valid
    with pytest.raises(ConfigError, match=r"x.yaml: rig.validity.overrun_share_max: 1.5 is out of range"):
        scenario_from_mapping({"rig": {"validity": {"overrun_share_max": 1.5}}}, "x.yaml")
    with pytest.raises(ConfigError, match="did you mean 'lateness_max_s'"):
        scenario_from_mapping({"rig": {"validity": {"lateness_max": 1}}}, "x.yaml")


def test_thermal_verdict_from_a_record():
    rec = RunRecord("r", temp_limit_c=40.0)
    for k, temp in enumerate([38.0, 39.5, 40.5, 41.0, 39.0]):           # 2 samples of 1 s above
        rec.append(time_s=float(k), module_temp_c=temp, fan_velocity_mps=0.0, turnaround_s=0.0)
    t = thermal_verdict(summarize(rec))
    assert (t["peak_temp_c"], t["time_above_limit_s"], t["margin_k"], t["kept"]) == (41.0, 2.0, -1.0, False)
    assert thermal_line(t) == "40 C limit EXCEEDED: peak 41.00 C, 2 s above, margin -1.00 K"
    assert thermal_verdict({"peak_temp_c": 39.2, "time_above_limit_s": 0.0})["kept"]


def test_mil_stops_where_the_plant_leaves_its_model_and_keeps_its_rows(tmp_path):
    """The air-property maps end at 100 C: 4xus06 from 60 C on the blended powertrain (cell RMS
    ~74 A) passes it; the run stops there with the verdict (what left the range, when), the rows
    up to then kept, no exception."""
    scn = load_scenario("4xus06_rule_based")
    scn = scn.replace(plant=dict(scn.mapping()["plant"], initial_temp_c=60.0, powertrain="blended",
                                 energy_management="cd_then_cs"))
    res = run_mil(scn, tmp_path, progress=False)
    assert res.stopped.startswith("plant left its model's validity range at t = ")
    assert "air temperature 100" in res.stopped and res.summary["validity"] == "INVALID: " + res.stopped
    rows = (tmp_path / "timeseries.csv").read_text().splitlines()[1:]
    assert len(rows) == len(res.record) > 100
    t_stop = float(res.stopped.split("t = ")[1].split(" s")[0])
    assert t_stop == pytest.approx(float(rows[-1].split(",")[0]) + 1.0)   # in the sample after the last row
    assert res.record.column("module_temp_c")[-1] > 95.0 and not res.thermal["kept"]


def test_event_log_prints_a_few_lines_and_one_summary_and_keeps_all_in_its_file(tmp_path, capsys):
    log = EventLog("ecu", tmp_path / "ecu_events.csv")
    log.log(1.0, math.nan, "PLANT_STATUS", "initial", "counter 0")        # before the first PLANT_STATUS
    log.log(1.5, -0.4, "PLANT_DIAG", "initial", "counter 0")              # before the plant's start
    for k in range(198):
        log.log(2.0 + k, 10.0 + k, "PLANT_STATUS", "timeout" if k % 2 else "reinit")
    log.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == EventLog.ECHO_LINES + 1 and "nan" not in "".join(err) and "t=-" not in "".join(err)
    assert err[0] == "ecu before the plant's first step PLANT_STATUS initial: counter 0"
    assert err[-1] == ("ecu: 200 receive/E2E events: initial 2, reinit 99 (10.0..206.0 s), "
                       "timeout 99 (11.0..207.0 s); all in ecu_events.csv")
    assert len((tmp_path / "ecu_events.csv").read_text().splitlines()) == 201


SHORT = """name: short
cycle: udds
duration_s: 20
plant: {initial_temp_c: 35.3, step_s: 0.01}
controller: {type: pid, setpoint_c: 35.0}
rig: {realtime_factor: 10%s}
"""


def test_a_real_in_process_run_states_its_verdict_and_exits_4_when_invalid(tmp_path, capsys):
    """One short in-process run, judged twice: with limits no run can break (VALID, exit 0) and
    re-reported with a lateness limit of 0 (a real loop always wakes a little late: INVALID, exit
    4).  The verdict is the same in report.md, summary.json, hil.json and the console's last line."""
    from btms_hil.hil import main

    loose = tmp_path / "loose.yaml"
    loose.write_text(SHORT % (", validity: {overrun_share_max: 1, lateness_max_s: 1e6, cycle_median_tolerance: 1e6, "
                              "cycle_max_gap_cycles: 1e6, "
                              "cycle_p99_cycles: 1e6, safe_fan_max_s: 1e6, fallback_max_samples: 1000000, "
                              "e2e_rejects_max: 1000000, mil_temp_diff_max_k: 1000, mil_fan_diff_max_mps: 1000}"))
    out = tmp_path / "run"
    assert main([str(loose), "--in-process", "--quiet", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "short: VALID"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["validity"]["valid"]
    assert json.loads((out / "hil.json").read_text())["validity"] == summary["validity"]
    assert "**Validity: VALID**" in (out / "report.md").read_text()
    plant = json.loads((out / "plant_summary.json").read_text())
    assert plant["lateness_max_ms"] > 0

    strict = tmp_path / "strict.yaml"
    strict.write_text(SHORT % ", validity: {lateness_max_s: 0}")
    assert main([str(strict), "--in-process", "--quiet", "--out", str(out), "--report-only"]) == EXIT_INVALID
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("short: INVALID: ") and "worst plant lateness" in last
    summary = json.loads((out / "summary.json").read_text())
    assert f"short: {summary['validity']['verdict']}" == last
    assert f"**Validity: {summary['validity']['verdict']}**" in (out / "report.md").read_text()
    assert summary["thermal"]["hil"]["peak_temp_c"] == pytest.approx(summary["hil"]["peak_temp_c"])
