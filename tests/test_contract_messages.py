"""The plant's frames come from the DBC, not from lists in the code: every control message the DBC
gives the plant is scheduled, packed and sent by the plant node and accepted by the contract's
receiver, and every message of the ``freezable`` group can be frozen by the fault gateway.  These
tests iterate the DBC, so adding a message (docs/contract.md) does not touch them."""
from __future__ import annotations

import uuid

import can
import numpy as np
import pytest

from btms_hil.faults import parse_faults
from btms_schema.scenario import scenario_from_mapping
from dbc import MessageMonitor, cycle_time_s, load_database, message_group, message_names
from plant_sim.node import build_node
from plant_sim.schedule import SEND_ORDER, STAGGER_LEAD, FrameSchedule

PLANT = message_names(sender="PLANT")


def _plant_time_clock():
    """(clock, sleep) on plant time: the node's loop runs as fast as it computes, deterministically."""
    now = [0.0]
    return (lambda: now[0]), (lambda dt: now.__setitem__(0, now[0] + dt))


def _run_plant(duration_s: float, step_s: float, **plant):
    """The plant node alone on a virtual bus for a US06 start: (node, stats, the frames it sent)."""
    scn = scenario_from_mapping({"name": "contract", "cycle": "us06", "duration_s": duration_s,
                                 "plant": {"step_s": step_s, "initial_temp_c": 30.0, **plant}}, "test")
    ch = f"contract-{uuid.uuid4().hex[:8]}"
    bus, tap = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    clock, sleep = _plant_time_clock()
    try:
        node = build_node(scn, bus, clock=clock, sleep=sleep, echo_events=False)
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
    node, stats, frames = _run_plant(3.0, 0.01)
    duration_s = node.n_steps * node.step_s            # the cycle truncated to 3 s: its 1 Hz samples 0..3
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


# ------------------------------------------------------------------ PLANT_HEAT, a message added so

def _heat_record(duration_s: float, **plant):
    """Each PLANT_HEAT frame as (PlantTime, ModuleTemp, HeatGenerated, HeatRejected) with the
    measurement and status sent on its step: at the 100 ms plant step every frame of a period
    shares the one step, MEASUREMENTS first and STATUS last (docs/contract.md)."""
    node, _, frames = _run_plant(duration_s, 0.1, **plant)
    by_id = {m.frame_id: m for m in load_database().messages}
    rows, temp, pending = [], None, None
    for msg in frames:
        m = by_id[msg.arbitration_id]
        v = m.decode(bytes(msg.data), decode_choices=False)
        if m.name == "PLANT_MEASUREMENTS":
            temp = v["ModuleTemp"]
        elif m.name == "PLANT_HEAT":
            pending = (temp, v["HeatGenerated"], v["HeatRejected"])
        elif m.name == "PLANT_STATUS" and pending is not None:
            rows.append((v["PlantTime"], *pending))
            pending = None
    return node, np.array(rows)


@pytest.mark.parametrize("kernel", ["python", "auto"])
def test_plant_heat_closes_the_module_energy_balance(kernel):
    """The lumped module obeys m c_p dT/dt = Q_gen - Q_tf (thesis eq. 3.7): between two PLANT_HEAT
    frames the heat capacity times the change of the module temperature equals (HeatGenerated -
    HeatRejected) times the plant time between them.  The temperature is the plant's own trajectory
    (its CSV rows, unquantised; the bus's 0.01 K ModuleTemp agrees with it), the heat the frames'
    0.1 W values: two paths through the model (the exact step of the temperature, the step-start
    heat flows of the energy counters)."""
    node, rec = _heat_record(120.0, initial_temp_c=35.0, cabin_temp_c=25.0, kernel=kernel)
    t, temp, gen, rej = rec.T
    c = node.plant.thermal.heat_capacity_jpk
    assert len(t) == round(node.n_steps * node.step_s) + 1 and t[0] == 0.0 and t[1] == pytest.approx(0.4)  # 0, .4, 1.4
    assert np.allclose(np.diff(t[1:]), 1.0)
    assert gen[0] == rej[0] == 0.0                              # the first frame: nothing has flowed yet
    exact = {round(r["time_s"], 6): r["module_temp_c"] for r in node.rows}
    temp_exact = np.array([exact[round(x, 6)] for x in t])
    assert np.abs(temp - temp_exact).max() <= 0.0051               # the bus's ModuleTemp: 0.01 K steps
    dt = np.diff(t)
    stored = c * np.diff(temp_exact)                            # J, the plant's temperature
    carried = (gen[1:] - rej[1:]) * dt                          # J, from PLANT_HEAT
    tol = 2 * 0.05 * dt + 1e-3 * np.abs(carried)                # each heat signal 0.1 W; the step's method
    worst = np.max(np.abs(stored - carried) - tol)
    print(f"[{node.plant.kernel}] C = {c:.1f} J/K; generated mean {gen[1:].mean():.1f} W (max {gen.max():.1f}), "
          f"rejected mean {rej[1:].mean():.1f} W; stored {stored.sum():.0f} J vs carried {carried.sum():.0f} J; "
          f"worst window {worst:+.2f} J beyond its tolerance")
    assert worst <= 0.0
    # the physics the frames show: US06 heats the cells, a module above the cabin air gives it heat
    assert gen[1:].mean() > 1.0 and np.all(gen >= 0.0) and np.all(rej[1:] > 0.0)
    sig = load_database().get_message_by_name("PLANT_HEAT").get_signal_by_name    # never saturated
    assert gen.max() < sig("HeatGenerated").maximum
    assert sig("HeatRejected").minimum < rej.min() and rej.max() < sig("HeatRejected").maximum


def test_plant_heat_is_negative_when_the_air_heats_the_module():
    _, rec = _heat_record(20.0, initial_temp_c=10.0, cabin_temp_c=40.0, kernel="python")
    assert len(rec) > 20 and np.all(rec[1:, 3] < 0.0)


def test_overruns_are_counted_per_step_and_per_episode():
    """An overrun is a step whose work ends after the next deadline; one stall of the machine that
    makes several consecutive steps late is one episode (the plant catches up without skipping a
    step).  On plant time, with stalls injected into the physics step at chosen steps (in wall
    steps w): 2.5 w at step 10 makes 10 and 11 late, 1.5 w at 20 only 20, 1.6 w at 30 and at 31
    make 30-32 late, 1.5 w at 40 and at 42 are two episodes with 41 in time: 8 steps, 5 episodes."""
    scn = scenario_from_mapping({"name": "stalls", "cycle": "us06", "duration_s": 1.0,
                                 "plant": {"step_s": 0.01, "initial_temp_c": 30.0}}, "test")
    bus = can.Bus(interface="virtual", channel=f"stalls-{uuid.uuid4().hex[:8]}")
    now = [0.0]
    try:
        node = build_node(scn, bus, clock=lambda: now[0], sleep=lambda dt: now.__setitem__(0, now[0] + dt),
                          echo_events=False)
        wall_step = node.step_s / node.rtf
        stall = {10: 2.5, 20: 1.5, 30: 1.6, 31: 1.6, 40: 1.5, 42: 1.5}
        physics = node.plant.step

        def stalled_step(*args, **kw):
            now[0] += stall.get(node.stats.steps, 0.0) * wall_step
            return physics(*args, **kw)

        node.plant.step = stalled_step
        stats = node.run()
    finally:
        bus.shutdown()
    assert stats.finished and (stats.overruns, stats.overrun_episodes) == (8, 5)
