"""The ECU process of the rig (the thesis's MicroAutoBox II, section 5.2.2).

    btms ecu SCENARIO --trip-prediction CSV --out DIR

:class:`EcuNode` receives the plant's frames (dbc.MessageMonitor; bus timestamps) on its
own loop's thread, and runs the configured controller once per controller
sample, ALIGNED TO PLANT TIME, by the sampling rule of docs/contract.md: sample k belongs to
the first accepted PLANT_STATUS with PlantTime >= k * sample_s and is taken once every other
required message has a frame received since the previous PLANT_STATUS (whatever the frame
order), or at the end of the period with the latest frames still within their timeout.  Per
step it sends ECU_FAN_COMMAND, then ECU_STATUS and ECU_DIAG, and records one CSV row.

What is measured (all wall seconds):

* turnaround_s -- the thesis's turnaround: the solver wall time of the step
  (``Command.turnaround_s``; for controllers that do not report one, the wall time
  of ``controller.step``).  Sent as ECU_STATUS.TurnaroundTime.
* round_trip_s -- CAN round trip: from the bus timestamp of the PLANT_STATUS frame
  that triggered the step (on SocketCAN the kernel's receive time of that frame on
  the ECU's socket; on the virtual bus the plant's send time) to the moment the
  ECU's ``bus.send`` of the ECU_FAN_COMMAND frame returned.  It contains bus
  delivery, the frames' receive checks, the preview window, the controller step and the
  packing.  Sent as ECU_DIAG.RoundTripTime.  (The plant records the other end: the
  plant-time delay until it first applies the command, ``actuation_delay_s``.)
* An overrun is a controller sample that was skipped (the ECU was still busy when
  the next sample's plant time came) or whose command left after the next sample
  had started (round trip > sample_s / realtime_factor).

What the ECU decides in a sample (preview, controller, fallback policy, clamping, mode) is
:class:`ecu_ctrl.application.EcuApplication`, the same object MIL steps; this module is
only the transport around it.

Safety: a plant frame with a bad CRC, a counter out of the E2E window or an out-of-range value
is rejected and counted (MeasRejectCount).  If a required message (``required_messages``:
PLANT_MEASUREMENTS, and PLANT_BATTERY for the EV) had no valid frame younger than 3 cycle times
when the sample completed, or is in a sequence conflict, the sample is DEGRADED: the ECU still
commands, conservatively (``EcuApplication.degraded``: the thermostat's v_max, EV heater off),
ControllerMode FALLBACK, MeasTimeoutActive = 1, logged on entry and exit (ecu_events.csv).
Timeouts are supervised continuously (every accepted frame and every loop pass), and
PLANT_STATUS.FanVelocityApplied is compared with the last command (``check_applied``).  While no
plant frames arrive at all, ECU_STATUS/ECU_DIAG keep going out once per sample period.  A
receive that fails stops the node with RigError.

No receive thread: the loop blocks on the bus itself and steps a sample as soon as its frame is
checked (``_receive``).  A python-can Notifier thread handing samples to the loop through a queue
cost a GIL and thread hand-off per sample and made the node's own sends compete with it for the
GIL (benchmarks/bench_netns.py --stages: queue put -> loop 228 -> 38 us, send 226 -> 54 us p50).

The ECU never imports plant_sim: the perfect preview comes from the trip-prediction
CSV the orchestration layer writes (like a navigation unit), indexed by PlantTime; the bus
preview (``controller.preview: bus``) from the TRIP_PREVIEW/TRIP_HORIZON frames, which are then
required messages, handed to the application with each sample's snapshot.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import can

from btms_schema import BtmsError, ConfigError, RigError
from btms_schema.scenario import ScenarioFile
from dbc import MessageMonitor, Packer, load_database, message_group
from dbc import node_runtime as rt
from dbc.bus import recv_queued
from dbc.secoc import SecOcSigner, node_key

from .application import EcuApplication, EcuInputs
from .controller import SolverStatus
from .registry import load_control_model, parse_controller
from .uds_server import attach_diagnostics

TRIGGER = "PLANT_STATUS"
MEASUREMENTS = "PLANT_MEASUREMENTS"
BATTERY = "PLANT_BATTERY"
_COUNT_MAX = {"MeasRejectCount": 65535, "EcuOverruns": 4095}
_US_MAX = 16_777_215

#: BTMS_STAGE_TRACE: wall times (time.time, the clock of the bus stamps) along one sample's path,
#: from the kernel's receive stamp of its frame to the command's send returning (ecu_stages.csv)
TRACE_COLUMNS = ("k", "stamp", "callback", "checked", "put", "wait", "got", "assembled", "stepped", "packed",
                 "sent", "turnaround")

CSV_COLUMNS = (
    "step", "plant_time_s", "meas_valid", "module_temp_c", "inlet_temp_c", "current_a", "soc",
    "preview_current_a", "fan_velocity_mps", "tempering_power_w", "mode", "status", "iterations",
    "fallback", "solver_fallback", "turnaround_s", "step_wall_s", "round_trip_s", "meas_reject_count",
    "overruns", "cost", "degraded", "wall_s",
)


def required_messages(platform: str, trip_messages: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The plant frames a step needs: temperatures and current always, SOC (PLANT_BATTERY) only
    for the EV, whose controllers use it, TRIP_PREVIEW/TRIP_HORIZON only for a controller whose
    preview comes from them (``EcuApplication.trip_messages``); PLANT_STATUS carries the plant
    time."""
    always = message_group("required", receiver="ECU")
    base = tuple(n for n in message_group("measurement", receiver="ECU") if platform == "ev" or n in always)
    return base + tuple(trip_messages) + (TRIGGER,)


def build_application(scn: ScenarioFile, trip_csv: str | Path | None, db=None) -> EcuApplication:
    """The scenario's ECU application (controller, fallback, preview) from its own sections."""
    from .preview import PerfectPreview

    spec = parse_controller(scn)
    params = load_control_model(scn)
    trip = None if trip_csv is None else PerfectPreview.from_csv(trip_csv)   # a bad file: ConfigError
    return EcuApplication.from_spec(spec, params, trip, db=db)


def secoc_signer(key_file: str, scn: ScenarioFile | None = None, db=None):
    """The authenticated-command signer of a key file ('' = profile off)."""
    key = node_key(key_file, scn)
    return None if key is None else SecOcSigner(key, db)


# ------------------------------------------------------------------------- records

@dataclass
class EcuStats:
    """What one run of the ECU loop measured (also written as ecu_summary.json)."""

    controller: str = ""
    sample_s: float = 1.0
    realtime_factor: float = 1.0
    steps: int = 0                  # controller samples handled (commanded or not)
    commands_sent: int = 0
    meas_invalid_steps: int = 0
    fallback_steps: int = 0
    overruns: int = 0
    turnaround_p50_ms: float = math.nan
    turnaround_p99_ms: float = math.nan
    turnaround_max_ms: float = math.nan
    round_trip_p50_ms: float = math.nan
    round_trip_p99_ms: float = math.nan
    round_trip_max_ms: float = math.nan
    meas_rejects: dict = field(default_factory=dict)
    send_errors: int = 0
    wall_s: float = 0.0
    degraded_steps: int = 0         # samples commanded in degraded mode (a required message missing)
    degraded_episodes: int = 0
    degraded_reasons: dict = field(default_factory=dict)     # reason -> samples
    meas_timeouts: dict = field(default_factory=dict)        # message -> timeout episodes (3-cycle rule)
    fan_mismatch_samples: int = 0   # samples whose FanVelocityApplied differed from the command sent
    fan_mismatch_episodes: int = 0
    preview_outside_steps: int = 0  # samples whose plant time lay outside the trip prediction
    events: dict = field(default_factory=dict)               # event -> count (ecu_events.csv)
    receive: dict = field(default_factory=dict)              # dbc.node_runtime.receive_report
    cpus: list = field(default_factory=list)                 # the CPUs it ran on (btms hil pins one each)
    gc: dict = field(default_factory=dict)           # dbc.node_runtime.gc_paused: what piled up meanwhile
    cpu_latency: dict = field(default_factory=dict)  # dbc.node_runtime.cpu_latency_held (rt runs): held or why not


@dataclass(frozen=True)
class _Trigger:
    """One controller sample, complete: its PLANT_STATUS (the plant time) and a snapshot of
    the latest valid frame of every other required message, taken when the sample completed."""

    k: int
    stamp_s: float                      # bus timestamp of the PLANT_STATUS frame
    plant_time_s: float
    inputs: dict                        # message -> (values, bus timestamp) of the last valid frame
    at_s: float = 0.0                   # bus time the sample completed (freshness is judged here)
    states: dict = field(default_factory=dict)   # message -> MessageState name at at_s
    trip: tuple = ()                    # (message, values) trip frames accepted since the previous sample
    trace: tuple = ()                   # BTMS_STAGE_TRACE: (callback, checked, put) wall times of the frame


class _Receiver(can.Listener):
    """The sampling rule (docs/contract.md, "The ECU's sampling rule").

    Sample k belongs to the first accepted PLANT_STATUS with PlantTime >= k * sample_s (the
    plant clock).  It is taken as soon as every other required message has an accepted frame
    received since the PREVIOUS accepted PLANT_STATUS (the frames of this plant period, whatever
    their order): at the STATUS itself when the plant sends it last, at the completing frame when
    it sends it first.  If the period ends (the next PLANT_STATUS) before that, the sample is taken
    anyway with the latest frames still within their timeout -- and degraded when one is not.  So
    no sample is lost to frame order or to one lost frame.

    It also supervises the 3-cycle timeout of every required message continuously (every
    accepted frame closes a gap longer than the timeout; the loop's ``poll`` opens one while it
    lasts), and compares PLANT_STATUS.FanVelocityApplied with the ECU's own last command."""

    def __init__(self, node: "EcuNode", trigger_id: int, sample_s: float, required: tuple[str, ...]):
        self.node = node
        self.monitor, self.trigger_id, self.sample_s = node.monitor, trigger_id, sample_s
        self.required = tuple(n for n in required if n != TRIGGER)
        self.supervised = tuple(required)
        # complete samples, oldest first; filled and emptied by the node's loop (EcuNode._receive)
        self.triggers: deque = deque()
        self._last_k: int | None = None
        self._pending: tuple | None = None          # (k, stamp, plant_time, values, since_s)
        self._prev_status_s = -math.inf
        self._lock = threading.Lock()
        self.timeout_since: dict[str, float | None] = {n: None for n in required}
        self.timeout_episodes: dict[str, int] = {n: 0 for n in required}
        self._last_accept: dict[str, float | None] = {n: None for n in required}
        self.trip_messages = frozenset(node.app.trip_messages)
        self._trip: list[tuple[str, dict]] = []     # trip frames for the next sample, in arrival order
        self.tracing = node.trace is not None
        self.transport_ids = node.diag.ids if node.diag else frozenset()
        self._t_frame = ()                          # (callback, checked) wall times of the frame in hand

    # -- continuous timeout supervision (3-cycle rule)
    def _timeout_begin(self, name: str, since_s: float, how: str) -> None:
        if self.timeout_since[name] is None:
            self.timeout_since[name] = since_s
            self.timeout_episodes[name] += 1
            self.node.log_event(since_s, name, "timeout", how)

    def _timeout_end(self, name: str, at_s: float) -> None:
        since = self.timeout_since[name]
        if since is not None:
            self.timeout_since[name] = None
            # a frame stamped before the deadline that poll() passed: on time on the bus, read late
            how = (f"after {at_s - since:.3f} s bus time" if at_s >= since else
                   f"frame stamped {since - at_s:.3f} s before the deadline, read late")
            self.node.log_event(at_s, name, "timeout_end", how)

    def _accepted(self, name: str, stamp: float) -> None:
        if name not in self._last_accept:
            return
        prev = self._last_accept[name]
        self._last_accept[name] = stamp
        if prev is not None and self.timeout_since[name] is None and \
                stamp - prev >= self.monitor.timeout_s(name) - 1e-9:
            self._timeout_begin(name, prev + self.monitor.timeout_s(name), f"gap of {stamp - prev:.3f} s")
        self._timeout_end(name, stamp)

    def poll(self, now_s: float) -> None:
        """Open a timeout episode for every required message that is not VALID now (the loop
        calls this every few ms of wall time, not only at sample instants)."""
        with self._lock:
            for name in self.supervised:
                if self.timeout_since[name] is None and self._last_accept[name] is not None and \
                        not self.monitor.is_valid(name, now_s):
                    since = self._last_accept[name] + self.monitor.timeout_s(name)
                    self._timeout_begin(name, since, self.monitor.state(name, now_s).value)

    # -- frames
    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id in self.transport_ids:    # UDS/XCP: the diagnostic shell's, not E2E
            return self.node.diag.on_frame(msg)
        if self.tracing:
            t_cb = time.time()
            res = self.monitor.check_message(msg)
            self._t_frame = (t_cb, time.time())
        else:
            res = self.monitor.check_message(msg)
        if res.values is None:
            return
        with self._lock:
            self._accepted(res.message, msg.timestamp)
            if res.message in self.trip_messages:
                self._trip.append((res.message, res.values))
                if len(self._trip) > 4096:          # no sample for minutes (clock lost): keep the newest
                    del self._trip[:2048]
            if msg.arbitration_id == self.trigger_id:
                self._on_status(res.values, msg.timestamp)
            elif self._pending is not None and res.message in self.required:
                self._try_emit(msg.timestamp, final=False)

    def _on_status(self, values: dict, stamp: float) -> None:
        self.node.check_applied(values, stamp)
        if self._pending is not None:               # the period ended: take it with what is valid
            self._try_emit(stamp, final=True)
        plant_time_s = float(values["PlantTime"])
        k = int(math.floor(plant_time_s / self.sample_s + 1e-6))
        since = self._prev_status_s
        self._prev_status_s = stamp
        if k == self._last_k:
            return
        self._last_k = k
        self._pending = (k, stamp, plant_time_s, values, since)
        self._try_emit(stamp, final=False)

    def _try_emit(self, at_s: float, *, final: bool) -> None:
        k, stamp, plant_time_s, values, since = self._pending
        mon = self.monitor
        if not final:
            for name in self.required:
                ts = mon.last_valid_timestamp(name)
                if ts is None or ts <= since:
                    return                          # this period's frame of `name` not yet here
        self._pending = None
        inputs = {name: (mon.latest(name), mon.last_valid_timestamp(name)) for name in self.required}
        inputs[TRIGGER] = (values, stamp)
        states = {name: mon.state(name, at_s).value for name in self.required}
        trip, self._trip = tuple(self._trip), []
        trace = (*self._t_frame, time.time()) if self.tracing else ()
        self.triggers.append(_Trigger(k, stamp, plant_time_s, inputs, at_s, states, trip, trace))


class EcuNode:
    """The ECU's loop on an already-open bus (``run(stop_event)``): receive, run the ECU
    application once per controller sample, send.  ``ready`` is set once the first ECU_STATUS
    is out."""

    def __init__(self, bus: can.BusABC, app: EcuApplication, *, platform: str = "phev",
                 realtime_factor: float = 1.0, timeout_cycles: float = 3.0,
                 out_dir: str | Path | None = None, clock=time.time, db=None, keep_rows: bool = True,
                 on_ready=None, rt_priority: int = 0, echo_events: bool = True,
                 fan_tolerance_mps: float = 0.1, signer=None):
        self.bus, self.app = bus, app
        self.platform = platform
        self.rtf = float(realtime_factor)
        self.sample_s = app.sample_s
        self.db = load_database(db)
        self.monitor = MessageMonitor("ECU", self.db, realtime_factor=self.rtf, timeout_cycles=timeout_cycles)
        self.packer = Packer("ECU", self.db)
        self.required = required_messages(platform, app.trip_messages)
        self.clock = clock
        self.out_dir = Path(out_dir) if out_dir else None
        self.events = rt.EventLog("ecu", self.out_dir / "ecu_events.csv" if self.out_dir else None,
                               echo=echo_events)
        self._events_lock = threading.Lock()
        self._t0 = clock()
        self._last_plant = (0.0, None)           # (plant time, bus time) of the last accepted PLANT_STATUS
        self._last_cmd = None                   # (k, fan m/s, wall time sent) of the last command
        self._mismatch_k = None                  # sample of the last mismatch counted
        self._mismatch_active = False
        self._degraded_reason = ""
        self.fan_tolerance_mps = fan_tolerance_mps
        self.signer = signer                     # dbc.secoc.SecOcSigner: the MAC frame after each command
        self.trace = rt.stage_trace(TRACE_COLUMNS)  # None unless BTMS_STAGE_TRACE=1 (benchmarks)
        self._t_packed = math.nan
        self.diag = attach_diagnostics(self)     # fault memory + UDS server (ecu_ctrl.uds_server), or None
        self._receiver = _Receiver(self, self.db.get_message_by_name(TRIGGER).frame_id, self.sample_s,
                                   self.required)
        self.keep_rows = keep_rows
        self.rt_priority = int(rt_priority)          # 0: normal scheduling
        self.rows: list[dict] = []
        self.ready = threading.Event()
        self.on_ready = on_ready
        self.stats = EcuStats(controller=app.name, sample_s=self.sample_s, realtime_factor=self.rtf)
        self._turnarounds: list[float] = []
        self._round_trips: list[float] = []
        self._last_status_wall = -math.inf

    # -- frames
    def _send(self, name: str, *, sample_index: int | None = None, **signals) -> bool:
        frame = self.packer.pack(name, **signals)
        try:
            msg = frame.to_message()
            if self.trace is not None:
                self._t_packed = time.time()
            self.bus.send(msg)
            if self.signer is not None and sample_index is not None:
                self.bus.send(self.signer.authenticate(frame, sample_index).to_message())
        except can.CanError:
            self.stats.send_errors += 1
            return False
        return True

    def _send_status(self, status: SolverStatus, fallback: bool, meas_timeout: bool, iterations: int,
                     turnaround_s: float, round_trip_s: float) -> None:
        st = self.stats
        self._send("ECU_STATUS", TurnaroundTime=min(int(round(turnaround_s * 1e6)), _US_MAX),
                   SolverStatus=int(status), FallbackActive=int(fallback), MeasTimeoutActive=int(meas_timeout),
                   SolverIterations=min(max(int(iterations), 0), 65535))
        self._send("ECU_DIAG", RoundTripTime=min(int(round(max(round_trip_s, 0.0) * 1e6)), _US_MAX),
                   MeasRejectCount=min(self.monitor.reject_total(), _COUNT_MAX["MeasRejectCount"]),
                   EcuOverruns=min(st.overruns, _COUNT_MAX["EcuOverruns"]))
        self._last_status_wall = self.clock()

    # -- transitions and actuator feedback
    def plant_time_of(self, bus_time_s: float) -> float:
        """Plant time at a bus time, from the last accepted PLANT_STATUS (the ECU's only clock of
        the plant; NaN before the first)."""
        pt, stamp = self._last_plant
        return math.nan if stamp is None else pt + (bus_time_s - stamp) * self.rtf

    def log_event(self, bus_time_s: float, source: str, event: str, detail: str = "") -> None:
        with self._events_lock:
            self.events.log(bus_time_s, self.plant_time_of(bus_time_s), source, event, detail)

    def _drain(self) -> None:
        with self._events_lock:
            self.events.drain(self.monitor, self.plant_time_of)

    def check_applied(self, status: dict, stamp: float) -> None:
        """PLANT_STATUS.FanVelocityApplied against the ECU's last command, once the command had
        time to arrive: in the same sample, at least half a sample after the sample instant and
        half a sample (bus time) after it was sent.  A difference above the tolerance (the plant
        on its safe fan, a spoofed command applied, an actuator fault) is a mismatch: logged on
        entry and exit, counted once per sample."""
        plant_time_s = float(status["PlantTime"])
        self._last_plant = (plant_time_s, stamp)
        cmd = self._last_cmd
        if cmd is None:
            return
        k, fan, sent_s = cmd
        settle = 0.5 * self.sample_s
        if not (k * self.sample_s + settle <= plant_time_s < (k + 1) * self.sample_s) or \
                stamp < sent_s + settle / self.rtf:
            return
        applied = float(status["FanVelocityApplied"])
        bad = abs(applied - fan) > self.fan_tolerance_mps
        if bad and self._mismatch_k != k:
            self._mismatch_k = k
            self.stats.fan_mismatch_samples += 1
        if bad != self._mismatch_active:
            self._mismatch_active = bad
            if bad:
                self.stats.fan_mismatch_episodes += 1
            detail = (f"applied {applied:.2f} m/s, commanded {fan:.2f} m/s (sample {k}"
                      f"{', plant on its safe fan' if status.get('SafeFanActive') else ''})")
            self.log_event(stamp, "PLANT_STATUS", "fan_mismatch" if bad else "fan_mismatch_end", detail)

    # -- loop
    def run(self, stop_event: threading.Event | None = None) -> EcuStats:
        stop = stop_event or threading.Event()
        self._t0 = self.clock()
        rt.run_loop(self, lambda writer: self._loop(stop, writer), self.out_dir and self.out_dir / "ecu.csv",
                    CSV_COLUMNS)
        return self.stats

    def _loop(self, stop: threading.Event, writer) -> None:
        period = self.sample_s / self.rtf          # wall seconds per controller sample
        self.app.reset()
        self._send_status(SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)
        self.ready.set()
        if self.on_ready:
            self.on_ready()
        next_k = None
        triggers = self._receiver.triggers
        while not stop.is_set():
            self._receiver.poll(self.clock())
            self._drain()
            t_wait = time.time() if self.trace is not None else 0.0
            trig = self._receive(min(period, 0.01))
            if self.trace is not None:
                self._t_wait, self._t_got = t_wait, time.time()
            while triggers:              # a whole sample late: act on the newest sample only
                if trig is not None:
                    self.app.receive_trip(trig.trip)     # a skipped sample's trip frames still count
                trig = triggers.popleft()
            if trig is None:
                now = self.clock()
                if now - self._last_status_wall >= period and not self.monitor.is_valid(TRIGGER, now):
                    self._send_status(SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)   # plant silent
                continue
            if next_k is not None and trig.k < next_k:
                next_k = None                          # plant time went back: a new trip
            if next_k is not None and trig.k > next_k:
                self.stats.overruns += trig.k - next_k          # samples the ECU was too busy for
            next_k = trig.k + 1
            self._step(trig, writer)

    #: frames read after a complete sample before it is stepped (what already waits on the socket)
    DRAIN_MAX = 256

    def _receive(self, timeout_s: float) -> _Trigger | None:
        """Receive frames on this thread, for up to ``timeout_s`` wall seconds or until a sample
        is complete; then read the frames already queued behind it (so a late ECU still acts on
        the newest sample, as below).  None: no sample completed."""
        triggers, on_frame, recv = self._receiver.triggers, self._receiver.on_message_received, self.bus.recv
        try:
            if not triggers:
                end = time.monotonic() + timeout_s
                while True:
                    left = end - time.monotonic()
                    msg = recv(left if left > 0.0 else 0.0)
                    if msg is None:
                        return None
                    on_frame(msg)
                    if triggers:
                        break
                    if left <= 0.0:         # a stream of frames completing no sample: housekeeping first
                        return None
            for msg in recv_queued(self.bus, self.DRAIN_MAX):
                on_frame(msg)
        except can.CanError as exc:
            raise RigError(f"the CAN receive failed: {type(exc).__name__}: {exc}") from exc
        return triggers.popleft()

    def _missing(self, trig: _Trigger) -> str:
        """Why the sample cannot run the controller ('' = every required message had a valid
        frame younger than its timeout when the sample completed, and none is in a sequence
        conflict).  Judged on bus timestamps only, so the verdict does not depend on how fast this
        thread woke up (a late ECU shows up as round trip and overruns instead)."""
        for name, (values, stamp) in trig.inputs.items():
            state = trig.states.get(name, "VALID")
            if state == "CONFLICT":
                return f"{name} conflict"
            if values is None or stamp is None:
                return f"{name} {'no data' if state == 'NODATA' else 'timeout'}"
            if trig.at_s - stamp >= self.monitor.timeout_s(name) - 1e-9:
                return f"{name} timeout"
        return ""

    def _set_degraded(self, reason: str, trig: _Trigger) -> None:
        if reason == self._degraded_reason:
            return
        if reason and not self._degraded_reason:
            self.stats.degraded_episodes += 1
            self.log_event(trig.at_s, "ECU", "degraded", f"{reason}: safe command, ControllerMode FALLBACK "
                                                           f"(sample {trig.k})")
        elif not reason:
            self.log_event(trig.at_s, "ECU", "degraded_end", f"inputs valid again (sample {trig.k})")
        else:
            self.log_event(trig.at_s, "ECU", "degraded", f"now {reason} (sample {trig.k})")
        self._degraded_reason = reason

    def _step(self, trig: _Trigger, writer) -> None:
        st, mon = self.stats, self.monitor
        k, plant_time_s, stamp = trig.k, trig.plant_time_s, trig.stamp_s
        st.steps += 1
        reason = self._missing(trig)
        valid = not reason
        self._set_degraded(reason, trig)
        self.app.receive_trip(trig.trip)     # the horizon also learns in a degraded sample
        row = dict(step=k, plant_time_s=plant_time_s, meas_valid=valid)
        t_asm = time.time() if self.trace is not None else 0.0
        if valid:
            m = trig.inputs[MEASUREMENTS][0]
            b = trig.inputs[BATTERY][0] if BATTERY in trig.inputs else None
            x = EcuInputs(plant_time_s, m["ModuleTemp"], m["InletAirTemp"], m["CellCurrent"],
                          b["SOC"] if b else math.nan)
            out = self.app.step(x)
            st.fallback_steps += int(out.fallback)
            if out.preview_outside:
                st.preview_outside_steps += 1
                if st.preview_outside_steps == 1 or st.preview_outside_steps % 100 == 0:
                    self.log_event(trig.at_s, "ECU", "preview_outside",
                                   f"plant time {plant_time_s:g} s outside the trip prediction "
                                   f"({st.preview_outside_steps} samples so far; {self.app.outside_note})")
            row.update(module_temp_c=x.module_temp_c, inlet_temp_c=x.inlet_temp_c, current_a=x.current_a,
                       soc=x.soc)
        else:
            st.meas_invalid_steps += 1
            st.degraded_steps += 1
            st.degraded_reasons[reason] = st.degraded_reasons.get(reason, 0) + 1
            out = self.app.degraded(plant_time_s, reason)
        if self.diag:                            # a running fan test's command (UDS routine 0x0201)
            out = self.diag.command(trig, out)
        t_app = time.time() if self.trace is not None else 0.0
        sent = self._send("ECU_FAN_COMMAND", sample_index=k, FanVelocityCmd=out.fan_velocity_mps,
                          TemperingPowerCmd=out.tempering_power_w, ControllerMode=out.mode, ControlStep=k % 65536)
        t_sent = self.clock()
        round_trip = t_sent - stamp
        if self.trace is not None and trig.trace:
            self.trace.add(k, stamp, *trig.trace, self._t_wait, self._t_got, t_asm, t_app, self._t_packed, t_sent,
                           out.turnaround_s)
        if sent:
            st.commands_sent += 1
            self._last_cmd = (k, out.fan_velocity_mps, t_sent)
        if round_trip > self.sample_s / self.rtf:
            st.overruns += 1
        self._send_status(out.status, out.fallback, not valid, out.iterations, out.turnaround_s, round_trip)
        if self.diag:                            # the fault memory's tests, once the frames are out
            self.diag.on_sample(trig, reason, out)
        if valid:
            self._turnarounds.append(out.turnaround_s)
        self._round_trips.append(round_trip)
        row.update(preview_current_a=out.preview_current_a, fan_velocity_mps=out.fan_velocity_mps,
                   tempering_power_w=out.tempering_power_w, mode=out.mode, status=int(out.status),
                   iterations=out.iterations, fallback=out.fallback, solver_fallback=out.solver_fallback,
                   turnaround_s=out.turnaround_s, step_wall_s=out.step_wall_s, round_trip_s=round_trip,
                   meas_reject_count=mon.reject_total(), overruns=st.overruns, cost=out.cost,
                   degraded=reason, wall_s=t_sent - self._t0)
        self._record(writer, row)

    def _record(self, writer, row: dict) -> None:
        if self.keep_rows:
            self.rows.append(row)
        if writer:
            writer.write(row)

    def _finish(self) -> None:
        st = self.stats
        st.wall_s = self.clock() - self._t0
        st.turnaround_p50_ms, st.turnaround_p99_ms = rt.pct_ms(self._turnarounds, 50), rt.pct_ms(self._turnarounds, 99)
        st.turnaround_max_ms = max(self._turnarounds) * 1e3 if self._turnarounds else math.nan
        st.round_trip_p50_ms, st.round_trip_p99_ms = rt.pct_ms(self._round_trips, 50), rt.pct_ms(self._round_trips, 99)
        st.round_trip_max_ms = max(self._round_trips) * 1e3 if self._round_trips else math.nan
        st.meas_rejects = {n: self.monitor.rejects(n) for n in self.monitor.message_names}
        self._drain()
        st.meas_timeouts = dict(self._receiver.timeout_episodes)
        st.events = dict(self.events.counts)
        if self.diag:
            self.diag.close(self.out_dir)        # ecu_dtc.json: the fault memory's image
        rt.write_summary(self, "ecu")


# ---------------------------------------------------------------------------- main

def main(argv=None, prog: str = "btms ecu") -> int:
    ap = rt.ArgumentParser(prog=prog, description="ECU process of the BTMS HIL rig.")
    rt.add_node_arguments(ap, outputs="ecu.csv, ecu_summary.json and ecu.ready (written once the ECU is on the bus)",
                       secoc="authenticate every command")
    ap.add_argument("--trip-prediction", metavar="CSV",
                    help="trip prediction (time_s,current_a[,traction_power_w]) for a perfect preview")
    args = ap.parse_args(argv)
    stop = threading.Event()
    rt.install_stop_handlers(stop)
    try:
        scn, app, key, bus = rt.open_node(args, "ECU", lambda scn: build_application(scn, args.trip_prediction))
        signer = None if key is None else SecOcSigner(key)
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return rt.EXIT_USAGE
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ready_file = out / "ecu.ready"
    ready_file.unlink(missing_ok=True)
    try:
        node = EcuNode(bus, app, platform=scn.platform, realtime_factor=scn.rig.realtime_factor,
                       timeout_cycles=scn.rig.command_timeout_cycles, out_dir=out, keep_rows=False,
                       rt_priority=args.rt_priority, on_ready=ready_file.touch, signer=signer)
        print(f"{prog}: {app.name} every {node.sample_s:g} s on {scn.rig.interface}:{scn.rig.channel} at "
              f"{node.rtf:g}x real time", file=sys.stderr, flush=True)
        try:
            st = node.run(stop)
        except ConfigError as exc:           # e.g. --rt-priority that the kernel refuses
            print(f"{prog}: {exc}", file=sys.stderr)
            return rt.EXIT_USAGE
    finally:
        bus.shutdown()
    print(f"{prog}: stopped after {st.steps} steps; turnaround p50/p99/max {st.turnaround_p50_ms:.3f}/"
          f"{st.turnaround_p99_ms:.3f}/{st.turnaround_max_ms:.3f} ms, round trip p50/p99 "
          f"{st.round_trip_p50_ms:.3f}/{st.round_trip_p99_ms:.3f} ms, overruns {st.overruns}, "
          f"fallbacks {st.fallback_steps}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m ecu_ctrl.node"))
