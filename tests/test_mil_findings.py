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
