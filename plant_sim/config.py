"""The plant's part of a scenario file (validated on load)."""
from __future__ import annotations

from dataclasses import dataclass

from btms_schema import spec


@dataclass(frozen=True)
class PlantConfig:
    """``plant:`` section of a scenario."""

    model: str = spec("high_fidelity", choices=("high_fidelity", "autonomie", "ev"),
                      doc="PHEV module model (high_fidelity, autonomie) or the RAV4 EV pack (ev)")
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

    tempering_mode: str = spec("heating", choices=("heating", "cooling"), doc="EV tempering circuit mode")
    tempering_max_w: float = spec(5000.0, range=(0.0, 20000.0), doc="EV tempering actuator limit")
    resistance_factor: float = spec(1.0, range=(0.5, 4.0),
                                    doc="cell resistance multiplier (2.0 = end of life by the power-fade criterion)")

    def check(self) -> None:
        if self.model != "ev" and not 0.2 <= self.initial_soc <= 0.9:
            raise ValueError(f"initial_soc = {self.initial_soc} is out of range for the Prius Plug-in "
                             f"(allowed: 0.2 .. 0.9, the powertrain's SOC window)")
        if self.safe_fan_mps > self.fan_max_mps:
            raise ValueError(f"safe_fan_mps = {self.safe_fan_mps} exceeds fan_max_mps = {self.fan_max_mps}")
