"""The rig's plant as an FMI 2.0 co-simulation slave (pythonfmu); built by ``btms export-fmu``.

The FMU carries this file, ``plant_sim`` and ``btms_schema`` (the physics is the
plant the rig runs, not a copy) and ``btms_plant.json``: the scenario's ``plant:``
section, its platform and its (truncated) drive cycle as CSV.  At
``exit_initialization_mode`` it builds :func:`plant_sim.plant.build_plant` from the
parameters and then steps it.

PHEV inputs: ``fan_velocity_mps``, ``inlet_temp_c`` and - with ``use_cycle = false`` -
``current_a`` (+ discharge); with ``use_cycle = true`` the packaged cycle's current
(the powertrain's 1 Hz profile) drives the cell.  EV inputs: ``tempering_power_w``
and - with ``use_cycle = false`` - ``traction_power_w``.  Outputs: ``module_temp_c``,
``soc``, ``current_a_out``.  ``max_step_s = 0`` takes one exact step per
communication step (what MIL and the rig do); > 0 splits longer steps.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Boolean, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

SPEC_FILE = "btms_plant.json"
CYCLE_FILE = "btms_cycle.csv"

#: FMI 2.0 unit definitions of the variables' units (SI base-unit exponents, offset for degC)
_UNITS = {"degC": {"K": "1", "offset": "273.15"}, "m/s": {"m": "1", "s": "-1"}, "A": {"A": "1"},
          "W": {"kg": "1", "m": "2", "s": "-3"}, "s": {"s": "1"}}


class BtmsPlant(Fmi2Slave):
    author = "btms-hil"
    description = "Battery thermal plant of the btms-hil rig (thesis ch. 3), FMI 2.0 co-simulation"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        spec = json.loads((Path(self.resources) / SPEC_FILE).read_text())
        self._plant_spec = spec["plant"]
        self._units = {}
        self.platform = spec["platform"]
        ev = self.platform == "ev"
        p = self._plant_spec
        par = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed)
        self.initial_temp_c = float(p["initial_temp_c"])
        self.initial_soc = float(p["initial_soc"])
        self.resistance_factor = float(p["resistance_factor"])
        self.max_step_s = 0.0
        self.use_cycle = True
        self._real("initial_temp_c", "degC", "initial module temperature", **par)
        self._real("initial_soc", None, "initial state of charge", **par)
        self.register_variable(Boolean("use_cycle", description="drive the load from the packaged cycle "
                                       f"({spec['cycle_name']}) instead of the load input", **par))
        self._real("max_step_s", "s", "longest internal step (0 = one step per communication step)", **par)
        inp = dict(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous)
        if ev:
            self.tempering_max_w = float(p["tempering_max_w"])
            self._real("tempering_max_w", "W", "tempering actuator limit", **par)
            self.tempering_power_w = 0.0
            self.traction_power_w = 0.0
            self._real("tempering_power_w", "W", "tempering power command", **inp)
            self._real("traction_power_w", "W", "traction power (used when use_cycle = false)", **inp)
        else:
            self.fan_max_mps = float(p["fan_max_mps"])
            self._real("resistance_factor", None, "cell resistance multiplier", **par)
            self._real("fan_max_mps", "m/s", "fan actuator limit", **par)
            self.fan_velocity_mps = 0.0
            self.inlet_temp_c = float(p["cabin_temp_c"])
            self.current_a = 0.0
            self._real("fan_velocity_mps", "m/s", "fan air velocity command", **inp)
            self._real("inlet_temp_c", "degC", "inlet (cabin) air temperature", **inp)
            self._real("current_a", "A", "cell current, + discharge (used when use_cycle = false)", **inp)
        out = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                   initial=Fmi2Initial.calculated)
        self.module_temp_c = self.initial_temp_c
        self.soc = self.initial_soc
        self.current_a_out = 0.0
        self._real("module_temp_c", "degC", "module temperature", **out)
        self._real("soc", None, "state of charge", **out)
        self._real("current_a_out", "A", "cell (PHEV) or pack (EV) current of the last step", **out)
        self._plant = None

    def _real(self, name, unit, description, **kw):
        self.register_variable(Real(name, description=description, **kw))
        if unit:
            self._units[name] = unit

    # -- model description: units, and the outputs as InitialUnknowns (pythonfmu lists only
    #    ModelStructure/Outputs; FMI 2.0 requires calculated outputs among the InitialUnknowns)
    def to_xml(self, model_options=None) -> Element:
        root = super().to_xml({} if model_options is None else model_options)
        used = sorted(set(self._units.values()))
        unit_defs = Element("UnitDefinitions")
        for name in used:
            SubElement(SubElement(unit_defs, "Unit", name=name), "BaseUnit", _UNITS[name])
        root.insert(list(root).index(root.find("CoSimulation")) + 1, unit_defs)
        for sv in root.find("ModelVariables"):
            unit = self._units.get(sv.get("name"))
            if unit and sv.find("Real") is not None:
                sv.find("Real").set("unit", unit)
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None:
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs:
                SubElement(initial, "Unknown", index=unknown.get("index"))
        return root

    # -- FMI
    def exit_initialization_mode(self):
        from dataclasses import replace

        from plant_sim.config import PlantConfig
        from plant_sim.drive_cycles import DriveCycle
        from plant_sim.plant import build_plant

        cfg = PlantConfig(**self._plant_spec)
        changes = dict(initial_temp_c=self.initial_temp_c, initial_soc=self.initial_soc)
        if self.platform == "ev":
            changes["tempering_max_w"] = self.tempering_max_w
        else:
            changes.update(resistance_factor=self.resistance_factor, fan_max_mps=self.fan_max_mps,
                           cabin_temp_c=self.inlet_temp_c)
        cfg = replace(cfg, **changes)
        cfg.check()
        cycle = DriveCycle.from_csv(Path(self.resources) / CYCLE_FILE, name="fmu_cycle")
        self._plant = build_plant(cfg, cycle)
        self._outputs()

    def do_step(self, current_time: float, step_size: float) -> bool:
        n = 1 if self.max_step_s <= 0 else max(1, math.ceil(step_size / self.max_step_s - 1e-9))
        h = step_size / n
        plant = self._plant
        for _ in range(n):
            if self.platform == "ev":
                load = None if self.use_cycle else self.traction_power_w
                plant.step(h, 0.0, self.tempering_power_w, traction_power_w=load)
            else:
                i = None if self.use_cycle else self.current_a
                self.current_a_out = plant.current_at(plant.time_s) if i is None else i
                plant.step(h, self.fan_velocity_mps, current_a=i, inlet_temp_c=self.inlet_temp_c)
        self._outputs()
        return True

    def _outputs(self) -> None:
        m = self._plant.measurement()
        self.module_temp_c = float(self._plant.temp_c)
        self.soc = float(m.soc)
        if self.platform == "ev":
            self.current_a_out = float(m.current_a)
