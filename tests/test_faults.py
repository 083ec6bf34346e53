"""The fault insertion unit (btms_hil.faults), test cases with verdicts (btms test), logs that
survive a kill.

The gateway's faults are checked against the contract's own receiver (dbc.MessageMonitor) or an
independent count: what a loss rate gives is a binomial count, what a bit flip gives is a CRC
reject, what a re-packed sensor gives is an accepted frame with the falsified value.  The
packaged suite then runs in-process with its verdicts (a shorter window at 8x real time here;
the published numbers come from the full 120 s at 1x, see the README section).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path
from xml.etree import ElementTree as ET

import can
import numpy as np
import pytest
from _shared import budget, pace, scaled_realtime_factor

from btms_hil import testcase
from btms_hil.faults import Gateway, parse_faults
from btms_hil.testcase import load_case, packaged_cases
from btms_schema import ConfigError, RigError
from dbc import MessageMonitor, Packer

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the faults: list

@pytest.mark.parametrize("item, problem", [
    ({"kind": "lose"}, "faults[0].kind: 'lose' is not allowed (allowed: loss | delay"),
    ({"kind": "loss", "probability": 1.5}, "faults[0].probability: 1.5 is out of range"),
    ({"kind": "loss", "start_s": 10, "end_s": 5}, "faults[0]: end_s: 5 is not after start_s = 10"),
    ({"kind": "stuck", "message": "PLANT_MEASURMENTS"}, "'PLANT_MEASURMENTS' is not a DBC message"),
    ({"kind": "sensor", "signal": "SOC"}, "faults[0].signal: 'SOC' is not allowed (allowed: ModuleTemp"),
    ({"kind": "restart", "node": "pc", "start_s": 3}, "faults[0].node: 'pc' is not allowed (allowed: ecu | plant)"),
    ({"kind": "loss", "probabilty": 0.1}, "did you mean 'probability'?"),
])
def test_a_bad_fault_is_one_line_naming_the_key(item, problem):
    with pytest.raises(ConfigError) as exc:
        parse_faults([item], "case.yaml")
    assert problem in str(exc.value) and "\n" not in str(exc.value)


def test_bad_case_file_exits_2_before_anything_runs(tmp_path, capsys):
    case = tmp_path / "c.yaml"
    case.write_text("name: c\nscenario: us06_hot_rule_based\nexpect: {safe_fan: {max: 1}}\n")
    assert testcase.main([str(case), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"btms test: {case}: expect.safe_fan: unknown metric (allowed: peak_temp_c")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ the gateway alone

class _Pair:
    """Plant side and ECU side virtual channels with the gateway between them; the test is both
    nodes (sends on one side, receives on the other)."""

    def __init__(self, faults, rtf=1.0):
        ch = f"fiu-{uuid.uuid4().hex[:8]}"
        self.plant = can.Bus(interface="virtual", channel=ch)
        self.ecu = can.Bus(interface="virtual", channel=ch + ".ecu")
        self.gw_buses = [can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch + ".ecu")]
        self.gw = Gateway(*self.gw_buses, parse_faults(faults, "t"), realtime_factor=rtf).start()
        self.pk = Packer("PLANT")

    def status(self, t_s):
        self.plant.send(self.pk.pack("PLANT_STATUS", PlantTime=t_s, FanVelocityApplied=0.0, SafeFanActive=0,
                                     CmdTimeoutActive=0).to_message())

    def drain(self, bus, settle_s=0.3):
        out, end = [], time.time() + settle_s
        while True:
            msg = bus.recv(timeout=max(end - time.time(), 0.0))
            if msg is None:
                return out
            out.append(msg)
            end = time.time() + settle_s

    def close(self):
        self.gw.stop()
        for b in [self.plant, self.ecu, *self.gw_buses]:
            b.shutdown()


def _meas(pk, temp_c=30.0):
    return pk.pack("PLANT_MEASUREMENTS", ModuleTemp=temp_c, InletAirTemp=25.0, CellCurrent=10.0).to_message()


def test_loss_rate_and_bursts_match_the_requested_statistics():
    """2000 frames at 20 % random loss: the forwarded count is within 4 sigma of the binomial
    mean; in bursts of 5 the mean rate is the same but every loss run is a multiple of 5."""
    n = 2000
    for burst in (1, 5):
        pair = _Pair([{"kind": "loss", "probability": 0.2, "burst_frames": burst, "seed": 11}])
        try:
            pk = Packer("PLANT")
            for i in range(n):
                pair.plant.send(pk.pack("PLANT_DIAG", CmdRejectCount=i % 60000, PlantOverruns=0,
                                        StepJitterMax=0.0).to_message())
            got = pair.drain(pair.ecu)
        finally:
            pair.close()
        sigma = math.sqrt(n * 0.2 * 0.8) * (math.sqrt(burst) if burst > 1 else 1)
        assert abs((n - len(got)) - 0.2 * n) < 4 * sigma
        seen = sorted(_diag_index(m) for m in got)
        gaps, prev = [], -1
        for idx in seen:
            if idx - prev > 1:
                gaps.append(idx - prev - 1)
            prev = idx
        if burst > 1:
            assert gaps and all(g % burst == 0 for g in gaps)
        else:
            assert any(g == 1 for g in gaps)


def _diag_index(msg) -> int:
    from dbc import load_database

    return int(load_database().get_message_by_name("PLANT_DIAG").decode(msg.data)["CmdRejectCount"])


def test_bit_errors_are_caught_by_the_crc_and_sensor_faults_pass_it():
    """A flipped bit fails the receiver's CRC; a sensor offset re-packed by the gateway is accepted
    (valid CRC and counter) with the falsified value -- only plausibility could catch it."""
    pair = _Pair([{"kind": "bit_error", "probability": 1.0, "messages": ["PLANT_DIAG"], "seed": 3},
                  {"kind": "sensor", "signal": "ModuleTemp", "offset": 5.0}])
    try:
        pk = Packer("PLANT")
        for _ in range(40):
            pair.plant.send(_meas(pk, 30.0))
            pair.plant.send(pk.pack("PLANT_DIAG", CmdRejectCount=0, PlantOverruns=0, StepJitterMax=0.0).to_message())
        got = pair.drain(pair.ecu)
    finally:
        pair.close()
    mon = MessageMonitor("ECU")
    for i, m in enumerate(got):
        mon.update(m.arbitration_id, m.data, i * 0.05)
    assert mon.counts("PLANT_DIAG")["crc"] == 40 and mon.accepted("PLANT_DIAG") == 0
    assert mon.accepted("PLANT_MEASUREMENTS") == 40 and mon.reject_total("PLANT_MEASUREMENTS") == 0
    assert mon.latest("PLANT_MEASUREMENTS")["ModuleTemp"] == pytest.approx(35.0)


def test_truncated_frames_are_rejected_by_length_before_the_crc():
    """A frame cut to 4 data bytes is a length (dlc) reject at the receiver, never a CRC reject or
    an accepted value; the other message passes untouched."""
    pair = _Pair([{"kind": "truncate", "dlc": 4, "messages": ["PLANT_DIAG"]}])
    try:
        pk = Packer("PLANT")
        for _ in range(30):
            pair.plant.send(_meas(pk, 30.0))
            pair.plant.send(pk.pack("PLANT_DIAG", CmdRejectCount=0, PlantOverruns=0, StepJitterMax=0.0).to_message())
        got = pair.drain(pair.ecu)
    finally:
        pair.close()
    assert sorted({len(m.data) for m in got}) == [4, 8]
    mon = MessageMonitor("ECU")
    for i, m in enumerate(got):
        mon.update(m.arbitration_id, m.data, i * 0.05)
    assert mon.counts("PLANT_DIAG")["dlc"] == 30 and mon.counts("PLANT_DIAG")["crc"] == 0
    assert mon.accepted("PLANT_DIAG") == 0 and mon.accepted("PLANT_MEASUREMENTS") == 30
    assert pair.gw.counts == {"truncate": 30}


def test_stuck_frame_is_a_byte_exact_replay_and_the_message_times_out():
    """A stuck PLANT_MEASUREMENTS (from plant time 1 s) forwards its last frame before the fault
    again and again: the receiver counts repeats, never an error, and the message times out."""
    pair = _Pair([{"kind": "stuck", "message": "PLANT_MEASUREMENTS", "start_s": 1.0}])
    try:
        pk = Packer("PLANT")
        for i in range(20):                  # plant time 0 .. 1.9 s
            pair.plant.send(_meas(pk, 30.0 + i))
            pair.status(i / 10)
            time.sleep(0.01)
        got = pair.drain(pair.ecu)
    finally:
        pair.close()
    meas = [m for m in got if m.arbitration_id == _meas(Packer("PLANT")).arbitration_id]
    assert len(meas) == 20 and len({bytes(m.data) for m in meas[10:]}) == 1
    mon = MessageMonitor("ECU")
    for i, m in enumerate(meas):
        mon.update(m.arbitration_id, m.data, i * 0.1)
    assert mon.counts("PLANT_MEASUREMENTS")["repeated"] >= 9 and mon.reject_total() == 0
    assert not mon.is_valid("PLANT_MEASUREMENTS", 1.9)


def test_delay_jitter_reorders_across_ids_never_within_one():
    """The delay fault's jitter may reorder frames of different IDs, never two frames of one ID
    (a store-and-forward gateway keeps each ID's queue): frames that reach the gateway back to back
    (a stalled sender or thread) still leave it in counter order.  That stall is how the suite's
    delay_jitter case once counted 8 sequence rejects at load 0.4."""
    pair = _Pair([{"kind": "delay", "delay_s": 0.02, "jitter_s": 0.03, "seed": 4}])
    try:
        pk = Packer("PLANT")
        for _ in range(32):                   # a burst: 2 x 16 counters, no gap between frames
            pair.plant.send(_meas(pk, 30.0))
            pair.plant.send(pk.pack("PLANT_DIAG", CmdRejectCount=0, PlantOverruns=0, StepJitterMax=0.0).to_message())
        got = pair.drain(pair.ecu)
    finally:
        pair.close()
    assert len(got) == 64
    meas_id = _meas(Packer("PLANT")).arbitration_id
    kinds = [m.arbitration_id == meas_id for m in got]
    assert kinds != [True, False] * 32                 # the jitter did reorder across the two IDs
    mon = MessageMonitor("ECU")
    for i, m in enumerate(got):
        mon.update(m.arbitration_id, m.data, i * 0.001)
    assert mon.accepted("PLANT_MEASUREMENTS") == 32 and mon.accepted("PLANT_DIAG") == 32
    assert mon.reject_total() == 0


# ------------------------------------------------------------------ the packaged suite

def test_packaged_cases_validate():
    names = [load_case(p)[0].name for p in packaged_cases()]
    assert len(names) >= 12 and len(set(names)) == len(names)


@pytest.mark.slow
def test_packaged_fault_suite_in_process_passes_with_its_verdicts(tmp_path, slowdown, capsys):
    """Every packaged case (issue 13's table) in the in-process rig, 40 s at 8x real time (on a
    machine ``slowdown`` times slower than the reference, 8/slowdown, at least 1x: the verdicts
    are timing bounds a starved GIL would miss, seen at load 11-16 with 8x fixed): the
    verdicts of the targets (20 % loss -> <= 5 s safe fan, bit errors -> 0 s, duplicates -> 0
    error rejects, babbling node -> 0 lost / 0 overruns / 0 s, spoof flagged within a command
    cycle, ECU restart accepted from its first frame, a stuck measurement -> degraded commands,
    not silence)."""
    out = tmp_path / "suite"
    rtf = max(1.0, scaled_realtime_factor(8.0, now=slowdown))
    rc = testcase.main(["--suite", "--realtime-factor", f"{rtf:.2f}", "--duration", "40", "--out", str(out), "--quiet"])
    res = json.loads((out / "results.json").read_text())
    load = os.getloadavg()[0]
    # a case whose run fell behind real time is INVALID (btms_hil.validity, exit 4): its timing
    # bounds cannot be judged, so only the valid cases must pass; the INVALID ones are reported
    valid = {c["name"]: c for c in res["cases"] if c["validity"].get("valid", True) and not c["error"]}
    invalid = {c["name"]: c["validity"].get("verdict") for c in res["cases"] if c["name"] not in valid}
    failed = {n: [k for k in c["checks"] if not k["ok"]] for n, c in valid.items() if not c["passed"]}
    assert not failed, f"failed cases {failed} (host load {load:.1f}, {rtf:.2f}x real time)"
    assert not any(c["error"] for c in res["cases"])
    _btms_diag_reads_the_suites_fault_memories(out, {c["name"]: c["metrics"] for c in res["cases"]}, valid, capsys)
    assert rc == (4 if invalid else 0), (rc, invalid)
    if invalid:
        warnings.warn(f"{len(invalid)} of {len(res['cases'])} fault cases INVALID at host load {load:.1f} "
                      f"({rtf:.2f}x): {invalid}", stacklevel=1)
    suite = ET.parse(out / "junit.xml").getroot().find("testsuite")
    # junit says what results.json says (an INVALID case may fail its timing checks: judged above)
    assert suite.get("tests") == str(len(res["cases"]))
    assert suite.get("failures") == str(sum(not c["passed"] for c in res["cases"]))
    assert suite.get("errors") == str(len(invalid))
    by = {c["name"]: c["metrics"] for c in res["cases"]}
    # discriminating baselines: the faults did act (counts, not timing: judged on every run)
    assert by["duplicate_all"]["meas_repeats"] > 100 and by["baseline"]["meas_repeats"] == 0
    assert by["bit_errors_5pct"]["meas_rejects"] > 0 and by["baseline"]["meas_rejects"] == 0
    assert by["stuck_measurements"]["degraded_samples"] >= 8
    if "baseline" in valid:                      # a starved baseline may time out: judged when valid
        assert by["baseline"]["degraded_samples"] == 0 and by["baseline"]["cmd_conflicts"] == 0
    assert (out / "spoofed_command" / "faults.csv").read_text().count(",spoof,") >= 10
    report = (out / "report.md").read_text()
    assert f"| spoofed_command | {'PASS' if 'spoofed_command' in valid else 'INVALID'} |" in report


def _btms_diag_reads_the_suites_fault_memories(out: Path, by: dict, valid: dict, capsys) -> None:
    """Issue 18: ``btms diag --nvm CASE --dtc`` after the suite lists loss_20pct's confirmed
    timeout DTC and nothing for a clean (valid) baseline; a raw can-isotp client written from
    docs/diagnostics.md alone (tests/test_diag.py) reads the same from the same image."""
    pytest.importorskip("isotp")
    from test_diag import doc_client_dtcs

    from btms_hil.diag import bench_ecu
    from btms_hil.diag import main as diag

    capsys.readouterr()
    listed = {}
    for case in ("loss_20pct", "baseline"):
        assert diag(["--nvm", str(out / case), "--dtc", "--json"]) == 0
        listed[case] = [x["name"] for x in json.loads(capsys.readouterr().out)["dtcs"]]
        with bench_ecu(json.loads((out / case / "ecu_dtc.json").read_text())) as bus:
            assert [n for n, _ in doc_client_dtcs(bus)] == listed[case]
        assert len(listed[case]) == by[case]["dtcs_confirmed"]          # what the verdict read
    assert "timeout_PLANT_MEASUREMENTS" in listed["loss_20pct"]
    if "baseline" in valid:
        assert listed["baseline"] == []


# ------------------------------------------------------------------ logs that survive a kill

_WRITER = """
import sys, time
from pathlib import Path
from dbc.node_runtime import CsvRows
w = CsvRows(Path(sys.argv[1]), ["i", "x"])
for i in range(100000):
    w.write({"i": i, "x": 0.5})
    print(i, flush=True)
    time.sleep(0.002)
"""


def test_csv_rows_written_before_a_kill_9_are_on_disk(tmp_path):
    """Every row CsvRows has written when the process is killed with SIGKILL is in the file (one
    os.write per row; nothing waits in a user-space buffer)."""
    path = tmp_path / "rows.csv"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    last = -1
    for line in proc.stdout:
        last = int(line)
        if last >= 200:
            break
    proc.kill()
    proc.wait()
    rows = path.read_text().splitlines()
    assert rows[0] == "i,x"
    assert int(rows[-1].split(",")[0]) >= last        # the printed row (and perhaps one more)


def test_ecu_process_writes_its_summary_on_sigterm(tmp_path):
    scn = tmp_path / "s.yaml"
    scn.write_text("name: s\nplatform: phev\ncycle: us06\nduration_s: 20\ncontroller: {type: rule_based}\n"
                   f"rig: {{interface: virtual, channel: term-{uuid.uuid4().hex[:6]}, realtime_factor: 10}}\n")
    out = tmp_path / "ecu"
    proc = subprocess.Popen([sys.executable, "-m", "ecu_ctrl.node", str(scn), "--out", str(out)], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), stderr=subprocess.PIPE, text=True)
    end = time.time() + budget(60)
    while not (out / "ecu.ready").exists() and time.time() < end and proc.poll() is None:
        time.sleep(0.05)
    assert (out / "ecu.ready").exists()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(budget(30)) == 0
    summary = json.loads((out / "ecu_summary.json").read_text())
    assert summary["steps"] == 0 and "receive" in summary and summary["wall_s"] > 0


def test_a_restarts_spare_prepares_ahead_and_joins_the_bus_only_when_released(tmp_path):
    """The launcher's spare for a restart fault (launch.ProcessNode.hold, the nodes' --hold): the
    ECU process imports, validates and builds its application, touches ecu.held and waits before
    the bus; released by start(), it joins the bus (ecu.ready) and runs; a spare whose stdin
    closes (its launcher gone) exits 0 without touching the bus."""
    from btms_hil.launch import ProcessNode, _python_env, _wait_ready

    scn = tmp_path / "s.yaml"
    scn.write_text("name: s\nplatform: phev\ncycle: us06\nduration_s: 20\ncontroller: {type: rule_based}\n"
                   f"rig: {{interface: virtual, channel: hold-{uuid.uuid4().hex[:6]}, realtime_factor: 10}}\n")
    out = tmp_path / "run"
    out.mkdir()
    ecu = ProcessNode("ecu", [sys.executable, "-m", "ecu_ctrl.node", str(scn), "--out", str(out)], out,
                      _python_env(), ready_file=True)
    first, unused = out / "ecu.1", out / "ecu.2"
    ecu.hold(first)
    ecu.hold(unused)
    end = time.monotonic() + budget(60)
    while not ecu.held() and time.monotonic() < end:
        pass
    assert (first / "ecu.held").exists() and (unused / "ecu.held").exists()
    time.sleep(0.2)                                  # held: prepared, but not on the bus
    assert not (first / "ecu.ready").exists() and not (first / "ecu.csv").exists()
    ecu.start(first)
    spare = ecu.spares.pop(unused)
    spare.stdin.close()
    _wait_ready(ecu)
    assert ecu.alive() and not (first / "ecu.held").exists()
    assert spare.wait(budget(30)) == 0 and not (unused / "ecu.ready").exists()
    ecu.stop()
    ecu.close()
    assert ecu.proc.returncode == 0
    assert json.loads((first / "ecu_summary.json").read_text())["wall_s"] > 0


# ------------------------------------------------------------------ SocketCAN (VM): kill -9

def _bus_log(path: Path, name: str) -> list[dict]:
    return [v for _, v in _bus_log_stamped(path, name)]


def _bus_log_stamped(path: Path, name: str) -> list[tuple[float, dict]]:
    from dbc import load_database

    msg = load_database().get_message_by_name(name)
    return [(m.timestamp, msg.decode(m.data)) for m in can.LogReader(str(path)) if m.arbitration_id == msg.frame_id]


@pytest.mark.vcan
def test_vcan_kill_9_and_restart_of_the_ecu_process_through_the_gateway(tmp_path):
    """Two processes, plant on vcan0, ECU on vcan1, the gateway between them (no other fault): the
    ECU process is killed with SIGKILL at 8 s and a new one joins the bus at 14 s.  The plant goes safe
    within 3 command periods, accepts the new ECU's first command (INITIAL after the timeout), and
    the killed ECU's ecu.csv lost at most one sample against the bus log."""
    from _shared import realtime_factor_now

    from btms_hil.hil import record_hil
    from btms_hil.scenario import load_scenario
    from btms_hil.testcase import metrics

    base = load_scenario("us06_hot_rule_based")
    # the guest's python is ~20x slower: a 100 ms plant step (as tests/test_rig_vcan.py); the new
    # ECU is the launcher's spare (prepared beside the first ECU, released at 14 s), so it joins
    # the bus in about a second of the guest's, not after an interpreter start-up of tens of
    # seconds (before the spare: 240 s at 1x, as the host suite beside the VM slowed it further)
    # real time in the idle guest, slower when it measures slower (plant-time bounds hold at any factor)
    rig = dict(base.mapping()["rig"], realtime_factor=realtime_factor_now())
    scn = base.replace(duration_s=30.0, rig=rig,
                       plant=dict(base.mapping()["plant"], step_s=0.1),
                       faults=[{"kind": "restart", "node": "ecu", "start_s": 8.0, "end_s": 14.0}])
    out = tmp_path / "run"
    out.mkdir()
    run = record_hil(scn, out, progress=False)
    m = metrics(scn, out, run)
    assert m["cmd_rejects"] == 0, m
    # the new ECU's commands on the plant's bus (the recorder's log on vcan0, the plant's side of the
    # gateway): its first frame accepted, INITIAL after the timeout (the plant's receiver re-initialised
    # on it, testcase.metrics), not checked against the dead ECU's counter
    from btms_hil.report import read_csv
    steps_new = read_csv(out / "ecu.csv")["step"]
    assert steps_new.size, f"the restarted ECU never sampled in {scn.duration_s} s: {run.get('faults')}"
    first_step = int(steps_new[0])
    new = [(t, v) for t, v in _bus_log_stamped(out / "bus.log", "ECU_FAN_COMMAND") if v["ControlStep"] >= first_step]
    new_on_bus = [int(v["ControlStep"]) for _, v in new]
    applied = read_csv(out / "plant.csv")["cmd_step"]
    applied = [int(k) for k in applied[np.isfinite(applied) & (applied >= first_step)]]
    next_status = [t for t, v in _bus_log_stamped(out / "bus.log", "PLANT_STATUS")
                   if new_on_bus and abs(v["PlantTime"] - (new_on_bus[0] + 1) * scn.command_period_s) < 1e-3]
    late_s = new[0][0] - next_status[0] if new and next_status else math.nan
    why = (f"new ECU's first step {first_step}, its first steps on the plant's bus {new_on_bus[:3]} (the first "
           f"{late_s:+.3f} s after the next sample's PLANT_STATUS), first applied {applied[:3]}, "
           f"restarts {run.get('faults', {}).get('restarts')}, duration {scn.duration_s}")
    assert new_on_bus and applied, why
    assert m["restart_first_frame_accepted"] == float(new_on_bus[0] == first_step), why
    # the plant applies the newest valid command at each of its steps: the first one, unless it reached
    # the plant's bus only after the next sample's PLANT_STATUS had left (a whole sample late: the fresh
    # process's first sample in the loaded guest), when the next command supersedes it in the same
    # plant step (seen beside two CPU burners: first on the bus 14, first applied 15). One plant step
    # of slack: the plant reads its queue at a step's start and sends PLANT_STATUS a little later.
    step_wall_s = scn.plant.step_s / scn.rig.realtime_factor
    assert applied[0] == new_on_bus[0] or (new_on_bus[1:2] == applied[:1] and late_s > -step_wall_s), why
    # safe within 3 command periods of the kill (plus the guest's round trip) ...
    assert m["safe_within_cycles"] <= 4.2, (why, {k: v for k, v in m.items() if v == v})
    # ... and 3 command periods after the last command the plant applied before it: the timeout runs
    # from the last accepted command, which a loaded guest's ECU may have sent well before the kill
    # (beside two CPU burners: safe 1.7 periods after the kill). Applied at the plant step after it
    # was accepted, on the plant's row grid: 2..4.2 periods.
    p = read_csv(out / "plant.csv")
    t_p, k_p, safe_p = p["time_s"], p["cmd_step"], p["safe_fan_active"] == 1
    t_safe = t_p[(t_p >= 8.0) & safe_p][0]
    before_safe = (t_p < t_safe) & np.isfinite(k_p) & (k_p >= 0)
    changed = np.flatnonzero(before_safe[1:] & (np.diff(k_p) != 0)) + 1
    t_last_cmd = t_p[changed[-1]] if changed.size else math.nan
    gap = (t_safe - t_last_cmd) / scn.command_period_s
    assert 2.0 <= gap <= 4.2, (why, f"safe at {t_safe:g} s, last new command applied at {t_last_cmd:g} s")
    steps = [int(v["ControlStep"]) for v in _bus_log(out / "bus.log", "ECU_FAN_COMMAND")]
    before = [k for k in steps if k * scn.command_period_s < 8.0 + 1.0]
    rows = (out / "ecu.0" / "ecu.csv").read_text().splitlines()
    assert int(rows[-1].split(",")[0]) >= max(before) - 1


@pytest.mark.vcan
def test_vcan_kill_9_of_the_plant_loses_at_most_one_plant_sample(tmp_path):
    """The plant process killed with SIGKILL at 10 s: plant.csv holds every sample up to the last
    PLANT_STATUS on the bus but at most one (rows are written with one os.write each)."""
    from _shared import realtime_factor_now

    from btms_hil.hil import record_hil
    from btms_hil.scenario import load_scenario

    base = load_scenario("us06_hot_rule_based")
    scn = base.replace(duration_s=30.0, plant=dict(base.mapping()["plant"], step_s=0.1),
                       rig=dict(base.mapping()["rig"], realtime_factor=realtime_factor_now()),
                       faults=[{"kind": "restart", "node": "plant", "start_s": 10.0}])
    out = tmp_path / "run"
    out.mkdir()
    try:
        record_hil(scn, out, progress=False)
    except RigError:                 # re-raised; the node logs are the diagnosis
        for log in ("ecu.log", "plant.log"):
            print(f"--- {log}\n" + (out / log).read_text()[-6000:])
        raise
    last_bus = max(float(v["PlantTime"]) for v in _bus_log(out / "bus.log", "PLANT_STATUS"))
    rows = (out / "plant.0" / "plant.csv").read_text().splitlines()
    last_row = float(rows[-1].split(",")[0])
    assert 9.5 < last_bus < 12.0
    assert last_row >= last_bus - 0.1 - 1e-6


def test_contract_doc_and_dbc_state_the_degraded_mode_and_the_sampling_rule():
    """Drift: the degraded-mode command the docs name is the one EcuApplication.degraded gives."""
    from dbc import DEFAULT_DBC_PATH
    from ecu_ctrl.application import EcuApplication
    from ecu_ctrl.registry import ControllerSpec, RuleBasedConfig

    doc = (ROOT / "docs" / "contract.md").read_text()
    dbc_text = DEFAULT_DBC_PATH.read_text()
    v_max = RuleBasedConfig().v_max_mps
    assert f"v_max, default {v_max:g} m/s" in doc and f"thermostat v_max, default {v_max:g} m/s" in dbc_text
    app = EcuApplication.from_spec(ControllerSpec("rule_based", RuleBasedConfig()))
    out = app.degraded(12.0, "PLANT_MEASUREMENTS timeout")
    assert (out.fan_velocity_mps, out.tempering_power_w, out.mode, out.fallback) == (v_max, 0.0, "FALLBACK", True)
    assert "## The ECU's sampling rule" in doc and "Sampling rule: sample k belongs" in dbc_text
    from ecu_ctrl.registry import REGISTRY

    ev = EcuApplication.from_spec(ControllerSpec("ev_pid", REGISTRY["ev_pid"].config(sample_s=40.0)))
    assert ev.degraded(0.0, "PLANT_BATTERY timeout").tempering_power_w == 0.0       # EV: heater off
    assert "EV: heater off" in doc and "EV heater off" in dbc_text


def test_readme_fault_section_is_generated_from_the_committed_suite_json():
    """The README's numbers come from docs/faults_suite.json (``btms test --suite`` at 1x on the
    hot 120 s US06 window); regenerate with ``python -m btms_hil.testcase --readme docs/faults_suite.json``."""
    from btms_hil.testcase import README_BEGIN, README_END, readme_section

    src = ROOT / "docs" / "faults_suite.json"
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index(README_BEGIN):readme.index(README_END) + len(README_END)]
    assert section == readme_section(json.loads(src.read_text()), "docs/faults_suite.json")
    cases = json.loads(src.read_text())["cases"]
    assert {c["name"] for c in cases} == {load_case(p)[0].name for p in packaged_cases()}


def test_node_processes_read_the_scenario_the_launcher_validated(tmp_path):
    """A scenario changed in code (a test case's faults and duration) reaches the node processes
    through a file in the run folder that loads to the same scenario; an unchanged one is its file."""
    from btms_hil.hil import node_scenario_file
    from btms_hil.scenario import load_scenario

    base = load_scenario("us06_hot_rule_based")
    assert node_scenario_file(base, tmp_path) == base.source and not (tmp_path / "scenario.yaml").exists()
    changed = base.replace(duration_s=30.0, faults=[{"kind": "loss", "probability": 0.1}])
    path = node_scenario_file(changed, tmp_path)
    assert path == str(tmp_path / "scenario.yaml")
    assert load_scenario(path).mapping() == changed.mapping()


def test_ecu_flags_a_plant_time_outside_the_trip_prediction():
    """The NMPC's perfect preview covers plant time 0..5 s; samples at 6, 7, 8 s lie outside it (the
    preview would hold its end values): counted and logged, not silently held."""
    from ecu_ctrl.application import EcuApplication
    from ecu_ctrl.node import EcuNode
    from ecu_ctrl.preview import PerfectPreview
    from ecu_ctrl.registry import parse_controller_mapping

    spec = parse_controller_mapping({"type": "nmpc", "solver": "fast", "horizon": 20, "preview": "perfect"},
                                    "t", "phev", 1.0)
    app = EcuApplication.from_spec(spec, None, PerfectPreview([0, 1, 2, 3, 4, 5], [10.0] * 6))
    ch = f"prev-{uuid.uuid4().hex[:8]}"
    ecu_bus, plant_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    # 10x on the idle reference host, slower on a busier one: this thread is the plant, its frames
    # 100 ms of plant time apart; a starved sleep at a fixed 10x timed the measurement out
    rtf = scaled_realtime_factor(10.0)
    node = EcuNode(ecu_bus, app, realtime_factor=rtf, echo_events=False)
    stop = threading.Event()
    th = threading.Thread(target=node.run, args=(stop,), daemon=True)
    th.start()
    try:
        assert node.ready.wait(budget(10))
        pk = Packer("PLANT")
        t0 = time.monotonic()
        for i in range(40, 81):                 # plant time 4.0 .. 8.0 s, paced on a schedule (no drift)
            plant_bus.send(_meas(pk, 35.0))
            plant_bus.send(pk.pack("PLANT_STATUS", PlantTime=i / 10, FanVelocityApplied=0.0, SafeFanActive=0,
                                   CmdTimeoutActive=0).to_message())
            pace(t0, i - 39, 0.1 / rtf)
        end = time.monotonic() + budget(1.0)     # the last sample's step (~1 ms here) is in ecu.rows
        while len(node.rows) < 5 and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        stop.set()
        th.join(budget(10))
        ecu_bus.shutdown()
        plant_bus.shutdown()
    assert sorted(r["step"] for r in node.rows) == [4, 5, 6, 7, 8]
    assert node.stats.preview_outside_steps == 3
    assert node.events.counts.get("preview_outside") == 1     # logged once (and every 100th sample)


def test_ecu_loop_stops_on_a_signal_whose_handler_outlasts_the_wait():
    """The ECU's main loop waits for frames with a 10 ms timeout (today in the bus's recv; once in
    a queue filled by a receive thread).  A stop signal whose handler takes longer than what is
    left of that wait (a CPU-starved VM) once made CPython's SimpleQueue.get retry with a
    negative timeout, i.e. forever: after a plant kill no frame woke it and the ECU ignored
    SIGINT (the VM kill -9 test failed 1 run in 4).  Any wait the loop uses must return.  Run in
    the main thread, as in the node process; SIGALRM breaks a hang so the test fails instead of
    hanging."""
    import os
    import signal

    from ecu_ctrl.application import EcuApplication
    from ecu_ctrl.node import EcuNode
    from ecu_ctrl.registry import ControllerSpec, RuleBasedConfig

    def hung(_signum, _frame):
        raise TimeoutError("the ECU loop ignored the stop signal")

    old = signal.getsignal(signal.SIGUSR1), signal.signal(signal.SIGALRM, hung)
    try:
        for delay_s in (0.3, 0.304, 0.307):      # several phases of the 10 ms wait
            bus = can.Bus(interface="virtual", channel=f"sig-{uuid.uuid4().hex[:8]}")
            node = EcuNode(bus, EcuApplication.from_spec(ControllerSpec("rule_based", RuleBasedConfig())),
                           realtime_factor=1.0, echo_events=False)
            stop = threading.Event()

            def slow_stop(_signum, _frame, stop=stop):
                time.sleep(0.05)                 # 5x the loop's wait: its deadline has passed on return
                stop.set()

            signal.signal(signal.SIGUSR1, slow_stop)
            timer = threading.Timer(delay_s, os.kill, (os.getpid(), signal.SIGUSR1))
            t0 = time.monotonic()
            timer.start()
            signal.alarm(max(5, round(budget(5))))   # reference seconds, scaled by the speed now
            try:
                node.run(stop)
            finally:
                signal.alarm(0)
                timer.cancel()
                bus.shutdown()
            assert stop.is_set() and time.monotonic() - t0 < budget(4.0)
    finally:
        signal.signal(signal.SIGUSR1, old[0])
        signal.signal(signal.SIGALRM, old[1])
