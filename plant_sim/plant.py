"""The plant a rig runs: thermal model + electrical model + the drive cycle's battery load.

This is what the real-time plant process (the thesis's DS1006) steps at its fixed
rate and what the MIL runner steps in one process.  One interface for both
platforms:

    plant.step(dt_s, fan_velocity_mps=..., tempering_power_w=...)
    plant.measurement() -> PlantMeasurement   (what the plant's sensors report)
    plant.trip_profile  -> TripProfile        (the trip's 1 Hz load, for a perfect preview)

PHEV: the powertrain turns the drive cycle into the cell-current profile once, at
the initial temperature (1 Hz, zero-order hold within each second, so the 10 ms
rig and the 1 s MIL apply the same charge); the Joule heat uses the cell
resistance at the live SOC and module temperature.  EV: the traction power
profile drives the RAV4 EV pack model (eq. 3.33 adds the tempering power).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np

from btms_schema import ConfigError

from .config import PlantConfig, plant_kernel_choice
from .drive_cycles import DriveCycle
from .electrical import CellElectricalModel
from .ev import EvPlant, ev_traction_power_w
from .fmu_plant import FmuPlant
from .measurement import PlantMeasurement
from .parameter_sets import PlantParameterSet, load_parameter_set
from .params import PRIUS_PHV_POWERTRAINS, RAV4_EV_THERMAL
from .thermal import AutonomieThermalModel, ModuleThermalModel
from .vehicle import Powertrain


@dataclass(frozen=True)
class TripProfile:
    """The trip's 1 Hz load: what a perfect trip prediction would hand the ECU."""

    time_s: np.ndarray
    current_a: np.ndarray
    traction_power_w: np.ndarray
    speed_mps: np.ndarray
    grade_rad: np.ndarray

    def to_csv(self, path) -> None:
        data = np.column_stack([self.time_s, self.current_a, self.traction_power_w])
        np.savetxt(path, data, delimiter=",", header="time_s,current_a,traction_power_w",
                   comments="", fmt="%.17g")   # full precision: MIL and the HIL's ECU use the same numbers


def _zoh_index(time_s: float, n: int) -> int:
    """Index of the 1 Hz sample that holds at ``time_s`` (-1 once the trip is over)."""
    k = int(math.floor(time_s + 1e-9))
    return k if k < n else -1


class PhevPlant:
    """Prius Plug-in module (high-fidelity or Autonomie thermal model) on a drive cycle."""

    def __init__(self, cfg: PlantConfig, cycle: DriveCycle, powertrain: Powertrain | None = None,
                 parameter_set: PlantParameterSet | None = None):
        """``parameter_set`` overrides ``cfg.parameters`` (the calibration tries candidate sets)."""
        self.cfg = cfg
        self.cycle = cycle
        pset = parameter_set or load_parameter_set(cfg.parameters)
        self.parameter_set = pset
        # the set applies to the high-fidelity module; the Autonomie model keeps its own calibration
        self.thermal = ModuleThermalModel(pset.module) if cfg.model == "high_fidelity" else AutonomieThermalModel()
        self._resistance_factor = cfg.resistance_factor * pset.resistance_factor
        pack, strategy = PRIUS_PHV_POWERTRAINS[cfg.powertrain]
        self.powertrain = powertrain or Powertrain(pack=pack, strategy=strategy,
                                                   energy_management=cfg.energy_management)
        self.cell: CellElectricalModel = self.powertrain.cell
        self.load = self.powertrain.current_profile(cycle, cfg.initial_soc, cfg.initial_temp_c)
        self._current = self.load.current_a.tolist()
        self._q_as = 3600.0 * self.cell.capacity_ah
        self.trip_profile = TripProfile(self.load.time_s, self.load.current_a, self.load.power_w,
                                        cycle.speed_mps, cycle.grade_rad)
        self.time_s = 0.0
        self.temp_c = cfg.initial_temp_c
        self.soc = cfg.initial_soc
        self.fan_velocity_mps = 0.0
        self.joule_energy_j = 0.0
        self.transferred_energy_j = 0.0
        self._kernel = self._load_kernel(plant_kernel_choice(cfg.kernel))
        self.kernel = "python" if self._kernel is None else self._kernel.name

    def _load_kernel(self, choice: str):
        """The compiled step (plant_sim._plantkernel) for the high-fidelity model; None: Python."""
        if choice == "python" or not isinstance(self.thermal, ModuleThermalModel):
            if choice == "c":
                raise ConfigError(f"plant.kernel: 'c' covers the high_fidelity model only (model is "
                                  f"{self.cfg.model}; allowed: auto, python)")
            return None
        try:
            from ._plantkernel import PlantKernel

            return PlantKernel(self.thermal, self.cell, self._resistance_factor)
        except (ImportError, OSError) as exc:
            if choice == "c":
                first = (str(exc).splitlines() or [type(exc).__name__])[0]      # one line: not the compiler's log
                raise ConfigError(f"plant.kernel: plant kernel 'c' is unavailable: {first} "
                                  f"(allowed: auto, python)") from exc
            warnings.warn(f"compiled plant kernel unavailable, using the Python model: {exc}", RuntimeWarning,
                          stacklevel=3)
            return None

    def scale_current(self, factor: float) -> None:
        """Multiply the trip's cell current by ``factor`` before the run (the Joule heat by
        factor^2): the sensitivity study of which current scales a thesis contrast admits
        (btms_hil.current_scale).  The powertrain's record (``load``) stays as the car drives."""
        if not (math.isfinite(factor) and factor >= 0.0) or self.time_s:
            raise ValueError(f"scale_current({factor!r}): a finite factor >= 0, before the first step")
        self._current = [factor * i for i in self._current]

    @property
    def duration_s(self) -> float:
        return float(len(self._current))

    def current_at(self, time_s: float) -> float:
        k = _zoh_index(time_s, len(self._current))
        return self._current[k] if k >= 0 else 0.0

    def step(self, dt_s: float, fan_velocity_mps: float = 0.0, tempering_power_w: float = 0.0, *,
             current_a: float | None = None, inlet_temp_c: float | None = None) -> None:
        """Advance ``dt_s`` with the fan command held; the actuator clips it to [0, fan_max].
        ``current_a`` / ``inlet_temp_c`` replace the drive cycle's current and the cabin
        temperature for this step (the FMU export's inputs, plant_sim.fmu_slave)."""
        v = min(max(float(fan_velocity_mps), 0.0), self.cfg.fan_max_mps)
        if not math.isfinite(v):
            raise ValueError(f"fan velocity command {fan_velocity_mps!r} is not finite")
        self.fan_velocity_mps = v
        i = self.current_at(self.time_s) if current_a is None else float(current_a)
        tin = self.cfg.cabin_temp_c if inlet_temp_c is None else float(inlet_temp_c)
        if self._kernel is not None and self._kernel.step(self, dt_s, i, tin, v):
            self.time_s += dt_s
            return
        # the Python reference (and where the kernel refuses: the model's own error is raised here)
        soc = min(max(self.soc, 0.0), 1.0)
        r = self.cell.resistance_ohm(soc, self.temp_c, i) * self._resistance_factor
        flows = self.thermal.heat_flows(self.temp_c, i, tin, v, r)
        self.temp_c = self.thermal.advance(self.temp_c, dt_s, tin, flows)
        self.soc -= i * dt_s / self._q_as
        self.joule_energy_j += flows.joule_w * dt_s
        self.transferred_energy_j += flows.transferred_w * dt_s
        self.time_s += dt_s

    def measurement(self) -> PlantMeasurement:
        return PlantMeasurement(self.time_s, self.temp_c, self.cfg.cabin_temp_c,
                                self.current_at(self.time_s), self.soc, self.fan_velocity_mps)


class EvPlantAdapter:
    """RAV4 EV pack on a drive cycle, with the PhevPlant interface (tempering power as input)."""

    def __init__(self, cfg: PlantConfig, cycle: DriveCycle):
        self.cfg = cfg
        self.cycle = cycle
        thermal = replace(RAV4_EV_THERMAL, tempering_power_max_w=cfg.tempering_max_w)
        self.ev = EvPlant(cfg.initial_temp_c, cfg.initial_soc, cfg.tempering_mode, thermal=thermal)
        self._traction = ev_traction_power_w(cycle).tolist()
        p = np.asarray(self._traction)
        self.trip_profile = TripProfile(cycle.time_s, np.array([self.ev.current_a(x, cfg.initial_soc) for x in p]),
                                        p, cycle.speed_mps, cycle.grade_rad)
        self.time_s = 0.0
        self.tempering_power_w = 0.0
        self._last_current = 0.0

    @property
    def temp_c(self) -> float:
        return self.ev.temp_c

    @property
    def soc(self) -> float:
        return self.ev.soc

    @property
    def duration_s(self) -> float:
        return float(len(self._traction))

    def traction_at(self, time_s: float) -> float:
        k = _zoh_index(time_s, len(self._traction))
        return self._traction[k] if k >= 0 else 0.0

    def step(self, dt_s: float, fan_velocity_mps: float = 0.0, tempering_power_w: float = 0.0, *,
             traction_power_w: float | None = None) -> None:
        """``traction_power_w`` replaces the drive cycle's load for this step (FMU input)."""
        p = min(max(float(tempering_power_w), 0.0), self.cfg.tempering_max_w)   # actuator limit
        self.tempering_power_w = p
        load = self.traction_at(self.time_s) if traction_power_w is None else float(traction_power_w)
        res = self.ev.step(dt_s, p, load)
        self._last_current = res.current_a
        self.time_s += dt_s

    def measurement(self) -> PlantMeasurement:
        return PlantMeasurement(self.time_s, self.ev.temp_c, self.cfg.ambient_temp_c, self._last_current,
                                self.ev.soc, 0.0, self.tempering_power_w)


def build_plant(cfg: PlantConfig, cycle: DriveCycle, base_dir: str = "."):
    """The plant of a scenario's ``plant:`` section on its drive cycle (``base_dir``: the
    scenario's folder, which a relative ``fmu_path`` is relative to)."""
    if cfg.model == "fmu":   # the trip and its current come from the native plant on the same cycle
        return FmuPlant(cfg, cycle, PhevPlant(replace(cfg, model="high_fidelity"), cycle), base_dir)
    if cfg.model == "ev":
        return EvPlantAdapter(cfg, cycle)
    return PhevPlant(cfg, cycle)
