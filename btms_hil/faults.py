"""The fault insertion unit (FIU): a gateway between the plant's and the ECU's CAN channels
that loses, delays, duplicates, reorders, corrupts, freezes and forges frames, falsifies the
plant's sensors and floods the bus -- each fault with a start, an end and a seed, every
injected fault logged with its time (``faults.csv`` in the run folder).

A scenario lists them under ``faults:``::

    faults:
      - {kind: loss, probability: 0.2, burst_frames: 1, direction: both}
      - {kind: bit_error, probability: 0.05, start_s: 10, end_s: 110, seed: 3}
      - {kind: stuck, message: PLANT_MEASUREMENTS, start_s: 30, end_s: 40}
      - {kind: sensor, signal: ModuleTemp, offset: 3.0, drift_per_s: 0.01, noise_std: 0.2}
      - {kind: babble, rate_hz: 700, side: ecu, start_s: 40, end_s: 70}
      - {kind: spoof, fan_velocity_mps: 0, start_s: 40, end_s: 70}
      - {kind: restart, node: ecu, start_s: 40, end_s: 50}

Times are plant seconds (the gateway reads the plant clock from the PLANT_STATUS frames it
forwards); ``end_s`` 0 means the end of the run.  ``direction``: ``to_ecu`` (plant frames),
``to_plant`` (ECU frames) or ``both``; ``messages`` restricts a frame fault to some messages.
Signal faults re-pack PLANT_MEASUREMENTS with the contract's codec (``dbc.Packer`` with the
frame's own counter), so CRC and counter stay valid: only plausibility can catch them.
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

import can

from btms_schema import ConfigError, from_mapping, join_key, spec
from dbc import Packer, load_database
from dbc.node_runtime import CsvRows

DIRECTIONS = ("both", "to_ecu", "to_plant")
SENSOR_SIGNALS = ("ModuleTemp", "InletAirTemp", "CellCurrent")
ECU_CHANNEL_SUFFIX = ".ecu"


@dataclass(frozen=True)
class _Fault:
    start_s: float = spec(0.0, range=(0.0, 1e6), doc="plant time the fault starts")
    end_s: float = spec(0.0, range=(0.0, 1e6), doc="plant time it ends (0 = end of the run)")
    seed: int = spec(0, range=(0, 2 ** 32 - 1), doc="random seed of this fault")

    def check(self) -> None:
        if self.end_s and self.end_s <= self.start_s:
            raise ConfigError(f"end_s: {self.end_s:g} is not after start_s = {self.start_s:g} "
                              f"(allowed: > start_s, or 0 = end of the run)")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s and (not self.end_s or t_s < self.end_s)


@dataclass(frozen=True)
class _FrameFault(_Fault):
    direction: str = spec("both", choices=DIRECTIONS)
    messages: list[str] = spec(default_factory=list, doc="message names (empty = all)")


@dataclass(frozen=True)
class LossFault(_FrameFault):
    """Frames lost at random (``burst_frames`` > 1: in bursts of that many, same mean rate)."""

    probability: float = spec(0.1, range=(0.0, 1.0))
    burst_frames: int = spec(1, range=(1, 1000))


@dataclass(frozen=True)
class DelayFault(_FrameFault):
    """Every frame delayed by ``delay_s`` plus a uniform jitter in [0, ``jitter_s``] (plant s).  The
    jitter reorders frames of different IDs; one ID's frames keep their order (per-ID FIFO)."""

    delay_s: float = spec(0.01, range=(0.0, 10.0))
    jitter_s: float = spec(0.0, range=(0.0, 10.0))


@dataclass(frozen=True)
class DuplicateFault(_FrameFault):
    probability: float = spec(1.0, range=(0.0, 1.0))
    copies: int = spec(1, range=(1, 10))


@dataclass(frozen=True)
class ReorderFault(_FrameFault):
    """A frame held back and sent after the next frame of the same direction."""

    probability: float = spec(0.1, range=(0.0, 1.0))


@dataclass(frozen=True)
class BitErrorFault(_FrameFault):
    """One random data bit flipped in a frame, with ``probability`` per frame."""

    probability: float = spec(0.05, range=(0.0, 1.0))


@dataclass(frozen=True)
class StuckFault(_Fault):
    """Each frame of ``message`` replaced by its last frame before the fault (byte-exact)."""

    message: str = spec("PLANT_MEASUREMENTS")


@dataclass(frozen=True)
class SensorFault(_Fault):
    """A falsified plant sensor in PLANT_MEASUREMENTS, re-packed with valid CRC and counter."""

    signal: str = spec("ModuleTemp", choices=SENSOR_SIGNALS)
    offset: float = spec(0.0, range=(-200.0, 200.0))
    drift_per_s: float = spec(0.0, range=(-10.0, 10.0), doc="added per plant second since start_s")
    noise_std: float = spec(0.0, range=(0.0, 100.0))
    stuck: bool = spec(False, doc="hold the value the signal had at start_s")


@dataclass(frozen=True)
class BabbleFault(_Fault):
    rate_hz: float = spec(700.0, range=(0.0, 20000.0), open_range=(True, False), doc="frames per wall second")
    side: str = spec("ecu", choices=("ecu", "plant", "both"))
    messages: list[str] = spec(default_factory=list, doc="IDs to babble on (empty = random IDs, cangen-like)")


@dataclass(frozen=True)
class SpoofFault(_Fault):
    fan_velocity_mps: float = spec(0.0, range=(0.0, 150.0))
    tempering_power_w: float = spec(0.0, range=(0.0, 5000.0))


@dataclass(frozen=True)
class RestartFault(_Fault):
    """The node stopped at start_s and a fresh one (counters from 0) started at end_s."""

    node: str = spec("ecu", choices=("ecu", "plant"))


KINDS = {"loss": LossFault, "delay": DelayFault, "duplicate": DuplicateFault, "reorder": ReorderFault,
         "bit_error": BitErrorFault, "stuck": StuckFault, "sensor": SensorFault, "babble": BabbleFault,
         "spoof": SpoofFault, "restart": RestartFault}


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
        for m in list(getattr(fault, "messages", ())) + ([fault.message] if kind == "stuck" else []):
            if m not in names:
                raise ConfigError(f"{w}: {m[:40]!r} is not a DBC message (allowed: {', '.join(sorted(names))})")
        if kind == "stuck" and fault.message not in {"PLANT_MEASUREMENTS", "PLANT_STATUS", "PLANT_BATTERY",
                                                     "ECU_FAN_COMMAND", "TRIP_PREVIEW", "TRIP_HORIZON",
                                                     "PLANT_DIAG", "ECU_STATUS", "ECU_DIAG"}:
            raise ConfigError(f"{w}.message: {fault.message} cannot be frozen by the gateway")
        out.append(fault)
    return tuple(out)


def kind_of(fault) -> str:
    return next(k for k, c in KINDS.items() if type(fault) is c)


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
        self.faults = tuple(f for f in faults if not isinstance(f, RestartFault))
        self.rtf, self.period_s = float(realtime_factor), float(command_period_s)
        self.db = load_database(db)
        self.clock = clock
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._ids = {m.name: m.frame_id for m in self.db.messages}
        self._rng = {i: random.Random(f.seed * 1000 + i) for i, f in enumerate(self.faults)}
        self._burst = {i: 0 for i in range(len(self.faults))}
        self._stuck: dict[int, bytes] = {}
        self._held: dict[str, can.Message | None] = {"to_ecu": None, "to_plant": None}
        self._release: dict[tuple[str, int], float] = {}   # (direction, ID) -> its last delayed release
        self._sensor0: dict[int, float] = {}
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
        kind = kind_of(self.faults[i]) if i >= 0 else "gateway"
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
        babblers = [(i, f) for i, f in enumerate(self.faults) if isinstance(f, BabbleFault)]
        next_babble = {i: self.clock() for i, _ in babblers}
        while not self._stop.is_set():
            now = self.clock()
            wake = now + 0.02
            for i, f in babblers:
                gap = 1.0 / f.rate_hz
                if not f.active(self.plant_time_s(now)) or self._plant[1] is None:
                    next_babble[i] = now + gap
                    continue
                while next_babble[i] <= now:
                    self._babble(i, f)
                    next_babble[i] += gap
                    if now - next_babble[i] > 0.5:          # far behind (a stalled thread): do not burst
                        next_babble[i] = now
                wake = min(wake, next_babble[i])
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

    def _babble(self, i: int, f: BabbleFault) -> None:
        rng = self._rng[i]
        if f.messages:
            arb, dlc = self._ids[rng.choice(f.messages)], 8
        else:
            arb, dlc = rng.randrange(0x800), rng.randrange(9)
        msg = can.Message(arbitration_id=arb, data=bytes(rng.randrange(256) for _ in range(dlc)), dlc=dlc,
                          is_extended_id=False)
        sides = ("to_ecu", "to_plant") if f.side == "both" else ("to_ecu",) if f.side == "ecu" else ("to_plant",)
        for d in sides:
            self._send(d, msg)
        self._record(i, "+".join(sides), f"0x{arb:03X}", "babble")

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
        t = self.plant_time_s()
        frames = [msg]
        delay_s = 0.0
        for i, f in enumerate(self.faults):
            if not f.active(t):
                if isinstance(f, StuckFault) and name == f.message:
                    self._stuck[i] = bytes(msg.data)          # its last frame before the fault
                continue
            if isinstance(f, (BabbleFault, RestartFault)):
                continue
            if isinstance(f, SpoofFault):
                if name == "ECU_FAN_COMMAND" and direction == "to_plant":
                    self._spoof(i, f, msg)
                continue
            if isinstance(f, SensorFault):
                if name == "PLANT_MEASUREMENTS" and direction == "to_ecu":
                    frames = [self._sensor(i, f, fr, t) for fr in frames]
                continue
            if isinstance(f, StuckFault):
                if name == f.message and i in self._stuck:
                    frames = [_with_data(fr, self._stuck[i]) for fr in frames]
                    self._record(i, direction, name, "stuck")
                continue
            if f.direction != "both" and f.direction != direction:
                continue
            if f.messages and name not in f.messages:
                continue
            rng = self._rng[i]
            if isinstance(f, LossFault):
                if self._lost(i, f, rng):
                    self._record(i, direction, name, "lost")
                    frames = []
            elif isinstance(f, BitErrorFault):
                if rng.random() < f.probability and frames and frames[0].dlc:
                    bit = rng.randrange(8 * len(frames[0].data))
                    data = bytearray(frames[0].data)
                    data[bit // 8] ^= 1 << (bit % 8)
                    frames = [_with_data(fr, bytes(data)) for fr in frames]
                    self._record(i, direction, name, "bit_flip", f"bit {bit}")
            elif isinstance(f, DuplicateFault):
                if frames and rng.random() < f.probability:
                    frames = frames + [frames[0]] * f.copies
                    self._record(i, direction, name, "duplicate", f"{f.copies} copies")
            elif isinstance(f, DelayFault):
                d = f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s else 0.0)
                delay_s += d
                if frames:
                    self._record(i, direction, name, "delay", f"{d * 1e3:.1f} ms")
            elif isinstance(f, ReorderFault):
                held = self._held[direction]
                if frames and held is None and rng.random() < f.probability:
                    self._held[direction] = frames[0]
                    frames = frames[1:]
                    self._record(i, direction, name, "held_back")
                elif held is not None:
                    self._held[direction] = None
                    frames = frames + [held]
        # One ID's frames leave in arrival order (a store-and-forward gateway queues per ID): the
        # jitter reorders across IDs only, even when frames arrive back to back after a stall.
        key = (direction, msg.arbitration_id)
        now = self.clock()
        at = max(now + delay_s / self.rtf, self._release.get(key, 0.0))
        if at > now:
            self._release[key] = at
            for fr in frames:
                self._later(at, direction, fr)
        else:
            for fr in frames:
                self._send(direction, fr)

    def _lost(self, i: int, f: LossFault, rng: random.Random) -> bool:
        if self._burst[i] > 0:
            self._burst[i] -= 1
            return True
        L, r = f.burst_frames, f.probability
        q = r / (L - r * (L - 1)) if L > 1 else r     # burst start rate that gives the mean loss rate r
        if rng.random() < q:
            self._burst[i] = L - 1
            return True
        return False

    def _sensor(self, i: int, f: SensorFault, msg: can.Message, t_s: float) -> can.Message:
        m = self._by_id[msg.arbitration_id]
        data = bytes(msg.data)
        try:
            values = m.decode(data, decode_choices=False, scaling=True)
        except ValueError:
            return msg
        true = float(values[f.signal])
        if f.stuck:
            value = self._sensor0.setdefault(i, true)
        else:
            value = true + f.offset + f.drift_per_s * (t_s - f.start_s)
            if f.noise_std:
                value += self._rng[i].gauss(0.0, f.noise_std)
        lo, hi = m.get_signal_by_name(f.signal).minimum, m.get_signal_by_name(f.signal).maximum
        value = min(max(value, lo), hi)
        counter = int(values[f"{m.name}_Counter"])
        signals = {k: v for k, v in values.items() if not k.endswith(("_Counter", "_CRC"))}
        signals[f.signal] = value
        frame = self._packer.pack(m.name, counter=counter, **signals)
        self._record(i, "to_ecu", m.name, "sensor", f"{f.signal} {true:.2f} -> {value:.2f}")
        return _with_data(msg, frame.data)

    def _spoof(self, i: int, f: SpoofFault, genuine: can.Message) -> None:
        m = self._by_id[genuine.arbitration_id]
        try:
            values = m.decode(bytes(genuine.data), decode_choices=False)
        except ValueError:
            return
        counter = (int(values["ECU_FAN_COMMAND_Counter"]) + 1) % 16
        frame = self._spoof_packer.pack("ECU_FAN_COMMAND", counter=counter, FanVelocityCmd=f.fan_velocity_mps,
                                        TemperingPowerCmd=f.tempering_power_w,
                                        ControllerMode=int(values["ControllerMode"]),
                                        ControlStep=int(values["ControlStep"]))
        self._later(self.clock() + 0.5 * self.period_s / self.rtf, "to_plant", frame.to_message(),
                    (i, "to_plant", "ECU_FAN_COMMAND", "spoof", f"counter {counter}, fan {f.fan_velocity_mps:g} m/s"))


class _Side(can.Listener):
    def __init__(self, gw: Gateway, direction: str):
        self.gw, self.direction = gw, direction

    def on_message_received(self, msg: can.Message) -> None:
        self.gw.on_frame(self.direction, msg)


def _with_data(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=data, dlc=len(data), is_extended_id=msg.is_extended_id,
                       timestamp=msg.timestamp)
