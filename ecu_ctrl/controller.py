"""The one interface every BTMS controller implements.

A controller sees only what a real ECU has: the measured module temperature, the
inlet (cabin) air temperature, the time, the SOC (EV) and the load preview that the
trip prediction provides.  It never reads plant internals.  It keeps its own state
(warm start, integrator, hysteresis) and is reset between runs.

Time is passed in; no controller reads a clock except to measure its own
turnaround (solver wall time, the thesis's definition), which it reports in the
Command it returns.
"""
from __future__ import annotations

import abc
import enum
from dataclasses import dataclass, field

import numpy as np


class SolverStatus(enum.IntEnum):
    """Status of one controller step (sent in the ECU status frame)."""

    OK = 0            # solved to tolerance (or a non-optimising controller)
    INACTIVE = 1      # below the activation temperature: fan off, no solve
    MAX_ITER = 2      # iteration limit reached, iterate returned (still feasible for the box)
    INFEASIBLE = 3    # solver reported infeasibility -> fallback command used
    FAILED = 4        # solver error / NaN -> fallback command used


@dataclass(frozen=True)
class Measurement:
    """What the ECU measures at one sample."""

    time_s: float
    module_temp_c: float
    inlet_temp_c: float
    soc: float = float("nan")


@dataclass(frozen=True)
class Preview:
    """Trip prediction over the horizon, one value per controller sample.

    Element 0 is the sample that starts now.  ``current_a`` is the predicted cell
    current (A, discharge positive) for the PHEV; ``traction_power_w`` the predicted
    battery traction power (W) for the EV.  Arrays may be shorter than the
    horizon near the end of a trip; controllers hold the last value.
    """

    current_a: np.ndarray = field(default_factory=lambda: np.zeros(0))
    traction_power_w: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: first sample not covered by the trip information (the tail from here on is a documented
    #: continuation, not a prediction); None = the whole window is covered or the provider
    #: does not say
    outside_from: int | None = None


@dataclass(frozen=True)
class Command:
    """A controller's output for one sample."""

    fan_velocity_mps: float = 0.0
    tempering_power_w: float = 0.0
    status: SolverStatus = SolverStatus.OK
    iterations: int = 0
    fallback: bool = False
    turnaround_s: float = 0.0   # solver wall time of this step
    cost: float = float("nan")  # optimal cost of the step's problem (optimising controllers)


class Controller(abc.ABC):
    """Base class: ``step`` once per sample, ``reset`` between runs."""

    #: controller sample time (s)
    sample_s: float = 1.0
    #: short name used in logs and plots
    name: str = "controller"
    #: the DBC's ControllerMode value sent with this controller's commands
    mode: str = "OFF"
    #: samples of preview each step wants (0: none) and where they come from (window/observe)
    preview_samples: int = 0
    preview_provider = None

    def reset(self) -> None:  # noqa: B027 - a no-op default: stateless controllers need none
        """Forget internal state (warm start, integrator, hysteresis)."""

    @abc.abstractmethod
    def step(self, meas: Measurement, preview: Preview) -> Command:
        """Return the command for the sample that starts at ``meas.time_s``."""
