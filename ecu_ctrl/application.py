"""The ECU application: everything the ECU decides in one sample, in one place.

MIL (``btms_hil.mil``) and the ECU node (``ecu_ctrl.node``) both call
:meth:`EcuApplication.step`, so the only difference between MIL and HIL is the transport (a
function call vs frames on a bus) and their comparison measures the rig alone.

One sample: the trip-prediction provider observes the measured load and gives the preview
window; the controller returns its command; the fallback policy decides what is applied;
the command is clamped to the DBC's signal range; the ControllerMode is the controller's
(or FALLBACK).

Fallback policy (one rule, for every controller):

* status OK / INACTIVE / MAX_ITER with a finite command: the controller's command is applied
  (at the iteration limit the NMPC returns its iterate or, when that is worse, the shifted
  previous plan -- still a model-based command; ``solver_fallback`` reports the latter);
* status INFEASIBLE / FAILED, or a non-finite command: the solver produced nothing usable; the
  rule-based thermostat at the same sample time produces this sample's command, ControllerMode
  FALLBACK, FallbackActive set.

Degraded mode (:meth:`EcuApplication.degraded`): when a measurement the controller needs is
missing (timed out, in a sequence conflict, never received), the controller is not run and
the ECU still commands, conservatively: the thermostat's safe command -- the PHEV fan at the
thermostat's 'on' velocity (v_max, full cooling, the plant's own safe fan by default), the EV
heater off -- with ControllerMode FALLBACK.  The node sends it with MeasTimeoutActive = 1.

Time is passed in (the measurement's plant time); nothing here reads a clock except to time
the controller (turnaround, the thesis's definition: solver wall time).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from btms_schema.errors import SolverError
from dbc import signal_range

from .controller import Command, Controller, Measurement, Preview, SolverStatus
from .registry import ControllerSpec, build_controller, fallback_spec

_UNUSABLE = (SolverStatus.INFEASIBLE, SolverStatus.FAILED)


@dataclass(frozen=True)
class EcuInputs:
    """What the ECU measured for one sample (plant time, sensors, load)."""

    time_s: float
    module_temp_c: float
    inlet_temp_c: float
    current_a: float
    soc: float = math.nan


@dataclass(frozen=True)
class EcuOutput:
    """The command of one sample and what produced it."""

    fan_velocity_mps: float
    tempering_power_w: float
    mode: str                   # DBC ControllerMode name
    status: SolverStatus        # the controller's status (also when the fallback produced the command)
    iterations: int
    fallback: bool              # the thermostat produced this command (FallbackActive)
    solver_fallback: bool       # the controller flagged its own command as a fallback
    turnaround_s: float         # controller wall time (solver time when it reports one)
    step_wall_s: float          # preview + controller + policy
    cost: float
    preview_current_a: float    # first preview sample (NaN without preview)
    preview_outside: bool = False   # the sample's time lies outside the trip prediction (ends held)
    degraded: str = ""          # why the controller was not run (degraded mode), "" when it was


class EcuApplication:
    """Controller + fallback + preview + clamping + mode: ``step(inputs) -> EcuOutput``."""

    def __init__(self, controller: Controller, fallback: Controller | None, *, db=None):
        self.controller, self.fallback = controller, fallback
        self.sample_s = float(controller.sample_s)
        self.name = controller.name
        self._fan_hi = signal_range("ECU_FAN_COMMAND", "FanVelocityCmd", db)[1]
        self._temper_hi = signal_range("ECU_FAN_COMMAND", "TemperingPowerCmd", db)[1]
        self.fallback_steps = 0

    @classmethod
    def from_spec(cls, spec: ControllerSpec, params=None, trip=None, *, db=None) -> "EcuApplication":
        """The application of a validated controller spec (``ecu_ctrl.registry``)."""
        return cls(build_controller(spec, params, trip), build_controller(fallback_spec(spec), params), db=db)

    @property
    def safe_command(self) -> tuple[float, float]:
        """(fan m/s, tempering W) of the degraded mode: the PHEV thermostat's 'on' velocity,
        the EV heater off."""
        fan = float(getattr(self.fallback, "v_on_mps", getattr(self.controller, "v_on_mps", 0.0)))
        if getattr(self.controller, "platform", None) == "ev" or hasattr(self.fallback, "power_w"):
            fan = 0.0
        return min(max(fan, 0.0), self._fan_hi), 0.0

    def degraded(self, time_s: float, reason: str) -> EcuOutput:
        """The command of a sample whose required measurements are missing (see the module
        doc): the controller is not stepped, so its state is not fed a stale measurement."""
        fan, temper = self.safe_command
        return EcuOutput(fan, temper, "FALLBACK", SolverStatus.INACTIVE, 0, True, False, 0.0, 0.0, math.nan,
                         math.nan, False, reason or "degraded")

    def preview_outside(self, time_s: float) -> bool:
        """True when ``time_s`` lies outside the controller's trip prediction (its ends are held)."""
        provider = self.controller.preview_provider
        lo, hi = getattr(provider, "start_time_s", None), getattr(provider, "end_time_s", None)
        if lo is None or hi is None or not int(self.controller.preview_samples or 0):
            return False
        return not (lo - 1e-9 <= time_s <= hi + 1e-9)

    def reset(self) -> None:
        self.controller.reset()
        if self.fallback is not None:
            self.fallback.reset()
        self.fallback_steps = 0

    @staticmethod
    def _preview(ctrl: Controller, x: EcuInputs) -> Preview:
        provider, n = ctrl.preview_provider, int(ctrl.preview_samples or 0)
        if provider is None or n <= 0:
            return Preview()
        provider.observe(x.time_s, current_a=x.current_a)
        return provider.window(x.time_s, n, float(ctrl.sample_s))

    def _clamp(self, cmd: Command) -> tuple[float, float]:
        fan = min(max(float(cmd.fan_velocity_mps), 0.0), self._fan_hi)
        temper = min(max(float(cmd.tempering_power_w), 0.0), self._temper_hi)
        return fan, temper

    def step(self, x: EcuInputs) -> EcuOutput:
        meas = Measurement(x.time_s, x.module_temp_c, x.inlet_temp_c, x.soc)
        w0 = time.perf_counter()
        preview = self._preview(self.controller, x)
        w1 = time.perf_counter()
        cmd = self.controller.step(meas, preview)
        w2 = time.perf_counter()
        turnaround = cmd.turnaround_s if cmd.turnaround_s > 0 else w2 - w1
        used, mode, fallback = cmd, self.controller.mode, False
        finite = math.isfinite(cmd.fan_velocity_mps) and math.isfinite(cmd.tempering_power_w)
        if (cmd.status in _UNUSABLE or not finite) and self.fallback is not None:
            used = self.fallback.step(meas, self._preview(self.fallback, x))
            mode, fallback = "FALLBACK", True
            self.fallback_steps += 1
        fan, temper = self._clamp(used)
        if not (math.isfinite(fan) and math.isfinite(temper)):
            raise SolverError(f"{self.name}: non-finite command {used} at t = {x.time_s:g} s and no fallback")
        return EcuOutput(fan, temper, mode, cmd.status, int(cmd.iterations), fallback, bool(cmd.fallback),
                         turnaround, time.perf_counter() - w0, float(cmd.cost),
                         float(preview.current_a[0]) if preview.current_a.size else math.nan,
                         self.preview_outside(x.time_s))
