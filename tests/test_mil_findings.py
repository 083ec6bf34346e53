"""The thesis's MIL findings (chapter 5) reproduced closed loop on the high-fidelity plant.

Each test runs packaged scenarios through the MIL runner: the ECU's controllers see only
the measured temperature and the trip prediction, and use the control model identified
against the plant (btms_hil/scenarios/control_model.yaml).
"""
from dataclasses import replace

import numpy as np
import pytest

from btms_hil.mil import run_mil
from btms_hil.scenario import load_scenario

pytestmark = pytest.mark.slow


def mil(name, **controller):
    scn = load_scenario(name)
    if controller:
        scn = replace(scn, controller={**scn.controller, **controller})
    return run_mil(scn, None, progress=False)


def test_udds_nmpc_fan_effort_far_below_rule_based_with_no_higher_peak():
    """Figure 5.10: ~80 % less fan effort than the rule-based fan, temperature slightly better."""
    rb, nmpc = mil("udds_warm_rule_based"), mil("udds_warm_nmpc")
    assert rb.summary["fan_effort_m2ps"] > 0                 # the thermostat did switch on
    assert nmpc.summary["fan_effort_m2ps"] < 0.3 * rb.summary["fan_effort_m2ps"]
    assert nmpc.summary["peak_temp_c"] <= rb.summary["peak_temp_c"]
    assert nmpc.summary["closed_loop_cost"] < rb.summary["closed_loop_cost"]   # same weights, better score
    assert nmpc.summary["fallback_samples"] == 0


def test_4xus06_no_controller_holds_40c_with_the_existing_fan_but_nmpc_with_50mps_does():
    """Figures 5.1, 5.15-5.18: at V_max = 24 m/s nothing keeps 40 degC; an upsized fan does."""
    peaks = {name: mil(name).summary["peak_temp_c"] for name in ("4xus06_rule_based", "4xus06_always_on")}
    peaks["nmpc_24"] = mil("4xus06_nmpc_v50", v_max_mps=24.0, solver="fast").summary["peak_temp_c"]
    assert all(p > 40.0 for p in peaks.values()), peaks
    up = mil("4xus06_nmpc_v50", solver="fast").summary
    assert up["peak_temp_c"] < 40.0 and up["time_above_limit_s"] == 0


def test_longer_horizons_start_the_fan_earlier():
    """Figure 5.11 / 5.16-5.17: with a fan-effort weight, a longer prediction starts cooling earlier
    and lowers the peak."""
    first_on, peaks = [], []
    for n in (10, 50, 200, 400):
        res = mil("4xus06_nmpc_v50", solver="fast", gam=1.0, horizon=n)
        v, t = res.record.column("fan_velocity_mps"), res.record.column("time_s")
        first_on.append(t[np.argmax(v > 2.0)])
        peaks.append(res.summary["peak_temp_c"])
    assert all(b < a for a, b in zip(first_on, first_on[1:])), first_on
    assert all(b < a for a, b in zip(peaks, peaks[1:])), peaks


def test_ev_nmpc_reaches_the_reference_with_less_energy_and_more_soc_than_pid():
    """Figures 5.24-5.25 (RAV4 EV, FTP-75): both reach 25 degC; NMPC uses less tempering energy."""
    nmpc, pid = mil("ftp75_ev_nmpc").summary, mil("ftp75_ev_pid").summary
    for s in (nmpc, pid):
        assert s["final_temp_c"] >= 24.9
    assert nmpc["tempering_energy_wh"] < pid["tempering_energy_wh"]
    assert nmpc["final_soc"] > pid["final_soc"]


def test_calgary_vancouver_nmpc_tracks_more_smoothly_and_dp_shows_8mps_suffices():
    """Figures 5.4-5.5 and 5.20 on the first two hours of the route (Calgary -> Rockies climbs).

    With our charge-sustaining powertrain the route heats the module far less than in the thesis
    (the rule-based fan never lets it pass ~35 degC, so Figure 5.2's excursion above 40 degC does
    not occur); what holds is the comparison: NMPC tracks the reference with a smaller and
    smoother error than the thermostat, and DP with a third of the fan (8 m/s) keeps 40 degC."""
    two_hours = 7200.0
    rb = run_mil(replace(load_scenario("calgary_vancouver_rule_based"), duration_s=two_hours), None, progress=False)
    nmpc = run_mil(replace(load_scenario("calgary_vancouver_nmpc"), duration_s=two_hours,
                           controller={**load_scenario("calgary_vancouver_nmpc").controller, "horizon": 200}),
                   None, progress=False)
    for res in (rb, nmpc):
        assert res.summary["time_above_limit_s"] == 0
    assert nmpc.summary["rms_tracking_error_k"] < 0.5 * rb.summary["rms_tracking_error_k"]
    dtemp = lambda r: np.abs(np.diff(r.record.column("module_temp_c"))).max()  # noqa: E731
    assert dtemp(nmpc) <= dtemp(rb)
    dp8 = run_mil(replace(load_scenario("calgary_vancouver_rule_based"), duration_s=two_hours,
                          controller={"type": "dp", "v_max_mps": 8.0, "lam": 1.0, "gam": 0.01}), None, progress=False)
    assert dp8.summary["peak_temp_c"] < 40.0
    assert np.max(dp8.record.column("fan_velocity_mps")) <= 8.0
