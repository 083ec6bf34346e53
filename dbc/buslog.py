"""Bus logs in the formats automotive tools read, chosen by the file's suffix.

    .log   candump -L (can-utils; the default)     .asc  Vector ASCII
    .blf   Vector binary logging format            .trc  PEAK trace
    .mf4   ASAM MDF 4 bus logging (needs asammdf: pip install 'btms-hil[mdf]')
    .db    SQLite (python-can's SqliteWriter: table messages, readable with any SQLite client)

:func:`open_bus_logger` returns a python-can listener (a ``can.Logger`` writer) for a
``can.Notifier``; every frame is written with the scenario's channel name
(``channel``, e.g. ``vcan0``) whatever the bus it came from is called, so a run on
a private in-process ``virtual`` channel logs the same channel as one on SocketCAN
(ASC, BLF, TRC and MF4 store the channel as a number - python-can takes the name's
trailing digits, so ``vcan0`` is channel 0 and a name ending in ``...6900`` overflows
MF4's uint8).  :func:`export_mdf` decodes a log with the DBC into MF4 signals with
their units (asammdf's bus-logging extraction).

It lives in ``dbc/`` (the CAN contract layer) because the plant and the ECU node
write bus logs too (``--bus-log``) and may import only ``dbc``; asammdf is imported
only for ``.mf4`` and :func:`export_mdf`.
"""
from __future__ import annotations

import copy
import re
import tempfile
from pathlib import Path

import can

from btms_schema import ConfigError
from btms_schema.lazy_mdf import enable_mf4

from .database import DEFAULT_DBC_PATH

#: suffix -> format, the formats :func:`open_bus_logger` writes (python-can's writers)
FORMATS = {".log": "candump -L (can-utils)", ".asc": "Vector ASC", ".blf": "Vector BLF",
           ".trc": "PEAK TRC", ".mf4": "ASAM MDF 4 (asammdf)", ".db": "SQLite (python-can)"}
DEFAULT_SUFFIX = ".log"


def formats_help() -> str:
    """The log formats for a help text, from :data:`FORMATS`: '.log (candump -L (can-utils)), ...'."""
    return ", ".join(f"{suffix} ({name})" for suffix, name in FORMATS.items())


def bus_log_problem(path: str | Path) -> str | None:
    """What is wrong with a log file name (unknown suffix, .mf4 without asammdf), or None."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        return f"{str(path)!r} has no known log suffix (allowed: {', '.join(FORMATS)})"
    if suffix == ".mf4" and not _has_asammdf():
        return (f"{str(path)!r}: .mf4 needs asammdf (pip install 'btms-hil[mdf]'; allowed without it: "
                f"{', '.join(s for s in FORMATS if s != '.mf4')})")
    return None


def check_bus_log_path(path: str | Path, where: str = "bus_log") -> Path:
    """The log path, or a ConfigError ``WHERE: problem (allowed: ...)`` before anything runs."""
    path = Path(path)
    problem = bus_log_problem(path)
    if problem:
        raise ConfigError(f"{where}: {problem}")
    if not path.parent.is_dir():
        raise ConfigError(f"{where}: folder {path.parent} does not exist")
    return path


#: a frame line of each text format (candump -L; Vector ASC, classic and FD; PEAK TRC)
_FRAME_LINE = {
    ".log": re.compile(rb"^\(\d+(?:\.\d*)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}##?[0-9A-Fa-fR]*(?:\s+[A-Z])?\s*$"),
    ".asc": re.compile(rb"^\s*\d+\.\d+\s+(?:\d+\s+[0-9A-Fa-f]+x?\s+(?:Rx|Tx)|CANFD\s)", re.IGNORECASE),
    ".trc": re.compile(rb"^\s*\d+\)?\s+\d+\.\d+\s"),
}
_MAGIC = {".blf": b"LOGG", ".mf4": b"MDF     "}
#: candump lines are checked one by one (cheap next to python-can's decoding); a log larger than this
#: is checked at its head and its tail only
_SCAN_BYTES = 256 << 20


def check_bus_log_file(path: str | Path, where: str | None = None) -> int | None:
    """A bus log checked before anything decodes it: its suffix, that it is the format the suffix
    names (a PNG named .blf, a CSV named .log, candump text named .asc are refused), not empty,
    not truncated (a cut last line, a BLF shorter than its header says, an ASC without its end).
    Returns the frame count where the file states or shows it (BLF objects, text frame lines).
    Every problem is one ConfigError ``WHERE: problem (allowed: ...)``."""
    path = Path(path)
    where = where or str(path)
    problem = bus_log_problem(path)
    if problem:
        raise ConfigError(f"{where}: {problem}")
    if not path.is_file():
        raise ConfigError(f"{where}: no such bus log")
    suffix = path.suffix.lower()
    fmt = FORMATS[suffix]
    size = path.stat().st_size
    if size == 0:
        raise ConfigError(f"{where}: empty file, no CAN frames (allowed: a {fmt} log with frames)")
    with path.open("rb") as fh:
        head = fh.read(1 << 16)
        if suffix in _MAGIC:
            if not head.startswith(_MAGIC[suffix]):
                raise ConfigError(f"{where}: not a {fmt} file (starts with {head[:8]!r}; allowed: a {fmt} "
                                  f"log, its suffix names the format: {', '.join(FORMATS)})")
            if suffix == ".blf":
                return _check_blf(head, size, where)
            return None
        if b"\0" in head:
            raise ConfigError(f"{where}: binary data, not {fmt} text (allowed: a {fmt} log, its suffix "
                              f"names the format: {', '.join(FORMATS)})")
        if size <= _SCAN_BYTES:
            fh.seek(0)
            lines = fh.read().splitlines(keepends=True)
        else:
            fh.seek(size - (1 << 16))
            lines = head.splitlines(keepends=True)[:-1] + fh.read().splitlines(keepends=True)[1:]
    pattern = _FRAME_LINE[suffix]
    frames = [i for i, line in enumerate(lines) if pattern.match(line)]
    if suffix == ".log":
        bad = next((i for i, line in enumerate(lines) if line.strip() and not pattern.match(line)), None)
        if bad is not None and not (bad == len(lines) - 1 and not lines[bad].endswith(b"\n")):
            raise ConfigError(f"{where}: line {bad + 1}: not a candump -L frame "
                              f"({lines[bad][:40].decode(errors='replace').strip()!r}; allowed: '(TIME) CHANNEL "
                              f"ID#DATA' lines, its suffix names the format: {', '.join(FORMATS)})")
    if not frames:
        sample = next((line for line in lines if line.strip()), b"")[:40].decode(errors="replace").strip()
        raise ConfigError(f"{where}: no {fmt} frame lines (first line {sample!r}; allowed: a {fmt} log "
                          f"with frames, its suffix names the format: {', '.join(FORMATS)})")
    if not lines[-1].endswith(b"\n"):
        raise ConfigError(f"{where}: truncated: the last line is cut off after {len(frames)} frame lines "
                          f"(allowed: a complete log; keep the complete lines, e.g. head -n -1)")
    if suffix == ".asc" and not any(line.strip().lower().startswith(b"end triggerblock") for line in lines[-4:]):
        raise ConfigError(f"{where}: truncated: no 'End TriggerBlock' after {len(frames)} frame lines "
                          f"(allowed: a complete Vector ASC log)")
    return len(frames) if size <= _SCAN_BYTES else None


def _check_blf(head: bytes, size: int, where: str) -> int:
    """A BLF's file header against the file: python-can writes the size and the object count when
    it closes the log, so a cut file is shorter than its header says, and a writer that never
    closed leaves its placeholder (size = header only, 0 objects)."""
    from can.io.blf import FILE_HEADER_SIZE, FILE_HEADER_STRUCT

    if len(head) < FILE_HEADER_STRUCT.size:
        raise ConfigError(f"{where}: truncated: {len(head)} bytes, shorter than a BLF file header")
    fields = FILE_HEADER_STRUCT.unpack(head[:FILE_HEADER_STRUCT.size])
    stated, objects = int(fields[10]), int(fields[12])
    if stated == FILE_HEADER_SIZE and size > stated and objects == 0:
        raise ConfigError(f"{where}: not closed: its header was never completed (the writer was killed?), "
                          f"{size} bytes (allowed: a complete Vector BLF log)")
    if size < stated:
        raise ConfigError(f"{where}: truncated: {size} of the {stated} bytes its header states "
                          f"({objects} objects; allowed: a complete Vector BLF log)")
    if objects == 0:
        raise ConfigError(f"{where}: no CAN frames (a BLF of 0 objects; allowed: a log with frames)")
    return objects


def _has_asammdf() -> bool:
    return enable_mf4()           # and python-can's MF4 reader/writer loaded (btms_schema.lazy_mdf)


def _require_asammdf(where: str) -> None:
    if not _has_asammdf():
        raise ConfigError(f"{where}: needs asammdf (pip install 'btms-hil[mdf]')")


class BusLogger(can.Listener):
    """A python-can writer that stamps every frame with one channel name.

    Frames may come out of time order (a node's :class:`LoggedBus` logs a send stamped at the
    send, then a frame its socket had received before): one stamped before the log's first frame
    is written at the measurement start in Vector ASC (``early_frames`` counts them), as
    python-can's BLF writer does and its ASC writer documents.  Its ASC code instead writes such a
    frame on the absolute (epoch) time base while the others are relative to the start: read back,
    one plant.asc frame sat 1.8e9 s away from the rest."""

    def __init__(self, path: Path, channel: str | None):
        self.path = path
        self.channel = channel
        self.writer = can.Logger(str(path))
        if isinstance(self.writer, can.SqliteWriter):
            # its thread writes one batch of at most this many after stop() and drops the rest:
            # no limit, it still writes every MAX_TIME_BETWEEN_WRITES (5 s) while running
            self.writer.MAX_BUFFER_SIZE_BEFORE_WRITES = 1 << 62
        self._asc, self._start = isinstance(self.writer, can.ASCWriter), None
        self.frames = self.early_frames = 0

    def on_message_received(self, msg: can.Message) -> None:
        if self.channel is not None and msg.channel != self.channel:
            msg = copy.copy(msg)            # other listeners of the notifier share the message
            msg.channel = self.channel
        if self._asc:
            if self._start is None:
                self._start = msg.timestamp     # the ASC measurement starts at its first frame
            elif msg.timestamp < self._start:
                msg = copy.copy(msg)
                msg.timestamp = self._start
                self.early_frames += 1
        self.writer.on_message_received(msg)
        self.frames += 1

    def stop(self) -> None:
        self.writer.stop()

    def __enter__(self) -> "BusLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def open_bus_logger(path: str | Path, channel: str | None = "vcan0", *, where: str = "bus_log") -> BusLogger:
    """A listener writing ``path`` in the format of its suffix (see :data:`FORMATS`).

    ``channel``: the channel name written with every frame (the scenario's
    ``rig.channel``); None keeps each message's own."""
    return BusLogger(check_bus_log_path(path, where), channel)


class LoggedBus:
    """A node's bus that logs what the node sends and what it receives (``--bus-log`` of
    ``btms plant`` / ``btms ecu``): ``send`` writes the frame stamped with the wall clock at
    the send (python-can's ``is_rx`` False), ``recv`` writes each frame the node gets, i.e.
    only the IDs its DBC filters pass (in the kernel on SocketCAN, in python-can's ``recv``
    elsewhere), with the bus's receive time stamp.  Everything else is the wrapped bus
    (a Notifier reads it as usual); ``shutdown`` closes the log, then the bus.  The sends
    of the node's loop and the receive thread share the writer under a lock."""

    def __init__(self, bus: can.BusABC, logger: BusLogger, clock=None):
        import threading
        import time

        self.wrapped, self._log = bus, logger
        self._lock = threading.Lock()
        self._clock = clock or time.time
        self.sent = self.received = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.wrapped.send(msg, timeout)
        logged = copy.copy(msg)
        with self._lock:
            logged.timestamp, logged.is_rx = self._clock(), False
            self._log.on_message_received(logged)
            self.sent += 1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.wrapped.recv(timeout)
        if msg is not None:
            with self._lock:
                self._log.on_message_received(msg)
                self.received += 1
        return msg

    def recv_queued(self, max_frames: int) -> list[can.Message]:
        """dbc.bus.recv_queued on the wrapped bus, each frame logged as ``recv`` logs it."""
        from .bus import recv_queued

        frames = recv_queued(self.wrapped, max_frames)
        if frames:
            with self._lock:
                for msg in frames:
                    self._log.on_message_received(msg)
                self.received += len(frames)
        return frames

    def shutdown(self) -> None:
        with self._lock:
            self._log.stop()
        self.wrapped.shutdown()

    def __getattr__(self, name):
        return getattr(self.wrapped, name)


def log_bus(bus: can.BusABC, path: str | Path | None, channel: str | None = "vcan0", *,
            where: str = "--bus-log") -> can.BusABC:
    """``bus`` itself without a path, else a :class:`LoggedBus` writing ``path`` in the format of
    its suffix, stamped with ``channel``.  Check the path first (:func:`check_bus_log_path`) so a
    bad one fails before the bus is opened."""
    if not path:
        return bus
    return LoggedBus(bus, open_bus_logger(path, channel, where=where))


def find_bus_log(run: str | Path) -> Path:
    """``run`` itself if it is a log file, else the run folder's ``bus.<suffix>``."""
    run = Path(run)
    if run.is_file():
        return run
    if run.is_dir():
        logs = [run / f"bus{s}" for s in FORMATS if (run / f"bus{s}").is_file()]
        if len(logs) == 1:
            return logs[0]
        if logs:
            raise ConfigError(f"{run}: several bus logs ({', '.join(p.name for p in logs)}); name one")
        raise ConfigError(f"{run}: no bus log (allowed: {', '.join('bus' + s for s in FORMATS)})")
    raise ConfigError(f"{run}: no such run folder or log file")


def _start_mf4_at(writer, timestamp: float) -> None:
    """Start a python-can MF4Writer's measurement at the log's first frame instead of at
    the writer's creation (a log converted later would otherwise get negative times).
    python-can has no public setter; without these attributes the times stay absolute-correct."""
    from datetime import datetime, timezone

    if hasattr(writer, "_start_time") and hasattr(writer, "_mdf"):
        start = datetime.fromtimestamp(timestamp, timezone.utc)
        writer._mdf.header.start_time = start
        writer._start_time = writer.last_timestamp = start.timestamp()


def export_mdf(run: str | Path, out: str | Path, dbc: str | Path | None = None,
               channel: str = "vcan0", progress=None) -> dict:
    """Decode the run's bus log with the DBC into ``out`` (.mf4): one MF4 channel per
    signal, with the DBC's units (``asammdf.MDF.extract_bus_logging``).  A non-MF4 log
    is first copied frame by frame into a raw MF4 bus log on ``channel``.

    The log is checked first (:func:`check_bus_log_file`: format, emptiness, truncation), so a
    bad one fails before minutes of decoding.  ``progress(text)`` is told each phase (a
    300 s HIL log takes about a minute).  Returns counts: frames read, signals written."""
    _require_asammdf("export-mdf")
    from asammdf import MDF

    log = find_bus_log(run)
    out = Path(out)
    if out.suffix.lower() != ".mf4":
        raise ConfigError(f"{out}: the output file must end in .mf4")
    dbc = Path(dbc) if dbc else DEFAULT_DBC_PATH
    if not dbc.is_file():
        raise ConfigError(f"{dbc}: no such DBC file")
    stated = check_bus_log_file(log)
    say = progress or (lambda text: None)
    with tempfile.TemporaryDirectory(prefix="btms_mdf_") as tmp:
        raw = log
        frames = None
        if log.suffix.lower() != ".mf4":
            raw = Path(tmp) / "bus.mf4"
            frames = 0
            say(f"copying {log.name}{f' ({stated} frames)' if stated else ''} into a raw MF4 bus log")
            with open_bus_logger(raw, channel) as writer:
                for msg in can.LogReader(str(log)):
                    if frames == 0:
                        _start_mf4_at(writer.writer, msg.timestamp)
                    writer.on_message_received(msg)
                    frames += 1
            if not frames:
                raise ConfigError(f"{log}: no CAN frames (allowed: a log with frames)")
        say("decoding the frames with " + dbc.name)
        with MDF(str(raw)) as mdf:
            decoded = mdf.extract_bus_logging({"CAN": [(str(dbc), 0)]})   # bus channel 0: any
            n_signals = sum(1 for g in decoded.groups for c in g.channels if c.name != "time")
            if not n_signals:
                decoded.close()
                raise ConfigError(f"{log}: no frame of {dbc.name} in the log (allowed: a log of this rig's bus)")
            say(f"writing {n_signals} signals to {out.name}")
            out.parent.mkdir(parents=True, exist_ok=True)
            decoded.save(str(out), overwrite=True)
            decoded.close()
    return {"log": str(log), "out": str(out), "frames": frames, "signals": n_signals}


class DecodedLog:
    """The frames of a bus log that the DBC's receiver checks accept, decoded to physical values.

    Every frame goes through :class:`dbc.e2e.MessageMonitor` (DLC, CRC, counter, ranges), as
    a receiving node would check it, so a corrupted or spoofed frame in a log never becomes
    data.  ``realtime_factor``: the rate the log was recorded at (the receiver's timeouts and
    its window for repeated frames shrink with it, as on the rig).  ``frames`` are ``(bus
    timestamp, message name, {signal: value})`` in log order; ``read`` counts every frame of
    the file, ``rejected`` the ones the checks refused by reason.
    """

    def __init__(self, path: str | Path, db=None, *, realtime_factor: float = 1.0, where: str | None = None):
        from .e2e import MessageMonitor

        path = Path(path)
        where = where or str(path)
        check_bus_log_file(path, where)
        monitor = MessageMonitor(None, db, realtime_factor=realtime_factor)
        self.path, self.read, self.frames = path, 0, []
        self.rejected: dict[str, int] = {}
        try:
            for msg in can.LogReader(str(path)):
                self.read += 1
                res = monitor.check_message(msg)
                if res.accepted:
                    self.frames.append((float(msg.timestamp), res.message, res.values))
                elif res.reason != "repeated":
                    self.rejected[res.reason] = self.rejected.get(res.reason, 0) + 1
        except ValueError as exc:       # python-can's readers: a line or block they cannot parse
            raise ConfigError(f"{where}: not a readable {FORMATS[path.suffix.lower()]} log "
                              f"({exc})") from None
        if not self.read:
            raise ConfigError(f"{where}: no CAN frames (allowed: a log with frames)")

    def count(self, name: str) -> int:
        return sum(1 for f in self.frames if f[1] == name)
