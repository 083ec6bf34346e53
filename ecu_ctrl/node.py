"""The ECU process of the rig (the thesis's MicroAutoBox II, section 5.2.2).

    python -m ecu_ctrl.node SCENARIO --trip-prediction CSV --out DIR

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

Safety: a plant frame with a bad CRC, a skipping or stalled counter or an
out-of-range value is rejected and counted (MeasRejectCount).  If PLANT_MEASUREMENTS or
PLANT_BATTERY had no valid frame younger than 3 cycle times at the sample instant (the
bus timestamp of the triggering PLANT_STATUS), the step does not use them:
MeasTimeoutActive is reported and NO command is sent, so the plant falls back to its
safe fan after its command timeout.  While no plant frames
arrive at all, ECU_STATUS/ECU_DIAG keep going out once per sample period.  When the
controller's solver fails (``Command.fallback``), the rule-based fallback controller
produces the command for that step (ControllerMode FALLBACK, FallbackActive, and the
solver's SolverStatus).

The ECU never imports plant_sim: the perfect preview comes from the trip-prediction
CSV the orchestration layer writes (like a navigation unit), indexed by PlantTime.
"""
from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from btms_schema import ConfigError, from_mapping, load_yaml, spec
from dbc import MessageMonitor, Packer, load_database, signal_range
from dbc.node_runtime import CsvRows, install_stop_handlers, pct_ms, set_realtime_priority
from dbc.bus import EXIT_NO_BUS, BusConfig, BusUnavailable, open_bus

from .controller import Command, Measurement, Preview, SolverStatus

TRIGGER = "PLANT_STATUS"
REQUIRED = ("PLANT_MEASUREMENTS", "PLANT_BATTERY", "PLANT_STATUS")
_COUNT_MAX = {"MeasRejectCount": 65535, "EcuOverruns": 4095}
_US_MAX = 16_777_215

#: ControllerMode value of a controller, by the first keyword found in its name
_MODE_KEYWORDS = (("fallback", "FALLBACK"), ("nmpc", "NMPC"), ("mpc", "NMPC"), ("rule", "RULE_BASED"),
                  ("always", "ALWAYS_ON"), ("pid", "PID"), ("dp", "DP_SCHEDULE"), ("off", "OFF"))

CSV_COLUMNS = (
    "step", "plant_time_s", "meas_valid", "module_temp_c", "inlet_temp_c", "current_a", "soc",
    "preview_current_a", "fan_velocity_mps", "tempering_power_w", "mode", "status", "iterations",
    "fallback", "solver_fallback", "turnaround_s", "step_wall_s", "round_trip_s", "meas_reject_count",
    "overruns", "cost", "wall_s",
)


def controller_mode(name: str) -> str:
    """The DBC ControllerMode name of a controller (by its ``name``)."""
    low = name.lower()
    for key, mode in _MODE_KEYWORDS:
        if key in low:
            return mode
    raise ValueError(f"controller name {name!r} maps to no ControllerMode of the DBC "
                     f"(names must contain one of: {', '.join(k for k, _ in _MODE_KEYWORDS)})")


@dataclass(frozen=True)
class EcuNodeScenario:
    """The ECU's view of a scenario file: the keys of btms_hil.scenario.Scenario, with the
    ECU's sections validated here (controller by the factory) and the plant's only typed."""

    name: str = spec("scenario")
    platform: str = spec("phev", choices=("phev", "ev"))
    cycle: str = spec("udds")
    duration_s: float = spec(0.0, range=(0.0, 1e6))
    plant: dict = spec(default_factory=dict)
    controller: dict = spec(default_factory=lambda: {"type": "rule_based"})
    rig: BusConfig = spec(default_factory=BusConfig)
    control_model: str = spec("")
    base_dir: str = field(default=".", init=False, compare=False)   # the file's folder, not a key

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p


def load_ecu_scenario(path: str | Path) -> EcuNodeScenario:
    path = Path(path)
    scn = from_mapping(EcuNodeScenario, load_yaml(path), str(path))
    object.__setattr__(scn, "base_dir", str(path.resolve().parent))
    return scn


def build_controllers(scn: EcuNodeScenario, trip_csv: str | Path | None):
    """(controller, rule-based fallback) of the scenario, from the ECU's factory."""
    from .control_model import ControlModelParams
    from .factory import ControllerSpecError, make_controller

    try:
        params = ControlModelParams.load(scn.resolve(scn.control_model)) if scn.control_model \
            else ControlModelParams()
        ctrl = make_controller(scn.controller, params, trip_csv)
        # the fallback runs at the controller's sample time; the PHEV rule's "on" velocity is
        # the scenario's fan limit v_max_mps (default 24 m/s, the Prius fan)
        fb_spec = {"type": "ev_rule_based" if scn.platform == "ev" else "rule_based",
                   "sample_s": float(ctrl.sample_s)}
        if scn.platform != "ev" and "v_max_mps" in scn.controller:
            fb_spec["v_max_mps"] = scn.controller["v_max_mps"]
        fallback = make_controller(fb_spec, params, trip_csv)
    except (ControllerSpecError, ValueError, OSError) as exc:
        raise ConfigError(f"{scn.name}: controller: {exc}") from None
    return ctrl, fallback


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

    def __init__(self, monitor: MessageMonitor, trigger_id: int, sample_s: float):
        self.monitor, self.trigger_id, self.sample_s = monitor, trigger_id, sample_s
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
        inputs = {name: (mon.latest(name), mon.last_valid_timestamp(name)) for name in REQUIRED if name != TRIGGER}
        inputs[TRIGGER] = (values, msg.timestamp)
        self.triggers.put(_Trigger(k, msg.timestamp, plant_time_s, inputs))


class EcuNode:
    """The ECU's loop on an already-open bus (``run(stop_event)``).

    ``controller`` is an ecu_ctrl Controller (``.sample_s``, ``.name``, optional
    ``.preview_samples`` and ``.preview_provider``); ``fallback`` the rule-based controller
    used when its solver fails.  ``ready`` is set once the first ECU_STATUS is out.
    """

    def __init__(self, bus: can.BusABC, controller, *, fallback=None, platform: str = "phev",
                 realtime_factor: float = 1.0, timeout_cycles: float = 3.0,
                 out_dir: str | Path | None = None, clock=time.time, db=None, keep_rows: bool = True,
                 on_ready=None, rt_priority: int = 0):
        if not (math.isfinite(realtime_factor) and realtime_factor > 0):
            raise ValueError(f"realtime_factor = {realtime_factor!r}: must be finite and > 0")
        self.bus, self.controller, self.fallback = bus, controller, fallback
        self.platform = platform
        self.rtf = float(realtime_factor)
        self.sample_s = float(controller.sample_s)
        self.mode = controller_mode(controller.name)
        self.db = load_database(db)
        self.monitor = MessageMonitor("ECU", self.db, realtime_factor=self.rtf, timeout_cycles=timeout_cycles)
        self.packer = Packer("ECU", self.db)
        self._receiver = _Receiver(self.monitor, self.db.get_message_by_name(TRIGGER).frame_id, self.sample_s)
        self.clock = clock
        self.out_dir = Path(out_dir) if out_dir else None
        self.keep_rows = keep_rows
        self.rt_priority = int(rt_priority)          # 0: normal scheduling
        self.rows: list[dict] = []
        self.ready = threading.Event()
        self.on_ready = on_ready
        self.stats = EcuStats(controller=controller.name, sample_s=self.sample_s, realtime_factor=self.rtf)
        self._fan_hi = signal_range("ECU_FAN_COMMAND", "FanVelocityCmd", self.db)[1]
        self._temper_hi = signal_range("ECU_FAN_COMMAND", "TemperingPowerCmd", self.db)[1]
        self._turnarounds: list[float] = []
        self._round_trips: list[float] = []
        self._last_status = (SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)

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
        notifier = can.Notifier(self.bus, [self._receiver], timeout=0.05)
        writer = CsvRows(self.out_dir / "ecu.csv", CSV_COLUMNS) if self.out_dir else None
        self._t0 = self.clock()
        try:
            self._loop(stop, writer)
        finally:
            notifier.stop()
            if writer:
                writer.close()
            self._finish()
        return self.stats

    def _loop(self, stop: threading.Event, writer) -> None:
        period = self.sample_s / self.rtf          # wall seconds per controller sample
        self.controller.reset()
        self._send_status(SolverStatus.INACTIVE, False, True, 0, 0.0, 0.0)
        self.ready.set()
        if self.on_ready:
            self.on_ready()
        next_k = None
        triggers = self._receiver.triggers
        while not stop.is_set():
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
        m, b = trig.inputs["PLANT_MEASUREMENTS"][0], trig.inputs["PLANT_BATTERY"][0]
        meas = Measurement(plant_time_s, m["ModuleTemp"], m["InletAirTemp"], b["SOC"])
        w0 = time.perf_counter()
        preview = self._preview(self.controller, plant_time_s, m["CellCurrent"])
        w1 = time.perf_counter()
        cmd: Command = self.controller.step(meas, preview)
        w2 = time.perf_counter()
        turnaround = cmd.turnaround_s if cmd.turnaround_s > 0 else w2 - w1
        used, mode, fallback = cmd, self.mode, False
        if cmd.fallback and self.fallback is not None:
            used = self.fallback.step(meas, self._preview(self.fallback, plant_time_s, m["CellCurrent"]))
            mode, fallback = "FALLBACK", True
            st.fallback_steps += 1
        fan = min(max(float(used.fan_velocity_mps), 0.0), self._fan_hi)
        temper = min(max(float(used.tempering_power_w), 0.0), self._temper_hi)
        if not (math.isfinite(fan) and math.isfinite(temper)):
            raise RuntimeError(f"controller {self.controller.name} returned a non-finite command {used}")
        sent = self._send("ECU_FAN_COMMAND", FanVelocityCmd=fan, TemperingPowerCmd=temper,
                          ControllerMode=mode, ControlStep=k % 65536)
        t_sent = self.clock()
        round_trip = t_sent - stamp
        if sent:
            st.commands_sent += 1
        if round_trip > self.sample_s / self.rtf:
            st.overruns += 1
        self._send_status(cmd.status, fallback, False, cmd.iterations, turnaround, round_trip)
        self._turnarounds.append(turnaround)
        self._round_trips.append(round_trip)
        row.update(module_temp_c=meas.module_temp_c, inlet_temp_c=meas.inlet_temp_c, current_a=m["CellCurrent"],
                   soc=meas.soc,
                   preview_current_a=float(preview.current_a[0]) if preview.current_a.size else math.nan,
                   fan_velocity_mps=fan, tempering_power_w=temper, mode=mode, status=int(cmd.status),
                   iterations=int(cmd.iterations), fallback=fallback, solver_fallback=bool(cmd.fallback),
                   turnaround_s=turnaround, step_wall_s=w2 - w0, round_trip_s=round_trip,
                   meas_reject_count=mon.reject_total(), overruns=st.overruns, cost=float(cmd.cost),
                   wall_s=t_sent - self._t0)
        self._record(writer, row)

    @staticmethod
    def _preview(controller, time_s: float, current_a: float) -> Preview:
        """The controller's preview window (as the MIL runner builds it)."""
        provider = getattr(controller, "preview_provider", None)
        n = int(getattr(controller, "preview_samples", 0) or 0)
        if provider is None or n <= 0:
            return Preview()
        provider.observe(time_s, current_a=current_a)
        return provider.window(time_s, n, float(controller.sample_s))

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
            (self.out_dir / "ecu_summary.json").write_text(json.dumps(st.__dict__, indent=1) + "\n")


# ---------------------------------------------------------------------------- main

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ecu_ctrl.node", description="ECU process of the BTMS HIL rig.")
    ap.add_argument("scenario", help="scenario YAML file")
    ap.add_argument("--trip-prediction", metavar="CSV",
                    help="trip prediction (time_s,current_a[,traction_power_w]) for a perfect preview")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help="run the loop under SCHED_FIFO priority N (1..99; needs root or CAP_SYS_NICE)")
    ap.add_argument("--out", default=".",
                    help="folder for ecu.csv, ecu_summary.json and ecu.ready (written once the ECU is on the bus; "
                         "it holds the controller's sample time in s)")
    args = ap.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        if args.rt_priority and not 1 <= args.rt_priority <= 99:
            raise ConfigError(f"--rt-priority {args.rt_priority} is out of range (allowed: 1..99)")
        scn = load_ecu_scenario(args.scenario)
        ctrl, fallback = build_controllers(scn, args.trip_prediction)
        bus = open_bus(scn.rig)
    except ConfigError as exc:
        print(f"ecu: {exc}", file=sys.stderr)
        return 2
    except BusUnavailable as exc:
        print(f"ecu: {exc}", file=sys.stderr)
        return EXIT_NO_BUS
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ready_file = out / "ecu.ready"
    ready_file.unlink(missing_ok=True)
    try:
        try:
            node = EcuNode(bus, ctrl, fallback=fallback, platform=scn.platform,
                           realtime_factor=scn.rig.realtime_factor, timeout_cycles=scn.rig.command_timeout_cycles,
                           out_dir=out, keep_rows=False, rt_priority=args.rt_priority,
                           on_ready=lambda: ready_file.write_text(f"{float(ctrl.sample_s)!r}\n"))
        except ValueError as exc:
            print(f"ecu: {exc}", file=sys.stderr)
            return 2
        print(f"ecu: {ctrl.name} every {node.sample_s:g} s on {scn.rig.interface}:{scn.rig.channel} at "
              f"{node.rtf:g}x real time", file=sys.stderr, flush=True)
        try:
            st = node.run(stop)
        except ConfigError as exc:
            print(f"ecu: {exc}", file=sys.stderr)
            return 2
    finally:
        bus.shutdown()
    print(f"ecu: stopped after {st.steps} steps; turnaround p50/p99/max {st.turnaround_p50_ms:.3f}/"
          f"{st.turnaround_p99_ms:.3f}/{st.turnaround_max_ms:.3f} ms, round trip p50/p99 "
          f"{st.round_trip_p50_ms:.3f}/{st.round_trip_p99_ms:.3f} ms, overruns {st.overruns}, "
          f"fallbacks {st.fallback_steps}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
