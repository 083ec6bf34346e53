"""counter_freeze (a sender whose rolling counter stops) against the contract's receiver: the
gateway forwards a plant's PLANT_STATUS + PLANT_MEASUREMENTS stream (one period per 100 ms of
plant time) and dbc.MessageMonitor judges what leaves it, at the plant time it left (1x).

Fresh data under a frozen counter must be a sequence conflict (nothing accepted while the fault
lasts, the message CONFLICT, so the ECU degrades), unchanged data a repeat that times out, and the
message must come back after the fault; the same stream without the fault is accepted whole."""
from __future__ import annotations

import uuid

import can
import pytest

from btms_hil.faults import Gateway, parse_faults
from btms_schema import ConfigError
from dbc import MessageMonitor, MessageState, Packer

MEAS = "PLANT_MEASUREMENTS"
N = 80                                      # 8 s of plant time
FREEZE = {"kind": "counter_freeze", "messages": [MEAS], "start_s": 2.0, "end_s": 5.0}


def _through_gateway(faults, fresh_data=True):
    """Per period k: (plant time, frames of MEAS accepted so far, its state 50 ms later), the
    receiver, and the gateway's fault counts."""
    ch = f"cfz-{uuid.uuid4().hex[:8]}"
    plant_side, ecu_side = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch + ".ecu")
    rx = can.Bus(interface="virtual", channel=ch + ".ecu")
    now = [0.0]
    # not started: this thread hands it every frame (Gateway.on_frame), on a clock that is plant time
    gw = Gateway(plant_side, ecu_side, parse_faults(faults, "t"), clock=lambda: now[0])
    pk, mon, rows = Packer("PLANT"), MessageMonitor("ECU"), []
    try:
        for k in range(N):
            t = now[0] = k * 0.1
            temp = 30.0 + (0.01 * k if fresh_data else 0.0)
            for frame in (pk.pack("PLANT_STATUS", PlantTime=t, FanVelocityApplied=24.0, SafeFanActive=0,
                                  CmdTimeoutActive=0),
                          pk.pack(MEAS, ModuleTemp=temp, InletAirTemp=25.0, CellCurrent=10.0)):
                gw.on_frame("to_ecu", frame.to_message())
                while (out := rx.recv(timeout=0.0)) is not None:
                    out.timestamp = t
                    mon.update_from_message(out)
            rows.append((t, mon.accepted(MEAS), mon.state(MEAS, t + 0.05)))
    finally:
        gw.stop()
        for b in (plant_side, ecu_side, rx):
            b.shutdown()
    return rows, mon, gw.counts


def _during(rows, t0, t1):
    return [r for r in rows if t0 <= r[0] < t1]


def test_a_frozen_counter_with_fresh_data_is_a_conflict_until_the_fault_ends():
    rows, mon, counts = _through_gateway([FREEZE])
    assert counts["counter_freeze"] == 30                              # every frame of 2.0 .. 4.9 s
    before, during, after = _during(rows, 0, 2), _during(rows, 2, 5), _during(rows, 6, 9)
    assert before[-1][1] == 20 and {r[2] for r in before} == {MessageState.VALID}
    assert {r[1] for r in during} == {20}                              # nothing accepted under the fault
    assert {r[2] for r in during} == {MessageState.CONFLICT}
    assert mon.counts(MEAS)["conflict"] >= 30 and mon.counts(MEAS)["crc"] == 0   # the CRC passed every time
    # back after the fault: the conflict hold ends one timeout after the last conflicting frame
    assert {r[2] for r in after} == {MessageState.VALID} and after[-1][1] - after[0][1] == len(after) - 1


def test_a_frozen_counter_with_unchanged_data_is_a_repeat_and_times_out():
    rows, mon, _ = _through_gateway([FREEZE], fresh_data=False)
    during = _during(rows, 2.4, 5)                                     # 3 cycles after the last new frame
    assert {r[1] for r in during} == {20} and {r[2] for r in during} == {MessageState.TIMEOUT}
    assert mon.counts(MEAS)["repeated"] >= 29 and mon.counts(MEAS)["conflict"] == 0


def test_without_the_fault_the_same_stream_is_accepted_whole():
    rows, mon, counts = _through_gateway([dict(FREEZE, messages=["PLANT_DIAG"])])   # a message not sent
    assert "counter_freeze" not in counts and rows[-1][1] == N and mon.reject_total(MEAS) == 0
    assert {r[2] for r in rows} == {MessageState.VALID}


def test_a_transport_frame_cannot_have_its_counter_frozen():
    with pytest.raises(ConfigError) as exc:
        parse_faults([dict(FREEZE, messages=["UDS_ECU_REQUEST"])], "case.yaml")
    msg = str(exc.value)
    assert msg.startswith("case.yaml: faults[0].messages: UDS_ECU_REQUEST is a transport frame") and "\n" not in msg
