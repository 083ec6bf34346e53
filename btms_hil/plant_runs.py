"""Open-loop plant runs of the findings and the current-scale probe (``btms_hil.findings``,
``btms_hil.current_scale``): the thesis's Prius thermostat or a fixed fan as a policy, the plant
stepped at 1 s.  One home that both import, so neither imports the other."""
from __future__ import annotations

LIMIT_C = 40.0
STOP_C = 95.0
CV = "calgary_vancouver"


#: the energy management each packaged thesis cycle runs (argued in the README): the owner's manual
#: recommends HV mode for long mountain passes and highway stretches (Calgary-Vancouver, 4xUS06 at
#: up to 129 km/h); city driving on a charged pack is EV mode (UDDS, 12 km of a 4.4 kWh pack)
THESIS_ENERGY_MANAGEMENT = {"calgary_vancouver": "charge_sustaining", "4xus06": "charge_sustaining",
                            "udds": "cd_then_cs"}


def energy_management_for(cycle: str) -> str:
    """The packaged scenarios' mode for a cycle (its route variants share the route's)."""
    base = CV if cycle.startswith(CV) else cycle
    return THESIS_ENERGY_MANAGEMENT.get(base, "cd_then_cs")


def plant_run(parameters: str, cycle: str, policy: str, velocity_mps: float = 24.0,
              cabin_temp_c: float = 25.0, initial_temp_c: float = 25.0, energy_management: str = "",
              strategy: dict | None = None, current_scale: float = 1.0) -> dict:
    """Open-loop plant run: policy 'off', 'always' (velocity_mps) or 'thermostat' (35/33 degC).
    ``energy_management``: '' = the packaged scenarios' mode for the cycle; ``strategy``: fields
    of the powertrain's PhevStrategyParams to change (sensitivity to the open parameter);
    ``current_scale``: the trip's cell current times this (btms_hil.current_scale)."""
    import dataclasses

    from plant_sim.config import PlantConfig
    from plant_sim.drive_cycles import DriveCycle
    from plant_sim.params import PRIUS_PHV_STRATEGY
    from plant_sim.plant import PhevPlant
    from plant_sim.vehicle import Powertrain

    em = energy_management or energy_management_for(cycle)
    cfg = PlantConfig(parameters=parameters, initial_soc=0.85, cabin_temp_c=cabin_temp_c,
                      initial_temp_c=initial_temp_c, energy_management=em)
    powertrain = Powertrain(energy_management=em, strategy=dataclasses.replace(PRIUS_PHV_STRATEGY, **strategy)) \
        if strategy else None
    plant = PhevPlant(cfg, DriveCycle.load(cycle), powertrain=powertrain)
    if current_scale != 1.0:
        plant.scale_current(current_scale)
    peak, above, effort, on, stopped = plant.temp_c, 0.0, 0.0, False, False
    for _ in range(int(plant.duration_s)):
        t = plant.temp_c
        if policy == "thermostat":
            on = t >= 35.0 or (on and t > 33.0)
            v = velocity_mps if on else 0.0
        else:
            v = velocity_mps if policy == "always" else 0.0
        plant.step(1.0, v)
        effort += v * v
        peak = max(peak, plant.temp_c)
        above += plant.temp_c > LIMIT_C
        if plant.temp_c >= STOP_C:
            stopped = True
            break
    i = plant.load.current_a
    return {"peak_temp_c": peak, "time_above_limit_s": above, "fan_effort_m2ps": effort,
            "stopped_at_95c": stopped, "rms_current_a": float((i @ i / i.size) ** 0.5)}
