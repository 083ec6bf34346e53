"""The CAN contract in code: pack and check frames of ``btms.dbc`` by signal name.

Both rig processes use this layer and nothing else touches frame bytes.  The DBC
is the single source of message names, IDs, scaling, units, ranges and cycle
times; this module adds the end-to-end protection that a DBC cannot express:

* every message carries ``<MSG>_Counter`` (4 bit, +1 mod 16 per frame) and
  ``<MSG>_CRC`` (one byte-aligned byte);
* the CRC is CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF; AUTOSAR
  SWS CRC Library check value 0x4B over "123456789") over the CAN ID as a
  16-bit data ID (low byte first) followed by the other data bytes in order, in
  the style of AUTOSAR E2E profile 1 -- so a frame copied to another ID fails;
* a receiver accepts a frame only if its DLC, CRC, counter (exactly +1 mod 16
  on the previous CRC-valid frame of that ID; the first frame is accepted) and
  every signal's DBC [min, max] are right; anything else is counted by reason
  and never changes the stored values;
* a message is valid while its last accepted frame is younger than
  ``TIMEOUT_CYCLES`` (3) GenMsgCycleTime; exactly 3 cycle times old is timed out.

Time is always passed in (bus timestamps); nothing here reads a clock.
"""
from __future__ import annotations

import functools
import math
import statistics
import threading
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools

from btms_schema.errors import ContractError

DEFAULT_DBC_PATH = Path(__file__).with_name("btms.dbc")
TIMEOUT_CYCLES = 3
COUNTER_MODULO = 16
COUNTER_SUFFIX = "_Counter"
CRC_SUFFIX = "_CRC"
REJECT_REASONS = ("dlc", "crc", "counter", "range", "unknown_id")
_TIME_EPS_S = 1e-9      # float slack so that "exactly 3 cycles" is timed out deterministically,
_TIME_EPS_ULPS = 8      # plus a few ulps: epoch timestamps (~1.7e9 s) resolve only ~0.24 us


class CodecError(ContractError):
    """A frame cannot be packed, or a DBC breaks the contract."""


# --------------------------------------------------------------------------- CRC

def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850_TABLE = _crc8_table(0x1D)


def crc8_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, not reflected, xorout 0xFF."""
    crc = 0xFF
    table = _J1850_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def e2e_crc(arbitration_id: int, data: bytes | bytearray, crc_byte: int = 7) -> int:
    """The contract's frame CRC: J1850 over the ID (2 bytes, little endian) and every
    data byte except ``crc_byte``.  Exposed for fault injection (cansend) and tools."""
    protected = bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF))
    protected += bytes(data[:crc_byte]) + bytes(data[crc_byte + 1:])
    return crc8_j1850(protected)


# ---------------------------------------------------------------------- database

@dataclass(frozen=True)
class _Spec:
    """What the codec needs to know about one message, derived once from the DBC."""

    message: cantools.database.Message
    counter_signal: str
    crc_signal: str
    crc_byte: int
    cycle_time_s: float
    ranges: Mapping[str, tuple[float, float, float]]      # signal -> (min, max, tolerance)
    data_signals: tuple[str, ...]                          # everything but counter and CRC
    data_signal_set: frozenset[str]


def _build_specs(db: cantools.database.Database, source: str) -> dict[str, _Spec]:
    """Check the contract rules the DBC cannot enforce itself; fail naming the message."""
    specs: dict[str, _Spec] = {}
    for msg in db.messages:
        where = f"{source}: message {msg.name} (0x{msg.frame_id:03X})"
        if msg.is_extended_frame or msg.frame_id > 0x7FF:
            raise CodecError(f"{where}: must use an 11-bit standard ID")
        if msg.length != 8:
            raise CodecError(f"{where}: must be 8 bytes long, is {msg.length}")
        if not msg.cycle_time or msg.cycle_time <= 0:
            raise CodecError(f"{where}: needs a GenMsgCycleTime > 0 ms")
        sigs = {s.name: s for s in msg.signals}
        counter, crc = msg.name + COUNTER_SUFFIX, msg.name + CRC_SUFFIX
        if counter not in sigs or crc not in sigs:
            raise CodecError(f"{where}: needs signals {counter} and {crc}")
        c, k = sigs[counter], sigs[crc]
        if (c.length, c.is_signed, c.scale, c.offset) != (4, False, 1, 0):
            raise CodecError(f"{where}: {counter} must be a 4-bit unsigned raw signal")
        if (k.length, k.is_signed, k.scale, k.offset, k.start % 8) != (8, False, 1, 0, 0):
            raise CodecError(f"{where}: {crc} must be one byte-aligned unsigned raw byte")
        ranges = {}
        for s in msg.signals:
            if s.minimum is None or s.maximum is None:
                raise CodecError(f"{where}: signal {s.name} needs [min|max]")
            ranges[s.name] = (float(s.minimum), float(s.maximum), abs(float(s.scale)) * 1e-6)
        specs[msg.name] = _Spec(
            message=msg, counter_signal=counter, crc_signal=crc, crc_byte=k.start // 8,
            cycle_time_s=msg.cycle_time / 1000.0, ranges=ranges,
            data_signals=tuple(n for n in sigs if n not in (counter, crc)),
            data_signal_set=frozenset(n for n in sigs if n not in (counter, crc)))
    return specs


@functools.lru_cache(maxsize=8)
def _load(path: str) -> tuple[cantools.database.Database, dict[str, _Spec]]:
    try:
        db = cantools.database.load_file(path, strict=True)
    except FileNotFoundError:
        raise CodecError(f"DBC file not found: {path}") from None
    except Exception as exc:          # cantools raises several parser error types
        raise CodecError(f"{path}: not a valid DBC for cantools (strict): {exc}") from exc
    return db, _build_specs(db, path)


def load_database(path: str | Path | None = None) -> cantools.database.Database:
    """Load (and cache) a DBC with cantools in strict mode and check the contract rules.

    ``None`` loads the packaged ``dbc/btms.dbc``.  The returned object is shared:
    treat it as read-only."""
    return _load(str(Path(path or DEFAULT_DBC_PATH).resolve()))[0]


def _specs_for(db: cantools.database.Database | str | Path | None) -> tuple[
        cantools.database.Database, dict[str, _Spec]]:
    if db is None or isinstance(db, (str, Path)):
        return _load(str(Path(db or DEFAULT_DBC_PATH).resolve()))
    specs = _SPEC_CACHE.get(db)
    if specs is None:
        specs = _SPEC_CACHE[db] = _build_specs(db, "database")
    return db, specs


_SPEC_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _lookup(specs: Mapping[str, _Spec], name: str) -> _Spec:
    try:
        return specs[name]
    except KeyError:
        raise CodecError(f"unknown message {name!r}; the DBC has {sorted(specs)}") from None


def cycle_time_s(message_name: str, db=None) -> float:
    """GenMsgCycleTime of a message in seconds."""
    return _lookup(_specs_for(db)[1], message_name).cycle_time_s


def signal_range(message_name: str, signal_name: str, db=None) -> tuple[float, float]:
    """The DBC's physical [min, max] of a signal (for clamping saturating counters)."""
    spec = _lookup(_specs_for(db)[1], message_name)
    if signal_name not in spec.ranges:
        raise CodecError(f"{message_name} has no signal {signal_name!r}; "
                         f"signals: {list(spec.ranges)}")
    lo, hi, _ = spec.ranges[signal_name]
    return lo, hi


def message_names(*, sender: str | None = None, receiver: str | None = None, db=None) -> list[str]:
    """Messages of the DBC, optionally only those a node sends or receives."""
    return [s.message.name for s in _specs_for(db)[1].values()
            if (sender is None or sender in s.message.senders)
            and (receiver is None or receiver in s.message.receivers)]


# ------------------------------------------------------------------------ packing

@dataclass(frozen=True)
class Frame:
    """A packed classic CAN frame, ready for ``bus.send(frame.to_message())``."""

    name: str
    arbitration_id: int
    data: bytes

    def to_message(self, timestamp: float = 0.0, channel: str | None = None) -> can.Message:
        return can.Message(timestamp=timestamp, arbitration_id=self.arbitration_id,
                           is_extended_id=False, data=self.data, channel=channel)


def _plain(value, where: str, signal) -> int | float | str:
    """Convert bools and numpy scalars to what cantools accepts; reject NaN/inf."""
    if isinstance(value, str):
        choices = {str(v) for v in (signal.choices or {}).values()}
        if value not in choices:
            raise CodecError(f"{where} = {value!r}: not a named value; allowed "
                             f"{sorted(choices) if choices else 'numbers only'}")
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CodecError(f"{where} = {value!r}: not a number") from None
    if not math.isfinite(number):
        raise CodecError(f"{where} = {value!r}: must be finite")
    return number


class Packer:
    """Packs the messages one node sends, filling rolling counter and CRC.

    Values are physical (DBC units) or a value-table name; an out-of-range,
    missing or unknown signal raises :class:`CodecError` naming it and its range.
    One Packer per sending thread (the counters are not locked).
    """

    def __init__(self, sender: str, db=None):
        self._db, all_specs = _specs_for(db)
        self.sender = sender
        self._specs = {n: s for n, s in all_specs.items() if sender in s.message.senders}
        if not self._specs:
            nodes = sorted({n for s in all_specs.values() for n in s.message.senders})
            raise CodecError(f"node {sender!r} sends no message in the DBC; senders: {nodes}")
        self._all = all_specs
        self._counters = {name: 0 for name in self._specs}

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._specs)

    def pack(self, message_name: str, /, *, counter: int | None = None, **signals) -> Frame:
        """Encode one frame.  ``counter`` overrides the rolling counter (fault
        injection only); normally it is 0, 1, ... 15, 0, ... per message."""
        spec = self._specs.get(message_name)
        if spec is None:
            other = self._all.get(message_name)
            if other is not None:
                raise CodecError(f"{message_name} is sent by {other.message.senders}, "
                                 f"not by {self.sender}")
            raise CodecError(f"unknown message {message_name!r}; {self.sender} sends "
                             f"{sorted(self._specs)}")
        msg = spec.message
        if signals.keys() != spec.data_signal_set:
            missing = [n for n in spec.data_signals if n not in signals]
            unknown = [n for n in signals if n not in spec.data_signal_set]
            raise CodecError(f"{message_name}: missing signals {missing}, unknown signals "
                             f"{unknown}; expected exactly {list(spec.data_signals)}")
        values: dict[str, int | float | str] = {}
        ranges = spec.ranges
        for name, value in signals.items():
            if type(value) is not float and type(value) is not int:   # bool, numpy, str
                value = _plain(value, f"{message_name}.{name}", msg.get_signal_by_name(name))
            if type(value) is not str:
                lo, hi, _ = ranges[name]
                if not lo <= value <= hi:       # also False for NaN
                    raise CodecError(self._range_message(msg, name, value, lo, hi))
            values[name] = value
        seq = self._counters[message_name] if counter is None else int(counter)
        if not 0 <= seq < COUNTER_MODULO:
            raise CodecError(f"{message_name}: counter {seq} outside [0, {COUNTER_MODULO - 1}]")
        values[spec.counter_signal] = seq
        values[spec.crc_signal] = 0
        try:
            # ranges are checked above against the same DBC min/max as cantools' strict
            # mode, with clearer messages; strict=True would double the cost of a pack
            data = bytearray(msg.encode(values, scaling=True, padding=False, strict=False))
        except (cantools.database.EncodeError, ValueError, KeyError) as exc:
            raise CodecError(f"{message_name}: {exc}") from exc
        data[spec.crc_byte] = e2e_crc(msg.frame_id, data, spec.crc_byte)
        if counter is None:
            self._counters[message_name] = (seq + 1) % COUNTER_MODULO
        return Frame(message_name, msg.frame_id, bytes(data))

    @staticmethod
    def _range_message(msg, name: str, value: float, lo: float, hi: float) -> str:
        where = f"{msg.name}.{name}"
        if not math.isfinite(value):
            return f"{where} = {value!r}: must be finite"
        unit = msg.get_signal_by_name(name).unit
        unit = f" {unit}" if unit else ""
        return f"{where} = {value:g}{unit} is outside its DBC range [{lo:g}, {hi:g}]{unit}"


# ---------------------------------------------------------------------- receiving

@dataclass
class _State:
    spec: _Spec
    values: dict | None = None
    timestamp_s: float | None = None
    last_counter: int | None = None
    accepted: int = 0
    rejects: dict = field(default_factory=lambda: {r: 0 for r in REJECT_REASONS if r != "unknown_id"})


class MessageMonitor(can.Listener):
    """Checks the frames one node receives and keeps the last valid values.

    ``receiver=None`` monitors every message of the DBC (log checking).  Use it
    directly as a python-can Listener (``can.Notifier(bus, [monitor])``) or call
    :meth:`update` with the bus timestamp.  Timestamps are bus seconds; with a
    real-time factor k every sender runs k times faster, so cycle times and the
    timeout shrink by k.  ``cycle_times_s`` overrides DBC cycle times (in
    simulated seconds), e.g. when a scenario sets another controller sample time.
    Thread-safe: the Notifier thread updates while the control loop reads.
    """

    def __init__(self, receiver: str | None, db=None, *, realtime_factor: float = 1.0,
                 cycle_times_s: Mapping[str, float] | None = None,
                 timeout_cycles: float = TIMEOUT_CYCLES):
        self._db, specs = _specs_for(db)
        if not (math.isfinite(realtime_factor) and realtime_factor > 0):
            raise CodecError(f"realtime_factor = {realtime_factor!r}: must be finite and > 0")
        if not (math.isfinite(timeout_cycles) and timeout_cycles > 0):
            raise CodecError(f"timeout_cycles = {timeout_cycles!r}: must be finite and > 0")
        self.receiver = receiver
        self.realtime_factor = float(realtime_factor)
        self.timeout_cycles = float(timeout_cycles)
        mine = {n: s for n, s in specs.items()
                if receiver is None or receiver in s.message.receivers}
        if not mine:
            raise CodecError(f"node {receiver!r} receives no message in the DBC")
        self._cycle_s = {n: s.cycle_time_s for n, s in mine.items()}
        for name, value in (cycle_times_s or {}).items():
            if name not in mine:
                raise CodecError(f"cycle_times_s: {name!r} is not a message {receiver} "
                                 f"receives; allowed {sorted(mine)}")
            if not (math.isfinite(value) and value > 0):
                raise CodecError(f"cycle_times_s[{name!r}] = {value!r}: must be finite and > 0 s")
            self._cycle_s[name] = float(value)
        self._states = {n: _State(s) for n, s in mine.items()}
        self._by_id = {s.message.frame_id: self._states[n] for n, s in mine.items()}
        self._lock = threading.Lock()
        self.unknown_id_count = 0
        self.ignored_frames = 0            # error and remote frames
        self.last_reject: tuple[str | None, str] | None = None   # (message or None, reason)

    # -- python-can Listener
    def on_message_received(self, msg: can.Message) -> None:
        self.update_from_message(msg)

    def update_from_message(self, msg: can.Message) -> dict | None:
        if msg.is_error_frame or msg.is_remote_frame:
            with self._lock:
                self.ignored_frames += 1
            return None
        return self.update(msg.arbitration_id, msg.data, msg.timestamp,
                           is_extended_id=msg.is_extended_id)

    def update(self, arbitration_id: int, data: bytes | bytearray, timestamp_s: float, *,
               is_extended_id: bool = False) -> dict | None:
        """Check one frame; return its decoded signals if accepted, else None."""
        with self._lock:
            state = None if is_extended_id else self._by_id.get(arbitration_id)
            if state is None:
                self.unknown_id_count += 1
                self.last_reject = (None, "unknown_id")
                return None
            reason, values = self._check(state, bytes(data))
            if reason is not None:
                state.rejects[reason] += 1
                self.last_reject = (state.spec.message.name, reason)
                return None
            state.values = values
            state.timestamp_s = float(timestamp_s)
            state.accepted += 1
            return dict(values)

    @staticmethod
    def _check(state: _State, data: bytes) -> tuple[str | None, dict | None]:
        spec = state.spec
        msg = spec.message
        if len(data) != msg.length:
            return "dlc", None
        if data[spec.crc_byte] != e2e_crc(msg.frame_id, data, spec.crc_byte):
            return "crc", None
        try:
            values = msg.decode(data, decode_choices=False, scaling=True)
        except Exception:                     # cannot happen for a full-length frame; be safe
            return "range", None
        counter = values[spec.counter_signal]
        previous, state.last_counter = state.last_counter, counter   # resync on every authentic frame
        if previous is not None and counter != (previous + 1) % COUNTER_MODULO:
            return "counter", None
        for name, (lo, hi, tol) in spec.ranges.items():
            if not lo - tol <= values[name] <= hi + tol:
                return "range", None
        return None, values

    # -- queries
    def _state(self, name: str) -> _State:
        try:
            return self._states[name]
        except KeyError:
            raise CodecError(f"{name!r} is not monitored by {self.receiver}; "
                             f"monitored: {sorted(self._states)}") from None

    def cycle_time_s(self, name: str) -> float:
        """Cycle time in simulated seconds (DBC or override)."""
        self._state(name)
        return self._cycle_s[name]

    def timeout_s(self, name: str) -> float:
        """Age (bus seconds) at which a message is timed out."""
        return self.timeout_cycles * self.cycle_time_s(name) / self.realtime_factor

    def is_valid(self, name: str, now_s: float) -> bool:
        """True when a valid frame arrived less than the timeout before ``now_s``."""
        with self._lock:
            ts = self._state(name).timestamp_s
        if ts is None:
            return False
        eps = _TIME_EPS_S + _TIME_EPS_ULPS * math.ulp(max(abs(now_s), abs(ts)))
        return (now_s - ts) < self.timeout_s(name) - eps

    def age_s(self, name: str, now_s: float) -> float:
        with self._lock:
            ts = self._state(name).timestamp_s
        return math.inf if ts is None else now_s - ts

    def latest(self, name: str) -> dict | None:
        """Signals of the last accepted frame (whatever its age), or None."""
        with self._lock:
            values = self._state(name).values
        return None if values is None else dict(values)

    def last_valid_timestamp(self, name: str) -> float | None:
        with self._lock:
            return self._state(name).timestamp_s

    def accepted(self, name: str) -> int:
        with self._lock:
            return self._state(name).accepted

    def rejects(self, name: str) -> dict[str, int]:
        """Rejected frames of one message by reason (dlc, crc, counter, range)."""
        with self._lock:
            return dict(self._state(name).rejects)

    def reject_total(self, name: str | None = None) -> int:
        """Rejected frames of one message, or of all monitored messages (unknown IDs
        are foreign traffic and not included; see ``unknown_id_count``)."""
        with self._lock:
            states = [self._state(name)] if name else list(self._states.values())
            return sum(sum(s.rejects.values()) for s in states)

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._states)


# ---------------------------------------------------------------- candump logs

@dataclass
class MessageLogStats:
    name: str
    frames: int
    accepted: int
    rejects: dict[str, int]
    expected_cycle_s: float                 # bus seconds (DBC cycle / real-time factor)
    cycle_median_s: float | None            # None with fewer than two frames
    cycle_min_s: float | None
    cycle_max_s: float | None


@dataclass
class LogReport:
    path: str
    frames: int
    unknown_ids: dict[int, int]
    ignored_frames: int
    messages: dict[str, MessageLogStats]
    cycle_tolerance: float

    def problems(self) -> list[str]:
        out = []
        for ident, n in sorted(self.unknown_ids.items()):
            out.append(f"ID 0x{ident:03X}: {n} frame(s) not in the DBC")
        for m in self.messages.values():
            bad = {r: n for r, n in m.rejects.items() if n}
            if bad:
                out.append(f"{m.name}: rejected frames {bad}")
            if m.cycle_median_s is not None:
                rel = m.cycle_median_s / m.expected_cycle_s - 1.0
                if abs(rel) > self.cycle_tolerance:
                    out.append(f"{m.name}: median cycle {m.cycle_median_s * 1e3:.3f} ms vs "
                               f"{m.expected_cycle_s * 1e3:.3f} ms expected ({rel:+.1%})")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems()

    def summary(self) -> str:
        lines = [f"{self.path}: {self.frames} frames",
                 f"{'message':<20} {'frames':>7} {'ok':>7} {'rejected':>9} "
                 f"{'cycle DBC ms':>12} {'median ms':>10} {'max ms':>9}"]
        for m in self.messages.values():
            med = "-" if m.cycle_median_s is None else f"{m.cycle_median_s * 1e3:.2f}"
            mx = "-" if m.cycle_max_s is None else f"{m.cycle_max_s * 1e3:.2f}"
            lines.append(f"{m.name:<20} {m.frames:>7} {m.accepted:>7} "
                         f"{sum(m.rejects.values()):>9} {m.expected_cycle_s * 1e3:>12.2f} "
                         f"{med:>10} {mx:>9}")
        lines += self.problems() or ["all frames valid, cycle times as the DBC says"]
        return "\n".join(lines)


def check_log(path: str | Path, db=None, *, realtime_factor: float = 1.0,
              cycle_tolerance: float = 0.1,
              cycle_times_s: Mapping[str, float] | None = None) -> LogReport:
    """Decode a bus log (``candump -L`` .log, or any format ``can.LogReader`` reads)
    with the DBC, checking every frame's DLC, CRC, counter and ranges, and the
    median cycle time of each message within ``cycle_tolerance`` (relative)."""
    monitor = MessageMonitor(None, db, realtime_factor=realtime_factor,
                             cycle_times_s=cycle_times_s)
    ids = {monitor._states[n].spec.message.frame_id: n for n in monitor.message_names}
    stamps: dict[str, list[float]] = {n: [] for n in monitor.message_names}
    unknown: dict[int, int] = {}
    frames = 0
    for msg in can.LogReader(str(path)):
        frames += 1
        monitor.update_from_message(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            continue
        name = None if msg.is_extended_id else ids.get(msg.arbitration_id)
        if name is None:
            unknown[msg.arbitration_id] = unknown.get(msg.arbitration_id, 0) + 1
        else:
            stamps[name].append(msg.timestamp)
    stats = {}
    for name in monitor.message_names:
        ts = stamps[name]
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        stats[name] = MessageLogStats(
            name=name, frames=len(ts), accepted=monitor.accepted(name),
            rejects=monitor.rejects(name),
            expected_cycle_s=monitor.cycle_time_s(name) / realtime_factor,
            cycle_median_s=statistics.median(gaps) if gaps else None,
            cycle_min_s=min(gaps) if gaps else None, cycle_max_s=max(gaps) if gaps else None)
    return LogReport(path=str(path), frames=frames, unknown_ids=unknown,
                     ignored_frames=monitor.ignored_frames, messages=stats,
                     cycle_tolerance=cycle_tolerance)
