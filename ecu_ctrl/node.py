"""The ECU process of the rig (the thesis's MicroAutoBox II, section 5.2.2).

    btms ecu SCENARIO --trip-prediction CSV --out DIR

:class:`EcuNode` receives the plant's frames (dbc.MessageMonitor on a python-can
Notifier; bus timestamps), and runs the configured controller once per controller
sample, ALIGNED TO PLANT TIME: sample k runs on the first valid PLANT_STATUS whose
PlantTime >= k * sample_s, with the measurement of that plant period (the plant sends
PLANT_STATUS last in a period), so HIL samples line up with the MIL runner's.  Per
step it sends ECU_FAN_COMMAND, then ECU_STATUS and ECU_DIAG, and records one CSV row.

What is measured (all wall seconds):

* turnaround_s -- the thesis's turnaround: the solver wall time of the step
  (``Command.turnaround_s``; for controllers that do not report one, the wall time
  of ``controller.step``).  Sent as ECU_STATUS.TurnaroundTime.
* round_trip_s -- CAN round trip: from the bus timestamp of the PLANT_STATUS frame
  that triggered the step (on SocketCAN the kernel's receive time of that frame on
  the ECU's socket; on the virtual bus the plant's send time) to the moment the
  ECU's ``bus.send`` of the ECU_FAN_COMMAND frame returned.  It contains bus
  delivery, the Notifier hand-over, the preview window, the controller step and the
  packing.  Sent as ECU_DIAG.RoundTripTime.  (The plant records the other end: the
  plant-time delay until it first applies the command, ``actuation_delay_s``.)
* An overrun is a controller sample that was skipped (the ECU was still busy when
  the next sample's plant time came) or whose command left after the next sample
  had started (round trip > sample_s / realtime_factor).

What the ECU decides in a sample (preview, controller, fallback policy, clamping, mode) is
:class:`ecu_ctrl.application.EcuApplication`, the same object MIL steps; this module is
only the transport around it.

Safety: a plant frame with a bad CRC, a skipping or stalled counter or an
out-of-range value is rejected and counted (MeasRejectCount).  If a required message
(``required_messages``: PLANT_MEASUREMENTS, and PLANT_BATTERY for the EV) had no valid frame
younger than 3 cycle times at the sample instant (the bus timestamp of the triggering
PLANT_STATUS), the step does not use them: MeasTimeoutActive is reported and NO command is
sent, so the plant falls back to its safe fan after its command timeout.  While no plant
frames arrive at all, ECU_STATUS/ECU_DIAG keep going out once per sample period.  The
Notifier's receive thread is checked every cycle: if it died, the node stops with RigError.

The ECU never imports plant_sim: the perfect preview comes from the trip-prediction
CSV the orchestration layer writes (like a navigation unit), indexed by PlantTime.
"""
from __future__ import annotations

import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from btms_schema import BtmsError, ConfigError
from btms_schema.scenario import ScenarioFile, load_scenario_file
from dbc import MessageMonitor, Packer, load_database
from dbc.bus import open_bus
from dbc.node_runtime import (EXIT_USAGE, ArgumentParser, CsvRows, WatchedNotifier, add_rt_priority,
                              install_stop_handlers, pct_ms, set_realtime_priority, write_json)

from .application import EcuApplication, EcuInputs
from .controller import SolverStatus
from .registry import load_control_model, parse_controller

TRIGGER = "PLANT_STATUS"
MEASUREMENTS = "PLANT_MEASUREMENTS"
BATTERY = "PLANT_BATTERY"
_COUNT_MAX = {"MeasRejectCount": 65535, "EcuOverruns": 4095}
_US_MAX = 16_777_215

CSV_COLUMNS = (
    "step", "plant_time_s", "meas_valid", "module_temp_c", "inlet_temp_c", "current_a", "soc",
    "preview_current_a", "fan_velocity_mps", "tempering_power_w", "mode", "status", "iterations",
    "fallback", "solver_fallback", "turnaround_s", "step_wall_s", "round_trip_s", "meas_reject_count",
    "overruns", "cost", "wall_s",
)


def required_messages(platform: str) -> tuple[str, ...]:
    """The plant frames a step needs: temperatures and current always, SOC (PLANT_BATTERY) only
    for the EV, whose controllers use it; PLANT_STATUS carries the plant time."""
    return (MEASUREMENTS, BATTERY, TRIGGER) if platform == "ev" else (MEASUREMENTS, TRIGGER)


def build_application(scn: ScenarioFile, trip_csv: str | Path | None, db=None) -> EcuApplication:
    """The scenario's ECU application (controller, fallback, preview) from its own sections."""
    from .preview import PerfectPreview

    spec = parse_controller(scn)
    params = load_control_model(scn)
    trip = None
    if trip_csv is not None:
        try:
            trip = PerfectPreview.from_csv(trip_csv)
        except (OSError, ValueError) as exc:        # the preview's own parse errors are ValueErrors
            raise ConfigError(f"{trip_csv}: trip prediction: {exc}") from None
    return EcuApplication.from_spec(spec, params, trip, db=db)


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


@dataclass(frozen=True)
class _Trigger:
    """The first accepted PLANT_STATUS of a controller sample, with a snapshot of the
    period's other measurements taken when it arrived (so a late ECU still uses them)."""

    k: int
    stamp_s: float                      # bus timestamp of the PLANT_STATUS frame
    plant_time_s: float
    inputs: dict                        # message -> (values, bus timestamp) of the last valid frame


class _Receiver(can.Listener):
    """Checks every plant frame (MessageMonitor) and queues a _Trigger at the first accepted
    PLANT_STATUS of each controller sample (PlantTime crossing k * sample_s)."""

    def __init__(self, monitor: MessageMonitor, trigger_id: int, sample_s: float, required: tuple[str, ...]):
        self.monitor, self.trigger_id, self.sample_s = monitor, trigger_id, sample_s
        self.required = tuple(n for n in required if n != TRIGGER)
        self.triggers: queue.SimpleQueue = queue.SimpleQueue()
        self._last_k: int | None = None

    def on_message_received(self, msg: can.Message) -> None:
        values = self.monitor.update_from_message(msg)
        if values is None or msg.arbitration_id != self.trigger_id:
            return
        plant_time_s = float(values["PlantTime"])
        k = int(math.floor(plant_time_s / self.sample_s + 1e-6))
        if k == self._last_k:
            return
        self._last_k = k
        mon = self.monitor
        inputs = {name: (mon.latest(name), mon.last_valid_timestamp(name)) for name in self.required}
        inputs[TRIGGER] = (values, msg.timestamp)
        self.triggers.put(_Trigger(k, msg.timestamp, plant_time_s, inputs))


class EcuNode:
    """The ECU's loop on an already-open bus (``run(stop_event)``): receive, run the ECU
    application once per controller sample, send.  ``ready`` is set once the first ECU_STATUS
    is out."""

    def __init__(self, bus: can.BusABC, app: EcuApplication, *, platform: str = "phev",
                 realtime_factor: float = 1.0, timeout_cycles: float = 3.0,
                 out_dir: str | Path | None = None, clock=time.time, db=None, keep_rows: bool = True,
                 on_ready=None, rt_priority: int = 0):
        self.bus, self.app = bus, app
        self.platform = platform
        self.rtf = float(realtime_factor)
        self.sample_s = app.sample_s
        self.db = load_database(db)
        self.monitor = MessageMonitor("ECU", self.db, realtime_factor=self.rtf, timeout_cycles=timeout_cycles)
        self.packer = Packer("ECU", self.db)
        self.required = required_messages(platform)
        self._receiver = _Receiver(self.monitor, self.db.get_message_by_name(TRIGGER).frame_id, self.sample_s,
                                   self.required)
        self.clock = clock
        self.out_dir = Path(out_dir) if out_dir else None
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
    def _send(self, name: str, **signals) -> bool:
        frame = self.packer.pack(name, **signals)
        try:
            self.bus.send(frame.to_message())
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

    # -- loop
    def run(self, stop_event: threading.Event | None = None) -> EcuStats:
        stop = stop_event or threading.Event()
        if self.rt_priority:
            set_realtime_priority(self.rt_priority)  # before the Notifier thread: it inherits it
        notifier = WatchedNotifier(self.bus, [self._receiver], timeout=0.05)
        writer = CsvRows(self.out_dir / "ecu.csv", CSV_COLUMNS) if self.out_dir else None
        self._t0 = self.clock()
        try:
            self._loop(stop, writer, notifier)
        finally:
            notifier.stop()
            if writer:
                writer.close()
            self._finish()
        return self.stats

    def _loop(self, stop: threading.Event, writer, notifier: WatchedNotifier) -> None:
        period = self.sample_s / self.rtf          # wall seconds per controller sample
        self.app.reset()
        self._send_status(SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)
        self.ready.set()
        if self.on_ready:
            self.on_ready()
        next_k = None
        triggers = self._receiver.triggers
        while not stop.is_set():
            notifier.check()
            try:
                trig = triggers.get(timeout=min(period, 0.05))
            except queue.Empty:
                trig = None
            while True:                  # a whole sample late: act on the newest sample only
                try:
                    trig = triggers.get_nowait()
                except queue.Empty:
                    break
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

    def _fresh(self, trig: _Trigger) -> bool:
        """Every input had a valid frame younger than its timeout (3 cycles) at the sample
        instant, i.e. at the bus timestamp of the triggering PLANT_STATUS.  Judged on bus
        timestamps only, so the verdict does not depend on how fast this thread woke up
        (a late ECU shows up as round trip and overruns instead)."""
        for name, (values, stamp) in trig.inputs.items():
            if values is None or stamp is None or trig.stamp_s - stamp >= self.monitor.timeout_s(name) - 1e-9:
                return False
        return True

    def _step(self, trig: _Trigger, writer) -> None:
        st, mon = self.stats, self.monitor
        k, plant_time_s, stamp = trig.k, trig.plant_time_s, trig.stamp_s
        st.steps += 1
        valid = self._fresh(trig)
        row = dict(step=k, plant_time_s=plant_time_s, meas_valid=valid)
        if not valid:
            st.meas_invalid_steps += 1
            self._send_status(SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)
            row.update(status=int(SolverStatus.INACTIVE), meas_reject_count=mon.reject_total(),
                       overruns=st.overruns, wall_s=self.clock() - self._t0)
            self._record(writer, row)
            return
        m = trig.inputs[MEASUREMENTS][0]
        b = trig.inputs[BATTERY][0] if BATTERY in trig.inputs else None
        x = EcuInputs(plant_time_s, m["ModuleTemp"], m["InletAirTemp"], m["CellCurrent"],
                      b["SOC"] if b else math.nan)
        out = self.app.step(x)
        st.fallback_steps += int(out.fallback)
        sent = self._send("ECU_FAN_COMMAND", FanVelocityCmd=out.fan_velocity_mps,
                          TemperingPowerCmd=out.tempering_power_w, ControllerMode=out.mode, ControlStep=k % 65536)
        t_sent = self.clock()
        round_trip = t_sent - stamp
        if sent:
            st.commands_sent += 1
        if round_trip > self.sample_s / self.rtf:
            st.overruns += 1
        self._send_status(out.status, out.fallback, False, out.iterations, out.turnaround_s, round_trip)
        self._turnarounds.append(out.turnaround_s)
        self._round_trips.append(round_trip)
        row.update(module_temp_c=x.module_temp_c, inlet_temp_c=x.inlet_temp_c, current_a=x.current_a, soc=x.soc,
                   preview_current_a=out.preview_current_a, fan_velocity_mps=out.fan_velocity_mps,
                   tempering_power_w=out.tempering_power_w, mode=out.mode, status=int(out.status),
                   iterations=out.iterations, fallback=out.fallback, solver_fallback=out.solver_fallback,
                   turnaround_s=out.turnaround_s, step_wall_s=out.step_wall_s, round_trip_s=round_trip,
                   meas_reject_count=mon.reject_total(), overruns=st.overruns, cost=out.cost,
                   wall_s=t_sent - self._t0)
        self._record(writer, row)

    def _record(self, writer, row: dict) -> None:
        if self.keep_rows:
            self.rows.append(row)
        if writer:
            writer.write(row)

    def _finish(self) -> None:
        st = self.stats
        st.wall_s = self.clock() - self._t0
        st.turnaround_p50_ms, st.turnaround_p99_ms = pct_ms(self._turnarounds, 50), pct_ms(self._turnarounds, 99)
        st.turnaround_max_ms = max(self._turnarounds) * 1e3 if self._turnarounds else math.nan
        st.round_trip_p50_ms, st.round_trip_p99_ms = pct_ms(self._round_trips, 50), pct_ms(self._round_trips, 99)
        st.round_trip_max_ms = max(self._round_trips) * 1e3 if self._round_trips else math.nan
        st.meas_rejects = {n: self.monitor.rejects(n) for n in self.monitor.message_names}
        if self.out_dir:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            write_json(self.out_dir / "ecu_summary.json", st.__dict__)


# ---------------------------------------------------------------------------- main

def main(argv=None, prog: str = "btms ecu") -> int:
    ap = ArgumentParser(prog=prog, description="ECU process of the BTMS HIL rig.")
    ap.add_argument("scenario", help="scenario YAML file")
    ap.add_argument("--trip-prediction", metavar="CSV",
                    help="trip prediction (time_s,current_a[,traction_power_w]) for a perfect preview")
    add_rt_priority(ap)
    ap.add_argument("--out", required=True,
                    help="folder for ecu.csv, ecu_summary.json and ecu.ready (written once the ECU is on the bus)")
    args = ap.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        scn = load_scenario_file(args.scenario)
        app = build_application(scn, args.trip_prediction)
        bus = open_bus(scn.rig, node="ECU")      # only its IDs, kernel filters on SocketCAN
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ready_file = out / "ecu.ready"
    ready_file.unlink(missing_ok=True)
    try:
        node = EcuNode(bus, app, platform=scn.platform, realtime_factor=scn.rig.realtime_factor,
                       timeout_cycles=scn.rig.command_timeout_cycles, out_dir=out, keep_rows=False,
                       rt_priority=args.rt_priority, on_ready=ready_file.touch)
        print(f"{prog}: {app.name} every {node.sample_s:g} s on {scn.rig.interface}:{scn.rig.channel} at "
              f"{node.rtf:g}x real time", file=sys.stderr, flush=True)
        try:
            st = node.run(stop)
        except ConfigError as exc:           # e.g. --rt-priority that the kernel refuses
            print(f"{prog}: {exc}", file=sys.stderr)
            return EXIT_USAGE
    finally:
        bus.shutdown()
    print(f"{prog}: stopped after {st.steps} steps; turnaround p50/p99/max {st.turnaround_p50_ms:.3f}/"
          f"{st.turnaround_p99_ms:.3f}/{st.turnaround_max_ms:.3f} ms, round trip p50/p99 "
          f"{st.round_trip_p50_ms:.3f}/{st.round_trip_p99_ms:.3f} ms, overruns {st.overruns}, "
          f"fallbacks {st.fallback_steps}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m ecu_ctrl.node"))
