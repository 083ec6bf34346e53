"""The real-time plant process of the rig (the thesis's DS1006, section 5.2.2).

    btms plant SCENARIO --out DIR

:class:`PlantNode` integrates the plant at a fixed step against ABSOLUTE deadlines
(deadline_k = t0 + k * step_s / realtime_factor; it sleeps to the next deadline, so
late wake-ups never accumulate into drift), applies the latest valid ECU_FAN_COMMAND,
and sends its frames at their DBC cycle times in plant time.  Per step it records the
wake-up lateness (jitter) and whether the step's work finished after the next
deadline (an overrun); the plant never skips a step, an overrun is caught up later.

Command supervision (dbc.MessageMonitor; the loop itself reads the frames that arrived since
the previous step at each step's start -- no receive thread, so the ECU's sends wake nothing
in the plant that would preempt its step; every frame keeps its bus receive time stamp, which is
all the supervision uses): a command with a bad CRC, a counter that skips or stalls, or an out-of-range value
is rejected and counted and never changes the applied fan.  Before the first valid
command and whenever the last one is ``command_timeout_cycles`` (3) command cycles
old, the plant applies the safe command -- full cooling, ``PlantConfig.safe_fan_mps``
(EV: heater off in heating mode, full tempering power in cooling mode) -- and says so
in PLANT_STATUS (SafeFanActive, CmdTimeoutActive).

Step k at plant time t_k = k * step_s: wait for its deadline; choose the command;
send the frames due at t_k (they carry the state at t_k and the actuator applied over
[t_k, t_k + step)); record a CSV row every PLANT_MEASUREMENTS cycle; integrate one
step; then (outside the overrun check, in the step's slack) write that row and log the E2E
events.  At the end of the cycle (or duration_s) it records the final state and sends
nothing more.  Frame order within a period: MEASUREMENTS, BATTERY, trip frames, DIAG,
then STATUS last, so an ECU that triggers on PLANT_STATUS already has the period's
measurements.

Staggered frames (docs/contract.md): the period's frames go out on consecutive steps ending at
the period's boundary -- PLANT_STATUS on the boundary step (t = k * cycle, as the DBC's cycle
times say), MEASUREMENTS one step before it, BATTERY two, the trip frames three and four, DIAG
five (``plant_sim.schedule``) -- so that no step carries more than one frame where the period
has room (a period of fewer steps than frames shares the steps, in the same order; step 0 sends
them all).  Each frame
carries the state of the step it goes out on.  MEASUREMENTS and the trip frames do not depend
on the step's command, so they are packed in the slack after the previous step's physics and
the step only sends them.  The garbage collector is frozen and off for the run
(``dbc.node_runtime.gc_paused``): a collection pass in the loop costs more than a step.

Time base: ``clock`` must be the clock of the bus timestamps (time.time: SocketCAN
stamps received frames with CLOCK_REALTIME, python-can's virtual bus with time.time),
because command ages are bus-timestamp differences.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from btms_schema import BtmsError, ConfigError, PhysicsLimitError, RigError
from btms_schema.scenario import ScenarioFile
from dbc import MessageMonitor, Packer, command_period_cycle_times, cycle_time_s, load_database, signal_range
from dbc.bus import recv_queued
from dbc.node_runtime import (
    EXIT_USAGE,
    ArgumentParser,
    EventLog,
    add_node_arguments,
    install_stop_handlers,
    open_node,
    pct_ms,
    run_loop,
    stage_trace,
    write_summary,
)
from dbc.secoc import SecOcVerifier, node_key

from .config import PlantConfig, plant_config, plant_cycle
from .plant import build_plant
from .schedule import SEND_ORDER, FrameSchedule
from .trip_info import MESSAGES as TRIP_MESSAGES
from .trip_info import TripInfo

COMMAND = "ECU_FAN_COMMAND"
ROW_MESSAGE = "PLANT_MEASUREMENTS"          # one CSV row per cycle of this frame
HEAT = "PLANT_HEAT"                         # needs the plant's energy counters (PhevPlant's)
#: frames that carry nothing of the step's command: packed in the previous step's slack
PREPARED = ("PLANT_MEASUREMENTS", "TRIP_PREVIEW", "TRIP_HORIZON")
_COUNT_MAX = 65535
#: exit status of a plant run that never applied one command of the ECU (safe fan throughout)
EXIT_NO_COMMAND = 3

#: BTMS_STAGE_TRACE: one row per step (plant_stages.csv): its deadline and the wall times (the bus
#: clock) it woke, chose the command, sent its frames and finished the physics; pack_s is the time
#: spent packing the step's frames (inside the sends), frames how many it sent
TRACE_COLUMNS = ("k", "deadline", "woke", "chosen", "sent", "recorded", "stepped", "pack_s", "frames")

CSV_COLUMNS = (
    "time_s", "module_temp_c", "inlet_temp_c", "current_a", "soc", "fan_velocity_mps",
    "tempering_power_w", "cmd_fan_velocity_mps", "cmd_tempering_power_w", "cmd_step", "cmd_mode",
    "safe_fan_active", "cmd_timeout_active", "cmd_reject_count", "overruns", "lateness_max_ms",
    "actuation_delay_s", "wall_s",
)


# ------------------------------------------------------------------------- records

@dataclass
class PlantStats:
    """What one run of the plant loop measured (also written as plant_summary.json)."""

    steps: int = 0
    plant_time_s: float = 0.0
    wall_s: float = 0.0
    realtime_factor: float = 1.0
    step_s: float = 0.01
    overruns: int = 0
    overrun_episodes: int = 0       # runs of consecutive overruns: one stall of the machine counts once
    lateness_p50_ms: float = math.nan
    lateness_p99_ms: float = math.nan
    lateness_max_ms: float = math.nan
    safe_fan_steps: int = 0
    first_command_time_s: float = math.nan
    commands_applied: int = 0
    actuation_delay_p50_s: float = math.nan
    actuation_delay_max_s: float = math.nan
    cmd_accepted: int = 0
    cmd_rejects: dict = field(default_factory=dict)
    frames_sent: dict = field(default_factory=dict)
    send_errors: int = 0
    finished: bool = False          # reached the end of the cycle (False: stopped early)
    cmd_conflicts: int = 0          # sequence conflicts on ECU_FAN_COMMAND (a second sender)
    cmd_conflict_steps: int = 0     # plant steps on the safe command because of a conflict
    first_conflict_time_s: float = math.nan
    first_conflict_bus_s: float = math.nan      # its bus time stamp
    events: dict = field(default_factory=dict)       # event -> count (plant_events.csv)
    receive: dict = field(default_factory=dict)      # dbc.node_runtime.receive_report
    cpus: list = field(default_factory=list)                 # the CPUs it ran on (btms hil pins one each)
    plant_kernel: str = "python"    # the physics step that ran: c (plant_sim._plantkernel) or python
    stopped: str = ""               # the plant left its model's validity range: what, and when
    gc: dict = field(default_factory=dict)           # dbc.node_runtime.gc_paused: what piled up meanwhile
    cpu_latency: dict = field(default_factory=dict)  # dbc.node_runtime.cpu_latency_held (rt runs): held or why not


# ---------------------------------------------------------------------------- node

class PlantNode:
    """The plant's real-time loop on an already-open bus.

    ``plant`` is a ``build_plant`` object; ``clock`` returns seconds in the bus-timestamp
    time base.  ``run(stop_event)`` returns :class:`PlantStats`; ``rows`` keeps the
    recorded rows (also streamed to ``out_dir/plant.csv`` when given).
    """

    def __init__(self, bus: can.BusABC, plant, cfg: PlantConfig, *, platform: str = "phev",
                 realtime_factor: float = 1.0, command_cycle_s: float | None = None,
                 timeout_cycles: float = 3.0, duration_s: float = 0.0, out_dir: str | Path | None = None,
                 clock=time.time, sleep=time.sleep, db=None, keep_rows: bool = True, rt_priority: int = 0,
                 echo_events: bool = True, verifier=None):
        self.bus, self.plant, self.cfg = bus, plant, cfg
        self.platform = platform
        self.rtf = float(realtime_factor)
        self.db = load_database(db)
        self.step_s = float(cfg.step_s)
        self._step_us = round(self.step_s * 1e6)
        self._cycles_us = {}
        # the frames this plant sends: every plant message of the DBC, PLANT_HEAT where the plant keeps
        # its heat balance (the EV and FMU plants have no energy counters)
        self._sends = tuple(n for n in SEND_ORDER if n != HEAT or hasattr(plant, "joule_energy_j"))
        for name in self._sends:
            cyc_us = round(cycle_time_s(name, self.db) * 1e6)
            if cyc_us % self._step_us:
                raise ConfigError(f"plant.step_s = {self.step_s:g} s must divide the {name} cycle "
                                  f"time {cyc_us / 1e6:g} s (the plant sends frames on its steps); "
                                  f"allowed e.g. 0.001, 0.005, 0.01, 0.02, 0.025, 0.05, 0.1")
            self._cycles_us[name] = cyc_us
        self._schedule = FrameSchedule(self._step_us, self._cycles_us, self._sends)
        self.command_cycle_s = float(command_cycle_s or cycle_time_s(COMMAND, self.db))
        ecu_cycles = command_period_cycle_times(self.command_cycle_s, receiver="PLANT", db=self.db)
        self.monitor = MessageMonitor("PLANT", self.db, realtime_factor=self.rtf, cycle_times_s=ecu_cycles,
                                      timeout_cycles=timeout_cycles)
        self.packer = Packer("PLANT", self.db)
        self.verifier = verifier             # dbc.secoc.SecOcVerifier: apply only authenticated commands
        self._cmd_msg = self.db.get_message_by_name(COMMAND)
        end = plant.duration_s if not duration_s else min(plant.duration_s, duration_s)
        self.n_steps = int(round(end / self.step_s))
        self.clock, self.sleep = clock, sleep
        self.out_dir = Path(out_dir) if out_dir else None
        self.keep_rows = keep_rows
        self.rt_priority = int(rt_priority)          # 0: normal scheduling
        self.rows: list[dict] = []
        self.stats = PlantStats(realtime_factor=self.rtf, step_s=self.step_s)
        self.events = EventLog("plant", self.out_dir / "plant_events.csv" if self.out_dir else None,
                               echo=echo_events)
        self._t0 = clock()
        self._ranges = {}
        self._heat_last = None                       # (plant time, energies) of the last PLANT_HEAT
        self._trip_setup()
        self.trace = stage_trace(TRACE_COLUMNS)      # None unless BTMS_STAGE_TRACE=1 (benchmarks)
        self._pack_s = 0.0

    def due(self, k: int) -> tuple[str, ...]:
        """The frames step ``k`` sends (step 0: every message, the start-up burst)."""
        return self._schedule.due(k) if k < self.n_steps else ()

    # -- safe command
    def safe_command(self) -> tuple[float, float]:
        """(fan m/s, tempering W) applied without a valid command: full cooling."""
        if self.platform == "ev":
            return 0.0, (self.cfg.tempering_max_w if self.cfg.tempering_mode == "cooling" else 0.0)
        return self.cfg.safe_fan_mps, 0.0

    # -- trip information (vehicle bus)
    def _trip_setup(self) -> None:
        tp = self.plant.trip_profile
        self._power = np.asarray(tp.traction_power_w, dtype=float)
        self._trip = TripInfo(tp, self.db)          # TRIP_PREVIEW / TRIP_HORIZON (plant_sim.trip_info)

    def _clamp(self, msg: str, sig: str, value: float) -> float:
        """Sensor-style saturation at the signal's DBC range (a frame can always be packed)."""
        key = (msg, sig)
        if key not in self._ranges:
            self._ranges[key] = signal_range(msg, sig, self.db)
        lo, hi = self._ranges[key]
        return lo if not value >= lo else hi if value > hi else value    # NaN -> lo

    # -- frames
    def _frame(self, name: str, t_s: float, meas, applied, flags, diag) -> dict:
        c = self._clamp
        if name == "PLANT_MEASUREMENTS":
            return dict(ModuleTemp=c(name, "ModuleTemp", meas.module_temp_c),
                        InletAirTemp=c(name, "InletAirTemp", meas.inlet_temp_c),
                        CellCurrent=c(name, "CellCurrent", meas.current_a))
        if name == "PLANT_BATTERY":
            k = min(int(t_s + 1e-9), len(self._power) - 1)
            power = self._power[k] + (applied[1] if self.platform == "ev" else 0.0)
            return dict(SOC=c(name, "SOC", meas.soc), BatteryPower=c(name, "BatteryPower", power),
                        TemperingPowerApplied=c(name, "TemperingPowerApplied", applied[1]))
        if name in TRIP_MESSAGES:
            return self._trip.signals(name, t_s)
        if name == HEAT:
            gen, rej = self._heat_flows(t_s)
            return dict(HeatGenerated=c(name, "HeatGenerated", gen), HeatRejected=c(name, "HeatRejected", rej))
        if name == "PLANT_DIAG":
            return dict(CmdRejectCount=min(diag[0], _COUNT_MAX), PlantOverruns=min(diag[1], _COUNT_MAX),
                        StepJitterMax=c(name, "StepJitterMax", diag[2]))
        if name == "PLANT_STATUS":
            return dict(PlantTime=c(name, "PlantTime", t_s),
                        FanVelocityApplied=c(name, "FanVelocityApplied", applied[0]),
                        SafeFanActive=int(flags[0]), CmdTimeoutActive=int(flags[1]))
        raise NotImplementedError(f"{name}: the DBC gives the plant this message but PlantNode._frame "
                                  f"builds no frame for it (plant_sim/node.py)")

    def _heat_flows(self, t_s: float) -> tuple[float, float]:
        """(generated, rejected) heat in W: the means since PLANT_HEAT's previous frame, from the
        increase of the plant's energy counters over the plant time between (0 in the first)."""
        p = self.plant
        energy = (p.joule_energy_j, p.transferred_energy_j)
        t0, e0 = self._heat_last or (t_s, energy)
        self._heat_last = (t_s, energy)
        dt = t_s - t0
        return ((energy[0] - e0[0]) / dt, (energy[1] - e0[1]) / dt) if dt > 0 else (0.0, 0.0)

    def _message(self, name: str, signals: dict) -> can.Message:
        return can.Message(arbitration_id=self._ids[name], is_extended_id=False,
                           data=self.packer.pack(name, **signals).data)

    def _prepare(self, k: int) -> None:
        """In step k-1's slack: pack step k's frames that need no command (the state is already
        the state at t_k)."""
        prepared = self._prepared
        meas = None
        for name in self.due(k):
            if name in PREPARED:
                if meas is None:
                    meas = self.plant.measurement()
                prepared[name] = self._message(name, self._frame(name, k * self._step_us / 1e6, meas,
                                                                 None, None, None))

    def _send(self, name: str, signals: dict | None) -> None:
        msg = self._prepared.pop(name, None)
        if msg is None:
            if self.trace is not None:
                t = self.clock()
                msg = self._message(name, signals)
                self._pack_s += self.clock() - t
            else:
                msg = self._message(name, signals)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats.send_errors += 1        # e.g. ENOBUFS on a full SocketCAN queue
            return
        self.stats.frames_sent[name] = self.stats.frames_sent.get(name, 0) + 1

    # -- loop
    def run(self, stop_event: threading.Event | None = None) -> PlantStats:
        stop = stop_event or threading.Event()
        # no receive thread: the loop reads its frames at each step (_receive)
        self._listener = self.monitor if self.verifier is None else _Authenticated(self)
        self._ids = {n: self.db.get_message_by_name(n).frame_id for n in self._sends}
        self._prepared: dict[str, can.Message] = {}
        run_loop(self, lambda writer: self._loop_in_range(stop, writer), self.out_dir and self.out_dir / "plant.csv",
                 CSV_COLUMNS)
        return self.stats

    def _loop_in_range(self, stop: threading.Event, writer) -> None:
        try:
            self._loop(stop, writer)
        except PhysicsLimitError as exc:       # out of the model's range: stop there, the record kept
            self.stats.stopped = f"plant left its model's validity range at t = {self.stats.plant_time_s:.2f} s: {exc}"

    def _loop(self, stop: threading.Event, writer) -> None:
        plant, st, clock, trace = self.plant, self.stats, self.clock, self.trace
        wall_step = self.step_s / self.rtf
        lateness = self._lateness = np.full(self.n_steps + 1, np.nan)
        delays = self._delays = []
        cycles, step_us = self._cycles_us, self._step_us
        row_cycle = cycles[ROW_MESSAGE]
        due, prepared = self.due, self._prepared
        safe = self.safe_command()
        last_step = None
        last_over = -2                  # the last step that overran
        row_late = diag_late = 0.0
        delay = math.nan
        t0 = self._t0 = clock()
        for k in range(self.n_steps + 1):
            if stop.is_set():
                return
            deadline = t0 + k * wall_step
            now = clock()
            if now < deadline:
                self.sleep(deadline - now)
                now = clock()
            late = max(now - deadline, 0.0)
            lateness[k] = late
            self._receive()
            row_late, diag_late = max(row_late, late), max(diag_late, late)
            t_us = k * step_us
            t_s = t_us / 1e6
            st.steps, st.plant_time_s = k, t_s
            self._step_clock = (t_s, now)

            # the command for this step: latest valid, else the safe command
            values = self._command(now)
            if values is None:
                applied, cmd_step, mode, timed_out = safe, -1, -1, True
                st.safe_fan_steps += 1
                if self.monitor.in_conflict(COMMAND, now):
                    st.cmd_conflict_steps += 1
            else:
                applied = (min(max(values["FanVelocityCmd"], 0.0), self.cfg.fan_max_mps),
                           min(max(values["TemperingPowerCmd"], 0.0), self.cfg.tempering_max_w))
                cmd_step, mode, timed_out = int(values["ControlStep"]), int(values["ControllerMode"]), False
                if cmd_step != last_step:
                    # plant time from the command's sample to its first application
                    k_cmd = cmd_step + 65536 * round((t_s / self.command_cycle_s - cmd_step) / 65536)
                    delay = t_s - k_cmd * self.command_cycle_s
                    delays.append(delay)
                    st.commands_applied += 1
                    if math.isnan(st.first_command_time_s):
                        st.first_command_time_s = t_s
                    last_step = cmd_step
            meas = plant.measurement()
            if trace is not None:
                t_chosen, self._pack_s, n_frames = clock(), 0.0, 0
            if k == self.n_steps:                 # end of the cycle: record, send nothing more
                self._end_wall = now              # the schedule's end: teardown after it is not lateness
                if writer or self.keep_rows:
                    self._row(writer, t_s, meas, applied, values, cmd_step, mode, timed_out, row_late, delay, now)
                st.finished = True
                return

            flags = (timed_out, timed_out)
            for name in due(k):
                diag = None
                if name == "PLANT_DIAG":
                    diag = (self.monitor.reject_total(COMMAND), st.overruns, diag_late * 1e3)
                    diag_late = 0.0
                self._send(name, None if name in prepared else
                           self._frame(name, t_s, meas, applied, flags, diag))
                if trace is not None:
                    n_frames += 1
            if trace is not None:
                t_sent = clock()
            row = None
            if t_us % row_cycle == 0:
                row = self._row(None, t_s, meas, applied, values, cmd_step, mode, timed_out, row_late, delay, now)
                row_late = 0.0
            if trace is not None:
                t_rec = clock()

            plant.step(self.step_s, fan_velocity_mps=applied[0], tempering_power_w=applied[1])
            done = clock()
            if done > deadline + wall_step:
                st.overruns += 1
                st.overrun_episodes += last_over != k - 1
                last_over = k
            if trace is not None:
                trace.add(k, deadline, now, t_chosen, t_sent, t_rec, done, self._pack_s, n_frames)
            # bookkeeping after the step's real-time work, in its slack before the next deadline (a
            # spill-over shows as the next step's lateness): the CSV row's write (~0.1 ms, once per
            # frame period, i.e. in the steps that also send the frames) and the E2E event log
            if row is not None and writer:
                writer.write(row)
            if k % 10 == 0:
                self._drain_events()
            self._prepare(k + 1)

    #: frames read per step at most (a flood cannot stall the loop; the rest waits for the next step)
    RECEIVE_MAX = 64

    def _receive(self) -> None:
        """The frames that arrived since the previous step, read on this thread at the step's
        start: the ECU's sends wake no receive thread of the plant (they would preempt its step),
        and every frame still carries its bus receive time stamp, which is all the command's
        supervision uses.  Before ``_step_clock`` moves on, so a frame is judged against the step
        that was current when it arrived (SecOC freshness)."""
        on_frame = self._listener.on_message_received
        try:
            for msg in recv_queued(self.bus, self.RECEIVE_MAX):
                on_frame(msg)
        except can.CanError as exc:
            raise RigError(f"the CAN receive failed: {type(exc).__name__}: {exc}") from exc

    def _row(self, writer, t_s, meas, applied, values, cmd_step, mode, timed_out, late_s, delay, now):
        row = dict(time_s=t_s, module_temp_c=meas.module_temp_c, inlet_temp_c=meas.inlet_temp_c,
                   current_a=meas.current_a, soc=meas.soc, fan_velocity_mps=applied[0],
                   tempering_power_w=applied[1],
                   cmd_fan_velocity_mps=values["FanVelocityCmd"] if values else math.nan,
                   cmd_tempering_power_w=values["TemperingPowerCmd"] if values else math.nan,
                   cmd_step=cmd_step, cmd_mode=mode, safe_fan_active=timed_out, cmd_timeout_active=timed_out,
                   cmd_reject_count=self.monitor.reject_total(COMMAND), overruns=self.stats.overruns,
                   lateness_max_ms=late_s * 1e3, actuation_delay_s=delay, wall_s=now - self._t0)
        if self.keep_rows:
            self.rows.append(row)
        if writer:
            writer.write(row)
        return row

    def _command(self, now: float) -> dict | None:
        """The command to apply: the latest valid one; with the SecOC profile the latest
        AUTHENTICATED one (its MAC frame's bus time counts for the timeout), and never while the
        command ID is in a sequence conflict."""
        mon = self.monitor
        if self.verifier is None:
            return mon.latest(COMMAND) if mon.is_valid(COMMAND, now) else None
        auth = self.verifier.authenticated
        if auth is None or mon.in_conflict(COMMAND, now) or now - auth[1] >= mon.timeout_s(COMMAND) - 1e-9:
            return None
        return self._cmd_msg.decode(auth[0], decode_choices=False, scaling=True)

    def plant_time_of(self, bus_time_s: float) -> float:
        """Plant time at a bus time, from the current step (the loop may lag its deadlines)."""
        t_s, now = getattr(self, "_step_clock", (0.0, self._t0))
        return t_s + (bus_time_s - now) * self.rtf

    def _drain_events(self) -> None:
        """Log the command's E2E transitions; a sequence conflict (a second sender on
        ECU_FAN_COMMAND) gets its own line and summary fields: the plant is then on its safe
        command (the monitor invalidates the command at once) until the ID is quiet for a timeout."""
        for ev in self.monitor.drain_events():
            t = self.plant_time_of(ev.timestamp_s)
            self.events.log(ev.timestamp_s, t, ev.message, ev.event, ev.detail)
            if ev.event == "conflict" and ev.message == COMMAND:
                st = self.stats
                st.cmd_conflicts += 1
                if math.isnan(st.first_conflict_time_s):
                    st.first_conflict_time_s, st.first_conflict_bus_s = t, ev.timestamp_s
                self.events.log(ev.timestamp_s, t, "PLANT", "command_conflict",
                                "a second sender on ECU_FAN_COMMAND: safe command until the ID is quiet "
                                "for a command timeout")

    def _finish(self) -> None:
        self._drain_events()
        st = self.stats
        lat = getattr(self, "_lateness", np.zeros(0))
        lat = lat[np.isfinite(lat)]
        end = getattr(self, "_end_wall", None)          # set when the cycle's last step began
        st.wall_s = (end if end is not None else self.clock()) - getattr(self, "_t0", self.clock())
        st.lateness_p50_ms, st.lateness_p99_ms = pct_ms(lat, 50), pct_ms(lat, 99)
        st.lateness_max_ms = float(lat.max() * 1e3) if lat.size else math.nan
        d = np.asarray(getattr(self, "_delays", []), dtype=float)
        if d.size:
            st.actuation_delay_p50_s, st.actuation_delay_max_s = float(np.median(d)), float(d.max())
        st.cmd_accepted = self.monitor.accepted(COMMAND)
        st.cmd_rejects = self.monitor.rejects(COMMAND)
        st.events = dict(self.events.counts)
        st.plant_kernel = getattr(self.plant, "kernel", "python")
        write_summary(self, "plant", **({} if self.verifier is None else {"secoc": dict(self.verifier.counts)}))


class _Authenticated(can.Listener):
    """The plant's receive path with the SecOC profile: the E2E check first, then every accepted
    command and MAC frame to the verifier (freshness judged against the plant's own sample)."""

    def __init__(self, node: PlantNode):
        self.node = node

    def on_message_received(self, msg: can.Message) -> None:
        node = self.node
        if node.monitor.update_from_message(msg) is None:
            return
        t_s = getattr(node, "_step_clock", (0.0, 0.0))[0]
        node.verifier.observe(msg.arbitration_id, bytes(msg.data), msg.timestamp,
                              expected_freshness=int(t_s / node.command_cycle_s + 1e-6))


def secoc_verifier(key_file: str, scn: ScenarioFile | None = None, db=None):
    """The plant's authenticated-command verifier of a key file ('' = profile off)."""
    key = node_key(key_file, scn)
    return None if key is None else SecOcVerifier(key, db)


# ---------------------------------------------------------------------------- main

def build_node(scn: ScenarioFile, bus: can.BusABC, out_dir=None, **kwargs) -> PlantNode:
    """The scenario's plant on its cycle, ready to run on ``bus``; the ECU's command period is
    the scenario's ``rig.command_period_s`` (the same key the ECU reads)."""
    cfg = plant_config(scn)
    plant = build_plant(cfg, plant_cycle(scn), scn.base_dir)
    return PlantNode(bus, plant, cfg, platform=scn.platform, realtime_factor=scn.rig.realtime_factor,
                     command_cycle_s=scn.command_period_s, timeout_cycles=scn.rig.command_timeout_cycles,
                     out_dir=out_dir, **kwargs)    # the cycle is already truncated to duration_s


def main(argv=None, prog: str = "btms plant") -> int:
    ap = ArgumentParser(prog=prog, description="Real-time plant process of the BTMS HIL rig.")
    add_node_arguments(ap, outputs="plant.csv and plant_summary.json", secoc="apply only commands authenticated")
    args = ap.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        # the plant's section checked before the bus is touched
        scn, _, key, bus = open_node(args, "PLANT", plant_config)
        verifier = None if key is None else SecOcVerifier(key)
    except BtmsError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        node = build_node(scn, bus, out_dir=args.out, keep_rows=False, rt_priority=args.rt_priority,
                          verifier=verifier)
        print(f"{prog}: {scn.name} on {scn.rig.interface}:{scn.rig.channel}, {node.n_steps} steps of "
              f"{node.step_s:g} s at {node.rtf:g}x real time", file=sys.stderr, flush=True)
        st = node.run(stop)
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        bus.shutdown()
    print(f"{prog}: {'finished' if st.finished else 'stopped'} at t = {st.plant_time_s:g} s; overruns "
          f"{st.overruns}, lateness p50/p99/max {st.lateness_p50_ms:.3f}/{st.lateness_p99_ms:.3f}/"
          f"{st.lateness_max_ms:.3f} ms, command rejects {sum(st.cmd_rejects.values())}",
          file=sys.stderr, flush=True)
    if st.commands_applied == 0 and st.finished:
        print(f"{prog}: no command of the ECU was ever applied: the safe fan ran on every step "
              f"(is the ECU on {scn.rig.interface}:{scn.rig.channel}?)", file=sys.stderr, flush=True)
        return EXIT_NO_COMMAND
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m plant_sim.node"))
