"""`btms identify --from BUS_LOG`: the control model fitted from a run's CAN traffic alone.

A short in-process HIL run (plant and ECU nodes on python-can's virtual bus, the rig's own
candump recording) on the public plant set with the thermostat from 34.5 degC: the fan is
off for a quarter of the run and on at 24 m/s for the rest, so the heating (A1) and the
cooling (A2) are both seen.  The same run is identified twice, from its plant.csv and from
its bus.log decoded with dbc/btms.dbc; the two differ only by the DBC's quantisation.

The tolerance is computed, not chosen: each decoded value differs from the CSV's by at most
half a DBC step (ModuleTemp/InletAirTemp 0.01 K, CellCurrent 0.02 A, FanVelocityApplied
0.01 m/s) plus half the CSV's last digit (``%.6g``).  Through the model's Euler recursion
x[k+1] = a_k x[k] + b_k (ecu_ctrl.identification.simulate) those input errors bound the
change of the simulated temperature, sample by sample (B[k+1] = |a_k| B[k] + dt |db_k/du| eps_u,
the model's own derivatives); adding the measured temperature's error bounds the change of
every residual; the fitted parameters move by -J^+ dr to first order (J the residual's
Jacobian at the CSV fit), so |dA_i| <= sum_n |J^+_in| |dr_n|max.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _shared import btms, scaled_realtime_factor

from ecu_ctrl.control_model import temp_rate
from ecu_ctrl.identification import simulate_recording

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = """\
name: identify_buslog
platform: phev
cycle: udds
duration_s: 900
plant: {model: high_fidelity, parameters: public, initial_temp_c: 34.5, initial_soc: 0.85, step_s: 0.1}
controller: {type: rule_based, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: RTF}
"""
#: half a DBC step (dbc/btms.dbc scale / 2) per decoded column
HALF_STEP = {"module_temp_c": 0.005, "inlet_temp_c": 0.005, "current_a": 0.01, "velocity_mps": 0.005}
CSV_COLUMN = {"module_temp_c": "module_temp_c", "inlet_temp_c": "inlet_temp_c", "current_a": "current_a",
              "velocity_mps": "fan_velocity_mps"}


def _btms(*args, **kw):
    return btms(*args, timeout=600, **kw)


def _csv_half_digit(x: np.ndarray) -> np.ndarray:
    """Half the last digit CsvRows writes (``%.6g``: 6 significant digits)."""
    mag = np.floor(np.log10(np.maximum(np.abs(x), 1e-300)))
    return np.where(x == 0, 0.0, 0.5 * 10.0 ** (mag - 5))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify_buslog")
    # 50x on the idle reference host, slower on a busier one (the identification is in plant time)
    (d / "scn.yaml").write_text(SCENARIO.replace("RTF", str(scaled_realtime_factor(50.0))))
    out = d / "run"
    r = _btms("hil", d / "scn.yaml", "--in-process", "--quiet", "--out", out)
    assert r.returncode in (0, 4), r.stderr      # 4: complete but INVALID (a loaded host): the recording is whole
    return out


def _fit(tmp: Path, src: Path, name: str) -> dict:
    r = _btms("identify", "--from", src, "--out", tmp / name)
    assert r.returncode == 0, r.stderr
    return json.loads((tmp / name / "identification.json").read_text())


@pytest.mark.slow
def test_bus_log_and_plant_csv_identify_the_same_model_within_the_dbc_quantisation(run, tmp_path):
    from btms_hil.hil import read_csv
    from btms_hil.identify import load_bus_log, load_run

    bus = load_bus_log(run / "bus.log")
    csv_cols = read_csv(run / "plant.csv")
    n = bus["time_s"].size
    # the plant's last CSV row (the final state) has no frame: the log ends one period earlier
    assert csv_cols["time_s"].size == n + 1
    np.testing.assert_allclose(bus["time_s"], csv_cols["time_s"][:n], atol=1e-9)
    eps_raw = {}
    for col, half in HALF_STEP.items():
        x_csv = csv_cols[CSV_COLUMN[col]][:n]
        eps_raw[col] = half + _csv_half_digit(x_csv)
        diff = np.abs(bus[col] - x_csv)
        assert np.all(diff <= eps_raw[col] + 1e-9), col        # decoded, rounded to the DBC's step
    assert np.max(np.abs(bus["module_temp_c"] - csv_cols["module_temp_c"][:n])) > 0.001  # really the log's values

    # the plant.csv of the same span as a recording (what `--from run/` fits, without the last row)
    lines = (run / "plant.csv").read_text().splitlines()
    (tmp_path / "plant.csv").write_text("\n".join(lines[:n + 1]) + "\n")
    rec = load_run(tmp_path / "plant.csv")
    got_csv = _fit(tmp_path, tmp_path / "plant.csv", "csv")
    got_bus = _fit(tmp_path, run / "bus.log", "bus")
    assert got_bus["samples"] == got_csv["samples"] == rec.time_s.size
    for got in (got_csv, got_bus):
        assert "a1" in got["stderr"] and "a2" in got["stderr"]       # both determined by this run

    # per-sample error bounds of the 1 s recording (the aggregation keeps a bound: the interval's
    # first value for temperatures, RMS and mean are 1-Lipschitz in the max norm)
    k = np.floor((csv_cols["time_s"][:n] - csv_cols["time_s"][0]) / 1.0 + 1e-9).astype(int)
    eps = {c: np.array([eps_raw[c][k == j].max() for j in range(rec.time_s.size)]) for c in HALF_STEP}

    from ecu_ctrl.control_model import ControlModelParams

    p = replace(ControlModelParams(), **{n_: got_csv["params"][n_] for n_ in ("a1", "a2", "a3", "m")},
                a4=float("nan"), a5=float("nan"))
    x = simulate_recording(p, rec)
    dt = np.diff(rec.time_s)
    v, i, tin = rec.velocity_mps[:-1], rec.current_a[:-1], rec.inlet_temp_c[:-1]
    cool = -temp_rate(1.0, v, 0.0, 0.0, p)                                   # c_k
    dh_di = np.abs(temp_rate(0.0, v, i + 1e-3, 0.0, p) - temp_rate(0.0, v, i - 1e-3, 0.0, p)) / 2e-3
    hv = 1e-6 * np.maximum(v, 1.0)
    dc_dv = np.where(v > 0, np.abs(-temp_rate(1.0, v + hv, 0.0, 0.0, p) + temp_rate(1.0, np.maximum(v - hv, 0.0),
                                                                                     0.0, 0.0, p)) / (2 * hv), 0.0)
    drive = dt * (dh_di * eps["current_a"][:-1] + dc_dv * eps["velocity_mps"][:-1] * np.abs(x[:-1] - tin)
                  + cool * eps["inlet_temp_c"][:-1])
    bound_x = np.empty_like(x)
    bound_x[0] = eps["module_temp_c"][0]
    for j in range(dt.size):
        bound_x[j + 1] = abs(1.0 - dt[j] * cool[j]) * bound_x[j] + drive[j]
    bound_r = bound_x + eps["module_temp_c"]

    def resid(a1, a2):
        return simulate_recording(replace(p, a1=a1, a2=a2), rec) - rec.module_temp_c

    jac = np.column_stack([(resid(p.a1 * (1 + h), p.a2) - resid(p.a1 * (1 - h), p.a2)) / (2 * h * p.a1)
                           if c == 0 else
                           (resid(p.a1, p.a2 * (1 + h)) - resid(p.a1, p.a2 * (1 - h))) / (2 * h * p.a2)
                           for c, h in ((0, 1e-6), (1, 1e-6))])
    tol = np.abs(np.linalg.pinv(jac)) @ bound_r
    for name, t in zip(("a1", "a2"), tol):
        d = abs(got_bus["params"][name] - got_csv["params"][name])
        rel = t / got_csv["params"][name]
        print(f"{name}: csv {got_csv['params'][name]:.6e}, bus {got_bus['params'][name]:.6e}, |d| {d:.3e}, "
              f"quantisation bound {t:.3e} ({rel:.2%})")
        assert d <= t, name
        assert rel < 0.05, name           # the bound is a real constraint, not a vacuous one


@pytest.mark.slow
def test_a_log_without_plant_measurements_is_one_line_exit_2(run, tmp_path):
    log = tmp_path / "ecu_only.log"
    lines = (run / "bus.log").read_text().splitlines()
    kept = [ln for ln in lines if " 110#" not in ln]           # PLANT_MEASUREMENTS is 0x110
    assert 0 < len(kept) < len(lines)
    log.write_text("\n".join(kept) + "\n")
    r = _btms("identify", "--from", log, "--out", tmp_path / "o")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "PLANT_MEASUREMENTS" in r.stderr and str(log) in r.stderr


@pytest.mark.slow
def test_an_unknown_suffix_is_one_line_exit_2(run, tmp_path):
    src = tmp_path / "bus.txt"
    src.write_text((run / "bus.log").read_text())
    r = _btms("identify", "--from", src, "--out", tmp_path / "o")
    assert r.returncode == 2
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "bus.txt" in line and ".log" in line and ".csv" in line, line


@pytest.mark.slow
def test_a_corrupted_frame_is_not_data(run, tmp_path):
    """A frame whose CRC is wrong is rejected by the DBC's checks, as a receiving node would."""
    from btms_hil.identify import load_bus_log

    lines = (run / "bus.log").read_text().splitlines()
    j = next(k for k, ln in enumerate(lines) if " 110#" in ln and k > 100)
    head, data = lines[j].rsplit("#", 1)
    lines[j] = f"{head}#{'FFFF' + data[4:]}"                  # ModuleTemp bytes changed, CRC kept
    (tmp_path / "bad.log").write_text("\n".join(lines) + "\n")
    good, bad = load_bus_log(run / "bus.log"), load_bus_log(tmp_path / "bad.log")
    assert bad["time_s"].size == good["time_s"].size - 1
    assert not np.any(np.isclose(bad["module_temp_c"], -0.01))  # 0xFFFF would decode as -0.01 degC
