"""The NMPC's preview from the trip frames on the bus, in the rig (python-can virtual bus, both
nodes as threads) and in MIL: the ECU requires and receives TRIP_PREVIEW/TRIP_HORIZON, its preview
follows the plant's current better than persistence, and MIL builds the same preview, sample by
sample, from the same signal values."""
from __future__ import annotations

import numpy as np
import pytest
from _shared import budget
from test_rig_virtual import nodes, rig, trip_csv_for, write_scenario  # noqa: F401 (rig: fixture)

from btms_hil.mil import TripFrames, run_mil
from btms_hil.scenario import load_scenario
from ecu_ctrl.load_model import interval_rms
from ecu_ctrl.node import required_messages
from ecu_ctrl.preview import TRIP_MESSAGES
from plant_sim.plant import build_plant

N_P = 10
BUS_NMPC = f"{{type: nmpc, solver: cgmres, horizon: {N_P}, lam: 10.0, gam: 0.001, v_max_mps: 24.0, preview: bus}}"


def test_trip_frames_are_required_only_by_a_bus_preview(tmp_path):
    assert not set(TRIP_MESSAGES) & set(required_messages("phev"))
    assert set(TRIP_MESSAGES) <= set(required_messages("phev", TRIP_MESSAGES))
    scn = load_scenario(write_scenario(tmp_path, controller=BUS_NMPC))
    assert scn.controller_spec.trip_messages == TRIP_MESSAGES and not scn.controller_spec.needs_trip
    csv_scn = load_scenario(write_scenario(tmp_path, "csv", controller=BUS_NMPC.replace("bus", "perfect")))
    assert csv_scn.controller_spec.trip_messages == () and csv_scn.controller_spec.needs_trip


def test_mil_trip_frames_are_the_plant_nodes_every_100_ms():
    scn = load_scenario("udds_nmpc")
    frames = TripFrames(build_plant(scn.plant, scn.drive_cycle(), scn.base_dir).trip_profile)
    first = frames.until(0.0)
    assert [n for n, _ in first] == ["TRIP_PREVIEW", "TRIP_HORIZON"]
    assert len(frames.until(1.0)) == 20 and frames.until(1.0) == []


def test_hil_bus_preview_receives_trip_frames_tracks_the_current_and_equals_mil(tmp_path, rig):  # noqa: F811
    scn = load_scenario(write_scenario(tmp_path, duration_s=50.0, initial_temp_c=35.5, controller=BUS_NMPC))
    plant, ecu = nodes(scn, rig, trip_csv_for(scn, tmp_path), tmp_path)
    assert set(TRIP_MESSAGES) <= set(ecu.required)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    pst = plant.run()
    stop.set()
    th.join(budget(10))
    assert pst.finished
    rows = {r["step"]: r for r in ecu.rows}
    assert sorted(rows) == list(range(51)) and all(r["meas_valid"] for r in rows.values())
    provider = ecu.app.controller.preview_provider
    # every trip frame sent up to the last sample's plant time (50 s, every 100 ms) reached the preview
    # (one per 100 ms cycle, staggered before each boundary, plus step 0's burst: 1 + 510)
    assert pst.frames_sent["TRIP_PREVIEW"] == pst.frames_sent["TRIP_HORIZON"] == 511
    assert provider.frames == 2 * 501
    # the preview against the plant's own current (RMS over each window of N_P samples)
    t = np.array(sorted(rows), dtype=float)
    tp = build_plant(scn.plant, scn.drive_cycle(), scn.base_dir).trip_profile
    first_true = interval_rms(tp.time_s, tp.current_a, np.append(t, t[-1] + 1.0))
    first = np.array([rows[k]["preview_current_a"] for k in sorted(rows)])
    assert np.all(np.isfinite(first)) and first[25:].max() > 20.0          # it sees the load once moving
    # MIL: the same frames give the same preview, sample by sample
    mil = run_mil(scn, tmp_path / "mil", progress=False).record
    assert mil.column("preview_current_a")[:51] == pytest.approx(first, abs=1e-9)
    outside = mil.column("preview_outside")[:51]
    assert ecu.stats.preview_outside_steps == int(outside.sum()) > 0        # the trip's end is flagged
    assert ecu.events.counts.get("preview_outside") == 1
    # tracking: over the moving part inside the horizon, the bus window's heat is closer to the
    # plant's than persistence of the measured current (and than predicting nothing)
    win = mil.column("preview_window_rms_a")[:51]
    win_true = interval_rms(tp.time_s, tp.current_a, np.stack([t, t + N_P]).T.ravel())[::2]
    moving = (t >= 15) & (outside == 0)
    persist = np.abs(np.array([rows[k]["current_a"] for k in sorted(rows)]))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x[moving]))))   # noqa: E731
    assert rms(win - win_true) < 0.9 * rms(persist - win_true)
    assert rms(win - win_true) < 0.6 * rms(win_true)
    assert rms(first - first_true) < rms(first_true)


def test_a_plant_without_trip_frames_degrades_a_bus_preview_ecu_and_names_the_message(tmp_path, rig,  # noqa: F811
                                                                                        monkeypatch):
    """The DBC: TRIP_PREVIEW and TRIP_HORIZON are required by a trip-preview controller.  A plant
    that never sends them gets the safe command (FALLBACK) with the missing message named; the
    CSV preview never requires them (test above)."""
    import plant_sim.node as plant_node

    monkeypatch.setattr(plant_node, "SEND_ORDER", tuple(n for n in plant_node.SEND_ORDER if n not in TRIP_MESSAGES))
    scn = load_scenario(write_scenario(tmp_path, duration_s=5.0, initial_temp_c=30.0, controller=BUS_NMPC))
    plant, ecu = nodes(scn, rig, trip_csv_for(scn, tmp_path), tmp_path)
    th, stop = rig.start(ecu.run)
    assert ecu.ready.wait(budget(10))
    pst = plant.run()
    stop.set()
    th.join(budget(10))
    assert "TRIP_PREVIEW" not in pst.frames_sent
    assert len(ecu.rows) == 6 and all(r["mode"] == "FALLBACK" and not r["meas_valid"] for r in ecu.rows)
    assert set(ecu.stats.degraded_reasons) == {"TRIP_PREVIEW no data"}
    assert all(r["fan_velocity_mps"] == pytest.approx(24.0) for r in ecu.rows)     # the thermostat's v_max


def test_preview_value_measures_the_three_sources_and_the_oracle(tmp_path):
    """python -m btms_hil.preview_value: one MIL run per preview source, the window error ordered
    perfect < bus < persistence on the start of UDDS; the oracle (true current inside the bus
    horizon's coverage) errs less than the bus inside it; CSV, JSON with the command, PNG."""
    import json

    from btms_hil.preview_value import main

    scn = write_scenario(tmp_path, duration_s=60.0, initial_temp_c=35.5, controller=BUS_NMPC)
    assert main([str(scn), "--modes", "perfect,bus,persistence,bus_oracle", "--out", str(tmp_path / "pv")]) == 0
    data = json.loads((tmp_path / "pv" / "preview_value.json").read_text())
    assert data["command"].startswith("python -m btms_hil.preview_value ")
    rows = {r["mode"]: r for r in data["rows"]}
    err = {m: r["window_error_rms_a"] for m, r in rows.items()}
    assert err["perfect"] < err["bus"] < err["persistence"]
    assert err["bus_oracle"] < err["bus"]
    assert rows["perfect"]["preview_outside_samples"] == 0 < rows["bus"]["preview_outside_samples"]
    assert (tmp_path / "pv" / "preview_value.png").stat().st_size > 10_000
    assert (tmp_path / "pv" / "preview_value.csv").read_text().count("\n") == 5
