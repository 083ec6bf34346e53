"""What both rig processes share besides the frames: stop signals, real-time priority,
CSV records and percentiles.  It sits beside the contract (plant_sim and ecu_ctrl may
not import each other), and holds no physics and no control.
"""
from __future__ import annotations

import argparse
import contextlib
import gc
import math
import os
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

from btms_schema import ConfigError, RigError
from btms_schema.args import EXIT_USAGE, ArgumentParser  # noqa: F401  (re-exported: the nodes' parsers)
from btms_schema.table import CsvRows  # noqa: F401  (re-exported: the nodes' records)

from .bus import recv_queued, rx_stats


def rt_priority_arg(text: str) -> int:
    """``--rt-priority N``: SCHED_FIFO priority 1..99 (0 = normal scheduling)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:20]!r} is not an integer (allowed: 1..99)") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} is out of range (allowed: 1..99)")
    return value


def add_rt_priority(ap: argparse.ArgumentParser, who: str = "the loop") -> None:
    ap.add_argument("--rt-priority", type=rt_priority_arg, default=0, metavar="N",
                    help=f"run {who} under SCHED_FIFO priority N (1..99; needs root or CAP_SYS_NICE) and, "
                         f"where it may (root), hold the CPUs' wake-up latency at 0 (/dev/cpu_dma_latency)")


class PollingReader:
    """A bus reader that wakes every ``interval_s`` and reads, with their receive time stamps,
    the frames that queued on the bus meanwhile -- the bus recorder's way.  A reader blocked on
    the socket (a Notifier) is woken by every frame, i.e. inside the plant's and the ECU's sends,
    and competes with them for a CPU exactly while they are busy (benchmarks/bench_netns.py
    --stages); a recorder must see every frame, not at once.  ``check()`` raises RigError once
    the thread died, ``stop()`` reads what is left and joins it."""

    def __init__(self, bus, listeners, interval_s: float = 0.01):
        self.bus, self.listeners, self.interval_s = bus, list(listeners), float(interval_s)
        self.exception: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="btms-bus-reader", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while frames := recv_queued(self.bus, 1024):
            for msg in frames:
                for listener in self.listeners:
                    listener.on_message_received(msg)

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.interval_s):
                self._drain()
            self._drain()
        except Exception as exc:  # noqa: BLE001 - handed to check(), which raises it as RigError
            self.exception = exc

    def check(self) -> None:
        if self.exception is not None:
            raise RigError(f"the bus reader stopped: {type(self.exception).__name__}: {self.exception}") \
                from self.exception
        if not self._stop.is_set() and not self._thread.is_alive():
            raise RigError("the bus reader stopped without an exception")

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout)


# ------------------------------------------------------------------ the node shell
# One home for what both node commands (btms plant, btms ecu) take and open, as python-can's
# can/cli.py does with add_bus_arguments / create_bus_from_namespace.

def add_node_arguments(ap: argparse.ArgumentParser, *, outputs: str, secoc: str) -> None:
    """The options every node command has: the scenario, --out (``outputs`` says what goes
    there), --rt-priority, --cpu, --secoc-key (``secoc`` says what the node does with it),
    --channel, --bus-log (formats from dbc.buslog.FORMATS)."""
    from .buslog import formats_help

    ap.add_argument("scenario", help="scenario YAML file")
    ap.add_argument("--out", required=True, help=f"folder for {outputs}")
    add_rt_priority(ap)
    add_cpu(ap)
    ap.add_argument("--secoc-key", metavar="FILE", help=f"{secoc} (dbc.secoc) with this key file (mode 0600; "
                                                        f"overrides rig.secoc_key)")
    ap.add_argument("--channel", help="bus channel instead of the scenario's rig.channel (the fault gateway's "
                                      "other side, e.g. vcan1)")
    ap.add_argument("--bus-log", metavar="PATH",
                    help=f"log the frames this node sends and receives to PATH, format by suffix: "
                         f"{formats_help()}; it receives only the IDs the DBC addresses to it (kernel filters on "
                         f"SocketCAN), so that is all its log holds of the others' frames")
    ap.add_argument("--hold", metavar="FILE",
                    help="a spare for a restart fault: do everything up to the bus, touch FILE, then wait for a "
                         "line on stdin before opening the bus (the launcher's new node joins the bus at the "
                         "fault's end_s, not an interpreter start-up later); end of stdin: exit 0")


def open_node(args: argparse.Namespace, node: str, prepare=None):
    """What a node command does before its loop, in the order that stops a user's error before
    anything runs: the --bus-log suffix, --cpu, the scenario (with --channel), the node's own
    sections (``prepare(scn)``, its result returned), the SecOC key (dbc.secoc.node_key), then
    the bus (only the node's IDs: kernel filters on SocketCAN) and its log; with ``--hold`` the
    bus waits for the launcher's line on stdin.  Returns ``(scn, prepared, key, bus)``; raises
    the BtmsError a user's input gives."""
    from dataclasses import replace

    from btms_schema.scenario import load_scenario_file

    from .bus import open_bus
    from .buslog import check_bus_log_path, log_bus
    from .secoc import node_key

    log = args.bus_log and check_bus_log_path(args.bus_log, "--bus-log")   # bad suffix: exit 2 first
    pin_to_cpu(args.cpu)
    scn = load_scenario_file(args.scenario)
    if args.channel:
        scn = replace(scn, rig=replace(scn.rig, channel=args.channel))
    prepared = prepare(scn) if prepare is not None else None
    key = node_key(args.secoc_key or scn.rig.secoc_key, scn)
    if args.hold:
        Path(args.hold).touch()
        if not sys.stdin.readline():          # the run ended without this spare
            raise SystemExit(0)
    bus = log_bus(open_bus(scn.rig, node=node), log, scn.rig.channel)
    return scn, prepared, key, bus


def allowed_cpus() -> list[int]:
    """The CPUs this process may run on (its affinity mask), in order."""
    return sorted(os.sched_getaffinity(0))


def cpu_arg(text: str) -> int:
    """``--cpu N``: a CPU number this process may run on."""
    allowed = allowed_cpus()
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:20]!r} is not an integer (allowed: {allowed})") from None
    if value not in allowed:
        raise argparse.ArgumentTypeError(f"CPU {value} is not one this process may use (allowed: {allowed})")
    return value


def add_cpu(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--cpu", type=cpu_arg, metavar="N",
                    help="pin the node to CPU N (sched_setaffinity; btms hil --pin-cpus gives the plant and the "
                         "ECU one each)")


def pin_to_cpu(cpu: int | None) -> None:
    """Run this process on ``cpu`` only (None: wherever the kernel puts it)."""
    if cpu is None:
        return
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        raise ConfigError(f"--cpu {cpu}: {exc} (allowed: {allowed_cpus()})") from None


def node_cpus(required: bool = True) -> tuple[int, int] | None:
    """(plant, ECU) CPUs of ``--pin-cpus``: the last two this process may use (fewer than two:
    ConfigError if ``required``, else None)."""
    allowed = allowed_cpus()
    if len(allowed) < 2:
        if not required:
            return None
        raise ConfigError(f"--pin-cpus: needs two CPUs, this process may use {allowed} (allowed: without "
                          f"--pin-cpus)")
    return allowed[-1], allowed[-2]


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM end the loop cleanly (logs flushed, exit 0)."""
    def handler(signum, _frame):
        stop.set()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def set_realtime_priority(priority: int) -> None:
    """Run the calling thread (and the threads it starts) under SCHED_FIFO ``priority``
    (1..99), so that other processes on a loaded host cannot preempt the loop.  Needs root or
    CAP_SYS_NICE; a request that cannot be met is an error, not a silent downgrade."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as exc:
        raise ConfigError(f"--rt-priority {priority}: cannot switch to SCHED_FIFO ({exc}); allowed 1..99 and "
                          f"needs root or CAP_SYS_NICE (or run without --rt-priority)") from None


@contextlib.contextmanager
def cpu_latency_held(limit_us: int = 0):
    """Hold the kernel's CPU wake-up latency limit (PM QoS, ``/dev/cpu_dma_latency``) at
    ``limit_us`` while the loop runs, as cyclictest does: the idle CPUs then poll instead of
    entering a halt/sleep state that a timer must wake them from (on this Firecracker VM the
    ``haltpoll`` idle state hands the vCPU back to the hypervisor).  The limit lasts as long as
    the file stays open.  Yields a dict saying whether it held (``held``, ``limit_us``) or why not
    (no such device, not root): a run without it is still a run, its summary says which."""
    report: dict = {"limit_us": int(limit_us)}
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        report.update(held=False, why=f"/dev/cpu_dma_latency: {exc.strerror}")
        yield report
        return
    try:
        os.write(fd, struct.pack("i", int(limit_us)))
        report["held"] = True
        yield report
    finally:
        os.close(fd)


_gc_lock = threading.Lock()
_gc_users = 0


@contextlib.contextmanager
def gc_paused():
    """No garbage collection inside a node's real-time loop: collect once before it, freeze
    what survived (``gc.freeze``: the start-up's objects are never scanned again) and disable
    the collector until the loop ends; then collect, so the next run starts clean.  A
    generation-2 pass over the imports costs more than a 1 ms step.  Nested use (the plant and
    the ECU as threads of one process) keeps it off until the last one leaves.  Yields a dict
    that is filled on exit with what piled up meanwhile (``collected``: objects in cycles the
    pause let live; the loops allocate few, tests/test_node_buslog.py reads it)."""
    global _gc_users
    report: dict = {}
    with _gc_lock:
        _gc_users += 1
        if _gc_users == 1:
            gc.collect()
            gc.freeze()
            gc.disable()
    try:
        yield report
    finally:
        with _gc_lock:
            _gc_users -= 1
            if _gc_users == 0:
                report["pending"] = sum(gc.get_count())
                gc.unfreeze()
                gc.enable()
                report["collected"] = gc.collect()


def run_loop(node, loop, csv_path: Path | None, columns) -> None:
    """A node's real-time loop between its set-up and its records, the same for the plant and
    the ECU: SCHED_FIFO and the CPUs' wake-up latency held at 0 (:func:`cpu_latency_held`) if
    ``node.rt_priority``, its CSV rows (``loop(writer)``; no file without
    ``csv_path``), no garbage collection inside (:func:`gc_paused`); afterwards, also after an
    error or a stop, the CSV closed, ``node._finish()`` (its summary) and its event log closed."""
    if node.rt_priority:
        set_realtime_priority(node.rt_priority)
    writer = CsvRows(csv_path, columns) if csv_path is not None else None
    report: dict = {}
    try:
        with contextlib.ExitStack() as held:
            if node.rt_priority:        # a real-time run: no CPU may doze off under the loop
                node.stats.cpu_latency = held.enter_context(cpu_latency_held(0))
            report = held.enter_context(gc_paused())
            loop(writer)
    finally:
        node.stats.gc = report
        if writer:
            writer.close()
        node._finish()
        node.events.close()


def write_summary(node, name: str, **receive_extra) -> None:
    """The end of a node's summary: its receive path (:func:`receive_report`, plus
    ``receive_extra``), its CPUs, then ``<name>_summary.json`` (and ``<name>_stages.csv`` with a
    stage trace) in ``node.out_dir`` when it has one."""
    st = node.stats
    st.receive = dict(receive_report(node.monitor, node.bus), **receive_extra)
    st.cpus = allowed_cpus()
    if node.out_dir:
        node.out_dir.mkdir(parents=True, exist_ok=True)
        write_json(node.out_dir / f"{name}_summary.json", st.__dict__)
        if node.trace is not None:
            node.trace.write(node.out_dir / f"{name}_stages.csv")


class EventLog:
    """A node's transitions, one line each, as they happen: E2E events of its receive path
    (``MessageMonitor.drain_events``), degraded-mode entry/exit, timeouts, mismatches.  Every
    line carries the bus time and the plant time; it goes in full to ``<node>_events.csv`` (written
    per line like CsvRows, so a kill keeps it).  The console gets the first ``ECHO_LINES`` of them
    and, at :meth:`close`, one summary line per node: count per event, first and last time
    (a bus hiccup at 10x is hundreds of events; the file has them all).  ``counts`` by event name."""

    COLUMNS = ("bus_time_s", "plant_time_s", "source", "event", "detail")
    ECHO_LINES = 3

    def __init__(self, node: str, path: Path | None = None, *, echo: bool = True, keep: int = 10000):
        self.node, self.echo, self.keep, self.path = node, echo, keep, path
        self.rows: list[dict] = []
        self.counts: dict[str, int] = {}
        self.span: dict[str, list[float]] = {}      # event -> [first, last] plant time (known times only)
        self._echoed = 0
        self._csv = CsvRows(path, self.COLUMNS) if path else None

    def log(self, bus_time_s: float, plant_time_s: float, source: str, event: str, detail: str = "") -> None:
        row = dict(bus_time_s=float(bus_time_s), plant_time_s=float(plant_time_s), source=source, event=event,
                   detail=detail)
        self.counts[event] = self.counts.get(event, 0) + 1
        # before the plant's first step there is no plant time (the ECU's NaN, a negative one extrapolated
        # back from the start): the line says so, never "nan" or "t=-5.4s"
        known = math.isfinite(plant_time_s) and plant_time_s >= 0.0
        when = f"t={plant_time_s:.3f}s" if known else "before the plant's first step"
        if known:
            first_last = self.span.setdefault(event, [plant_time_s, plant_time_s])
            first_last[0], first_last[1] = min(first_last[0], plant_time_s), max(first_last[1], plant_time_s)
        if len(self.rows) < self.keep:
            self.rows.append(row)
        if self._csv:
            self._csv.write(dict(row, bus_time_s=f"{bus_time_s:.6f}"))
        if self.echo and self._echoed < self.ECHO_LINES:
            self._echoed += 1
            print(f"{self.node} {when} {source} {event}" + (f": {detail}" if detail else ""),
                  file=sys.stderr, flush=True)

    def summary(self) -> str:
        """One line: every event's count with its first and last time, and where the full list is."""
        total = sum(self.counts.values())
        parts = [f"{ev} {n}" + (f" ({self.span[ev][0]:.1f}..{self.span[ev][1]:.1f} s)" if ev in self.span else "")
                 for ev, n in sorted(self.counts.items())]
        where = f"; all in {self.path.name}" if self.path else ""
        return f"{self.node}: {total} receive/E2E events: " + ", ".join(parts) + where

    def drain(self, monitor, plant_time_of) -> None:
        """Log the monitor's events; ``plant_time_of(bus_time_s)`` converts their stamps."""
        for ev in monitor.drain_events():
            self.log(ev.timestamp_s, plant_time_of(ev.timestamp_s), ev.message, ev.event, ev.detail)

    def close(self) -> None:
        if self._csv:
            self._csv.close()
            self._csv = None
        if self.echo and sum(self.counts.values()) > self._echoed:     # once: what the console did not show
            self._echoed = sum(self.counts.values())
            print(self.summary(), file=sys.stderr, flush=True)


#: environment switch of :class:`StageTrace` (benchmarks/bench_netns.py --stages sets it)
STAGE_TRACE_ENV = "BTMS_STAGE_TRACE"


class StageTrace:
    """Time stamps of the stages of a node's hot path, one row per sample (ECU) or step (plant),
    for the benchmarks: off unless ``BTMS_STAGE_TRACE=1`` (:func:`stage_trace` then returns one,
    else None, so the nodes pay one ``is None`` test per frame).  Rows are kept in memory and
    written at the end as ``<node>_stages.csv`` (wall seconds on the bus-timestamp clock, or
    durations, as the node's ``columns`` say)."""

    def __init__(self, columns):
        self.columns = tuple(columns)
        self.rows: list[tuple] = []

    def add(self, *values) -> None:
        self.rows.append(values)

    def write(self, path: Path) -> None:
        with path.open("w") as fh:
            fh.write(",".join(self.columns) + "\n")
            for r in self.rows:
                fh.write(",".join(repr(v) for v in r) + "\n")


def stage_trace(columns) -> StageTrace | None:
    """A :class:`StageTrace` when ``BTMS_STAGE_TRACE=1``, else None (the default)."""
    return StageTrace(columns) if os.environ.get(STAGE_TRACE_ENV) == "1" else None


def pct_ms(values, q: float) -> float:
    """q-th percentile of finite ``values`` (s) in ms; NaN when there are none."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q) * 1e3) if a.size else math.nan


def json_safe(obj):
    """Strict JSON values: NaN and infinities become null (bare NaN is not JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    return obj


def write_json(path: Path, obj) -> None:
    import json

    path.write_text(json.dumps(json_safe(obj), indent=1, allow_nan=False, default=str) + "\n")


def receive_report(monitor, bus=None) -> dict:
    """What a node's receive path saw, for its summary JSON and the test verdicts: every E2E
    counter per message (``MessageMonitor.counts``), their sums (with unknown IDs and ignored
    error/remote frames) and the bus's kernel receive path (``dbc.bus.rx_stats``:
    kernel filter on, buffer granted, frames dropped on a full queue; None off socketcan).
    Frames the kernel dropped also appear as counter gaps (``lost``): the two overlap.
    The monitor's events are left for the node to drain and log as they come."""
    return {"messages": {name: monitor.counts(name) for name in monitor.message_names},
            "totals": monitor.counts(),
            "rx": None if bus is None else rx_stats(bus).as_dict()}


def _bench_rows(n: int = 20000) -> dict:
    """Wall cost of one CsvRows row: written per row (the default) vs buffered (flush_s = 1)."""
    import tempfile

    row = {c: 1.2345 for c in "abcdefghijklmnopqr"}
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, flush_s in (("per_row_us", 0.0), ("buffered_us", 1.0)):
            w = CsvRows(Path(tmp) / f"{label}.csv", row.keys(), flush_s=flush_s)
            t0 = time.perf_counter()
            for _ in range(n):
                w.write(row)
            w.close()
            out[label] = (time.perf_counter() - t0) / n * 1e6
    out["load_1min"] = os.getloadavg()[0]
    return out


if __name__ == "__main__":
    if sys.argv[1:] == ["--bench-rows"]:
        import json

        print(json.dumps(_bench_rows()))
