"""The plant's part of a scenario file (validated on load): the ``plant:`` section, and the
drive cycle the plant runs.  Only this package parses them (btms_schema.scenario holds the
top-level keys)."""
from __future__ import annotations

import os
from dataclasses import dataclass

from btms_schema import ConfigError, from_mapping, spec
from btms_schema.scenario import ScenarioFile

from .drive_cycles import DriveCycle, DriveCycleError, scenario_cycle

# model: fmu -- the roles an FMU's variables play (plant_sim.fmu_plant steps it)
INPUT_ROLES = ("fan_velocity_mps", "inlet_temp_c", "current_a")
OUTPUT_ROLES = ("module_temp_c", "soc")
#: the plant section's values handed to the FMU's parameters before initialisation
PARAMETER_ROLES = ("initial_temp_c", "initial_soc", "resistance_factor")
ROLES = INPUT_ROLES + OUTPUT_ROLES + PARAMETER_ROLES
#: the variable names of an FMU written by ``btms export-fmu`` (plant_sim/fmu_slave.py);
#: map a role to "" to leave it out (an FMU without that variable)
DEFAULT_MAP = {"fan_velocity_mps": "fan_velocity_mps", "inlet_temp_c": "inlet_temp_c",
               "module_temp_c": "module_temp_c", "soc": "soc", "initial_temp_c": "initial_temp_c",
               "initial_soc": "initial_soc", "resistance_factor": "resistance_factor"}


KERNELS = ("auto", "c", "python")


def plant_kernel_choice(cfg_kernel: str) -> str:
    """``$BTMS_PLANT_KERNEL`` (auto | c | python) overrides the scenario's ``plant.kernel``, so a run
    can be forced onto the Python reference without editing its scenario."""
    choice = os.environ.get("BTMS_PLANT_KERNEL") or cfg_kernel
    if choice not in KERNELS:
        raise ConfigError(f"$BTMS_PLANT_KERNEL: {choice[:20]!r} is not allowed (allowed: {', '.join(KERNELS)})")
    return choice


def check_fmu_config(cfg: "PlantConfig") -> None:
    """Static checks of a ``model: fmu`` section (the FMU itself is read in FmuPlant)."""
    if not cfg.fmu_path:
        raise ConfigError("model: fmu needs fmu_path (an FMI 2.0 co-simulation .fmu)")
    for role in cfg.fmu_map:
        if role not in ROLES:
            raise ConfigError(f"fmu_map.{role}: unknown role (allowed: {', '.join(ROLES)})")
    roles = {**DEFAULT_MAP, **cfg.fmu_map}
    for role in ("fan_velocity_mps", "module_temp_c"):
        if not roles.get(role):
            raise ConfigError(f"fmu_map.{role}: required role has no variable")


@dataclass(frozen=True)
class PlantConfig:
    """``plant:`` section of a scenario."""

    model: str = spec("high_fidelity", choices=("high_fidelity", "autonomie", "ev", "fmu"),
                      doc="PHEV module model (high_fidelity, autonomie), the RAV4 EV pack (ev) or a "
                          "third-party FMI 2.0 co-simulation FMU of the PHEV module (fmu, see fmu_*)")
    parameters: str = spec("public", choices=("public", "thesis"),
                           doc="plant parameter set: public (cited data) or thesis (calibrated to eq. 3.21)")
    cabin_temp_c: float = spec(25.0, range=(-30.0, 50.0), doc="inlet (cabin) air temperature")
    ambient_temp_c: float = spec(25.0, range=(-30.0, 50.0), doc="ambient temperature (EV pack surroundings)")
    initial_temp_c: float = spec(25.0, range=(-30.0, 60.0), doc="initial module temperature")
    initial_soc: float = spec(0.9, range=(0.05, 1.0), doc="initial state of charge")
    fan_max_mps: float = spec(150.0, range=(0.0, 300.0),
                              doc="physical limit of the fan actuator; commands above are clipped")
    safe_fan_mps: float = spec(24.0, range=(0.0, 300.0),
                               doc="fan velocity the plant applies when the ECU's command times out")
    step_s: float = spec(0.01, range=(0.001, 10.0), doc="fixed integration step of the plant")
    energy_management: str = spec("cd_then_cs", choices=("cd_then_cs", "charge_depleting", "charge_sustaining"),
                                  doc="PHEV power split that gives the battery load")
    powertrain: str = spec("owners_manual", choices=("owners_manual", "blended"),
                           doc="PHEV powertrain rules: the Prius Plug-in as its owner's manual describes it "
                               "(EV mode to 100 km/h and 27 kW, HV a gen-3 hybrid), or the earlier blended "
                               "stand-in (plant_sim.params.PRIUS_PHV_POWERTRAINS)")

    tempering_mode: str = spec("heating", choices=("heating", "cooling"), doc="EV tempering circuit mode")
    tempering_max_w: float = spec(5000.0, range=(0.0, 20000.0), open_range=(True, False),
                                  doc="EV tempering actuator limit")
    resistance_factor: float = spec(1.0, range=(0.5, 4.0),
                                    doc="cell resistance multiplier (2.0 = end of life by the power-fade criterion)")
    kernel: str = spec("auto", choices=("auto", "c", "python"),
                       doc="plant step of the high_fidelity model: compiled (c), the Python reference (python) "
                           "or c where a C compiler is found (auto); $BTMS_PLANT_KERNEL overrides it")
    # model: fmu (plant_sim.fmu_plant): the FMU and which of its variables play which role
    fmu_path: str = spec("", doc="FMI 2.0 co-simulation FMU (model: fmu), relative to the scenario file")
    fmu_map: dict = spec(default_factory=dict,
                         doc="role -> FMU variable name ('' = none); roles: fan_velocity_mps, inlet_temp_c, "
                             "current_a, module_temp_c, soc, initial_temp_c, initial_soc, resistance_factor "
                             "(default: the names of a btms export-fmu FMU)")
    fmu_start: dict = spec(default_factory=dict, doc="FMU variable name -> start value (e.g. use_cycle: false)")

    def check(self) -> None:
        if self.model == "fmu":
            check_fmu_config(self)
        elif self.fmu_path or self.fmu_map or self.fmu_start:
            raise ConfigError(f"fmu_path: fmu_path / fmu_map / fmu_start need model: fmu (model is {self.model}; "
                              f"allowed: leave them out)")
        if self.model != "ev" and not 0.2 <= self.initial_soc <= 0.9:
            raise ConfigError(f"initial_soc: {self.initial_soc} is out of range for the Prius Plug-in "
                              f"(allowed: 0.2 .. 0.9, the powertrain's SOC window)")
        kernel = plant_kernel_choice(self.kernel)          # the environment's override checked here too
        if kernel == "c" and self.model == "autonomie":
            raise ConfigError(f"kernel: 'c' covers the high_fidelity model only (model is autonomie"
                              f"{'' if kernel == self.kernel else ', by $BTMS_PLANT_KERNEL'}; allowed: auto, python)")
        if self.safe_fan_mps > self.fan_max_mps:
            raise ConfigError(f"safe_fan_mps: {self.safe_fan_mps} exceeds fan_max_mps = {self.fan_max_mps} "
                              f"(allowed: <= fan_max_mps)")


def plant_config(scn: ScenarioFile) -> PlantConfig:
    """The scenario's ``plant:`` section, validated, and consistent with its ``platform``."""
    cfg = from_mapping(PlantConfig, scn.plant, scn.where("plant"))
    if (scn.platform == "ev") != (cfg.model == "ev"):
        raise ConfigError(f"{scn.where('plant.model')}: {cfg.model!r} does not fit platform {scn.platform} "
                          f"(allowed: ev for platform ev; high_fidelity | autonomie for phev)")
    return cfg


def plant_cycle(scn: ScenarioFile) -> DriveCycle:
    """The scenario's drive cycle (built-in name or CSV relative to the file), truncated to
    ``duration_s``: the one rule the plant node, MIL and the trip prediction share."""
    try:
        return scenario_cycle(scn.cycle, scn.base_dir, scn.duration_s)
    except DriveCycleError as exc:
        raise ConfigError(f"{scn.where('cycle')}: {exc}") from None
