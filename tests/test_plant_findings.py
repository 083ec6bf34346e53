"""The thesis's plant findings (Figures 5.1-5.3, 5.10) on both parameter sets, open loop.

Constant fan ('fan always on') and the Prius's rule-based thermostat (on at 35 degC, off at
33 degC, thesis section 3.1.2); cabin air 25 degC, start 25 degC, SOC 0.85, 1 s plant step,
each cycle in the energy management its packaged scenario runs (HV for Calgary-Vancouver and
4xUS06, EV mode for UDDS; btms_hil.plant_runs.THESIS_ENERGY_MANAGEMENT).  Each assertion is made
against a baseline that must behave differently; where a finding does not reproduce the test
asserts what the physics gives instead and says so (README, "Thesis findings").  Whole-cycle
runs: slow.
"""
import pytest

from btms_hil.findings import plant_run

pytestmark = pytest.mark.slow


def peak(cycle, policy, v=24.0, parameters="thesis", **kw):
    return plant_run(parameters, cycle, policy, velocity_mps=v, **kw)["peak_temp_c"]


def test_4xus06_more_fan_gives_a_lower_peak_on_both_sets():
    for p in ("thesis", "public"):
        peaks = [peak("4xus06", "always", v, p) for v in (24.0, 50.0, 100.0, 120.0)]
        assert all(b < a for a, b in zip(peaks, peaks[1:])), (p, peaks)


def test_4xus06_fig_5_1_on_the_thesis_set_50_fails_and_100_holds():
    """The one declared tuning contrast (the HV SOC-return gain was chosen on it): on the thesis
    set always-on 50 m/s exceeds 40 degC and 100 m/s holds; the thermostat exceeds."""
    assert peak("4xus06", "always", 50.0) > 40.0
    assert peak("4xus06", "always", 100.0) < 40.0
    assert peak("4xus06", "thermostat") > 40.0


def test_4xus06_half_the_open_parameter_loses_the_contrast():
    """The tuning was needed: at half the gain (76 kW) 50 m/s holds (the contrast is gone)."""
    assert peak("4xus06", "always", 50.0, strategy={"power_scale_w": 76e3}) < 40.0


def test_calgary_vancouver_in_hv_mode_no_fan_stays_below_40c_on_both_sets():
    """HV mode: the engine carries the 90 km/h cruise and the climbs; the descents charge the pack
    only to the SOC window's top.  With no cruise current the pack stays below 40 degC with no fan
    at all, so Figs. 5.2-5.3 (the thermostat exceeds, always-on holds) do not reproduce."""
    for p in ("thesis", "public"):
        assert peak("calgary_vancouver", "off", parameters=p) < 40.0


def test_calgary_vancouver_ev_mode_start_exceeds_40c_even_with_the_fan_always_on():
    """The other side: starting in EV mode the car cruises its first ~20 km on the battery
    (~50 A per cell), and on the thesis set the fan always on at 24 m/s exceeds 40 degC like the
    thermostat - no energy management of the described car gives the thesis's contrast."""
    th = peak("calgary_vancouver", "thermostat", energy_management="cd_then_cs")
    on = peak("calgary_vancouver", "always", energy_management="cd_then_cs")
    assert th > 40.0 and on > 40.0


def test_udds_from_25c_the_thermostat_switches_on_and_holds_where_no_fan_does_not():
    """Fig. 5.10 and 'the thermostat works well in city driving' (5.1.1) on the thesis set, EV mode."""
    r = plant_run("thesis", "udds", "thermostat")
    assert r["fan_effort_m2ps"] > 0.0 and r["peak_temp_c"] < 40.0
    assert peak("udds", "off") > 40.0
