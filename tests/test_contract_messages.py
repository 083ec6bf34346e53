"""The plant's frames come from the DBC, not from lists in the code: every control message the DBC
gives the plant is scheduled, packed and sent by the plant node and accepted by the contract's
receiver, and every message of the ``freezable`` group can be frozen by the fault gateway.  These
tests iterate the DBC, so adding a message (docs/contract.md) does not touch them."""
from __future__ import annotations

import uuid

import can
import pytest

from btms_hil.faults import parse_faults
from btms_schema.scenario import scenario_from_mapping
from dbc import MessageMonitor, cycle_time_s, message_group, message_names
from plant_sim.node import build_node
from plant_sim.schedule import SEND_ORDER, STAGGER_LEAD, FrameSchedule

PLANT = message_names(sender="PLANT")


class _Clock:
    """Plant time as the node's clock: the loop runs as fast as it computes, deterministically."""

    t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def _run_plant(duration_s: float, step_s: float):
    scn = scenario_from_mapping({"name": "contract", "cycle": "us06", "duration_s": duration_s,
                                 "plant": {"step_s": step_s, "initial_temp_c": 30.0}}, "test")
    ch = f"contract-{uuid.uuid4().hex[:8]}"
    bus, tap = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    clock = _Clock()
    try:
        node = build_node(scn, bus, clock=clock, sleep=clock.sleep, echo_events=False)
        stats = node.run()
        frames = []
        while (msg := tap.recv(timeout=0.0)) is not None:
            frames.append(msg)
    finally:
        bus.shutdown()
        tap.shutdown()
    return node, stats, frames


def test_the_schedule_holds_every_plant_message_of_the_dbc():
    assert set(SEND_ORDER) == set(PLANT) == set(STAGGER_LEAD)
    assert SEND_ORDER[-1] == "PLANT_STATUS" and STAGGER_LEAD["PLANT_STATUS"] == 0
    assert sorted(STAGGER_LEAD.values()) == list(range(len(PLANT)))        # one step each
    # the 10 ms step: each message once per its cycle, no step with two frames (the period has room)
    cycles = {n: round(cycle_time_s(n) * 1e6) for n in PLANT}
    sched = FrameSchedule(10_000, cycles)
    steps = max(cycles.values()) // 10_000
    per_step = [sched.due(k) for k in range(1, steps + 1)]
    assert max(len(d) for d in per_step) == 1
    for n in PLANT:
        assert sum(n in d for d in per_step) == max(cycles.values()) // cycles[n], n


def test_the_plant_node_sends_every_plant_message_and_the_receiver_accepts_them():
    duration_s = 3.0
    node, stats, frames = _run_plant(duration_s, 0.01)
    assert stats.finished and set(stats.frames_sent) == set(PLANT)
    for n in PLANT:       # one frame per cycle (staggered: the last may fall after the end) + the start-up burst's
        assert duration_s / cycle_time_s(n) <= stats.frames_sent[n] <= duration_s / cycle_time_s(n) + 1, n
    ecu = MessageMonitor("ECU")
    for msg in frames:
        ecu.update_from_message(msg)
    for n in PLANT:
        assert ecu.accepted(n) == stats.frames_sent[n] and ecu.reject_total(n) == 0, (n, ecu.counts(n))


@pytest.mark.parametrize("name", message_group("freezable"))
def test_every_freezable_message_can_be_frozen(name):
    (fault,) = parse_faults([{"kind": "stuck", "message": name}], "t")
    assert fault.message == name
