"""The ECU's load model and the bus preview (ecu_ctrl/load_model.py, ecu_ctrl/preview.py BusPreview).

The fit is checked against a synthetic road load whose physics is written out here (forces,
drivetrain efficiencies, a cell solved by Newton's method), not with the model's own formulas;
the bus preview against the perfect preview of the same cycle (plant_sim.trip_info generates the
horizon the plant would send)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from _shared import budget

from btms_schema import ConfigError
from ecu_ctrl.load_model import LoadModel, fit_load_model, interval_rms, load_model_path
from ecu_ctrl.preview import BusPreview, PerfectPreview
from plant_sim.trip_info import TripInfo

MASS_KG, CRR, RHO_CDA_HALF, ETA_DRIVE, ETA_REGEN, AUX_W, N_CELLS = 1600.0, 0.009, 0.36, 0.88, 0.55, 350.0, 56
OCV_V, R_OHM = 3.7, 2.5e-3


def synthetic_trip(seed: int, n: int = 1800):
    """A moving trip (10-30 m/s, smooth accelerations, +-4 % grade), 1 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=float)
    f = rng.uniform(1 / 200, 1 / 40, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    v = 20.0 + 4.0 * np.sin(2 * np.pi * f[0] * t + ph[0]) + 3.0 * np.sin(2 * np.pi * f[1] * t + ph[1])
    a = 4.0 * 2 * np.pi * f[0] * np.cos(2 * np.pi * f[0] * t + ph[0]) + \
        3.0 * 2 * np.pi * f[1] * np.cos(2 * np.pi * f[1] * t + ph[1])
    grade = 0.04 * np.sin(2 * np.pi * f[2] * t + ph[2])
    return t, v, a, grade


def true_cell_current(v, a, grade):
    """Independent road load: force balance, efficiencies, cell by Newton on Voc I - R I^2 = P."""
    force = MASS_KG * a + MASS_KG * 9.81 * (CRR * np.cos(np.arctan(grade)) * 0 + CRR) + RHO_CDA_HALF * v ** 2 \
        + MASS_KG * 9.81 * grade
    p_wheel = force * v
    p_bat = np.where(p_wheel > 0, p_wheel / ETA_DRIVE, p_wheel * ETA_REGEN) + AUX_W
    p_cell = p_bat / N_CELLS
    i = p_cell / OCV_V
    for _ in range(30):
        i = i - (OCV_V * i - R_OHM * i * i - p_cell) / (OCV_V - 2 * R_OHM * i)
    return i


def test_fit_recovers_a_synthetic_road_load():
    t, v, a, g = synthetic_trip(1)
    i = true_cell_current(v, a, g)
    fit = fit_load_model(v, a, g, i, ocv_v=OCV_V, r_ohm=R_OHM)
    m = fit.model
    phys = np.array([MASS_KG * 9.81 * CRR, RHO_CDA_HALF, MASS_KG, MASS_KG]) / N_CELLS
    assert np.array(m.theta_pos) == pytest.approx(phys / ETA_DRIVE, rel=0.01)
    assert np.array(m.theta_neg) == pytest.approx(phys * ETA_REGEN, rel=0.02)
    assert m.p_aux_w == pytest.approx(AUX_W / N_CELLS, rel=0.05)
    assert not m.provenance["grade_tied_to_inertia"]
    # a trip not used in the fit: current within 0.5 % of its RMS
    t2, v2, a2, g2 = synthetic_trip(2)
    i2 = true_cell_current(v2, a2, g2)
    err = m.current_a(v2, a2, g2) - i2
    assert np.sqrt(np.mean(err ** 2)) < 0.005 * np.sqrt(np.mean(i2 ** 2))


def test_fit_without_grade_ties_the_grade_term_and_clips_at_the_recorded_limits():
    t, v, a, _ = synthetic_trip(3)
    i = true_cell_current(v, a, 0.0 * v)
    cap = np.percentile(i, 90)                       # an energy management capping the battery
    fit = fit_load_model(v, a, 0.0 * v, np.minimum(i, cap), ocv_v=OCV_V, r_ohm=R_OHM)
    m = fit.model
    assert m.provenance["grade_tied_to_inertia"] and m.theta_pos[3] == m.theta_pos[2]
    assert m.i_max_a == pytest.approx(cap)
    assert m.theta_pos[2] == pytest.approx(MASS_KG / N_CELLS / ETA_DRIVE, rel=0.02)   # capped samples not fitted
    assert np.max(m.current_a(v, a + 2.0, 0.0 * v)) == pytest.approx(cap)


def test_load_model_file_round_trip_and_bad_files(tmp_path):
    m = LoadModel((1.0, 2e-3, 30.0, 31.0), (0.5, 1e-3, 15.0, 16.0), 0.7, i_min_a=-100.0, i_max_a=200.0,
                  provenance={"command": "test"})
    back = LoadModel.load(m.save(tmp_path / "lm.yaml"))
    assert back == m and back.provenance == {"command": "test"}
    (tmp_path / "bad.yaml").write_text("load_model: {theta_pos: [1, 2], bogus: 1}\n")
    with pytest.raises(ConfigError, match="bogus"):
        LoadModel.load(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="allowed: load_model_public"):
        load_model_path("nonexistent")


def test_packaged_load_model_says_which_command_fitted_it():
    m = LoadModel.load(load_model_path("load_model_thesis"))
    assert m.provenance["command"].startswith("btms identify-load")
    val = {r["cycle"]: r for r in m.provenance["validation"]}
    assert "us06" in val and "us06" not in m.provenance["fit_cycles"]
    assert val["us06"]["rms_error_a"] < 0.1 * val["us06"]["rms_current_a"]


def _profile(t, v, g, i):
    return SimpleNamespace(time_s=t, speed_mps=v, grade_rad=np.arctan(g), current_a=i,
                           traction_power_w=np.zeros_like(t))


def _feed(bus: BusPreview, info: TripInfo, t_from: float, t_to: float):
    """The frames the plant node sends every 100 ms of plant time in (t_from, t_to]."""
    for k in range(int(round(t_from * 10)) + 1, int(round(t_to * 10)) + 1):
        for name in ("TRIP_PREVIEW", "TRIP_HORIZON"):
            bus.on_frame(name, info.signals(name, k / 10))


def test_bus_window_matches_the_perfect_preview_of_the_same_cycle():
    """A horizon generated from the cycle with the true load: the bus window is the perfect
    preview's within the horizon's resolution (100 m points, uniform acceleration between)."""
    t, v, a, g = synthetic_trip(4, n=900)
    model = fit_load_model(v, a, g, true_cell_current(v, a, g), ocv_v=OCV_V, r_ohm=R_OHM).model
    i = model.current_a(v, a, g)                    # the true load of this cycle, by the model
    perfect = PerfectPreview(t, i)
    info = TripInfo(_profile(t, v, g, i))
    bus = BusPreview(model)
    errs, heat_errs, persist_errs, scale, heat = [], [], [], [], []
    last = -0.1
    for t_k in range(60, 800, 7):
        _feed(bus, info, last, float(t_k))
        last = float(t_k)
        w_bus = bus.window(float(t_k), 30, 1.0).current_a
        w_ref = perfect.window(float(t_k), 30, 1.0).current_a
        assert not bus.outside and 30 < bus.covered_s < 80       # 10 points of 100 m at ~20 m/s
        errs.append(w_bus - w_ref)
        persist_errs.append(abs(i[t_k]) - w_ref)                # what persistence would predict
        scale.append(w_ref)
        rms = math.sqrt(np.mean(w_ref ** 2))
        heat.append(rms)
        heat_errs.append(math.sqrt(np.mean(w_bus ** 2)) - rms)
    rms_of = lambda x: float(np.sqrt(np.mean(np.square(np.concatenate(x) if isinstance(x, list) else x))))  # noqa: E731
    # per sample: the 100 m horizon's acceleration resolution (class doc), far better than persistence
    print(f"bus {rms_of(errs):.1f} A, persistence {rms_of(persist_errs):.1f} A, scale {rms_of(scale):.1f} A, "
          f"heat {rms_of(np.array(heat_errs)):.2f} of {rms_of(np.array(heat)):.1f} A")
    assert rms_of(errs) < 0.3 * rms_of(scale)
    assert rms_of(errs) < 0.4 * rms_of(persist_errs)
    # the heat the horizon sees (RMS of each window): within 8 %
    assert rms_of(np.array(heat_errs)) < 0.08 * rms_of(np.array(heat))


def test_bus_window_beyond_the_horizon_is_flagged_and_persists_the_last_prediction():
    t, v, a, g = synthetic_trip(5, n=600)
    model = fit_load_model(v, a, g, true_cell_current(v, a, g), ocv_v=OCV_V, r_ohm=R_OHM).model
    info = TripInfo(_profile(t, v, g, model.current_a(v, a, g)))
    bus = BusPreview(model)
    w = bus.window(0.0, 5, 1.0)                     # no trip frame yet: all flagged, measured current held
    assert bus.outside and bus.outside_from == 0 and np.all(w.current_a == 0.0)
    _feed(bus, info, -0.1, 100.0)
    w = bus.window(100.0, 200, 1.0).current_a
    k = bus.outside_from
    assert bus.outside and 20 < k < 80 and k == math.floor(bus.covered_s)
    assert bus.window(100.0, 200, 1.0).outside_from == k and bus.window(100.0, 10, 1.0).outside_from is None
    assert np.all(w[k + 1:] == w[-1])               # persistence of the predicted value
    assert w[-1] == pytest.approx(math.sqrt(np.mean(w[:k] ** 2)), rel=0.02)   # "mean": the heat rate ahead
    s, _, _, inside = bus.profile(np.array([bus.covered_s + 1.0]))
    pos = info.horizon_position_m
    last = pos[pos > info.odometer_m(100.0)][9]    # the farthest of the 10 points ahead
    assert not inside[0] and s[0] == pytest.approx(info.horizon_speed_mps[pos == last][0], abs=0.01)
    cruise = BusPreview(model, continuation="last")
    _feed(cruise, info, -0.1, 100.0)
    wl = cruise.window(100.0, 200, 1.0).current_a
    g_last = info.horizon_grade_pct[pos == last][0] / 100
    assert wl[-1] == pytest.approx(abs(model.current_a(s[0], 0.0, g_last)), rel=1e-3)   # cruise at the last point


def test_bus_preview_forgets_the_route_when_the_odometer_goes_back():
    t, v, a, g = synthetic_trip(6, n=300)
    model = fit_load_model(v, a, g, true_cell_current(v, a, g), ocv_v=OCV_V, r_ohm=R_OHM).model
    info = TripInfo(_profile(t, v, g, model.current_a(v, a, g)))
    bus = BusPreview(model)
    _feed(bus, info, -0.1, 100.0)
    bus.window(100.0, 5, 1.0)                       # drops the points passed
    assert len(bus._points) == 10 and not bus.outside
    bus.on_frame("TRIP_PREVIEW", {"VehicleSpeed": 0.0, "RoadGrade": 0.0, "TripOdometer": 0.0})   # a new trip
    assert bus._points == {}
    bus.window(0.0, 5, 1.0)
    assert bus.outside and bus.outside_from == 0


def test_perfect_preview_marks_the_window_tail_beyond_its_profile():
    p = PerfectPreview([0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0])
    assert p.window(0.0, 3, 1.0).outside_from is None
    assert p.window(1.0, 4, 1.0).outside_from == 2          # [3, 4) lies after the profile's end


def test_interval_rms_is_the_rms_of_a_zero_order_hold_profile():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([3.0, -4.0, 0.0, 0.0])
    assert interval_rms(t, y, [0.0, 2.0]) == pytest.approx([math.sqrt((9 + 16) / 2)])
    assert interval_rms(t, y, [0.5, 1.5, 3.0]) == pytest.approx([math.sqrt((9 + 16) / 2), math.sqrt(16 * 0.5 / 1.5)])


@pytest.mark.parametrize("controller, needle", [
    ("{type: nmpc, preview: {mode: bus, load_model: load_model_nowhere}}",
     "controller.preview: load_model: 'load_model_nowhere' is not a packaged load model (allowed: load_model_public"),
    ("{type: nmpc, preview: {mode: bus, tau_s: 30}}",
     "mode: bus takes no other keys (allowed: mode, load_model, continuation)"),
    ("{type: nmpc, preview: {mode: smoothed, continuation: last}}", "continuation: applies to mode bus only"),
    ("{type: nmpc, preview: {mode: perfect, load_model: load_model_thesis}}",
     "load_model: applies to mode bus only (mode is perfect)"),
    ("{type: nmpc, preview: radar}", "(allowed: perfect | persistence | smoothed | bus"),
])
def test_bus_preview_keys_are_validated_at_load(tmp_path, controller, needle):
    from btms_hil.scenario import load_scenario

    p = tmp_path / "s.yaml"
    p.write_text(f"name: s\ncycle: udds\nplant: {{initial_temp_c: 30}}\ncontroller: {controller}\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert needle in str(exc.value) and str(exc.value).startswith(str(p))


def test_ev_nmpc_refuses_the_bus_preview(tmp_path):
    from btms_hil.scenario import load_scenario

    p = tmp_path / "ev.yaml"
    p.write_text("name: ev\nplatform: ev\ncycle: udds\nplant: {model: ev}\ncontroller: {type: ev_nmpc, preview: bus}\n")
    with pytest.raises(ConfigError, match="bus predicts the PHEV cell current only"):
        load_scenario(p)


@pytest.mark.slow
def test_identify_load_command_writes_a_model_with_its_provenance(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "lm.yaml"
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "identify-load", "--fit", "udds", "--validate", "hwfet",
                        "--out", str(out)], capture_output=True, text=True, timeout=budget(300))
    assert r.returncode == 0, r.stderr
    m = LoadModel.load(out)
    assert m.provenance["command"] == f"btms identify-load --fit udds --validate hwfet --out {out}"
    assert m.provenance["fit_cycles"] == ["udds"] and m.provenance["validation"][0]["cycle"] == "hwfet"
    assert "validation on hwfet" in r.stdout
    bad = subprocess.run([sys.executable, "-m", "btms_hil.cli", "identify-load", "--fit", "udds", "--validate", "udds",
                          "--out", str(tmp_path / "x.yaml")], capture_output=True, text=True, timeout=budget(300))
    assert bad.returncode == 2 and "--validate: ['udds'] are also fitted" in bad.stderr
    assert not (tmp_path / "x.yaml").exists()
