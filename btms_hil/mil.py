"""Model-in-the-loop: the plant and the ECU's controller closed in one process, no CAN.

The reference every HIL run is compared against (thesis Figure 5.9).  Each
controller sample: the plant's sensors are read, the trip prediction gives the
preview, the controller returns a command, and the plant integrates over the
sample with the command held.  Rows are streamed to CSV as they are produced, so an
interrupted run keeps what it recorded.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ecu_ctrl.control_model import ControlModelParams
from ecu_ctrl.controller import Command, Measurement
from ecu_ctrl.cost import closed_loop_cost
from ecu_ctrl.nmpc_config import NmpcConfig
from btms_schema import ConfigError
from plant_sim.drive_cycles import DriveCycle, DriveCycleError, scenario_cycle
from plant_sim.plant import build_plant

from .progress import Progress
from .results import CsvStream, RunRecord, summarize
from .scenario import Scenario


def load_cycle(scn: Scenario) -> DriveCycle:
    """The scenario's drive cycle (built-in name or CSV relative to the scenario), truncated."""
    try:
        return scenario_cycle(scn.cycle, scn.base_dir, scn.duration_s)
    except DriveCycleError as exc:
        raise ConfigError(f"{scn.source}: cycle: {exc}") from None


def control_model_params(scn: Scenario) -> ControlModelParams:
    """The ECU's control-model parameters: the identified file if given, else the thesis's."""
    return ControlModelParams.load(scn.resolve(scn.control_model)) if scn.control_model else ControlModelParams()


def cost_config(scn: Scenario) -> NmpcConfig:
    """The cost every controller of this scenario is scored with (the NMPC's settings)."""
    keys = {f.name for f in fields(NmpcConfig)}
    return NmpcConfig(**{k: v for k, v in scn.controller.items() if k in keys})


def make_controller(scn: Scenario, trip_csv: Path | None):
    """The scenario's controller with its preview provider (ECU side of the layering)."""
    from ecu_ctrl.factory import make_controller as factory

    return factory(scn.controller, control_model_params(scn), trip_csv)


@dataclass
class MilResult:
    record: RunRecord
    summary: dict
    out_dir: Path | None = None
    wall_s: float = 0.0
    extras: dict = field(default_factory=dict)


def run_mil(scn: Scenario, out_dir: str | Path | None = None, *, plant_step_s: float | None = None,
            progress: bool = True, label: str | None = None, controller=None) -> MilResult:
    """Run one scenario closed loop.  ``plant_step_s`` defaults to the plant's step in the
    scenario if it is >= 0.1 s, else to 0.1 s (the plant's exact step is accurate at 1 s;
    MIL does not need the rig's 10 ms)."""
    cycle = load_cycle(scn)
    plant = build_plant(scn.plant, cycle)
    out = Path(out_dir) if out_dir else None
    trip_csv = None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        trip_csv = out / "trip_prediction.csv"
        plant.trip_profile.to_csv(trip_csv)
    if controller is None:
        if trip_csv is None:
            import tempfile

            trip_csv = Path(tempfile.mkdtemp(prefix="btms_mil_")) / "trip_prediction.csv"
            plant.trip_profile.to_csv(trip_csv)
        controller = make_controller(scn, trip_csv)
    controller.reset()
    provider = getattr(controller, "preview_provider", None)
    sample_s = float(controller.sample_s)
    h = plant_step_s or max(scn.plant.step_s, 0.1)
    sub = max(1, int(round(sample_s / h)))
    h = sample_s / sub
    n_samples = int(math.ceil(plant.duration_s / sample_s))
    ev = scn.platform == "ev"
    cfg = cost_config(scn)
    rec = RunRecord(label or scn.name, temp_limit_c=cfg.temp_max_c, temp_ref_c=cfg.temp_ref_c,
                    meta={"scenario": scn.source, "cycle": scn.cycle, "controller": controller.name})
    stream = CsvStream(out / "timeseries.csv") if out else None
    bar = Progress(n_samples, f"MIL {rec.label}", enabled=progress)
    temp_next, vel = [], []
    t0 = time.perf_counter()
    try:
        for _ in range(n_samples):
            m = plant.measurement()
            meas = Measurement(m.time_s, m.module_temp_c, m.inlet_temp_c, m.soc)
            preview = _preview(controller, provider, m, sample_s)
            cmd: Command = controller.step(meas, preview)
            for _ in range(sub):
                plant.step(h, cmd.fan_velocity_mps, cmd.tempering_power_w)
            row = dict(time_s=m.time_s, module_temp_c=m.module_temp_c, inlet_temp_c=m.inlet_temp_c,
                       current_a=m.current_a, soc=m.soc, fan_velocity_mps=plant.measurement().fan_velocity_mps,
                       tempering_power_w=plant.measurement().tempering_power_w, status=int(cmd.status),
                       iterations=cmd.iterations, fallback=bool(cmd.fallback), turnaround_s=cmd.turnaround_s,
                       cost=cmd.cost)
            rec.append(**row)
            if stream:
                stream.write(row)
            temp_next.append(plant.temp_c)
            vel.append(row["fan_velocity_mps"])
            bar.update()
    finally:
        bar.close()
        if stream:
            stream.close()
    wall = time.perf_counter() - t0
    j = math.nan if ev else closed_loop_cost(np.array(temp_next), np.array(vel), cfg)
    summary = summarize(rec, j)
    summary["wall_s"] = wall
    return MilResult(rec, summary, out, wall)


def _preview(controller, provider, m, sample_s):
    """The controller's preview window from its trip-prediction provider."""
    from ecu_ctrl.controller import Preview

    n = int(getattr(controller, "preview_samples", 0) or 0)
    if provider is None or n <= 0:
        return Preview()
    provider.observe(m.time_s, current_a=m.current_a)
    return provider.window(m.time_s, n, sample_s)
