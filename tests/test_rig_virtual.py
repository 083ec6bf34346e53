"""The CAN rig on python-can's `virtual` bus: plant and ECU nodes as threads of this process.

Everything real runs: the plant physics, the ECU application and its controllers, the DBC codec,
python-can's Notifier/virtual bus.  The tests act as the other node only where a fault must be
injected (corrupt frames, a silent ECU, a failing solver); the checks read the frames on the bus
the way a third node would (dbc.MessageMonitor), not the nodes' internals.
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
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from _shared import budget, pace, rig_scenario, scaled_realtime_factor

from btms_hil.hil import read_csv, run_hil
from btms_hil.mil import run_mil
from btms_hil.scenario import Scenario, load_scenario
from dbc import Packer, check_log, e2e_crc, load_database
from ecu_ctrl.application import EcuApplication
from ecu_ctrl.controller import Command, Controller, SolverStatus
from ecu_ctrl.node import EcuNode, build_application
from ecu_ctrl.registry import build_controller, fallback_spec
from plant_sim.node import PlantNode, build_node

ROOT = Path(__file__).resolve().parents[1]
DB = load_database()


def rig_rtf() -> float:
    """This file's real-time factor, measured at the call (a test's start, not the module's import:
    load that comes later in the session counts). 10 ms plant step -> 1 ms wall step at 10x on the
    idle reference host (3 frame cycles = 30 ms of wall time); slower on a busier machine (a fresh
    clone's make test at host load 9-11: 1788 plant overruns at 10x and a PLANT_STATUS cycle 11 %
    short), the bounds being in plant time. A test reads it back from its scenario
    (``scn.rig.realtime_factor``) so both nodes and the checks use the same one."""
    return scaled_realtime_factor(10.0)


def write_scenario(tmp_path: Path, name: str = "rig", *, rtf: float | None = None, **kw) -> Path:
    """tests/_shared.rig_scenario at this file's real-time factor now (``rig_rtf``)."""
    return rig_scenario(tmp_path, name, rtf=rig_rtf() if rtf is None else rtf, **kw)


class BusTap(can.Listener):
    """A third node on the bus: keeps every frame (bus timestamp) for checks and a log file."""

    def __init__(self):
        self.frames: list[can.Message] = []

    def on_message_received(self, msg):
        self.frames.append(msg)

    def decoded(self, name: str) -> list[tuple[float, dict]]:
        msg = DB.get_message_by_name(name)
        return [(m.timestamp, msg.decode(m.data, decode_choices=False)) for m in self.frames
                if m.arbitration_id == msg.frame_id]

    def write_log(self, path: Path) -> Path:
        with can.Logger(str(path)) as w:
            for m in self.frames:
                w.on_message_received(m)
        return path


class Rig:
    """Buses on a private virtual channel, node threads, and a tap; always cleaned up."""

    def __init__(self):
        self.channel = f"test-{uuid.uuid4().hex[:10]}"
        self.buses: list[can.BusABC] = []
        self.tap = BusTap()
        self._notifier = can.Notifier(self.bus(), [self.tap], timeout=0.02)
        self.threads: list[threading.Thread] = []
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)

    def bus(self) -> can.BusABC:
        b = can.Bus(interface="virtual", channel=self.channel)
        self.buses.append(b)
        return b

    def start(self, run) -> tuple[threading.Thread, threading.Event]:
        """Run a node's ``run(stop_event)`` in a thread; close() stops and joins it."""
        stop = threading.Event()
        th = threading.Thread(target=run, args=(stop,), daemon=True)
        th.start()
        self.threads.append((th, stop))
        return th, stop

    def close(self):
        for th, stop in self.threads:
            stop.set()
            th.join(budget(10))
        self._notifier.stop()
        for b in self.buses:
            b.shutdown()
        sys.setswitchinterval(self._switch)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def node_file(scn: Scenario, rig: Rig):
    """The scenario file both nodes read, moved onto the test's private virtual channel."""
    return replace(scn.file, rig=replace(scn.file.rig, interface="virtual", channel=rig.channel))


def nodes(scn: Scenario, rig: Rig, trip_csv: Path, tmp_path: Path, app: EcuApplication | None = None):
    f = node_file(scn, rig)
    ecu = EcuNode(rig.bus(), app or build_application(f, trip_csv), realtime_factor=scn.rig.realtime_factor,
                  out_dir=tmp_path / "ecu")
    plant = build_node(f, rig.bus(), out_dir=tmp_path / "plant")
    return plant, ecu


def trip_csv_for(scn: Scenario, tmp_path: Path) -> Path:
    from btms_hil.hil import trip_prediction

    return trip_prediction(scn, tmp_path)


# --------------------------------------------------------------------------- full loop

def test_full_loop_aligned_commands_applied_and_close_to_mil(tmp_path, rig):
    """A PID fan controller (a new command every sample) on the high-fidelity plant over CAN:
    the ECU samples at PlantTime k*1 s, every command reaches the plant within its sample, the
    bus log obeys the DBC, and temperature and fan follow the MIL run of the same scenario."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=40.0, initial_temp_c=35.3,
                                       controller="{type: pid, setpoint_c: 35.0, v_max_mps: 24.0}"))
    trip = trip_csv_for(scn, tmp_path)
    plant, ecu = nodes(scn, rig, trip, tmp_path)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    pst = plant.run()
    stop.set()
    th.join(budget(10))
    assert pst.finished and pst.steps == 4100                     # 41 s of UDDS[0:40] (1 Hz samples)
    rows = ecu.rows
    # one controller step per second of plant time, each at exactly PlantTime = k s, all valid
    assert [r["step"] for r in rows] == list(range(41))
    assert all(r["plant_time_s"] == pytest.approx(r["step"]) for r in rows)
    assert all(r["meas_valid"] for r in rows) and ecu.stats.overruns == 0
    # every command is applied by the plant (to the DBC's 0.01 m/s), before its sample ends
    applied = {}
    for r in plant.rows:
        if r["cmd_step"] >= 0:
            applied.setdefault(r["cmd_step"], r["fan_velocity_mps"])
    fans = [r["fan_velocity_mps"] for r in rows]
    assert len(set(round(f, 2) for f in fans)) > 20                # the PID moves the fan every sample
    assert [applied[r["step"]] for r in rows] == pytest.approx(fans, abs=0.005)
    assert pst.commands_applied == 41 and pst.actuation_delay_max_s < 1.0
    # the ECU measured what the plant had at t_k (its frame goes out one 10 ms step before the
    # sample's PLANT_STATUS: staggered frames), to the DBC's 0.01 K resolution
    t_plant = np.array([r["time_s"] for r in plant.rows])
    temp_plant = np.array([r["module_temp_c"] for r in plant.rows])
    assert [r["module_temp_c"] for r in rows] == pytest.approx(np.interp(range(41), t_plant, temp_plant), abs=0.0051)
    # the bus obeyed the contract: every frame valid, cycle times as the DBC (scaled by RTF) says
    report = check_log(rig.tap.write_log(tmp_path / "bus.log"), realtime_factor=scn.rig.realtime_factor,
                       cycle_tolerance=0.15)
    assert report.ok, report.summary()
    # one per 100 ms cycle, staggered one plant step before each PLANT_STATUS, plus step 0's burst
    assert report.messages["PLANT_MEASUREMENTS"].frames == 410 + 1
    # MIL of the same scenario: HIL differs only by the actuation delay (a few 10 ms plant steps
    # per sample) and the 0.01 K temperature quantisation the PID sees over CAN
    mil = run_mil(scn, tmp_path / "mil", progress=False).record
    dtemp = np.abs(np.interp(mil.column("time_s"), t_plant, temp_plant) - mil.column("module_temp_c"))
    assert dtemp.max() < 0.005, dtemp.max()
    assert np.abs(mil.column("fan_velocity_mps") - fans).max() < 0.5       # kp * 0.005 K is ~0.1 m/s


# --------------------------------------------------------------------- command supervision

def _plant_alone(tmp_path, rig, *, duration_s=30.0, command_cycle_s=1.0):
    scn = load_scenario(write_scenario(tmp_path, duration_s=duration_s, initial_temp_c=30.0))
    return build_node(node_file(scn, rig), rig.bus()), scn


def _wait_plant_time(node: PlantNode, t_s: float, timeout_s: float = 20.0):
    end = time.monotonic() + budget(timeout_s)
    while node.stats.plant_time_s < t_s:
        assert time.monotonic() < end, f"plant did not reach t = {t_s} s"
        time.sleep(0.002)


def _applied_fan_after(tap: BusTap, t0: float) -> list[float]:
    return [v["FanVelocityApplied"] for ts, v in tap.decoded("PLANT_STATUS") if ts > t0]


def test_plant_rejects_bad_crc_and_out_of_range_commands_and_ignores_a_replay(tmp_path, rig):
    """Corrupt ECU_FAN_COMMAND frames are rejected, counted by reason (PLANT_DIAG.CmdRejectCount)
    and never change the applied fan; the good command keeps being applied."""
    node, _ = _plant_alone(tmp_path, rig)
    ecu_bus, pk = rig.bus(), Packer("ECU")
    rig.start(node.run)
    counter = 0

    def send(fan, *, counter_override=None, corrupt_crc=False, raw_fan=None):
        nonlocal counter
        c = counter if counter_override is None else counter_override
        frame = pk.pack("ECU_FAN_COMMAND", counter=c, FanVelocityCmd=fan, TemperingPowerCmd=0.0,
                        ControllerMode="NMPC", ControlStep=0)
        data = bytearray(frame.data)
        if raw_fan is not None:           # a value beyond the DBC range, with a correct CRC
            data[0:2] = int(raw_fan / 0.01).to_bytes(2, "little")
            data[7] = e2e_crc(frame.arbitration_id, data)
        if corrupt_crc:
            data[7] ^= 0x5A
        ecu_bus.send(can.Message(arbitration_id=frame.arbitration_id, data=bytes(data), is_extended_id=False))
        if counter_override is None and not corrupt_crc:
            counter = (counter + 1) % 16

    _wait_plant_time(node, 1.0)
    send(7.5)
    _wait_plant_time(node, 2.0)
    t_inject = time.time()
    send(20.0, corrupt_crc=True)                          # bad CRC (counter would be right)
    send(7.5, counter_override=(counter - 1) % 16)        # a replay of the last frame: a repeat, not an error
    send(0.0, raw_fan=200.0)                              # 200 m/s > DBC max 150 m/s
    _wait_plant_time(node, 3.0)
    send(7.5)                                             # next good frame: accepted (in sequence)
    _wait_plant_time(node, 4.0)
    assert node.monitor.rejects("ECU_FAN_COMMAND") == {"dlc": 0, "crc": 1, "range": 1, "wrong_sequence": 0,
                                                       "conflict": 0, "held": 0}
    assert node.monitor.counts("ECU_FAN_COMMAND")["repeated"] == 1
    assert node.monitor.accepted("ECU_FAN_COMMAND") == 2
    fans = _applied_fan_after(rig.tap, t_inject)
    assert len(fans) >= 15 and all(f == pytest.approx(7.5) for f in fans)
    _wait_plant_time(node, 5.1)
    diag = [v["CmdRejectCount"] for _, v in rig.tap.decoded("PLANT_DIAG")]
    assert diag[:2] == [0, 0] and diag[-1] == 2            # PLANT_DIAG once per plant second


def test_plant_safe_fan_before_first_command_and_after_timeout(tmp_path, rig):
    """Before the first command, and from 3 command cycles after the last one, the plant applies
    PlantConfig.safe_fan_mps (full cooling) and reports SafeFanActive/CmdTimeoutActive."""
    node, scn = _plant_alone(tmp_path, rig)
    ecu_bus, pk = rig.bus(), Packer("ECU")
    rig.start(node.run)
    _wait_plant_time(node, 0.5)
    st0 = rig.tap.decoded("PLANT_STATUS")
    assert st0 and all(v["SafeFanActive"] == 1 and v["CmdTimeoutActive"] == 1 and
                       v["FanVelocityApplied"] == pytest.approx(scn.plant.safe_fan_mps) for _, v in st0)
    for k in range(3):                                     # an ECU that commands 3 s, then dies
        _wait_plant_time(node, 1.0 + k)
        ecu_bus.send(pk.pack("ECU_FAN_COMMAND", FanVelocityCmd=3.0, TemperingPowerCmd=0.0,
                             ControllerMode="PID", ControlStep=k).to_message())
    last_cmd_wall = time.time()
    _wait_plant_time(node, 8.0)
    status = rig.tap.decoded("PLANT_STATUS")
    on_cmd = [(ts, v) for ts, v in status if v["SafeFanActive"] == 0]
    assert on_cmd and all(v["FanVelocityApplied"] == pytest.approx(3.0) for _, v in on_cmd)
    first_safe = min(ts for ts, v in status if ts > last_cmd_wall and v["SafeFanActive"] == 1)
    # timed out after 3 command cycles (3 s of plant time = 3/RTF s of bus time) -- not before
    # (exactly 3 cycles old is timed out), and not much later than the plant's frame period
    age = (first_safe - last_cmd_wall) * scn.rig.realtime_factor
    assert 2.9 <= age <= 3.0 + 0.3, age
    assert all(v["FanVelocityApplied"] == pytest.approx(scn.plant.safe_fan_mps) and v["CmdTimeoutActive"] == 1
               for ts, v in status if ts > first_safe)


def test_ecu_stopped_plant_goes_to_safe_fan_within_3_command_cycles(tmp_path, rig):
    """The full loop, then the ECU stops: the plant notices within 3 command cycles."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=20.0, initial_temp_c=30.0))
    plant, ecu = nodes(scn, rig, trip_csv_for(scn, tmp_path), tmp_path)
    _, ecu_stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    rig.start(plant.run)
    _wait_plant_time(plant, 6.5)
    ecu_stop.set()
    _wait_plant_time(plant, 14.0)
    rows = plant.rows
    last = max(r["cmd_step"] for r in rows)
    t_last_cmd = min(r["time_s"] for r in rows if r["cmd_step"] == last)
    t_safe = min(r["time_s"] for r in rows if r["time_s"] > t_last_cmd and r["safe_fan_active"])
    assert last in (6, 7) and 2.9 <= t_safe - t_last_cmd <= 3.3     # stop lands within a sample
    assert all(r["safe_fan_active"] and r["fan_velocity_mps"] == scn.plant.safe_fan_mps
               for r in rows if r["time_s"] >= t_safe)


# ------------------------------------------------------------------------ ECU supervision

class _FailingSolver(Controller):
    """Fault injection: an optimising controller whose solver fails at given samples (what the
    NMPC reports when IPOPT fails: status FAILED, fallback=True); otherwise a fixed command."""

    name = "nmpc_failing"
    mode = "NMPC"
    sample_s = 1.0

    def __init__(self, fail_at_s):
        self.fail_at_s = set(fail_at_s)

    def step(self, meas, preview):
        if round(meas.time_s) in self.fail_at_s:
            return Command(fan_velocity_mps=0.0, status=SolverStatus.FAILED, fallback=True, turnaround_s=1e-3)
        return Command(fan_velocity_mps=5.0, status=SolverStatus.OK, iterations=4, turnaround_s=2e-4)


def test_solver_failure_uses_rule_based_fallback_and_reports_it(tmp_path, rig):
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0, initial_temp_c=36.0))
    app = EcuApplication(_FailingSolver({3, 4}), build_controller(fallback_spec(scn.controller_spec)))
    ecu = EcuNode(rig.bus(), app, realtime_factor=scn.rig.realtime_factor)
    plant = build_node(node_file(scn, rig), rig.bus())
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    plant.run()
    stop.set()
    th.join(budget(10))
    status = [v for _, v in rig.tap.decoded("ECU_STATUS")]
    cmds = {int(v["ControlStep"]): v for _, v in rig.tap.decoded("ECU_FAN_COMMAND")}
    failed = [v for v in status if v["FallbackActive"] == 1]
    assert len(failed) == 2 and all(v["SolverStatus"] == int(SolverStatus.FAILED) for v in failed)
    assert all(v["SolverStatus"] == int(SolverStatus.OK) for v in status if v["MeasTimeoutActive"] == 0
               and v["FallbackActive"] == 0)
    mode = DB.get_message_by_name("ECU_FAN_COMMAND").get_signal_by_name("ControllerMode").choices
    names = {int(k): str(v) for k, v in mode.items()}
    for k in (3, 4):
        # module at ~36 degC > 35 degC: the Prius rule switches the fan on at its full 24 m/s
        assert names[int(cmds[k]["ControllerMode"])] == "FALLBACK"
        assert cmds[k]["FanVelocityCmd"] == pytest.approx(24.0)
    ok_steps = [k for k in (0, 1, 2, 5, 6, 7, 8) if k in cmds]    # a loaded host may skip a late sample
    assert len(ok_steps) >= 5 and {0, 1, 2} <= set(ok_steps)
    assert all(names[int(cmds[k]["ControllerMode"])] == "NMPC" and cmds[k]["FanVelocityCmd"] == pytest.approx(5.0)
               for k in ok_steps)
    applied = {}
    for r in plant.rows:
        applied.setdefault(r["cmd_step"], r["fan_velocity_mps"])
    assert applied[3] == pytest.approx(24.0) and applied[5] == pytest.approx(5.0)


class _FakePlant:
    """Fault injection on the ECU's inputs: the test sends the plant's frames itself."""

    def __init__(self, bus):
        self.bus, self.pk = bus, Packer("PLANT")

    def period(self, t_s: float, temp_c: float, *, corrupt_meas: bool = False):
        meas = self.pk.pack("PLANT_MEASUREMENTS", ModuleTemp=temp_c, InletAirTemp=25.0, CellCurrent=10.0)
        data = bytearray(meas.data)
        if corrupt_meas:
            data[7] ^= 0xFF
        self.bus.send(can.Message(arbitration_id=meas.arbitration_id, data=bytes(data), is_extended_id=False))
        self.bus.send(self.pk.pack("PLANT_BATTERY", SOC=0.8, BatteryPower=1000.0,
                                   TemperingPowerApplied=0.0).to_message())
        self.bus.send(self.pk.pack("PLANT_STATUS", PlantTime=t_s, FanVelocityApplied=0.0, SafeFanActive=0,
                                   CmdTimeoutActive=0).to_message())


def test_ecu_rejects_corrupt_measurements_and_degrades_instead_of_going_silent(tmp_path, rig):
    """Plant frames with a bad CRC are rejected and counted (ECU_DIAG.MeasRejectCount); once the
    last valid measurement is 3 cycles old the ECU reports MeasTimeoutActive and -- degraded mode,
    issue 13 item 3; it used to send no command at all -- keeps commanding the thermostat's safe
    fan (v_max = 24 m/s) with ControllerMode FALLBACK, logged on entry and exit."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0))
    ecu = EcuNode(rig.bus(), build_application(node_file(scn, rig), trip_csv_for(scn, tmp_path)),
                  realtime_factor=scn.rig.realtime_factor, out_dir=tmp_path / "ecu")
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    fake = _FakePlant(rig.bus())
    period_wall = 0.1 / scn.rig.realtime_factor
    corrupt = set(range(15, 28))            # plant time 1.5 .. 2.7 s: 13 corrupt measurement frames
    t0 = time.monotonic()
    for i in range(41):                     # plant time 0 .. 4 s
        fake.period(i / 10, 32.0, corrupt_meas=i in corrupt)
        pace(t0, i + 1, period_wall)
    time.sleep(budget(0.05))
    stop.set()
    th.join(budget(10))
    cmd_frames = rig.tap.decoded("ECU_FAN_COMMAND")
    by_step = {int(v["ControlStep"]): v for _, v in cmd_frames}
    assert sorted(by_step) == [0, 1, 2, 3, 4]           # no sample without a command
    modes = DB.get_message_by_name("ECU_FAN_COMMAND").get_signal_by_name("ControllerMode").choices
    fallback = next(k for k, v in modes.items() if str(v) == "FALLBACK")
    # 32 degC is below the thermostat's 'on' temperature: the controller would command 0 m/s
    assert [by_step[k]["FanVelocityCmd"] for k in (0, 1, 3, 4)] == [0.0] * 4
    assert by_step[2]["FanVelocityCmd"] == pytest.approx(24.0) and by_step[2]["ControllerMode"] == fallback
    assert all(by_step[k]["ControllerMode"] != fallback for k in (0, 1, 3, 4))
    status = rig.tap.decoded("ECU_STATUS")
    after = {k: next(v for ts, v in status if ts > ts_cmd) for ts_cmd, v in cmd_frames
             for k in [int(v["ControlStep"])]}
    assert [after[k]["MeasTimeoutActive"] for k in range(5)] == [0, 0, 1, 0, 0]
    diag = [v for _, v in rig.tap.decoded("ECU_DIAG")]
    # the first good frame after them comes 1.4 s after the last one: the message had timed
    # out, so it re-initialises the E2E state and is accepted whatever its counter
    assert diag[-1]["MeasRejectCount"] == 13
    assert ecu.monitor.rejects("PLANT_MEASUREMENTS") == {"dlc": 0, "crc": 13, "range": 0, "wrong_sequence": 0,
                                                         "conflict": 0, "held": 0}
    row2 = [r for r in ecu.rows if r["step"] == 2]
    assert row2 and not row2[0]["meas_valid"] and row2[0]["degraded"] == "PLANT_MEASUREMENTS timeout"
    # at t = 1.5..1.7 s the measurement of t = 1.4 s is younger than 3 cycles and still used
    assert {r["step"] for r in ecu.rows if r["meas_valid"]} == {0, 1, 3, 4}
    ev = [(r["event"], r["source"]) for r in ecu.events.rows]
    assert ev.count(("degraded", "ECU")) == 1 and ev.count(("degraded_end", "ECU")) == 1
    # the 3-cycle rule, supervised between samples: the measurement timed out at ~1.7 s
    t_out = [r["plant_time_s"] for r in ecu.events.rows if r == {**r, "event": "timeout",
                                                                  "source": "PLANT_MEASUREMENTS"}]
    assert t_out and 1.5 < t_out[0] < 1.9
    summary = __import__("json").loads((tmp_path / "ecu" / "ecu_summary.json").read_text())
    assert summary["degraded_steps"] == 1 and summary["degraded_episodes"] == 1
    assert summary["receive"]["messages"]["PLANT_MEASUREMENTS"]["crc"] == 13
    assert (tmp_path / "ecu" / "ecu_events.csv").read_text().count("degraded") >= 2


def test_ecu_sample_zero_is_taken_when_the_plant_sends_status_first(tmp_path, rig):
    """The sampling rule does not depend on frame order: a plant that sends PLANT_STATUS before
    its measurements (the DBC allows any order) gets every sample commanded, sample 0 included,
    with the measurement of the same period.  The old rule (step on PLANT_STATUS with what had
    arrived) lost sample 0 to such a plant."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0))
    ecu = EcuNode(rig.bus(), build_application(node_file(scn, rig), trip_csv_for(scn, tmp_path)),
                  realtime_factor=scn.rig.realtime_factor)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    bus, pk = rig.bus(), Packer("PLANT")
    t0 = time.monotonic()
    for i in range(31):                     # plant time 0 .. 3 s, STATUS first in each period
        bus.send(pk.pack("PLANT_STATUS", PlantTime=i / 10, FanVelocityApplied=0.0, SafeFanActive=0,
                         CmdTimeoutActive=0).to_message())
        bus.send(pk.pack("PLANT_MEASUREMENTS", ModuleTemp=30.0 + i / 10, InletAirTemp=25.0,
                         CellCurrent=10.0).to_message())
        pace(t0, i + 1, 0.1 / scn.rig.realtime_factor)
    time.sleep(budget(0.05))
    stop.set()
    th.join(budget(10))
    steps = sorted(int(v["ControlStep"]) for _, v in rig.tap.decoded("ECU_FAN_COMMAND"))
    assert steps == [0, 1, 2, 3]
    rows = {r["step"]: r for r in ecu.rows}
    assert all(rows[k]["meas_valid"] for k in range(4))
    assert rows[0]["module_temp_c"] == pytest.approx(30.0)       # sample 0's own measurement


def test_ecu_flags_a_slow_measurement_stream_between_samples(tmp_path, rig):
    """PLANT_MEASUREMENTS every 500 ms (5x its DBC period): at each 1 s sample instant the last
    frame may be fresh, but the 3-cycle rule (300 ms) is broken between them; the ECU's
    continuous supervision counts every gap."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=8.0))
    ecu = EcuNode(rig.bus(), build_application(node_file(scn, rig), trip_csv_for(scn, tmp_path)),
                  realtime_factor=scn.rig.realtime_factor)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    bus, pk = rig.bus(), Packer("PLANT")
    t0 = time.monotonic()
    for i in range(41):
        if i % 5 == 0:
            bus.send(pk.pack("PLANT_MEASUREMENTS", ModuleTemp=30.0, InletAirTemp=25.0,
                             CellCurrent=10.0).to_message())
        bus.send(pk.pack("PLANT_STATUS", PlantTime=i / 10, FanVelocityApplied=0.0, SafeFanActive=0,
                         CmdTimeoutActive=0).to_message())
        pace(t0, i + 1, 0.1 / scn.rig.realtime_factor)
    stop.set()
    th.join(budget(10))
    # 9 frames at 0, 0.5, .. 4.0 s: 8 gaps of 500 ms, each longer than the 300 ms timeout
    assert ecu.stats.meas_timeouts["PLANT_MEASUREMENTS"] >= 8
    assert ecu.stats.meas_timeouts["PLANT_STATUS"] == 0


# ------------------------------------------------------------------------ processes, CLI

def _run(args, timeout=60, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=budget(timeout), cwd=ROOT,
                          env=env, **kw)


@pytest.mark.parametrize("module", ["plant_sim.node", "ecu_ctrl.node"])
def test_node_without_bus_says_how_to_create_it_and_exits_2(tmp_path, module):
    scn = write_scenario(tmp_path, interface="socketcan", channel="vcan7")
    proc = _run(["-m", module, str(scn), "--out", str(tmp_path)])
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "vcan7" in lines[0] and "setup-vcan" in lines[0], proc.stderr


@pytest.mark.parametrize("module", ["plant_sim.node", "ecu_ctrl.node"])
def test_node_with_bad_scenario_names_the_key_and_exits_2(tmp_path, module):
    scn = write_scenario(tmp_path, rtf=10.0)
    scn.write_text(scn.read_text().replace("realtime_factor: 10.0", "realtime_factor: 5000"))
    proc = _run(["-m", module, str(scn), "--out", str(tmp_path / "out")])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    line, = proc.stderr.strip().splitlines()
    assert f"{scn}: rig.realtime_factor: 5000.0 is out of range (allowed: 0.1 .. 1000.0)" in line
    assert not (tmp_path / "out").exists()          # stopped at the door: nothing written


def test_plant_process_stops_on_sigint_with_its_logs_flushed(tmp_path):
    scn = write_scenario(tmp_path, duration_s=300.0, rtf=5.0)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "plant_sim.node", str(scn), "--out", str(tmp_path)],
                            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    csv_path = tmp_path / "plant.csv"
    end = time.monotonic() + budget(30)
    while not (csv_path.exists() and csv_path.read_text().count("\n") > 21):   # header + 21 rows
        assert time.monotonic() < end and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=budget(20))
    assert proc.returncode == 0 and "Traceback" not in err and "stopped at" in err
    rows = read_csv(csv_path)
    summary = (tmp_path / "plant_summary.json").read_text()
    assert '"finished": false' in summary and rows["time_s"].size > 20
    assert rows["time_s"][-1] < 300 and np.all(np.diff(rows["time_s"]) == pytest.approx(0.1))


@pytest.mark.parametrize("kind", ["plant", "ecu"])
def test_node_commands_validate_every_section_before_starting(tmp_path, kind):
    """`btms plant` and `btms ecu` validate the whole scenario (the other node's section too)
    before the node starts; the node modules alone parse only their own section."""
    scn = write_scenario(tmp_path)
    other = "controller: {type: rule_based, v_max_mps: 24.0}" if kind == "ecu" else "plant: {"
    bad = (scn.read_text().replace("initial_soc: 0.85", "initial_soc: 7") if kind == "ecu"
           else scn.read_text().replace("{type: rule_based, v_max_mps: 24.0}", "{type: rule_based, v_max_mps: -1}"))
    assert other in scn.read_text()
    scn.write_text(bad)
    proc = _run(["-m", "btms_hil.cli", kind, str(scn), "--out", str(tmp_path / "out")])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    line, = proc.stderr.strip().splitlines()
    needle = ("plant.initial_soc: 7.0 is out of range" if kind == "ecu"
              else "controller.v_max_mps: -1.0 is out of range")
    assert needle in line, line
    assert not (tmp_path / "out").exists()


def test_hil_in_process_run_writes_the_report(tmp_path):
    """The launcher's --in-process mode end to end: report, plots, CSVs, and MIL vs HIL."""
    scn = load_scenario(write_scenario(tmp_path, name="short", duration_s=30.0, initial_temp_c=35.2))
    res = run_hil(scn, tmp_path / "run", in_process=True, progress=False)
    out = tmp_path / "run"
    report = (out / "report.md").read_text().splitlines()
    assert report[0].startswith("IN-PROCESS RUN")
    for f in ("summary.txt", "mil_vs_hil.png", "timing.png", "plant.csv", "ecu.csv", "bus.log",
              "hil_timeseries.csv", "mil/timeseries.csv", "trip_prediction.csv", "hil.json"):
        assert (out / f).stat().st_size > 0, f
    cmp = res.report["comparison"]
    assert cmp["samples"] == 31 and cmp["max_abs_temp_diff_k"] < 0.02
    assert res.report["bus_log_ok"], res.report["bus_log_problems"]
    hil = res.report["hil"]
    assert hil["plant_steps"] == 3100 and hil["cmd_rejects"] == 0 and hil["meas_rejects"] == 0
    assert math.isfinite(hil["round_trip_p50_ms"]) and hil["round_trip_p50_ms"] > 0


def test_realtime_priority_request_that_cannot_be_met_is_an_error(tmp_path):
    """--rt-priority asks for SCHED_FIFO; an impossible request fails loudly (exit 2), it is
    never silently downgraded to normal scheduling."""
    scn = write_scenario(tmp_path)
    proc = _run(["-m", "plant_sim.node", str(scn), "--out", str(tmp_path), "--rt-priority", "100"])
    assert proc.returncode == 2 and "--rt-priority: 100 is out of range (allowed: 1..99)" in proc.stderr
    from btms_schema import ConfigError
    from dbc.node_runtime import set_realtime_priority

    with pytest.raises(ConfigError, match="SCHED_FIFO"):
        set_realtime_priority(0)          # 0 is not a FIFO priority (EINVAL), with or without root


def test_a_realtime_run_keeps_the_cpus_awake_and_lets_go_after(tmp_path):
    """--rt-priority also holds the kernel's CPU wake-up latency limit at 0 µs while the loop runs
    (/dev/cpu_dma_latency, read back from the kernel, not from the node), and only then: an
    idle vCPU of this VM halts and comes back late (61 s at 1 kHz: 2225 and 3246 overruns without
    it, 25-33 with it).  The summary says whether it held."""
    import struct

    from dbc.node_runtime import cpu_latency_held

    dev = Path("/dev/cpu_dma_latency")
    if not dev.exists() or not os.access(dev, os.R_OK | os.W_OK):
        pytest.skip("no /dev/cpu_dma_latency to hold here (needs root)")

    def kernel_limit_us() -> int:
        return struct.unpack("i", dev.read_bytes()[:4])[0]

    before = kernel_limit_us()
    with cpu_latency_held(0) as held:
        assert held == {"limit_us": 0, "held": True} and kernel_limit_us() == 0
    assert kernel_limit_us() == before > 0
    scn = write_scenario(tmp_path, duration_s=2.0)
    # no ECU on the bus: the run is invalid (exit 3, safe fan throughout), its summary still written
    proc = _run(["-m", "plant_sim.node", str(scn), "--out", str(tmp_path / "p"), "--rt-priority", "20"])
    assert proc.returncode == 3, proc.stderr
    assert json.loads((tmp_path / "p" / "plant_summary.json").read_text())["cpu_latency"] == {"limit_us": 0,
                                                                                             "held": True}
    proc = _run(["-m", "plant_sim.node", str(scn), "--out", str(tmp_path / "q")])
    assert proc.returncode == 3, proc.stderr
    assert json.loads((tmp_path / "q" / "plant_summary.json").read_text())["cpu_latency"] == {}


class _ScriptedSolver(Controller):
    """Fault injection: an optimiser whose solver fails (FAILED), hits its iteration limit and
    keeps its previous plan (MAX_ITER, flagged fallback) or converges, by sample; its own command
    is a function of time only, so MIL and HIL must command exactly the same."""

    name = "nmpc_scripted"
    mode = "NMPC"
    sample_s = 1.0
    FAILED_AT, MAX_ITER_AT = {2, 5, 6}, {3, 8}

    def step(self, meas, preview):
        k = round(meas.time_s)
        own = 4.0 + 0.5 * k
        if k in self.FAILED_AT:
            return Command(fan_velocity_mps=float("nan"), status=SolverStatus.FAILED, fallback=True)
        if k in self.MAX_ITER_AT:
            return Command(fan_velocity_mps=own, status=SolverStatus.MAX_ITER, iterations=100, fallback=True)
        return Command(fan_velocity_mps=own, status=SolverStatus.OK, iterations=3)


def test_mil_and_hil_apply_the_same_commands_under_solver_failures(tmp_path, rig):
    """One ECU application for both: forced solver failures go to the thermostat (FALLBACK, 24 m/s
    at 36 degC), an iteration limit keeps the controller's command; MIL's commands and modes are
    the HIL ECU's, sample by sample."""
    scn = load_scenario(write_scenario(tmp_path, duration_s=10.0, initial_temp_c=36.5))
    mil = run_mil(scn, tmp_path / "mil", progress=False, controller=_ScriptedSolver()).record
    app = EcuApplication(_ScriptedSolver(), build_controller(fallback_spec(scn.controller_spec)))
    plant, ecu = nodes(scn, rig, trip_csv_for(scn, tmp_path), tmp_path, app=app)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    plant.run()
    stop.set()
    th.join(budget(10))
    hil = {r["step"]: r for r in ecu.rows if r["meas_valid"]}
    assert set(range(10)) <= set(hil) and len(mil.rows) >= 10
    for i, row in enumerate(mil.rows[:10]):
        h = hil[i]
        keys = ("mode", "fallback", "solver_fallback")
        assert tuple(h[k] for k in keys) == tuple(row[k] for k in keys)
        assert h["fan_velocity_mps"] == pytest.approx(row["fan_velocity_mps"], abs=1e-9), i
    modes = [r["mode"] for r in mil.rows]
    assert [k for k, m in enumerate(modes) if m == "FALLBACK"] == sorted(_ScriptedSolver.FAILED_AT)
    assert all(mil.rows[k]["fan_velocity_mps"] == pytest.approx(24.0) for k in _ScriptedSolver.FAILED_AT)
    assert all(mil.rows[k]["fan_velocity_mps"] == pytest.approx(4.0 + 0.5 * k) for k in _ScriptedSolver.MAX_ITER_AT)
