"""The CAN contract: btms.dbc loads in two independent parsers that agree, its
signals cover the ranges the thesis and the rig need, and the codec packs,
checks and times out frames as the contract says."""
from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from decimal import Decimal
from pathlib import Path

import can
import canmatrix.formats
import cantools
import numpy as np
import pytest
from _shared import budget
from crccheck.crc import Crc8SaeJ1850

import dbc
import dbc.bus
from dbc import CodecError, E2EStatus, MessageMonitor, MessageState, Packer, check_log, e2e_crc, load_database

DBC_PATH = Path(dbc.__file__).with_name("btms.dbc")


@pytest.fixture(scope="module")
def cdb():
    return cantools.database.load_file(str(DBC_PATH), strict=True)


@pytest.fixture(scope="module")
def cmx():
    matrices = canmatrix.formats.loadp(str(DBC_PATH))
    assert list(matrices) == [""]
    return matrices[""]


def _control(cdb):
    """The control loop's signal messages (E2E-protected, cyclic); the UDS/XCP transport frames
    follow their own rules (test_transport_frames_are_declared_apart)."""
    return [m for m in cdb.messages if m.name not in dbc.transport_frames()]


def _sample_values(message):
    """A valid physical value for every data signal: mid-range, or the first named value."""
    out = {}
    for s in message.signals:
        if s.name.endswith(("_Counter", "_CRC")):
            continue
        if s.choices:
            out[s.name] = min(s.choices)
        else:
            out[s.name] = round((s.minimum + s.maximum) / 2 / s.scale) * s.scale
    return out


# ------------------------------------------------------------------ the DBC file

def test_two_parsers_agree_on_every_message_and_signal(cdb, cmx):
    frames = {f.name: f for f in cmx.frames}
    assert sorted(frames) == sorted(m.name for m in cdb.messages)
    for m in _control(cdb):
        f = frames[m.name]
        assert (f.arbitration_id.id, f.arbitration_id.extended, f.size) == (m.frame_id, False, 8)
        assert f.cycle_time == m.cycle_time > 0
        assert f.transmitters == m.senders
        assert set(f.receivers) == m.receivers
        assert f.comment, m.name
        csigs = {s.name: s for s in f.signals}
        assert sorted(csigs) == sorted(s.name for s in m.signals)
        for s in m.signals:
            c = csigs[s.name]
            assert (c.start_bit, c.size, c.is_signed, c.is_little_endian) == \
                (s.start, s.length, s.is_signed, s.byte_order == "little_endian"), s.name
            assert c.factor == Decimal(str(s.scale)) and c.offset == Decimal(str(s.offset))
            assert c.min == Decimal(str(s.minimum)) and c.max == Decimal(str(s.maximum)), s.name
            assert c.unit == (s.unit or "")
            assert {int(k): v for k, v in c.values.items()} == \
                {int(k): str(v) for k, v in (s.choices or {}).items()}
            assert c.comment and s.comment, s.name


def test_layout_rules_every_frame_has_counter_and_crc(cdb):
    ids = [m.frame_id for m in cdb.messages]
    assert len(set(ids)) == len(ids) and max(ids) <= 0x7FF
    assert set(cdb.dbc.attribute_definitions) >= {"GenMsgCycleTime"}
    assert {n.name for n in cdb.nodes} == {"PLANT", "ECU", "TESTER"}
    for m in _control(cdb):
        assert m.length == 8 and not m.is_extended_frame
        assert all(s.byte_order == "little_endian" for s in m.signals)
        counter = m.get_signal_by_name(f"{m.name}_Counter")
        crc = m.get_signal_by_name(f"{m.name}_CRC")
        assert (counter.start, counter.length, counter.is_signed) == (52, 4, False)
        assert (crc.start, crc.length, crc.is_signed) == (56, 8, False)
        # no two signals share a bit
        used = [b for s in m.signals for b in range(s.start, s.start + s.length)]
        assert len(used) == len(set(used)) and max(used) == 63, m.name


def test_raw_field_covers_declared_range(cdb):
    """[min|max] must be representable: otherwise strict encode could never reach it."""
    for m in _control(cdb):
        for s in m.signals:
            raw_lo = -(2 ** (s.length - 1)) if s.is_signed else 0
            raw_hi = 2 ** (s.length - 1) - 1 if s.is_signed else 2 ** s.length - 1
            phys_lo, phys_hi = raw_lo * s.scale + s.offset, raw_hi * s.scale + s.offset
            assert phys_lo <= s.minimum + 1e-9 and s.maximum <= phys_hi + 1e-9, (m.name, s.name)


def test_ranges_and_resolution_cover_the_rig(cdb):
    sig = lambda m, s: cdb.get_message_by_name(m).get_signal_by_name(s)  # noqa: E731
    # automotive temperature range; 0.01 K resolution
    for name in ("ModuleTemp", "InletAirTemp"):
        s = sig("PLANT_MEASUREMENTS", name)
        assert (s.minimum, s.maximum, s.unit) == (-40, 125, "degC") and s.scale <= 0.01
    s = sig("PLANT_MEASUREMENTS", "CellCurrent")
    assert s.minimum <= -400 and s.maximum >= 400 and s.scale <= 0.05 and s.unit == "A"
    # thesis: fan up to 120 m/s upsized (sec. 5.1); EV tempering bound 1000 W (sec. 4.2.4)
    assert sig("ECU_FAN_COMMAND", "FanVelocityCmd").maximum >= 120
    assert sig("ECU_FAN_COMMAND", "TemperingPowerCmd").maximum >= 1000
    # an 11 h trip (Calgary-Vancouver at 90 km/h) at 10 ms resolution, and its distance
    s = sig("PLANT_STATUS", "PlantTime")
    assert s.maximum >= 11 * 3600 and s.scale <= 0.01 and s.unit == "s"
    s = sig("TRIP_PREVIEW", "TripOdometer")
    assert s.maximum >= 11 * 100e3 and s.unit == "m"
    # turnaround: thesis saw 10 us .. 1 ms; allow a 10 s NMPC solve at 1 us
    s = sig("ECU_STATUS", "TurnaroundTime")
    assert s.maximum >= 10e6 and s.scale == 1 and s.unit == "us"
    s = sig("PLANT_BATTERY", "SOC")
    assert (s.minimum, s.maximum) == (0, 1)


def test_cycle_times(cdb):
    # the command runs at the controller sample time, 1 s in the thesis (sec. 5.2)
    assert dbc.cycle_time_s("ECU_FAN_COMMAND") == 1.0
    for m in _control(cdb):
        assert dbc.cycle_time_s(m.name) == m.cycle_time / 1000
        assert m.cycle_time in (100, 1000)
    # the command has the highest priority (lowest ID) on the bus
    assert min(cdb.messages, key=lambda m: m.frame_id).name == "ECU_FAN_COMMAND"


def test_value_tables_match_the_controller_code(cdb):
    from ecu_ctrl.controller import SolverStatus

    choices = cdb.get_message_by_name("ECU_STATUS").get_signal_by_name("SolverStatus").choices
    assert {str(v): k for k, v in choices.items()} == {s.name: s.value for s in SolverStatus}
    modes = cdb.get_message_by_name("ECU_FAN_COMMAND").get_signal_by_name("ControllerMode")
    assert {"OFF", "RULE_BASED", "ALWAYS_ON", "PID", "NMPC", "DP_SCHEDULE", "FALLBACK"} == \
        {str(v) for v in modes.choices.values()}
    for m in cdb.messages:
        for s in m.signals:
            for raw in (s.choices or {}):
                assert s.minimum <= raw <= s.maximum, (m.name, s.name, raw)


def test_cantools_dump_reads_well():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", "--with-comments",
                          str(DBC_PATH)], capture_output=True, text=True, timeout=budget(60))
    assert out.returncode == 0, out.stderr
    for m in _control(load_database()):
        block = out.stdout.split(f"Name:           {m.name}\n", 1)
        assert len(block) == 2, m.name
        assert re.search(rf"Id:\s+0x{m.frame_id:x}\b", block[1][:200])
        assert f"Cycle time:     {m.cycle_time} ms" in block[1][:300]
    assert "NMPC" in out.stdout and "INFEASIBLE" in out.stdout


def test_transport_frames_are_declared_apart(cdb, cmx):
    """UDS and XCP (docs/contract.md, "Diagnostics and calibration"): 11-bit, 8-byte frames
    marked by TransportProtocol, one raw 64-bit field each, between TESTER and ECU only, with
    IDs above every control message (they never delay the loop's frames in arbitration); no
    E2E, so the codec does not know them and no node requires them."""
    frames = dbc.transport_frames()
    kinds = {n: dbc.database.transport_protocol(m) for n, m in frames.items()}
    assert kinds == {"UDS_ECU_REQUEST": "ISOTP_UDS", "UDS_ECU_RESPONSE": "ISOTP_UDS",
                     "XCP_ECU_CMD": "XCP", "XCP_ECU_RES": "XCP"}
    cm = {f.name: f for f in cmx.frames}
    top = max(m.frame_id for m in _control(cdb))
    for name, m in frames.items():
        assert m.length == 8 and not m.is_extended_frame and m.frame_id > top, name
        assert cm[name].attributes["TransportProtocol"] == kinds[name] and cm[name].comment
        (sig,) = m.signals
        assert (sig.start, sig.length, sig.byte_order) == (0, 64, "little_endian") and sig.comment
        assert {m.senders[0], *m.receivers} == {"TESTER", "ECU"}
        assert name not in dbc.message_names()              # not in the codec: no counter/CRC rule
    assert [f["can_id"] for f in dbc.bus.can_filters_for("ECU") if f["can_id"] > top] == \
        [frames["UDS_ECU_REQUEST"].frame_id, frames["XCP_ECU_CMD"].frame_id]
    assert all(f["can_id"] <= top for f in dbc.bus.can_filters_for("PLANT"))


# ------------------------------------------------------------------------- CRC

def test_crc8_j1850_known_answers():
    # AUTOSAR SWS CRC Library, CRC8 SAE-J1850: check value over "123456789"
    assert dbc.crc8_j1850(b"123456789") == 0x4B
    # an independent implementation (crccheck, shipped with cantools) on random data
    rng = np.random.default_rng(7)
    for n in (0, 1, 2, 7, 9, 64):
        for _ in range(20):
            data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            assert dbc.crc8_j1850(data) == Crc8SaeJ1850.calc(data)


def test_frame_crc_covers_id_and_data():
    data = bytes([1, 2, 3, 4, 5, 6, 7, 0xAA])
    expect = Crc8SaeJ1850.calc(bytes([0x10, 0x01, 1, 2, 3, 4, 5, 6, 7]))
    assert e2e_crc(0x110, data) == expect            # the CRC byte itself is excluded
    assert e2e_crc(0x110, data[:7] + b"\x00") == expect


# ---------------------------------------------------------------------- packing

def test_pack_roundtrip_counter_and_crc(cdb):
    for sender in ("PLANT", "ECU"):
        packer = Packer(sender)
        for name in packer.message_names:
            m = cdb.get_message_by_name(name)
            values = _sample_values(m)
            for i in range(20):
                f = packer.pack(name, **values)
                assert f.arbitration_id == m.frame_id and len(f.data) == 8
                decoded = m.decode(f.data, decode_choices=False)
                assert decoded[f"{name}_Counter"] == i % 16
                assert decoded[f"{name}_CRC"] == Crc8SaeJ1850.calc(
                    bytes([m.frame_id & 0xFF, m.frame_id >> 8]) + f.data[:7])
                for k, v in values.items():
                    assert decoded[k] == pytest.approx(v, abs=m.get_signal_by_name(k).scale / 2)
                assert f.data == m.encode({**values, f"{name}_Counter": i % 16,
                                           f"{name}_CRC": decoded[f"{name}_CRC"]}, strict=True)
            msg = f.to_message(timestamp=1.5, channel="vcan0")
            assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.timestamp) == \
                (m.frame_id, f.data, False, 1.5)


def test_pack_quantisation_within_half_a_step(cdb):
    rng = np.random.default_rng(3)
    packer, monitor = Packer("PLANT"), MessageMonitor("ECU")
    m = cdb.get_message_by_name("PLANT_MEASUREMENTS")
    for i in range(300):
        v = {s.name: float(rng.uniform(s.minimum, s.maximum)) for s in m.signals
             if not s.name.endswith(("_Counter", "_CRC"))}
        f = packer.pack("PLANT_MEASUREMENTS", **v)
        got = monitor.update(f.arbitration_id, f.data, i * 0.1)
        for k in v:
            assert abs(got[k] - v[k]) <= m.get_signal_by_name(k).scale / 2 + 1e-9


def test_pack_accepts_numpy_bools_and_choice_names():
    packer = Packer("ECU")
    a = packer.pack("ECU_STATUS", TurnaroundTime=np.int64(850), SolverStatus="MAX_ITER",
                    FallbackActive=np.bool_(True), MeasTimeoutActive=False,
                    SolverIterations=np.float64(12))
    b = Packer("ECU").pack("ECU_STATUS", TurnaroundTime=850, SolverStatus=2, FallbackActive=1,
                           MeasTimeoutActive=0, SolverIterations=12)
    assert a == b


@pytest.mark.parametrize("signals, fragment", [
    (dict(FanVelocityCmd=150.01, TemperingPowerCmd=0, ControllerMode=4, ControlStep=0),
     "FanVelocityCmd = 150.01 m/s is outside its DBC range [0, 150] m/s"),
    (dict(FanVelocityCmd=-0.5, TemperingPowerCmd=0, ControllerMode=4, ControlStep=0),
     "outside its DBC range [0, 150]"),
    (dict(FanVelocityCmd=math.nan, TemperingPowerCmd=0, ControllerMode=4, ControlStep=0),
     "must be finite"),
    (dict(FanVelocityCmd=1, TemperingPowerCmd=math.inf, ControllerMode=4, ControlStep=0),
     "TemperingPowerCmd = inf: must be finite"),
    (dict(FanVelocityCmd=1, TemperingPowerCmd=0, ControllerMode=7, ControlStep=0),
     "ControllerMode = 7 is outside its DBC range [0, 6]"),
    (dict(FanVelocityCmd=1, TemperingPowerCmd=0, ControllerMode="MPC", ControlStep=0),
     "not a named value"),
    (dict(FanVelocityCmd=1, TemperingPowerCmd=0, ControllerMode=4), "missing signals ['ControlStep']"),
    (dict(FanVelocityCmd=1, TemperingPowerCmd=0, ControllerMode=4, ControlStep=0,
          ECU_FAN_COMMAND_Counter=3), "unknown signals ['ECU_FAN_COMMAND_Counter']"),
    (dict(FanVelocityCmd="fast", TemperingPowerCmd=0, ControllerMode=4, ControlStep=0),
     "not a named value; allowed numbers only"),
])
def test_pack_rejects_bad_values_clearly(signals, fragment):
    packer = Packer("ECU")
    with pytest.raises(CodecError) as err:
        packer.pack("ECU_FAN_COMMAND", **signals)
    assert fragment in str(err.value)
    # a failed pack does not consume a counter value
    f = packer.pack("ECU_FAN_COMMAND", FanVelocityCmd=1, TemperingPowerCmd=0, ControllerMode=4,
                    ControlStep=0)
    assert load_database().decode_message(f.arbitration_id, f.data)["ECU_FAN_COMMAND_Counter"] == 0


def test_pack_wrong_node_or_message():
    with pytest.raises(CodecError, match="sent by .*ECU.*not by PLANT"):
        Packer("PLANT").pack("ECU_FAN_COMMAND", FanVelocityCmd=1)
    with pytest.raises(CodecError, match="unknown message 'FOO'"):
        Packer("PLANT").pack("FOO")
    with pytest.raises(CodecError, match="sends no message"):
        Packer("GATEWAY")
    with pytest.raises(CodecError, match="receives no message"):
        MessageMonitor("GATEWAY")


# ------------------------------------------------------------------- receiving

def _plant_stream():
    packer = Packer("PLANT")
    return lambda temp, **kw: packer.pack("PLANT_MEASUREMENTS", ModuleTemp=temp, InletAirTemp=25.0,
                                          CellCurrent=10.0, **kw)


def test_monitor_accepts_in_sequence_and_wraps_counter():
    pack, mon = _plant_stream(), MessageMonitor("ECU")
    for i in range(40):                                # 0..15, 0..15, 0..7: two wraps
        f = pack(20.0 + i * 0.01)
        assert mon.update(f.arbitration_id, f.data, i * 0.1) is not None
    assert mon.accepted("PLANT_MEASUREMENTS") == 40 and mon.reject_total() == 0
    assert mon.latest("PLANT_MEASUREMENTS")["ModuleTemp"] == pytest.approx(20.39)


def test_same_counter_other_value_is_a_conflict_and_values_kept():
    """A second frame with the counter just accepted but another value is not a repeat: it
    is a second sender.  Rejected as ``conflict``, the message invalid at once, and the
    conflicting frame sent again is a repeat; after a silence of more than a timeout it is
    taken for a restarted sender."""
    pack, mon = _plant_stream(), MessageMonitor("ECU")
    f = pack(30.0)
    assert mon.update(f.arbitration_id, f.data, 0.0)["ModuleTemp"] == 30.0
    stalled = pack(99.0, counter=0)                    # same counter again, new value
    for k in range(3):
        assert mon.update(stalled.arbitration_id, stalled.data, 0.1 + 0.05 * k) is None
    counts = mon.counts("PLANT_MEASUREMENTS")
    assert (counts["conflict"], counts["repeated"], mon.reject_total()) == (1, 2, 1)
    assert mon.latest("PLANT_MEASUREMENTS")["ModuleTemp"] == 30.0
    assert mon.last_valid_timestamp("PLANT_MEASUREMENTS") is None
    assert mon.last_reject == ("PLANT_MEASUREMENTS", "conflict")
    assert mon.state("PLANT_MEASUREMENTS", 0.39) is MessageState.CONFLICT   # 3 cycles after the last conflict
    assert mon.state("PLANT_MEASUREMENTS", 0.41) is MessageState.TIMEOUT
    r = mon.check(stalled.arbitration_id, stalled.data, 1.2)
    assert (r.status, r.values["ModuleTemp"]) == (E2EStatus.INITIAL, 99.0)


def test_skipped_counter_within_max_delta_accepted_and_counted_lost():
    pack, mon = _plant_stream(), MessageMonitor("ECU")
    f0 = pack(30.0)                                    # counter 0
    pack(31.0)                                         # counter 1: lost on the bus
    f2, f3 = pack(32.0), pack(33.0)                    # counters 2, 3
    assert mon.update(f0.arbitration_id, f0.data, 0.0) is not None
    r = mon.check(f2.arbitration_id, f2.data, 0.2)
    assert (r.status, r.reason, r.lost, r.values["ModuleTemp"]) == (E2EStatus.OKSOMELOST, "ok_some_lost", 1, 32.0)
    assert mon.reject_total() == 0 and mon.counts("PLANT_MEASUREMENTS")["lost"] == 1
    assert mon.check(f3.arbitration_id, f3.data, 0.3).status is E2EStatus.OK


def test_bad_crc_dlc_and_unknown_id_rejected():
    pack, mon = _plant_stream(), MessageMonitor("ECU")
    f = pack(30.0)
    bad = bytearray(f.data)
    bad[7] ^= 0x01
    assert mon.update(f.arbitration_id, bytes(bad), 0.0) is None
    assert mon.update(f.arbitration_id, f.data[:7], 0.0) is None
    assert mon.update(0x7FF, f.data, 0.0) is None
    assert mon.update(f.arbitration_id, f.data, 0.0, is_extended_id=True) is None
    assert mon.update(0x100, f.data, 0.0) is None       # the ECU's own command: not for the ECU
    assert mon.rejects("PLANT_MEASUREMENTS") == {"dlc": 1, "crc": 1, "range": 0, "wrong_sequence": 0,
                                                 "conflict": 0, "held": 0}
    assert mon.unknown_id_count == 3 and mon.latest("PLANT_MEASUREMENTS") is None
    assert mon.update(f.arbitration_id, f.data, 0.0) is not None  # the genuine frame still passes


def test_out_of_range_frame_with_valid_crc_rejected(cdb):
    """A sender bug (raw value beyond the DBC max) sealed with a valid CRC is still rejected."""
    m = cdb.get_message_by_name("PLANT_MEASUREMENTS")
    data = bytearray(m.encode({"ModuleTemp": 200.0, "InletAirTemp": 25.0, "CellCurrent": 0.0,
                               "PLANT_MEASUREMENTS_Counter": 0, "PLANT_MEASUREMENTS_CRC": 0},
                              strict=False))
    data[7] = e2e_crc(m.frame_id, data)
    mon = MessageMonitor("ECU")
    assert mon.update(m.frame_id, bytes(data), 0.0) is None
    assert mon.rejects("PLANT_MEASUREMENTS")["range"] == 1
    # its counter was authentic and in sequence: the next frame (counter 1) is accepted
    f = Packer("PLANT")
    f.pack("PLANT_MEASUREMENTS", ModuleTemp=25.0, InletAirTemp=25.0, CellCurrent=0.0)
    good = f.pack("PLANT_MEASUREMENTS", ModuleTemp=25.0, InletAirTemp=25.0, CellCurrent=0.0)
    assert mon.update(good.arbitration_id, good.data, 0.1) is not None


@pytest.mark.parametrize("name, sender, receiver", [
    ("PLANT_MEASUREMENTS", "PLANT", "ECU"), ("ECU_FAN_COMMAND", "ECU", "PLANT")])
@pytest.mark.parametrize("t0", [0.0, 0.1, 1234.567, 1.7e9 + 0.3])
def test_timeout_at_exactly_three_cycle_times(cdb, name, sender, receiver, t0):
    cycle = cdb.get_message_by_name(name).cycle_time / 1000
    f = Packer(sender).pack(name, **_sample_values(cdb.get_message_by_name(name)))
    mon = MessageMonitor(receiver)
    assert not mon.is_valid(name, t0)                  # never received
    mon.update(f.arbitration_id, f.data, t0)
    assert mon.timeout_s(name) == pytest.approx(3 * cycle)
    assert mon.is_valid(name, t0)
    assert mon.is_valid(name, t0 + 3 * cycle - 1e-5)
    assert not mon.is_valid(name, t0 + 3 * cycle)
    assert not mon.is_valid(name, t0 + 3 * cycle + 1e-3)


def test_timeout_not_refreshed_by_bad_frames_and_scaled_by_realtime_factor():
    pack = _plant_stream()
    mon = MessageMonitor("ECU", realtime_factor=10.0)   # 100 ms cycle -> 30 ms timeout
    f = pack(30.0)
    mon.update(f.arbitration_id, f.data, 5.0)
    g = pack(31.0)
    corrupted = bytes(g.data[:2]) + bytes([g.data[2] ^ 0x40]) + bytes(g.data[3:])
    mon.update(g.arbitration_id, corrupted, 5.02)
    assert mon.is_valid("PLANT_MEASUREMENTS", 5.029)
    assert not mon.is_valid("PLANT_MEASUREMENTS", 5.030)
    assert mon.age_s("PLANT_MEASUREMENTS", 5.03) == pytest.approx(0.03)


def test_cycle_time_override_for_a_scenario_sample_time():
    mon = MessageMonitor("PLANT", cycle_times_s={"ECU_FAN_COMMAND": 2.0})
    assert mon.cycle_time_s("ECU_FAN_COMMAND") == 2.0 and mon.timeout_s("ECU_FAN_COMMAND") == 6.0
    assert mon.cycle_time_s("ECU_STATUS") == 1.0
    with pytest.raises(CodecError, match="not a message PLANT receives"):
        MessageMonitor("PLANT", cycle_times_s={"PLANT_MEASUREMENTS": 1.0})
    with pytest.raises(CodecError, match="must be finite and > 0"):
        MessageMonitor("PLANT", cycle_times_s={"ECU_FAN_COMMAND": 0.0})
    with pytest.raises(CodecError, match="realtime_factor"):
        MessageMonitor("PLANT", realtime_factor=0)


def test_monitor_as_python_can_listener_on_virtual_bus():
    """Both nodes on python-can's in-process virtual bus, the monitor fed by a Notifier."""
    channel = "btms_test_dbc_listener"
    with can.Bus(interface="virtual", channel=channel) as tx, \
            can.Bus(interface="virtual", channel=channel) as rx:
        mon = MessageMonitor("PLANT")
        notifier = can.Notifier(rx, [mon])
        try:
            packer = Packer("ECU")
            for step in range(5):
                tx.send(packer.pack("ECU_FAN_COMMAND", FanVelocityCmd=10.0 + step,
                                    TemperingPowerCmd=0, ControllerMode="NMPC",
                                    ControlStep=step).to_message())
            tx.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True))
            deadline = time.monotonic() + budget(5.0)
            while time.monotonic() < deadline and mon.ignored_frames < 1:
                time.sleep(0.005)
        finally:
            notifier.stop()
    assert mon.accepted("ECU_FAN_COMMAND") == 5 and mon.ignored_frames == 1
    assert mon.latest("ECU_FAN_COMMAND")["FanVelocityCmd"] == 14.0
    assert mon.latest("ECU_FAN_COMMAND")["ControlStep"] == 4


def test_contract_violations_in_a_dbc_fail_on_load(tmp_path):
    text = DBC_PATH.read_text()
    no_crc = tmp_path / "no_crc.dbc"
    no_crc.write_text(re.sub(r" SG_ ECU_STATUS_CRC .*\n", "", text))
    with pytest.raises(CodecError, match=r"ECU_STATUS \(0x120\): needs signals ECU_STATUS_Counter "
                                         r"and ECU_STATUS_CRC"):
        load_database(no_crc)
    no_cycle = tmp_path / "no_cycle.dbc"
    no_cycle.write_text(text.replace('BA_ "GenMsgCycleTime" BO_ 289 1000;\n', ""))
    with pytest.raises(CodecError, match=r"ECU_DIAG \(0x121\): needs a GenMsgCycleTime"):
        load_database(no_cycle)
    with pytest.raises(CodecError, match="not found"):
        load_database(tmp_path / "missing.dbc")


# ------------------------------------------------------------------ candump logs

def _write_run(path, seconds=6.0, rtf=1.0, t0=1.7e9, mutate=None):
    """A bus log as the rig produces it: plant frames each 100 ms, ECU each 1 s."""
    plant, ecu = Packer("PLANT"), Packer("ECU")
    db = load_database()
    rows = []
    for k in range(int(round(seconds / 0.1))):
        t_sim = k * 0.1
        for name in ("PLANT_MEASUREMENTS", "PLANT_STATUS", "PLANT_BATTERY", "TRIP_PREVIEW",
                     "TRIP_HORIZON"):
            rows.append((t_sim, plant.pack(name, **_sample_values(db.get_message_by_name(name)))))
        if k % 10 == 5:
            for name in ("ECU_FAN_COMMAND", "ECU_STATUS", "ECU_DIAG"):
                rows.append((t_sim + 0.002, ecu.pack(name, **_sample_values(
                    db.get_message_by_name(name)))))
            rows.append((t_sim + 0.003, plant.pack("PLANT_DIAG", **_sample_values(
                db.get_message_by_name("PLANT_DIAG")))))
    msgs = [f.to_message(timestamp=t0 + t / rtf, channel="vcan0") for t, f in rows]
    if mutate:
        msgs = mutate(msgs)
    with can.Logger(str(path)) as writer:
        assert isinstance(writer, can.CanutilsLogWriter)
        for m in msgs:
            writer.on_message_received(m)
    return len(msgs)


def test_check_log_of_a_clean_run(tmp_path):
    path = tmp_path / "bus.log"
    n = _write_run(path)
    first = path.read_text().splitlines()[0]
    assert re.fullmatch(r"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]{16}( [RT])?", first)
    report = check_log(path)
    assert report.ok, report.summary()
    assert report.frames == n
    meas = report.messages["PLANT_MEASUREMENTS"]
    assert meas.frames == meas.accepted == 60
    assert meas.cycle_median_s == pytest.approx(0.1, abs=1e-5)
    cmd = report.messages["ECU_FAN_COMMAND"]
    assert cmd.frames == cmd.accepted == 6 and cmd.cycle_median_s == pytest.approx(1.0, abs=1e-5)
    assert "all frames valid" in report.summary()


def test_check_log_accelerated_run_needs_the_realtime_factor(tmp_path):
    path = tmp_path / "fast.log"
    _write_run(path, rtf=10.0)
    assert check_log(path, realtime_factor=10.0).ok
    problems = check_log(path).problems()
    assert any("PLANT_MEASUREMENTS: median cycle 10.000 ms vs 100.000 ms" in p for p in problems)


def test_check_log_finds_injected_faults(tmp_path):
    def mutate(msgs):
        out = list(msgs)
        bad = out[10]                                  # a plant frame with a flipped bit
        out[10] = can.Message(timestamp=bad.timestamp, arbitration_id=bad.arbitration_id,
                              is_extended_id=False, channel="vcan0",
                              data=bytes([bad.data[0] ^ 0x08]) + bytes(bad.data[1:]))
        dup = out[20]                                  # a replayed frame: stalled counter
        out.insert(21, can.Message(timestamp=dup.timestamp + 1e-4, arbitration_id=dup.arbitration_id,
                                   is_extended_id=False, channel="vcan0", data=dup.data))
        out.append(can.Message(timestamp=out[-1].timestamp + 0.01, arbitration_id=0x7E0,
                               is_extended_id=False, channel="vcan0", data=bytes(8)))
        return out

    path = tmp_path / "faulty.log"
    _write_run(path, mutate=mutate)
    report = check_log(path)
    assert not report.ok
    rejects = {n: {r: c for r, c in m.rejects.items() if c} for n, m in report.messages.items()}
    # frames 10 and 20 are PLANT_MEASUREMENTS; the corrupted frame is lost, so the next
    # one skips a counter value (accepted, one lost); the replay is a repeat, not an error
    assert {n: r for n, r in rejects.items() if r} == {"PLANT_MEASUREMENTS": {"crc": 1}}
    meas = report.messages["PLANT_MEASUREMENTS"]
    assert meas.accepted == 60 - 1 and (meas.counts["lost"], meas.counts["repeated"]) == (1, 1)
    assert "PLANT_MEASUREMENTS: 1 frame(s) lost (counter gaps), 1 repeated" in report.problems()
    assert report.unknown_ids == {0x7E0: 1}
    assert any("0x7E0" in p for p in report.problems())


# ------------------------------------------------------------------ message groups (BtmsGroups)

def test_message_groups_say_what_the_dbc_comments_and_senders_say():
    """The groups the nodes, the launcher and the gateway ask for, against the DBC's own text:
    every ECU message goes out once per controller sample, the trip frames are the plant's
    vehicle-bus messages, the ECU always requires what its node comment names, the measurements
    are the ones MeasTimeoutActive covers, and a gateway may freeze everything but the MAC."""
    db = load_database()
    assert set(dbc.message_group("command_period")) == set(dbc.message_names(sender="ECU", db=db))
    assert dbc.message_group("trip") == tuple(m.name for m in db.messages if m.name.startswith("TRIP_"))
    ecu_comment = db.get_node_by_name("ECU").comment
    always = re.search(r"Requires (.*?) always", ecu_comment).group(1)
    assert set(dbc.message_group("required", receiver="ECU")) == set(re.findall(r"PLANT_[A-Z]+", always))
    measured = re.search(r"The measurements are (.*?) \(MeasTimeoutActive\)", ecu_comment).group(1)
    assert set(dbc.message_group("measurement")) == set(re.findall(r"PLANT_[A-Z]+", measured))
    assert "ECU_FAN_COMMAND" in db.get_node_by_name("PLANT").comment.split("Requires only ")[1][:20]
    assert dbc.message_group("required", receiver="PLANT") == ("ECU_FAN_COMMAND",)
    assert set(dbc.message_group("freezable")) == set(dbc.message_names(db=db)) - {"ECU_FAN_COMMAND_MAC"}
    assert dbc.command_period_cycle_times(0.5, receiver="PLANT") == {
        n: 0.5 for n in dbc.message_names(sender="ECU", receiver="PLANT", db=db)}
    with pytest.raises(CodecError, match="allowed: command_period"):
        dbc.message_group("commands")


def test_an_unknown_group_in_the_dbc_fails_on_load(tmp_path):
    text = dbc.DEFAULT_DBC_PATH.read_text().replace('BO_ 304 "trip freezable"', 'BO_ 304 "trip frozen"')
    assert "trip frozen" in text
    bad = tmp_path / "bad_group.dbc"
    bad.write_text(text)
    with pytest.raises(CodecError, match=r"TRIP_PREVIEW.*BtmsGroups \['frozen'\] unknown"):
        load_database(bad)
