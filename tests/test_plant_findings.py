"""The thesis's plant findings (Figures 5.1-5.3) on our high-fidelity plant with public parameters.

Open loop with a constant fan (the 'fan always on' runs) and with the Prius's rule-based
thermostat (on at 35 degC, off at 33 degC, thesis section 3.1.2), cabin air 25 degC,
start 25 degC, SOC 0.85, 1 s plant step.  Where a finding does not hold with public
parameters the test asserts what the physics gives instead and says so (README, issue note).
"""
import pytest

from plant_sim.config import PlantConfig
from plant_sim.drive_cycles import DriveCycle
from plant_sim.plant import PhevPlant

pytestmark = pytest.mark.slow


def _run(cycle, policy, **cfg):
    plant = PhevPlant(PlantConfig(initial_soc=0.85, **cfg), DriveCycle.load(cycle))
    peak, on = plant.temp_c, False
    for _ in range(int(plant.duration_s)):
        v, on = policy(plant.temp_c, on)
        plant.step(1.0, v)
        peak = max(peak, plant.temp_c)
    return peak


def always(v):
    return lambda temp_c, on: (v, True)


def rule_based(temp_c, on, v_on=24.0):
    on = temp_c >= 35.0 or (on and temp_c > 33.0)
    return (v_on if on else 0.0), on


def test_4xus06_existing_fan_cannot_hold_40c_but_an_upsized_one_can():
    assert _run("4xus06", rule_based) > 40.0               # Figure 5.1: the rule-based fan fails
    assert _run("4xus06", always(24.0)) > 40.0             # ... and so does the fan always on at 24 m/s
    for v in (100.0, 120.0):                               # 100-120 m/s always on keeps it below
        assert _run("4xus06", always(v)) < 40.0


def test_more_fan_gives_a_lower_peak_on_4xus06():
    peaks = [_run("4xus06", always(v)) for v in (8.0, 24.0, 50.0, 100.0)]
    assert all(b < a for a, b in zip(peaks, peaks[1:]))


def test_calgary_vancouver_fan_always_on_stays_below_40c():
    # Figure 5.3 holds: the fan always on at 24 m/s keeps the module far below 40 degC.  Figure 5.2
    # (rule-based exceeding 40 degC) does NOT hold with our charge-sustaining powertrain: the engine
    # carries the grades, the cell RMS current is ~25 A and the thermostat caps the module near 35 degC.
    assert _run("calgary_vancouver", always(24.0)) < 32.0
    peak_rb = _run("calgary_vancouver", rule_based)
    assert 34.0 < peak_rb < 40.0
