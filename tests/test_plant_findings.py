"""The thesis's plant findings (Figures 5.1-5.3, 5.10) on both parameter sets, open loop.

Constant fan ('fan always on') and the Prius's rule-based thermostat (on at 35 degC, off at
33 degC, thesis section 3.1.2); cabin air 25 degC, start 25 degC, SOC 0.85, 1 s plant step.
Each assertion is made against a baseline that must behave differently.  Where a finding
does not reproduce on a set the test asserts what the physics gives instead and says so
(README, "Thesis findings, each against a baseline").  Runs stop at 95 degC (the air maps end
at 100 degC).
"""
import pytest

from plant_sim.config import PlantConfig
from plant_sim.drive_cycles import DriveCycle
from plant_sim.plant import PhevPlant

pytestmark = pytest.mark.slow


def _run(cycle, policy, parameters="thesis", **cfg):
    plant = PhevPlant(PlantConfig(parameters=parameters, initial_soc=0.85, **cfg), DriveCycle.load(cycle))
    peak, on, effort = plant.temp_c, False, 0.0
    for _ in range(int(plant.duration_s)):
        v, on = policy(plant.temp_c, on)
        plant.step(1.0, v)
        effort += v * v
        peak = max(peak, plant.temp_c)
        if peak >= 95.0:
            break
    return peak, effort


def always(v):
    return lambda temp_c, on: (v, True)


def rule_based(temp_c, on, v_on=24.0):
    on = temp_c >= 35.0 or (on and temp_c > 33.0)
    return (v_on if on else 0.0), on


def test_4xus06_more_fan_gives_a_lower_peak_on_both_sets():
    for p in ("thesis", "public"):
        peaks = [_run("4xus06", always(v), p)[0] for v in (24.0, 50.0, 100.0, 120.0)]
        # strictly lower, except between runs both stopped at 95 degC (thesis set, 24 and 50 m/s)
        assert all(b < a or min(a, b) >= 95.0 for a, b in zip(peaks, peaks[1:])), (p, peaks)
        assert peaks[-1] < 95.0


def test_4xus06_fig_5_1_on_the_public_set_only_half_holds():
    """Public: 100-120 m/s hold 40 degC while 24 m/s does not (reproduced), but 50 m/s also
    holds (38.9 degC) where the thesis says it does not."""
    assert _run("4xus06", rule_based, "public")[0] > 40.0
    assert _run("4xus06", always(24.0), "public")[0] > 40.0
    assert _run("4xus06", always(50.0), "public")[0] < 40.0
    for v in (100.0, 120.0):
        assert _run("4xus06", always(v), "public")[0] < 40.0


def test_4xus06_on_the_thesis_set_even_120mps_exceeds_40c():
    """Thesis set: with our powertrain's 4xUS06 currents (RMS 74 A; eq. 3.21 holds 40 degC at
    120 m/s only below ~62 A) no fan size holds 40 degC - Fig. 5.1's 100-120 m/s does not
    reproduce; the small fans run away (>= 95 degC)."""
    assert _run("4xus06", always(24.0))[0] >= 95.0
    assert 40.0 < _run("4xus06", always(120.0))[0] < 95.0


def test_calgary_vancouver_public_always_on_holds_where_no_fan_does_not():
    """Fig. 5.3 on the public set, against the fan-off baseline (7 % grades)."""
    assert _run("calgary_vancouver", always(24.0), "public")[0] < 40.0
    assert _run("calgary_vancouver", always(0.0), "public")[0] > 40.0


def test_calgary_vancouver_thermostat_exceeds_40c_where_always_on_does_not_at_10pct_public():
    """Fig. 5.2 against Fig. 5.3's always-on baseline: only with 10 % grades on the public set
    (at 7 % the thermostat peaks ~36 degC; on the thesis set both exceed 40 degC)."""
    assert _run("calgary_vancouver_10pct", rule_based, "public")[0] > 40.0
    assert _run("calgary_vancouver_10pct", always(24.0), "public")[0] < 40.0


def test_calgary_vancouver_thesis_set_thermostat_and_always_on_both_exceed():
    """Thesis set: the thermostat exceeds 40 degC (Fig. 5.2) but so does the fan always on at
    24 m/s, so Fig. 5.3 does not reproduce and Fig. 5.2 does not discriminate."""
    rb, on = _run("calgary_vancouver", rule_based)[0], _run("calgary_vancouver", always(24.0))[0]
    assert rb > 40.0 and on > 40.0
    assert abs(rb - on) < 3.0


def test_udds_from_25c_the_thermostat_switches_on_only_on_the_thesis_set():
    """Fig. 5.10 at the thesis's settings (start 25 degC): on the thesis set the thermostat
    switches on; on the public set the module never reaches 35 degC."""
    assert _run("udds", rule_based, "thesis")[1] > 0.0
    assert _run("udds", rule_based, "public")[1] == 0.0
