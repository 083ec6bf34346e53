"""One bus suite, two transports: python-can's ``virtual`` bus and SocketCAN ``vcan0``.

python-can tests its interfaces with one back-to-back test case that every interface runs
(``test/back2back_test.py``); this is the same pattern for the rig's contract.  Both buses
of a test are opened through ``dbc.bus.open_bus`` (what the plant and ECU processes call),
and every test that rests on the transport runs unchanged on both, so the in-process path (virtual, host
CI) and the two-process path (SocketCAN, the VM) cannot drift apart:

* Packer -> bus -> MessageMonitor for every message of the DBC, both directions, with
  counter wrap, CRC and values within half a DBC scale step;
* the message timeout at 3 cycle times, measured against ``time.time()`` -- the nodes'
  clock -- from the bus timestamp of the last frame (so the bus must stamp in that base);
* corrupted frames sent over the bus are rejected by reason and never change the values;
* a ``can.Notifier`` delivering to a MessageMonitor on its own thread;
* received timestamps are monotonic, in order and in the sender's clock base.

The tests whose outcome rests on the transport (timestamps and the timeout measured from them,
kernel filters, the receive queue) run on both; those that exercise only python-can's and the
codec's own code (round trips, CRC rejects, a Notifier's thread) run on ``virtual`` alone, since
the 1-vCPU guest would show nothing more in many times the time.
The ``socketcan`` case is marked ``vcan``: on a host without vcan it is not selected
(``-m "not vcan"``); ``launch_scripts/vm/pytest-vcan tests/test_bus_suite.py`` runs it
on a real vcan0 (inside the qemu guest here, where python is ~20x slower: time bounds
below leave room for that and say so).  Measured numbers are printed (``-rP``).
"""
from __future__ import annotations

import statistics
import threading
import time
import uuid

import can
import pytest
from _shared import budget

from btms_schema.scenario import RigConfig
from dbc import MessageMonitor, Packer, e2e_crc, load_database, message_names
from dbc.bus import BusUnavailable, open_bus

TRANSPORTS = [
    pytest.param(("virtual", None), id="virtual"),
    pytest.param(("socketcan", "vcan0"), id="socketcan-vcan0", marks=pytest.mark.vcan),
]
#: what python-can and our codec do alike on every transport (packing, E2E, a Notifier's thread):
#: shown on the virtual bus; the kernel's part -- its timestamps, filters, queue -- on both
PYTHON_ONLY = TRANSPORTS[:1]
RECV_TIMEOUT_S = budget(2.0)    # a frame that takes longer than this is lost (the guest is slow, not that slow)


class BusPair:
    """Two connections to one bus: ``plant`` and ``ecu`` side, as the two nodes have."""

    def __init__(self, interface: str, channel: str):
        self.interface, self.channel = interface, channel
        cfg = RigConfig(interface=interface, channel=channel)
        try:
            self.plant = open_bus(cfg)
            self.ecu = open_bus(cfg)
        except BusUnavailable as exc:
            pytest.fail(f"{exc}\n(the socketcan case needs a real vcan0: run it with "
                        f"launch_scripts/vm/pytest-vcan tests/test_bus_suite.py)", pytrace=False)

    def close(self) -> None:
        for bus in (self.plant, self.ecu):
            bus.shutdown()


@pytest.fixture
def buses(request):
    interface, channel = request.param
    # a private virtual channel per test; vcan0 is one shared medium (tests run one at a time)
    pair = BusPair(interface, channel or f"bus-suite-{uuid.uuid4().hex[:12]}")
    yield pair
    pair.close()


def recv_exactly(bus: can.BusABC, n: int) -> list[can.Message]:
    out = []
    while len(out) < n:
        msg = bus.recv(RECV_TIMEOUT_S)
        assert msg is not None, f"lost frames: got {len(out)} of {n} within {RECV_TIMEOUT_S} s each"
        out.append(msg)
    return out


def sample_values(msg, k: int) -> dict:
    """In-range physical values that differ per frame (choices cycle, numbers sweep the range)."""
    values = {}
    for i, s in enumerate(msg.signals):
        if s.name.endswith(("_Counter", "_CRC")):
            continue
        if s.choices:
            keys = sorted(s.choices)
            values[s.name] = keys[(k + i) % len(keys)]
        else:
            frac = ((k * 7 + i * 3) % 20) / 19.0
            values[s.name] = s.minimum + frac * (s.maximum - s.minimum)
    return values


def plant_status(packer: Packer, t_s: float, fan_mps: float = 10.0, **override) -> can.Message:
    return packer.pack("PLANT_STATUS", PlantTime=t_s, FanVelocityApplied=fan_mps, SafeFanActive=0,
                       CmdTimeoutActive=0, **override).to_message()


class TestBusContract:
    @pytest.mark.parametrize("buses", PYTHON_ONLY, indirect=True)
    def test_every_message_round_trips_with_counter_and_crc(self, buses):
        """20 frames of each of the 9 messages, sent by its DBC sender and checked by its
        receiver: all accepted in order (the counter wraps 15 -> 0), bytes unchanged, values
        within half a scale step of what was packed."""
        db = load_database()
        sides = {"PLANT": (buses.plant, buses.ecu), "ECU": (buses.ecu, buses.plant)}
        n = 20
        for m in _signal_messages(db):
            sender = m.senders[0]
            (receiver,) = m.receivers                 # one receiver per message in this DBC
            tx, rx = sides[sender]
            packer, monitor = Packer(sender, db), MessageMonitor(receiver, db)
            sent = []
            for k in range(n):
                values = sample_values(m, k)
                frame = packer.pack(m.name, **values)
                tx.send(frame.to_message())
                sent.append((frame, values))
            got = recv_exactly(rx, n)
            for k, (msg, (frame, values)) in enumerate(zip(got, sent)):
                assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (m.frame_id, False, 8)
                assert bytes(msg.data) == frame.data
                decoded = monitor.update_from_message(msg)
                assert decoded is not None, (m.name, k, monitor.last_reject)
                assert decoded[f"{m.name}_Counter"] == k % 16
                for name, value in values.items():
                    scale = m.get_signal_by_name(name).scale
                    assert abs(decoded[name] - value) <= scale / 2 + 1e-9, (m.name, name)
            assert monitor.accepted(m.name) == n and monitor.reject_total() == 0

    @pytest.mark.parametrize("buses", PYTHON_ONLY, indirect=True)
    def test_plant_to_ecu_to_plant_round_trip(self, buses):
        """The rig's exchange on one thread: PLANT_STATUS out, the ECU side checks it and answers
        with ECU_FAN_COMMAND carrying the plant time's step, the plant side checks that.  The
        measured round trip (send of the status to receipt of the command) is printed."""
        p_pack, e_pack = Packer("PLANT"), Packer("ECU")
        p_mon, e_mon = MessageMonitor("PLANT"), MessageMonitor("ECU")
        rtts, latencies = [], []
        n = 60
        for k in range(n):
            t0 = time.time()
            buses.plant.send(plant_status(p_pack, k * 0.1, fan_mps=k * 0.5))
            status = buses.ecu.recv(RECV_TIMEOUT_S)
            assert status is not None
            latencies.append(status.timestamp - t0)
            values = e_mon.update_from_message(status)
            assert values is not None and abs(values["PlantTime"] - k * 0.1) < 5e-4
            buses.ecu.send(e_pack.pack("ECU_FAN_COMMAND", FanVelocityCmd=values["FanVelocityApplied"],
                                       TemperingPowerCmd=0.0, ControllerMode="ALWAYS_ON",
                                       ControlStep=k).to_message())
            cmd = buses.plant.recv(RECV_TIMEOUT_S)
            assert cmd is not None
            rtts.append(time.time() - t0)
            back = p_mon.update_from_message(cmd)
            assert back is not None and back["ControlStep"] == k
            assert abs(back["FanVelocityCmd"] - k * 0.5) <= 0.01
        assert p_mon.accepted("ECU_FAN_COMMAND") == n and e_mon.accepted("PLANT_STATUS") == n
        # bus timestamps share the sender's clock: never before the send started
        assert min(latencies) >= -1e-3, f"receive stamp before the send: {min(latencies) * 1e3:.3f} ms"
        q = statistics.quantiles(rtts, n=100, method="inclusive")
        print(f"[{buses.interface}:{buses.channel}] round trip over {n}: p50 {statistics.median(rtts) * 1e3:.3f} ms, "
              f"p99 {q[98] * 1e3:.3f} ms, max {max(rtts) * 1e3:.3f} ms; send->receive stamp p50 "
              f"{statistics.median(latencies) * 1e3:.3f} ms")

    @pytest.mark.parametrize("buses", TRANSPORTS, indirect=True)
    def test_timeout_at_three_cycle_times_on_the_nodes_clock(self, buses):
        """PLANT_STATUS at its DBC cycle (100 ms) at real-time factor 2 (50 ms): valid while it
        comes, invalid once the last frame's bus timestamp is 3 cycles (150 ms) old judged by
        time.time(), as the nodes judge it.  Observed by polling every 2 ms; the slack allowed
        after 150 ms is 100 ms (polling plus the VM guest's scheduling; reference seconds, scaled by
        the speed now)."""
        rtf = 2.0
        cycle_s = 0.1 / rtf
        timeout_s = 3 * cycle_s
        monitor = MessageMonitor("ECU", realtime_factor=rtf)
        assert monitor.timeout_s("PLANT_STATUS") == pytest.approx(timeout_s)
        packer = Packer("PLANT")
        assert not monitor.is_valid("PLANT_STATUS", time.time())        # nothing received yet
        next_send = time.time()
        for k in range(8):
            buses.plant.send(plant_status(packer, k * 0.1))
            msg = buses.ecu.recv(RECV_TIMEOUT_S)
            assert msg is not None and monitor.update_from_message(msg) is not None
            assert monitor.is_valid("PLANT_STATUS", time.time()), "fresh frame not valid"
            next_send += cycle_s
            time.sleep(max(next_send - time.time(), 0.0))
        last_ts = monitor.last_valid_timestamp("PLANT_STATUS")
        assert abs(last_ts - time.time()) < 1.0, "bus timestamps are not in the time.time() base"
        # a corrupted frame arriving now must not refresh the timeout
        bad = plant_status(packer, 0.8)
        bad.data = bytearray(bad.data)
        bad.data[7] ^= 0x01
        buses.plant.send(bad)
        assert monitor.update_from_message(buses.ecu.recv(RECV_TIMEOUT_S)) is None
        while monitor.is_valid("PLANT_STATUS", time.time()):
            time.sleep(0.002)
            assert time.time() - last_ts < budget(2.0), "message never timed out"
        age = time.time() - last_ts
        assert timeout_s <= age < timeout_s + budget(0.1), \
            f"timed out at {age * 1e3:.1f} ms, expected {timeout_s * 1e3:.0f} ms"
        # at the boundary itself, by the bus timestamp: 3 cycles minus 10 us valid, 3 cycles timed out
        assert monitor.is_valid("PLANT_STATUS", last_ts + timeout_s - 1e-5)
        assert not monitor.is_valid("PLANT_STATUS", last_ts + timeout_s)
        print(f"[{buses.interface}:{buses.channel}] timeout observed {age * 1e3:.1f} ms after the last frame "
              f"(3 cycles = {timeout_s * 1e3:.0f} ms)")

    @pytest.mark.parametrize("buses", PYTHON_ONLY, indirect=True)
    def test_corrupted_frames_over_the_bus_are_rejected_and_change_nothing(self, buses):
        """Every kind of bad frame the contract names, sent over the bus between genuine ones."""
        db = load_database()
        status = db.get_message_by_name("PLANT_STATUS")
        packer, monitor = Packer("PLANT"), MessageMonitor("ECU")

        def good(counter, fan):
            return packer.pack("PLANT_STATUS", counter=counter, PlantTime=1.0 + counter, FanVelocityApplied=fan,
                               SafeFanActive=0, CmdTimeoutActive=0).to_message()

        def with_data(msg, data, **kw):
            return can.Message(arbitration_id=kw.get("arbitration_id", msg.arbitration_id), data=data,
                               is_extended_id=kw.get("is_extended_id", False),
                               is_remote_frame=kw.get("is_remote_frame", False),
                               dlc=kw.get("dlc", len(data)))

        first = good(0, 12.0)
        flipped = bytearray(first.data)
        flipped[1] ^= 0x04                       # a data bit, CRC left as it was
        wrong_crc = bytearray(first.data)
        wrong_crc[7] ^= 0xA5
        raw = status.encode({"PlantTime": 3.0, "FanVelocityApplied": 200.0, "SafeFanActive": 0,
                             "CmdTimeoutActive": 0, "PLANT_STATUS_Counter": 3, "PLANT_STATUS_CRC": 0},
                            strict=False)
        out_of_range = bytearray(raw)            # 200 m/s > the DBC's 150, with a valid CRC and counter
        out_of_range[7] = e2e_crc(status.frame_id, out_of_range)
        meas_id = db.get_message_by_name("PLANT_MEASUREMENTS").frame_id
        cases = [
            (first, None),
            (with_data(first, wrong_crc), "crc"),
            (with_data(first, flipped), "crc"),
            (with_data(first, first.data, arbitration_id=meas_id), "crc"),     # copied to another ID
            (first, "repeated"),                                               # a replay: no new data, no error
            (good(2, 30.0), "ok_some_lost"),                                   # skipped 1: accepted, 1 lost
            (with_data(first, first.data[:7]), "dlc"),
            (with_data(first, out_of_range), "range"),                         # counter 3 in sequence
            (with_data(first, first.data, is_extended_id=True), "unknown_id"),
            (with_data(first, b"", is_remote_frame=True, dlc=8), "ignored"),
            (good(4, 20.0), "ok"),
            (good(4, 25.0), "conflict"),                                       # same counter, other data
        ]
        for msg, _ in cases:
            buses.plant.send(msg)
        got = recv_exactly(buses.ecu, len(cases))
        kept = None
        for k, (msg, (sent, reason)) in enumerate(zip(got, cases)):
            assert (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame) == \
                (sent.arbitration_id, sent.is_extended_id, sent.is_remote_frame), k
            before_ignored = monitor.ignored_frames
            result = monitor.check_message(msg)
            assert result.reason == (reason or "initial"), (k, result, reason)
            if reason in (None, "ok", "ok_some_lost"):
                assert result.values is not None, (k, result)
                kept = result.values
            else:
                assert result.values is None, (k, reason)
                if reason == "ignored":
                    assert monitor.ignored_frames == before_ignored + 1
                assert monitor.latest("PLANT_STATUS") == kept, f"frame {k} ({reason}) changed the values"
        assert monitor.rejects("PLANT_STATUS") == {"dlc": 1, "crc": 2, "range": 1, "wrong_sequence": 0,
                                                   "conflict": 1, "held": 0}
        counts = monitor.counts("PLANT_STATUS")
        assert (counts["repeated"], counts["lost"]) == (1, 1)
        assert monitor.in_conflict("PLANT_STATUS", got[-1].timestamp)
        assert monitor.rejects("PLANT_MEASUREMENTS")["crc"] == 1
        assert monitor.unknown_id_count == 1
        assert monitor.latest("PLANT_STATUS")["FanVelocityApplied"] == pytest.approx(20.0)

    @pytest.mark.parametrize("buses", PYTHON_ONLY, indirect=True)
    def test_notifier_feeds_a_monitor_on_its_own_thread(self, buses):
        """can.Notifier -> MessageMonitor (how both nodes receive): genuine frames of three
        messages with one bad-CRC frame per message mixed in, read while the notifier thread
        writes; all genuine ones accepted, the bad ones counted, the last values kept."""
        packer = Packer("PLANT")
        monitor = MessageMonitor("ECU")
        seen = threading.Event()

        status_id = load_database().get_message_by_name("PLANT_STATUS").frame_id

        class LastFrame(can.Listener):          # the one PLANT_STATUS goes out last: all delivered
            def on_message_received(self, msg):
                if msg.arbitration_id == status_id:
                    seen.set()

        notifier = can.Notifier(buses.ecu, [monitor, LastFrame()], timeout=0.05)
        try:
            n = 30
            for k in range(n):
                buses.plant.send(packer.pack("PLANT_MEASUREMENTS", ModuleTemp=25.0 + k * 0.1, InletAirTemp=25.0,
                                             CellCurrent=-10.0 + k).to_message())
                buses.plant.send(packer.pack("PLANT_BATTERY", SOC=0.8 - k * 0.001, BatteryPower=1000.0 * k,
                                             TemperingPowerApplied=0.0).to_message())
                if k % 10 == 5:
                    bad = packer.pack("PLANT_MEASUREMENTS", counter=0, ModuleTemp=99.0, InletAirTemp=99.0,
                                      CellCurrent=0.0).to_message()
                    bad.data = bytearray(bad.data)
                    bad.data[7] ^= 0xFF
                    buses.plant.send(bad)
                monitor.latest("PLANT_MEASUREMENTS")        # reads while the notifier thread writes
                assert monitor.reject_total() <= 3
            buses.plant.send(plant_status(packer, 9.9))
            assert seen.wait(budget(10.0)), "the notifier thread did not deliver the last frame"
        finally:
            notifier.stop()
        assert monitor.accepted("PLANT_MEASUREMENTS") == n and monitor.accepted("PLANT_BATTERY") == n
        assert monitor.rejects("PLANT_MEASUREMENTS")["crc"] == 3 and monitor.reject_total() == 3
        assert monitor.latest("PLANT_MEASUREMENTS")["ModuleTemp"] == pytest.approx(25.0 + (n - 1) * 0.1, abs=0.006)
        assert monitor.latest("PLANT_BATTERY")["BatteryPower"] == pytest.approx(1000.0 * (n - 1))
        assert monitor.accepted("PLANT_STATUS") == 1

    @pytest.mark.parametrize("buses", TRANSPORTS, indirect=True)
    def test_timestamps_monotonic_in_order_and_in_the_senders_clock(self, buses):
        """200 frames back to back: received in send order (the counter proves it), stamps never
        decrease and lie between the first send and the last receive on time.time()."""
        packer, monitor = Packer("PLANT"), MessageMonitor("ECU")
        n = 200
        t_first = time.time()
        for k in range(n):
            buses.plant.send(plant_status(packer, k * 0.1))
        got = recv_exactly(buses.ecu, n)
        t_last = time.time()
        stamps = [m.timestamp for m in got]
        assert all(b >= a for a, b in zip(stamps, stamps[1:])), "bus timestamps went backwards"
        assert t_first - 1e-3 <= stamps[0] and stamps[-1] <= t_last + 1e-3
        assert all(monitor.update_from_message(m) is not None for m in got), monitor.last_reject
        assert [round(m.data[0] | m.data[1] << 8) for m in got[:3]] == [0, 100, 200]   # PlantTime ms
        assert monitor.latest("PLANT_STATUS")["PlantTime"] == pytest.approx((n - 1) * 0.1)
        print(f"[{buses.interface}:{buses.channel}] {n} frames stamped over {(stamps[-1] - stamps[0]) * 1e3:.2f} ms")


def _signal_messages(db):
    """The DBC's E2E-protected messages (its UDS/XCP transport frames carry raw bytes: not in the codec)."""
    names = set(message_names())
    return [m for m in db.messages if m.name in names]


# ------------------------------------------------------------ receive paths of the nodes

def _every_dbc_frame_and_foreign_ones():
    """One frame of every DBC message (from its sender's packer) plus foreign traffic: an
    unknown standard ID, the same IDs as 29-bit frames, and a babbling-node ID."""
    db = load_database()
    packers = {"PLANT": Packer("PLANT"), "ECU": Packer("ECU")}
    signal = {m.name for m in _signal_messages(db)}       # UDS/XCP transport frames: raw bytes
    frames = [packers[m.senders[0]].pack(m.name, **sample_values(m, 0)).to_message() if m.name in signal
              else can.Message(arbitration_id=m.frame_id, data=bytes(8), is_extended_id=False) for m in db.messages]
    foreign = [can.Message(arbitration_id=0x6E0, data=bytes(8), is_extended_id=False),
               can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False)]
    foreign += [can.Message(arbitration_id=m.frame_id, data=bytes(8), is_extended_id=True) for m in db.messages]
    return db, frames, foreign


@pytest.mark.parametrize("buses", TRANSPORTS, indirect=True)
class TestNodeReceivePath:
    """``open_bus(cfg, node=...)``: a node's bus passes only the IDs the DBC addresses to it."""

    def test_node_bus_receives_only_its_dbc_ids(self, buses):
        from dbc.bus import can_filters_for, rx_stats
        cfg = RigConfig(interface=buses.interface, channel=buses.channel)
        db, frames, foreign = _every_dbc_frame_and_foreign_ones()
        nodes = {n: open_bus(cfg, node=n) for n in ("PLANT", "ECU")}
        try:
            for msg in foreign + frames + foreign:
                buses.plant.send(msg)
            everything = recv_exactly(buses.ecu, 2 * len(foreign) + len(frames))  # the unfiltered tap
            assert len(everything) == 2 * len(foreign) + len(frames)
            for node, bus in nodes.items():
                want = [(m.frame_id, m.name) for m in db.messages if node in m.receivers]
                got = recv_exactly(bus, len(want))
                assert [(g.arbitration_id, g.is_extended_id) for g in got] == [(i, False) for i, _ in want]
                assert bus.recv(0.2) is None, f"{node} received a frame not addressed to it"
                assert {f["can_id"] for f in can_filters_for(node)} == {i for i, _ in want}
                st = rx_stats(bus)
                if buses.interface == "socketcan":
                    # the filters are in the kernel; the buffer as large as the kernel grants
                    assert st.kernel_filter and st.dropped == 0
                    print(f"\n{node}: {st.as_dict()}")
                else:
                    assert (st.kernel_filter, st.dropped) == (False, None)
        finally:
            for bus in nodes.values():
                bus.shutdown()

    def test_recv_queued_reads_past_the_frames_a_filter_drops(self, buses, tmp_path):
        """A node that reads once per step (the plant) takes what is queued with
        dbc.bus.recv_queued: a babbler's frames on foreign IDs, queued ahead of the commands,
        do not hide them (python-can's recv(0) returns None at the first filtered frame where the
        filter is in software); through LoggedBus too, each frame logged once."""
        from dbc.bus import recv_queued, rx_stats
        from dbc.buslog import log_bus
        cfg = RigConfig(interface=buses.interface, channel=buses.channel)
        packer = Packer("ECU")
        commands = [packer.pack("ECU_FAN_COMMAND", FanVelocityCmd=float(k), TemperingPowerCmd=0.0, ControllerMode=0,
                                ControlStep=k).to_message() for k in range(3)]
        plain = open_bus(cfg, node="PLANT")
        logged = log_bus(open_bus(cfg, node="PLANT"), tmp_path / "plant.log")
        open_buses = [plain, logged]
        try:
            for cmd in commands:
                for i in range(20):                  # a babbler on IDs the plant does not receive
                    buses.ecu.send(can.Message(arbitration_id=0x700 + i, data=bytes(8), is_extended_id=False))
                buses.ecu.send(cmd)
            time.sleep(budget(0.5 if buses.interface == "socketcan" else 0.05))   # all queued (the guest is slow)
            for bus in (plain, logged):
                got = recv_queued(bus, 64)
                assert [bytes(m.data) for m in got] == [bytes(c.data) for c in commands]
                assert recv_queued(bus, 64) == []
            open_buses.remove(logged)
            logged.shutdown()                        # closes the log
            assert len((tmp_path / "plant.log").read_text().splitlines()) == len(commands)
            if not rx_stats(plain).kernel_filter:    # what recv(0) in a loop would have read
                for cmd in commands:
                    for i in range(20):
                        buses.ecu.send(can.Message(arbitration_id=0x700 + i, data=bytes(8), is_extended_id=False))
                    buses.ecu.send(cmd)
                time.sleep(budget(0.05))
                assert plain.recv(0.0) is None       # the head of its queue is a filtered frame
        finally:
            for bus in open_buses:
                bus.shutdown()


def test_open_bus_for_an_unknown_node_names_the_nodes():
    from btms_schema.errors import ContractError
    with pytest.raises(ContractError, match=r"'GATEWAY' receives no message in the DBC \(allowed: ECU, PLANT\)"):
        open_bus(RigConfig(interface="virtual", channel=f"x-{uuid.uuid4().hex[:8]}"), node="GATEWAY")


def test_socket_drops_counts_what_a_full_receive_queue_lost():
    """The drop counter rx_stats reads (SO_MEMINFO sk_drops, what SO_RXQ_OVFL reports), checked
    on a loopback UDP socket (the same kernel counter; no CAN needed): received + dropped ==
    sent, with a buffer small enough to overflow."""
    import socket as so

    from dbc.bus import socket_drops
    rx = so.socket(so.AF_INET, so.SOCK_DGRAM)
    tx = so.socket(so.AF_INET, so.SOCK_DGRAM)
    try:
        rx.setsockopt(so.SOL_SOCKET, so.SO_RCVBUF, 4096)
        rx.bind(("127.0.0.1", 0))
        if socket_drops(rx) is None:
            pytest.skip("kernel without SO_MEMINFO")
        assert socket_drops(rx) == 0
        n = 2000
        for k in range(n):
            tx.sendto(k.to_bytes(4, "little") * 4, rx.getsockname())
        rx.setblocking(False)
        received = 0
        while True:
            try:
                rx.recv(64)
            except BlockingIOError:
                break
            received += 1
        dropped = socket_drops(rx)
        assert 0 < received < n and received + dropped == n
    finally:
        rx.close()
        tx.close()


@pytest.mark.vcan
def test_vcan_flood_of_foreign_ids_costs_a_filtered_node_nothing():
    """The babbling node of issue 13 on vcan0: 5000 foreign frames sent back to back
    while the ECU's socket is not read.  Its kernel filters keep them out of its queue: every
    genuine frame sent among them is there, none dropped.  An unfiltered socket with the
    default buffer, in the same flood, drops frames (the baseline that must differ)."""
    from dbc.bus import rx_stats
    cfg = RigConfig(interface="socketcan", channel="vcan0")
    try:
        sender, ecu = open_bus(cfg), open_bus(cfg, node="ECU")
        unfiltered = open_bus(cfg, rcvbuf_bytes=4096)
    except BusUnavailable as exc:
        pytest.fail(f"{exc} (run inside the VM: launch_scripts/vm/pytest-vcan)", pytrace=False)
    try:
        packer = Packer("PLANT")
        genuine = 0
        for k in range(5000):
            sender.send(can.Message(arbitration_id=0x6E0 - (k % 64), data=k.to_bytes(8, "little"),
                                    is_extended_id=False), timeout=budget(1.0))
            if k % 100 == 0:
                sender.send(plant_status(packer, k / 1000), timeout=budget(1.0))
                genuine += 1
        got = []
        while (msg := ecu.recv(budget(0.5))) is not None:
            got.append(msg)
        monitor = MessageMonitor("ECU")
        assert len(got) == genuine and all(monitor.update_from_message(m) is not None for m in got)
        st, base = rx_stats(ecu), rx_stats(unfiltered)
        print(f"\nfiltered ECU: {st.as_dict()}; unfiltered 4 kB socket: {base.as_dict()}")
        assert st.kernel_filter and st.dropped == 0
        assert not base.kernel_filter and base.dropped > 0
    finally:
        for bus in (sender, ecu, unfiltered):
            bus.shutdown()


@pytest.mark.vcan
def test_vcan_node_receive_buffer_is_enlarged():
    import os
    from pathlib import Path

    from dbc.bus import NODE_RCVBUF_BYTES, rx_stats
    cfg = RigConfig(interface="socketcan", channel="vcan0")
    try:
        plain, node = open_bus(cfg), open_bus(cfg, node="PLANT")
    except BusUnavailable as exc:
        pytest.fail(f"{exc} (run inside the VM: launch_scripts/vm/pytest-vcan)", pytrace=False)
    try:
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
        granted = rx_stats(node).rcvbuf_bytes
        # the kernel doubles a request; SO_RCVBUFFORCE (root) passes rmem_max, SO_RCVBUF is capped by it
        expected = 2 * (NODE_RCVBUF_BYTES if os.geteuid() == 0 else min(NODE_RCVBUF_BYTES, rmem_max))
        print(f"\nrcvbuf default {rx_stats(plain).rcvbuf_bytes} B, node {granted} B (rmem_max {rmem_max})")
        assert granted == expected and granted > rx_stats(plain).rcvbuf_bytes
    finally:
        plain.shutdown()
        node.shutdown()


def test_receive_report_of_a_filtered_node_sees_no_flood():
    """A babbling node on foreign IDs among genuine plant frames (virtual bus): the ECU's node
    bus never hands the flood to its monitor (unknown_id 0), an unfiltered bus does, and both
    account for every genuine frame."""
    from dbc.node_runtime import receive_report
    cfg = RigConfig(interface="virtual", channel=f"flood-{uuid.uuid4().hex[:8]}")
    sender, node, tap = open_bus(cfg), open_bus(cfg, node="ECU"), open_bus(cfg)
    try:
        packer = Packer("PLANT")
        for k in range(2000):
            sender.send(can.Message(arbitration_id=0x6FF - (k % 50), data=bytes(8), is_extended_id=False))  # no DBC ID
            if k % 20 == 0:
                sender.send(plant_status(packer, k / 200))
        reports = []
        for bus in (node, tap):
            monitor = MessageMonitor("ECU")
            while (msg := bus.recv(0.05)) is not None:
                monitor.update_from_message(msg)
            reports.append(receive_report(monitor, bus))
        filtered, unfiltered = reports
        assert filtered["messages"]["PLANT_STATUS"]["ok"] + filtered["messages"]["PLANT_STATUS"]["initial"] == 100
        assert unfiltered["totals"]["ok"] + unfiltered["totals"]["initial"] == 100
        assert (filtered["totals"]["unknown_id"], unfiltered["totals"]["unknown_id"]) == (0, 2000)
        assert filtered["rx"] == {"interface": "VirtualBus", "kernel_filter": False, "rcvbuf_bytes": None,
                                  "dropped": None}
    finally:
        for bus in (sender, node, tap):
            bus.shutdown()
