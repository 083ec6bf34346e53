"""Scenario files: one YAML per experiment, validated on load.

    name: udds_nmpc
    platform: phev            # phev | ev
    cycle: udds               # built-in (udds, ftp75, us06, hwfet, 4xus06, calgary_vancouver, NxNAME)
                              # or a CSV path (time_s,speed_mps[,grade]) relative to this file
    duration_s: 0             # 0 = the whole cycle; else truncate (s)
    plant:    {...}           # plant_sim.config.PlantConfig
    controller: {type: nmpc, horizon: 20, ...}   # ecu_ctrl.factory (validated there)
    rig:      {interface: socketcan, channel: vcan0, realtime_factor: 10}
    control_model: null       # YAML of identified control-model parameters (default: thesis values)

Every error names the file, the key and what is allowed; nothing falls back silently.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from btms_schema import ConfigError, from_mapping, load_yaml, spec
from dbc.bus import BusConfig
from plant_sim.config import PlantConfig

PACKAGED_DIR = Path(__file__).resolve().parent / "scenarios"


@dataclass(frozen=True)
class Scenario:
    name: str = spec("scenario", doc="label used in file names and plots")
    platform: str = spec("phev", choices=("phev", "ev"))
    cycle: str = spec("udds", doc="built-in drive cycle name or CSV path")
    duration_s: float = spec(0.0, range=(0.0, 1e6), doc="truncate the cycle (0 = whole cycle)")
    plant: PlantConfig = spec(default_factory=PlantConfig)
    controller: dict = spec(default_factory=lambda: {"type": "rule_based"})
    rig: BusConfig = spec(default_factory=BusConfig)
    control_model: str = spec("", doc="YAML of identified control-model parameters ('' = thesis eq. 3.21)")
    source: str = field(default="<defaults>", compare=False, metadata={"internal": True})  # not YAML keys:
    base_dir: str = field(default=".", compare=False, metadata={"internal": True})         # where it came from

    def check(self) -> None:
        if self.platform == "ev" and self.plant.model != "ev":
            raise ValueError("platform ev needs plant.model: ev")
        if self.platform == "phev" and self.plant.model == "ev":
            raise ValueError("plant.model ev needs platform: ev")

    def resolve(self, path: str) -> Path:
        """A path from the file, relative to the file's folder."""
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p

    def with_controller(self, **changes) -> "Scenario":
        return replace(self, controller={**self.controller, **changes})


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file (a packaged name such as 'udds_rule_based' works too)."""
    path = Path(path)
    if not path.exists() and not path.suffix:
        packaged = PACKAGED_DIR / f"{path.name}.yaml"
        if packaged.exists():
            path = packaged
    data = load_yaml(path)
    scn = from_mapping(Scenario, data, str(path))
    scn = replace(scn, source=str(path), base_dir=str(path.resolve().parent))
    validate_controller(scn)
    return scn


def validate_controller(scn: Scenario) -> None:
    """The controller section is validated by the ECU's own factory (it owns those keys)."""
    from ecu_ctrl.factory import ControllerSpecError, parse_controller_spec

    try:
        parse_controller_spec(scn.controller)
    except (ControllerSpecError, ValueError) as exc:
        raise ConfigError(f"{scn.source}: controller: {exc}") from None


def packaged_scenarios() -> list[Path]:
    """The packaged scenario files (control_model*.yaml beside them are ECU parameter files)."""
    return sorted(p for p in PACKAGED_DIR.glob("*.yaml") if not p.name.startswith("control_model"))
