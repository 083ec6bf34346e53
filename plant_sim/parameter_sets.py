"""Named plant parameter sets: ``plant: {parameters: public | thesis}``.

``public``  the cited public parameters of ``params.py`` / ``thermal.py`` as they are.
``thesis``  a calibration of a few physically meaningful parameters so that the plant
            behaves as the thesis's *identified* model (eq. 3.21) says its plant did -
            not new data.  Written by ``btms calibrate`` to
            ``plant_sim/data/parameters/thesis.yaml`` with its provenance.

A set overrides fields of :class:`~plant_sim.thermal.ModuleThermalParams` (``module_thermal``)
and scales the cell's Joule-heat resistance (``cell.resistance_factor``, on top of the
scenario's own ``resistance_factor``).  The powertrain's current profile is left as it is, so
both sets drive the same currents and differ only in the thermal scale.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import yaml

from btms_schema import ConfigError

from .thermal import ModuleThermalParams

DATA_DIR = Path(__file__).resolve().parent / "data" / "parameters"
PARAMETER_SETS = ("public", "thesis")


@dataclass(frozen=True)
class PlantParameterSet:
    name: str
    module: ModuleThermalParams
    resistance_factor: float = 1.0
    provenance: dict = field(default_factory=dict, compare=False)

    def changed(self) -> list[tuple[str, float, float]]:
        """(parameter, public value, this set's value) of every parameter that differs."""
        pub = ModuleThermalParams()
        rows = [(f.name, getattr(pub, f.name), getattr(self.module, f.name))
                for f in dataclasses.fields(ModuleThermalParams)
                if getattr(pub, f.name) != getattr(self.module, f.name)]
        if self.module.heat_capacity_jpk != pub.heat_capacity_jpk:
            rows.append(("module heat_capacity_jpk", pub.heat_capacity_jpk, self.module.heat_capacity_jpk))
        if self.resistance_factor != 1.0:
            rows.append(("cell resistance_factor", 1.0, self.resistance_factor))
        return rows


def parameter_set_path(name: str) -> Path:
    return DATA_DIR / f"{name}.yaml"


def from_mapping(data: dict, origin: str) -> PlantParameterSet:
    """Build a set from its YAML mapping; unknown keys are an error naming ``origin``."""
    allowed = {"name", "description", "provenance", "module_thermal", "cell"}
    unknown = set(data) - allowed
    if unknown:
        raise ConfigError(f"{origin}: unknown key(s) {sorted(unknown)} (allowed: {', '.join(sorted(allowed))})")
    mod = dict(data.get("module_thermal") or {})
    fields = {f.name for f in dataclasses.fields(ModuleThermalParams)}
    bad = set(mod) - fields
    if bad:
        raise ConfigError(f"{origin}: module_thermal: unknown parameter(s) {sorted(bad)} "
                         f"(allowed: {', '.join(sorted(fields))})")
    cell = dict(data.get("cell") or {})
    if set(cell) - {"resistance_factor"}:
        raise ConfigError(f"{origin}: cell: unknown key(s) {sorted(set(cell) - {'resistance_factor'})} "
                         f"(allowed: resistance_factor)")
    types = {f.name: f.type for f in dataclasses.fields(ModuleThermalParams)}
    conv = {"int": int, int: int, "bool": bool, bool: bool}
    module = ModuleThermalParams(**{k: conv.get(types[k], float)(v) for k, v in mod.items()})
    module.validate()
    rf = float(cell.get("resistance_factor", 1.0))
    if not rf > 0:
        raise ConfigError(f"{origin}: cell: resistance_factor must be > 0, got {rf}")
    return PlantParameterSet(str(data.get("name", "")), module, rf, dict(data.get("provenance") or {}))


@lru_cache(maxsize=None)
def load_parameter_set(name: str) -> PlantParameterSet:
    """The named set (``public`` is built in; others are read from plant_sim/data/parameters/)."""
    if name == "public":
        return PlantParameterSet("public", ModuleThermalParams())
    if name not in PARAMETER_SETS:
        raise ConfigError(f"plant parameters = {name!r} is not a parameter set (allowed: {', '.join(PARAMETER_SETS)})")
    path = parameter_set_path(name)
    data = yaml.safe_load(path.read_text()) or {}
    return from_mapping(data, str(path))
