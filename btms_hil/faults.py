"""The fault insertion unit (FIU): a gateway between the plant's and the ECU's CAN channels
that loses, delays, duplicates, reorders, corrupts, freezes and forges frames, falsifies the
plant's sensors, cuts frames short and floods the bus -- each fault with a start, an end and a seed, every
injected fault logged with its time (``faults.csv`` in the run folder).

A scenario lists them under ``faults:``::

    faults:
      - {kind: loss, probability: 0.2, burst_frames: 1, direction: both}
      - {kind: bit_error, probability: 0.05, start_s: 10, end_s: 110, seed: 3}
      - {kind: truncate, dlc: 4, messages: [PLANT_DIAG]}
      - {kind: stuck, message: PLANT_MEASUREMENTS, start_s: 30, end_s: 40}
      - {kind: counter_freeze, messages: [PLANT_MEASUREMENTS], start_s: 30, end_s: 40}
      - {kind: sensor, signal: ModuleTemp, offset: 3.0, drift_per_s: 0.01, noise_std: 0.2}
      - {kind: babble, rate_hz: 700, side: ecu, start_s: 40, end_s: 70}
      - {kind: spoof, fan_velocity_mps: 0, start_s: 40, end_s: 70}
      - {kind: restart, node: ecu, start_s: 40, end_s: 50}

Times are plant seconds (the gateway reads the plant clock from the PLANT_STATUS frames it
forwards); ``end_s`` 0 means the end of the run.  ``direction``: ``to_ecu`` (plant frames),
``to_plant`` (ECU frames) or ``both``; ``messages`` restricts a frame fault to some messages.
Signal faults re-pack PLANT_MEASUREMENTS with the contract's codec (``dbc.Packer`` with the
frame's own counter), so CRC and counter stay valid: only plausibility can catch them.
Each kind is one class below (how to add one: docs/faults.md).
``counter_freeze`` keeps a sender's data but stops its rolling counter (CRC recomputed): fresh data
under an old counter is the contract's sequence conflict, unchanged data a repeat that times out.
``babble`` sends random frames (random 11-bit ID, DLC and data, like ``cangen -g 1``) on one
side; ``spoof`` sends an ECU_FAN_COMMAND with a valid CRC and the counter continuing the
ECU's, half a command period after each genuine one (a node without the SecOC key);
``restart`` stops the node at ``start_s`` and starts a fresh one (counters from 0) at
``end_s`` -- in the in-process rig (ECU only) a new node thread on a new bus, with processes
a SIGKILL and a new process (``end_s`` 0: killed for good; a restarted plant starts its trip
again from plant time 0).

The rig wiring: in-process the plant is on python-can ``virtual`` channel ``rig.channel``, the
ECU on ``rig.channel + ".ecu"``, and :class:`Gateway` forwards between them; in the VM the
plant is on vcan0, the ECU on vcan1.
"""
from __future__ import annotations

import heapq
import itertools
import random
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import can

from btms_schema import ConfigError, from_mapping, join_key, spec
from dbc import Packer, e2e_crc, load_database, message_group, message_names
from dbc.node_runtime import CsvRows

DIRECTIONS = ("both", "to_ecu", "to_plant")
SENSOR_SIGNALS = ("ModuleTemp", "InletAirTemp", "CellCurrent")
ECU_CHANNEL_SUFFIX = ".ecu"


KINDS: dict[str, type] = {}      # kind -> fault class; each class registers itself (``kind=`` below)


@dataclass(frozen=True)
class NodeAction:
    """A node-level fault's order to the supervision loop: at plant time ``at_s`` call ``action``
    (a ``NodeHandle`` method name: "kill" = SIGKILL / stop the thread, no handler runs; "start" = a
    fresh node, counters from 0) on the handle of ``node`` ("ecu" | "plant")."""

    at_s: float
    node: str
    action: str
    fault: "_Fault"


@dataclass
class FramePass:
    """One received frame on its way through the gateway: faults edit ``frames`` (what leaves, in
    order) and ``delay_s`` (plant seconds added before it leaves)."""

    direction: str
    name: str
    msg: can.Message
    t_s: float
    frames: list
    delay_s: float = 0.0


class Slot:
    """One fault's place in a gateway: its index (the ``fault`` column of faults.csv), its own random
    stream, its state between frames, and the gateway's sending and packing."""

    def __init__(self, gw: "Gateway", i: int, fault: "_Fault"):
        self.gw, self.i, self.fault = gw, i, fault
        self.rng = random.Random(fault.seed * 1000 + i)
        self.state: dict = {}

    def record(self, direction: str, message: str, action: str, detail: str = "") -> None:
        self.gw._record(self.i, direction, message, action, detail)


@dataclass(frozen=True)
class _Fault:
    """A fault kind is one subclass: its YAML fields, ``kind=`` (registers it in KINDS) and what it
    does -- ``on_frame`` for each frame while active, ``idle`` for each frame while not, ``tick`` on the
    gateway's scheduler thread, ``node_actions`` for the supervision loop."""

    kind: ClassVar[str] = ""
    on_frames: ClassVar[bool] = True         # False: a node-level fault, the gateway never sees it

    start_s: float = spec(0.0, range=(0.0, 1e6), doc="plant time the fault starts")
    end_s: float = spec(0.0, range=(0.0, 1e6), doc="plant time it ends (0 = end of the run)")
    seed: int = spec(0, range=(0, 2 ** 32 - 1), doc="random seed of this fault")

    def __init_subclass__(cls, kind: str = "", **kw):
        super().__init_subclass__(**kw)
        if kind:
            cls.kind = kind
            KINDS[kind] = cls

    def check(self) -> None:
        if self.end_s and self.end_s <= self.start_s:
            raise ConfigError(f"end_s: {self.end_s:g} is not after start_s = {self.start_s:g} "
                              f"(allowed: > start_s, or 0 = end of the run)")

    def check_messages(self, names: set[str], where: str) -> None:
        """The DBC messages this fault names exist (``messages``; a subclass adds its own)."""
        for m in getattr(self, "messages", ()):
            if m not in names:
                raise ConfigError(f"{where}: {m[:40]!r} is not a DBC message (allowed: {', '.join(sorted(names))})")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s and (not self.end_s or t_s < self.end_s)

    def on_frame(self, slot: Slot, p: FramePass) -> None:
        """A frame while the fault is active: edit ``p.frames`` / ``p.delay_s``, log with ``slot.record``."""

    def idle(self, slot: Slot, p: FramePass) -> None:
        """A frame while the fault is not active (to remember what it will need)."""

    def tick(self, slot: Slot, now: float) -> float | None:
        """The scheduler's turn (wall time ``now``): the next wall time it needs one, or None."""
        return None

    def node_actions(self) -> tuple[NodeAction, ...]:
        """What the supervision loop does to a node for this fault (none for a frame fault)."""
        return ()


@dataclass(frozen=True)
class _FrameFault(_Fault):
    direction: str = spec("both", choices=DIRECTIONS)
    messages: list[str] = spec(default_factory=list, doc="message names (empty = all)")

    def on_frame(self, slot: Slot, p: FramePass) -> None:
        if (self.direction == "both" or self.direction == p.direction) and (not self.messages
                                                                           or p.name in self.messages):
            self.hit(slot, p)

    def hit(self, slot: Slot, p: FramePass) -> None:
        """A frame of this fault's direction and messages while it is active."""
        raise NotImplementedError


@dataclass(frozen=True)
class LossFault(_FrameFault, kind="loss"):
    """Frames lost at random (``burst_frames`` > 1: in bursts of that many, same mean rate)."""

    probability: float = spec(0.1, range=(0.0, 1.0))
    burst_frames: int = spec(1, range=(1, 1000))

    def hit(self, slot: Slot, p: FramePass) -> None:
        burst = slot.state.get("burst", 0)
        if burst > 0:
            slot.state["burst"] = burst - 1
            lost = True
        else:
            L, r = self.burst_frames, self.probability
            q = r / (L - r * (L - 1)) if L > 1 else r     # burst start rate that gives the mean loss rate r
            lost = slot.rng.random() < q
            if lost:
                slot.state["burst"] = L - 1
        if lost:
            slot.record(p.direction, p.name, "lost")
            p.frames = []


@dataclass(frozen=True)
class DelayFault(_FrameFault, kind="delay"):
    """Every frame delayed by ``delay_s`` plus a uniform jitter in [0, ``jitter_s``] (plant s).  The
    jitter reorders frames of different IDs; one ID's frames keep their order (per-ID FIFO)."""

    delay_s: float = spec(0.01, range=(0.0, 10.0))
    jitter_s: float = spec(0.0, range=(0.0, 10.0))

    def hit(self, slot: Slot, p: FramePass) -> None:
        d = self.delay_s + (slot.rng.uniform(0.0, self.jitter_s) if self.jitter_s else 0.0)
        p.delay_s += d
        if p.frames:
            slot.record(p.direction, p.name, "delay", f"{d * 1e3:.1f} ms")


@dataclass(frozen=True)
class DuplicateFault(_FrameFault, kind="duplicate"):
    probability: float = spec(1.0, range=(0.0, 1.0))
    copies: int = spec(1, range=(1, 10))

    def hit(self, slot: Slot, p: FramePass) -> None:
        if p.frames and slot.rng.random() < self.probability:
            p.frames = p.frames + [p.frames[0]] * self.copies
            slot.record(p.direction, p.name, "duplicate", f"{self.copies} copies")


@dataclass(frozen=True)
class ReorderFault(_FrameFault, kind="reorder"):
    """A frame held back and sent after the next frame of the same direction."""

    probability: float = spec(0.1, range=(0.0, 1.0))

    def hit(self, slot: Slot, p: FramePass) -> None:
        held = slot.state.setdefault("held", {})
        if p.frames and held.get(p.direction) is None and slot.rng.random() < self.probability:
            held[p.direction] = p.frames[0]
            p.frames = p.frames[1:]
            slot.record(p.direction, p.name, "held_back")
        elif held.get(p.direction) is not None:
            p.frames = p.frames + [held.pop(p.direction)]


@dataclass(frozen=True)
class BitErrorFault(_FrameFault, kind="bit_error"):
    """One random data bit flipped in a frame, with ``probability`` per frame."""

    probability: float = spec(0.05, range=(0.0, 1.0))

    def hit(self, slot: Slot, p: FramePass) -> None:
        if slot.rng.random() < self.probability and p.frames and p.frames[0].dlc:
            bit = slot.rng.randrange(8 * len(p.frames[0].data))
            data = bytearray(p.frames[0].data)
            data[bit // 8] ^= 1 << (bit % 8)
            p.frames = [_with_data(fr, bytes(data)) for fr in p.frames]
            slot.record(p.direction, p.name, "bit_flip", f"bit {bit}")


@dataclass(frozen=True)
class TruncateFault(_FrameFault, kind="truncate"):
    """A frame cut to its first ``dlc`` data bytes (a wrong DLC), with ``probability`` per frame: the
    receiver's length check must reject it before the CRC is read."""

    probability: float = spec(1.0, range=(0.0, 1.0))
    dlc: int = spec(4, range=(0, 7), doc="data bytes kept")

    def hit(self, slot: Slot, p: FramePass) -> None:
        if p.frames and len(p.frames[0].data) > self.dlc and slot.rng.random() < self.probability:
            p.frames = [_with_data(fr, bytes(fr.data[:self.dlc])) for fr in p.frames]
            slot.record(p.direction, p.name, "truncate", f"dlc {self.dlc}")


#: the rolling counter is bits 52-55 of every control frame (the high nibble of byte 6), the CRC byte 7
_COUNTER_BYTE = 6


@dataclass(frozen=True)
class CounterFreezeFault(_FrameFault, kind="counter_freeze"):
    """A sender whose rolling counter stops (a task that sends fresh data but no longer counts): each
    frame of the fault's messages keeps its data and carries the counter of that message's last frame
    before the fault, its CRC recomputed, so only the counter can tell.  The receiver sees the same
    counter with other data, the contract's sequence conflict: the message is held invalid while the
    fault lasts (the ECU degrades on a measurement, the plant applies its safe fan on the command);
    unchanged data is REPEATED and the message times out."""

    CONTROL: ClassVar[frozenset] = frozenset(message_names())      # the frames with a counter

    def check_messages(self, names: set[str], where: str) -> None:
        super().check_messages(names, where)
        for m in self.messages:
            if m not in self.CONTROL:
                raise ConfigError(f"{where}.messages: {m} is a transport frame, it has no counter "
                                  f"(allowed: {', '.join(sorted(self.CONTROL))})")

    def idle(self, slot: Slot, p: FramePass) -> None:
        if p.name in self.CONTROL and len(p.msg.data) == 8:
            slot.state[p.msg.arbitration_id] = p.msg.data[_COUNTER_BYTE] >> 4    # its last counter

    def hit(self, slot: Slot, p: FramePass) -> None:
        if p.name not in self.CONTROL or not p.frames or len(p.frames[0].data) != 8:
            return
        arb = p.msg.arbitration_id
        frozen = slot.state.setdefault(arb, p.frames[0].data[_COUNTER_BYTE] >> 4)
        data = bytearray(p.frames[0].data)
        data[_COUNTER_BYTE] = (data[_COUNTER_BYTE] & 0x0F) | frozen << 4
        data[7] = e2e_crc(arb, data)
        p.frames = [_with_data(fr, bytes(data)) for fr in p.frames]
        slot.record(p.direction, p.name, "counter_freeze", f"counter {frozen}")


@dataclass(frozen=True)
class StuckFault(_Fault, kind="stuck"):
    """Each frame of ``message`` replaced by its last frame before the fault (byte-exact)."""

    #: the DBC's ``freezable`` group (BtmsGroups): a new message is freezable by its DBC line alone
    FREEZABLE: ClassVar[frozenset] = frozenset(message_group("freezable"))

    message: str = spec("PLANT_MEASUREMENTS")

    def check_messages(self, names: set[str], where: str) -> None:
        if self.message not in names:
            raise ConfigError(f"{where}: {self.message[:40]!r} is not a DBC message "
                              f"(allowed: {', '.join(sorted(names))})")
        if self.message not in self.FREEZABLE:
            raise ConfigError(f"{where}.message: {self.message} cannot be frozen by the gateway")

    def idle(self, slot: Slot, p: FramePass) -> None:
        if p.name == self.message:
            slot.state["data"] = bytes(p.msg.data)          # its last frame before the fault

    def on_frame(self, slot: Slot, p: FramePass) -> None:
        if p.name == self.message and "data" in slot.state:
            p.frames = [_with_data(fr, slot.state["data"]) for fr in p.frames]
            slot.record(p.direction, p.name, "stuck")


@dataclass(frozen=True)
class SensorFault(_Fault, kind="sensor"):
    """A falsified plant sensor in PLANT_MEASUREMENTS, re-packed with valid CRC and counter."""

    signal: str = spec("ModuleTemp", choices=SENSOR_SIGNALS)
    offset: float = spec(0.0, range=(-200.0, 200.0))
    drift_per_s: float = spec(0.0, range=(-10.0, 10.0), doc="added per plant second since start_s")
    noise_std: float = spec(0.0, range=(0.0, 100.0))
    stuck: bool = spec(False, doc="hold the value the signal had at start_s")

    def on_frame(self, slot: Slot, p: FramePass) -> None:
        if p.name == "PLANT_MEASUREMENTS" and p.direction == "to_ecu":
            p.frames = [self._falsify(slot, fr, p.t_s) for fr in p.frames]

    def _falsify(self, slot: Slot, msg: can.Message, t_s: float) -> can.Message:
        m = slot.gw._by_id[msg.arbitration_id]
        try:
            values = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except ValueError:
            return msg
        true = float(values[self.signal])
        if self.stuck:
            value = slot.state.setdefault("value", true)
        else:
            value = true + self.offset + self.drift_per_s * (t_s - self.start_s)
            if self.noise_std:
                value += slot.rng.gauss(0.0, self.noise_std)
        sig = m.get_signal_by_name(self.signal)
        value = min(max(value, sig.minimum), sig.maximum)
        counter = int(values[f"{m.name}_Counter"])
        signals = {k: v for k, v in values.items() if not k.endswith(("_Counter", "_CRC"))}
        signals[self.signal] = value
        frame = slot.gw._packer.pack(m.name, counter=counter, **signals)
        slot.record("to_ecu", m.name, "sensor", f"{self.signal} {true:.2f} -> {value:.2f}")
        return _with_data(msg, frame.data)


@dataclass(frozen=True)
class BabbleFault(_Fault, kind="babble"):
    rate_hz: float = spec(700.0, range=(0.0, 20000.0), open_range=(True, False), doc="frames per wall second")
    side: str = spec("ecu", choices=("ecu", "plant", "both"))
    messages: list[str] = spec(default_factory=list, doc="IDs to babble on (empty = random IDs, cangen-like)")

    def tick(self, slot: Slot, now: float) -> float | None:
        gw, gap = slot.gw, 1.0 / self.rate_hz
        if not self.active(gw.plant_time_s(now)) or gw._plant[1] is None:
            slot.state["next"] = now + gap
            return None
        nxt = slot.state.setdefault("next", now)
        while nxt <= now:
            self._babble(slot)
            nxt += gap
            if now - nxt > 0.5:          # far behind (a stalled thread): do not burst
                nxt = now
        slot.state["next"] = nxt
        return nxt

    def _babble(self, slot: Slot) -> None:
        rng, gw = slot.rng, slot.gw
        if self.messages:
            arb, dlc = gw._ids[rng.choice(self.messages)], 8
        else:
            arb, dlc = rng.randrange(0x800), rng.randrange(9)
        msg = can.Message(arbitration_id=arb, data=bytes(rng.randrange(256) for _ in range(dlc)), dlc=dlc,
                          is_extended_id=False)
        sides = {"both": ("to_ecu", "to_plant"), "ecu": ("to_ecu",), "plant": ("to_plant",)}[self.side]
        for d in sides:
            gw._send(d, msg)
        slot.record("+".join(sides), f"0x{arb:03X}", "babble")


@dataclass(frozen=True)
class SpoofFault(_Fault, kind="spoof"):
    fan_velocity_mps: float = spec(0.0, range=(0.0, 150.0))
    tempering_power_w: float = spec(0.0, range=(0.0, 5000.0))

    def on_frame(self, slot: Slot, p: FramePass) -> None:
        if p.name != "ECU_FAN_COMMAND" or p.direction != "to_plant":
            return
        gw = slot.gw
        m = gw._by_id[p.msg.arbitration_id]
        try:
            values = m.decode(bytes(p.msg.data), decode_choices=False)
        except ValueError:
            return
        counter = (int(values["ECU_FAN_COMMAND_Counter"]) + 1) % 16
        frame = gw._spoof_packer.pack("ECU_FAN_COMMAND", counter=counter, FanVelocityCmd=self.fan_velocity_mps,
                                      TemperingPowerCmd=self.tempering_power_w,
                                      ControllerMode=int(values["ControllerMode"]),
                                      ControlStep=int(values["ControlStep"]))
        gw._later(gw.clock() + 0.5 * gw.period_s / gw.rtf, "to_plant", frame.to_message(),
                  (slot.i, "to_plant", "ECU_FAN_COMMAND", "spoof",
                   f"counter {counter}, fan {self.fan_velocity_mps:g} m/s"))


@dataclass(frozen=True)
class RestartFault(_Fault, kind="restart"):
    """The node stopped at start_s and a fresh one (counters from 0) started at end_s."""

    on_frames: ClassVar[bool] = False

    node: str = spec("ecu", choices=("ecu", "plant"))

    def node_actions(self) -> tuple[NodeAction, ...]:
        kill = NodeAction(self.start_s, self.node, "kill", self)
        return (kill, NodeAction(self.end_s, self.node, "start", self)) if self.end_s else (kill,)


def node_actions(faults) -> list[NodeAction]:
    """Every node-level fault's actions in plant-time order (the supervision loop's plan): call
    ``getattr(handles[a.node], a.action)()`` once plant time reaches ``a.at_s``."""
    return sorted((a for f in faults for a in f.node_actions()), key=lambda a: a.at_s)


def parse_faults(items, where: str, db=None) -> tuple:
    """The scenario's ``faults:`` list as typed faults (one-line ConfigError on any problem)."""
    db = load_database(db)
    names = {m.name for m in db.messages}
    out = []
    for i, item in enumerate(items or ()):
        w = f"{join_key(where, 'faults')}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(f"{w}: expected a mapping with a kind (allowed: {' | '.join(KINDS)})")
        kind = item.get("kind")
        if kind not in KINDS:
            raise ConfigError(f"{w}.kind: {str(kind)[:30]!r} is not allowed (allowed: {' | '.join(KINDS)})")
        fault = from_mapping(KINDS[kind], {k: v for k, v in item.items() if k != "kind"}, w)
        fault.check_messages(names, w)
        out.append(fault)
    return tuple(out)


def kind_of(fault) -> str:
    return fault.kind


def ecu_channel(channel: str, interface: str = "virtual") -> str:
    """The ECU's channel in a rig with faults: in-process ``<channel>.ecu``; on SocketCAN the
    next interface number (vcan0 -> vcan1, the VM's pair)."""
    if interface == "virtual":
        return channel + ECU_CHANNEL_SUFFIX
    if interface == "udp_multicast":       # groups on one port are not separate buses on Linux
        raise ConfigError("rig.interface: udp_multicast cannot give the fault gateway two separate buses "
                          "(allowed: socketcan, e.g. vcan0 <-> vcan1, or --in-process)")
    m = re.match(r"^(.*?)(\d+)$", channel)
    if not m:
        raise ConfigError(f"rig.channel: {channel!r} has no interface number for the ECU's side of the fault "
                          f"gateway (allowed: e.g. vcan0, whose ECU side is vcan1)")
    return f"{m.group(1)}{int(m.group(2)) + 1}"


# ---------------------------------------------------------------------------- gateway

FAULT_COLUMNS = ("plant_time_s", "bus_time_s", "wall_s", "fault", "kind", "direction", "message", "action", "detail")


class Gateway:
    """Forwards frames between the plant's bus and the ECU's bus, applying the frame, signal,
    babble and spoof faults.  One receive thread per side (python-can Notifier), one scheduler
    thread for delayed frames and the babbler.  ``counts`` by kind, ``forwarded`` by direction."""

    def __init__(self, plant_bus: can.BusABC, ecu_bus: can.BusABC, faults, *, realtime_factor: float = 1.0,
                 command_period_s: float = 1.0, out_dir: Path | None = None, db=None, clock=time.time):
        self.buses = {"to_ecu": ecu_bus, "to_plant": plant_bus}
        self.faults = tuple(f for f in faults if f.on_frames)
        self.rtf, self.period_s = float(realtime_factor), float(command_period_s)
        self.db = load_database(db)
        self.clock = clock
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._ids = {m.name: m.frame_id for m in self.db.messages}
        self._slots = [Slot(self, i, f) for i, f in enumerate(self.faults)]
        self._release: dict[tuple[str, int], float] = {}   # (direction, ID) -> its last delayed release
        self._packer = Packer("PLANT", self.db)
        self._spoof_packer = Packer("ECU", self.db)
        self._plant = (0.0, None)                 # (PlantTime, wall time) of the last PLANT_STATUS
        self._heap: list = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.counts: dict[str, int] = {}
        self.forwarded = {"to_ecu": 0, "to_plant": 0}
        self.send_errors = 0
        self._log = CsvRows(out_dir / "faults.csv", FAULT_COLUMNS) if out_dir else None
        self._t0 = clock()
        self._notifiers = []
        self._thread = threading.Thread(target=self._schedule, name="fiu", daemon=True)

    # -- clock
    def plant_time_s(self, wall_s: float | None = None) -> float:
        pt, at = self._plant
        if at is None:
            return 0.0
        return pt + ((self.clock() if wall_s is None else wall_s) - at) * self.rtf

    # -- log
    def _record(self, i: int, direction: str, msg_name: str, action: str, detail: str = "") -> None:
        kind = self.faults[i].kind if i >= 0 else "gateway"
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if self._log:
            now = self.clock()
            with self._lock:
                self._log.write(dict(plant_time_s=f"{self.plant_time_s(now):.4f}", bus_time_s=f"{now:.6f}",
                                     wall_s=f"{now - self._t0:.4f}",
                                     fault=i, kind=kind, direction=direction, message=msg_name, action=action,
                                     detail=detail))

    # -- life cycle
    def start(self) -> "Gateway":
        self._notifiers = [can.Notifier(self.buses["to_plant"], [_Side(self, "to_ecu")], timeout=0.02),
                           can.Notifier(self.buses["to_ecu"], [_Side(self, "to_plant")], timeout=0.02)]
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify()
        for n in self._notifiers:
            n.stop()
        if self._thread.ident:
            self._thread.join(5)
        if self._log:
            self._log.close()

    # -- sending
    def _send(self, direction: str, msg: can.Message) -> None:
        out = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), dlc=msg.dlc,
                          is_extended_id=msg.is_extended_id)
        try:
            self.buses[direction].send(out)
        except can.CanError:
            self.send_errors += 1
            return
        self.forwarded[direction] += 1

    def _later(self, wall_s: float, direction: str, msg: can.Message, record=None) -> None:
        with self._cv:
            heapq.heappush(self._heap, (wall_s, next(self._seq), direction, msg, record))
            self._cv.notify()

    def _schedule(self) -> None:
        while not self._stop.is_set():
            now = self.clock()
            wake = now + 0.02
            for s in self._slots:
                at = s.fault.tick(s, now)
                if at is not None:
                    wake = min(wake, at)
            with self._cv:
                while self._heap and self._heap[0][0] <= now:
                    _, _, direction, msg, record = heapq.heappop(self._heap)
                    self._send(direction, msg)
                    if record:
                        self._record(*record)
                if self._heap:
                    wake = min(wake, self._heap[0][0])
                timeout = wake - self.clock()
                if timeout > 0:
                    self._cv.wait(timeout)

    # -- the frame path
    def on_frame(self, direction: str, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        m = self._by_id.get(msg.arbitration_id)
        name = m.name if m else f"0x{msg.arbitration_id:03X}"
        if name == "PLANT_STATUS" and direction == "to_ecu" and len(msg.data) == 8:
            try:
                self._plant = (float(m.decode(bytes(msg.data), decode_choices=False)["PlantTime"]), self.clock())
            except (ValueError, KeyError):       # cantools' decode errors on a corrupt frame: keep the clock
                pass
        p = FramePass(direction, name, msg, self.plant_time_s(), [msg])
        for s in self._slots:
            (s.fault.on_frame if s.fault.active(p.t_s) else s.fault.idle)(s, p)
        # One ID's frames leave in arrival order (a store-and-forward gateway queues per ID): the
        # jitter reorders across IDs only, even when frames arrive back to back after a stall.
        key = (direction, msg.arbitration_id)
        now = self.clock()
        at = max(now + p.delay_s / self.rtf, self._release.get(key, 0.0))
        if at > now:
            self._release[key] = at
            for fr in p.frames:
                self._later(at, direction, fr)
        else:
            for fr in p.frames:
                self._send(direction, fr)


class _Side(can.Listener):
    def __init__(self, gw: Gateway, direction: str):
        self.gw, self.direction = gw, direction

    def on_message_received(self, msg: can.Message) -> None:
        self.gw.on_frame(self.direction, msg)


def _with_data(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=data, dlc=len(data), is_extended_id=msg.is_extended_id,
                       timestamp=msg.timestamp)
