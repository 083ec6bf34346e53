"""R_int cell model: eq. 3.25, the power limit, coulomb counting, the maps' temperature trend."""
import math
import timeit

import numpy as np
import pytest

from plant_sim.electrical import (
    ADVISOR_SAFT_LI7,
    PRIUS_PHV_CELL_MAPS,
    CellElectricalModel,
    OutOfMapError,
    PackElectricalModel,
    PowerLimitError,
    current_from_power,
)
from plant_sim.params import PRIUS_PHV_PACK

CELL = CellElectricalModel()


@pytest.mark.parametrize("soc, temp_c", [(0.25, 0.0), (0.5, 25.0), (0.85, 41.0), (0.33, 12.5), (0.7, 33.0)])
def test_eq_3_25_delivers_the_requested_power(soc, temp_c):
    u = CELL.ocv_v(soc, temp_c)
    pmax = CELL.max_discharge_power_w(soc, temp_c)
    for p in np.concatenate([np.linspace(-600.0, -1.0, 7), [0.0], np.linspace(1.0, 0.99 * pmax, 9)]):
        i = CELL.current_from_power(float(p), soc, temp_c)
        r = CELL.resistance_ohm(soc, temp_c, i)
        # independent check: terminal voltage times current is the power (eq. 3.23 + 3.24)
        assert (u - r * i) * i == pytest.approx(p, rel=1e-10, abs=1e-9)
        # and it is the thesis's root (U - sqrt(U^2 - 4RP)) / 2R, the one with I -> P/U as P -> 0
        assert i == pytest.approx((u - math.sqrt(u * u - 4 * r * p)) / (2 * r), rel=1e-9, abs=1e-12)
        assert math.copysign(1.0, i) == math.copysign(1.0, p) or p == 0.0


def test_power_limit_error_at_and_above_matched_load():
    soc, t = 0.5, 25.0
    u, r = CELL.ocv_v(soc, t), CELL.resistance_ohm(soc, t)
    pmax = u * u / (4 * r)
    assert CELL.max_discharge_power_w(soc, t) == pytest.approx(pmax, rel=1e-12)
    for p in (pmax, pmax * (1 + 1e-9), 1.5 * pmax, 10 * pmax):
        with pytest.raises(PowerLimitError, match="at most U_oc\\^2/\\(4R\\)"):
            CELL.current_from_power(p, soc, t)
    # just below the limit the current approaches the matched-load current U/(2R)
    i = CELL.current_from_power(pmax * (1 - 1e-8), soc, t)
    assert i == pytest.approx(u / (2 * r), rel=1e-3)
    with pytest.raises(PowerLimitError, match="sample 1"):
        CELL.current_from_power(np.array([10.0, 2 * pmax]), soc, t)


def test_power_limit_is_far_lower_when_cold():
    assert CELL.max_discharge_power_w(0.3, 0.0) < 0.5 * CELL.max_discharge_power_w(0.3, 25.0)


def test_coulomb_counting_constant_current():
    q_ah = CELL.capacity_ah
    i_a, dt, n = 43.0, 0.01, 36_000            # 6 minutes at 2C in 10 ms steps
    soc = 0.9
    for _ in range(n):
        soc = CELL.soc_step(soc, i_a, dt)
    expected = 0.9 - i_a * n * dt / (3600 * q_ah)
    assert soc == pytest.approx(expected, abs=1e-10)
    trace = CELL.integrate_soc(np.full(360, i_a), 1.0, 0.9)
    assert trace.shape == (361,)
    assert trace[-1] == pytest.approx(expected, abs=1e-12)
    assert np.all(np.diff(trace) < 0)
    # charging raises SOC by the same amount
    assert CELL.integrate_soc(np.full(360, -i_a), 1.0, 0.5)[-1] == pytest.approx(0.5 + 0.9 - expected, abs=1e-12)


def test_resistance_rises_when_cold():
    socs = np.linspace(0.2, 1.0, 17)
    r0 = CELL.resistance_ohm(socs, np.full_like(socs, 0.0))
    r25 = CELL.resistance_ohm(socs, np.full_like(socs, 25.0))
    assert np.all(r0 > 1.8 * r25)
    # monotone between the 0 and 25 degC nodes
    temps = np.linspace(0.0, 25.0, 11)
    r = [CELL.resistance_ohm(0.5, float(t)) for t in temps]
    assert np.all(np.diff(r) < 0)


def test_resistance_in_the_public_range_for_a_21_ah_cell():
    # ~20 Ah PHEV cells: 1.5-3.5 mOhm DC resistance at 25 degC across the usable SOC window
    for soc in np.linspace(0.2, 0.9, 8):
        assert 1.5e-3 <= CELL.resistance_ohm(float(soc), 25.0) <= 3.5e-3


def test_maps_are_advisor_data_scaled_by_capacity():
    f = ADVISOR_SAFT_LI7.capacity_ah / 21.5
    for j, t in enumerate(ADVISOR_SAFT_LI7.temp_c):
        for i, s in enumerate(ADVISOR_SAFT_LI7.soc):
            assert CELL.resistance_ohm(s, t) == pytest.approx(ADVISOR_SAFT_LI7.r_discharge_ohm[j][i] * f, rel=1e-12)
            assert CELL.resistance_ohm(s, t, -1.0) == pytest.approx(ADVISOR_SAFT_LI7.r_charge_ohm[j][i] * f,
                                                                    rel=1e-12)
            assert CELL.ocv_v(s, t) == ADVISOR_SAFT_LI7.ocv_v[j][i]
    # bilinear interpolation, checked by hand between nodes soc 0.4/0.6 and 25/41 degC
    o = PRIUS_PHV_CELL_MAPS.ocv_v
    by_hand = 0.5 * (0.75 * o[1][3] + 0.25 * o[1][4]) + 0.5 * (0.75 * o[2][3] + 0.25 * o[2][4])
    assert CELL.ocv_v(0.45, 33.0) == pytest.approx(by_hand, rel=1e-14)


def test_ocv_increases_with_soc():
    for t in (0.0, 25.0, 41.0):
        v = CELL.ocv_v(np.linspace(0, 1, 101), np.full(101, t))
        assert np.all(np.diff(v) > 0)


def test_scalar_and_array_paths_agree():
    rng = np.random.default_rng(1)
    soc = rng.uniform(0.0, 1.0, 200)
    temp = rng.uniform(0.0, 41.0, 200)
    p = rng.uniform(-0.5, 0.9, 200) * CELL.max_discharge_power_w(soc, temp)
    r_arr = CELL.resistance_ohm(soc, temp, p)
    i_arr = CELL.current_from_power(p, soc, temp)
    for k in range(200):
        assert r_arr[k] == pytest.approx(CELL.resistance_ohm(float(soc[k]), float(temp[k]), float(p[k])), rel=1e-13)
        assert i_arr[k] == pytest.approx(CELL.current_from_power(float(p[k]), float(soc[k]), float(temp[k])),
                                         rel=1e-12)
        u, rd, rc = CELL.ocv_and_resistances(float(soc[k]), float(temp[k]))
        assert (u, rd, rc) == pytest.approx((CELL.ocv_v(float(soc[k]), float(temp[k])),
                                             CELL.resistance_ohm(float(soc[k]), float(temp[k])),
                                             CELL.resistance_ohm(float(soc[k]), float(temp[k]), -1.0)), rel=1e-13)


def test_out_of_map_clamps_with_counter_or_raises():
    cell = CellElectricalModel(temp_out_of_range="clamp")
    assert cell.out_of_map_count == 0
    assert cell.resistance_ohm(0.5, 55.0) == cell.resistance_ohm(0.5, 41.0)
    assert cell.resistance_ohm(0.5, -10.0) == cell.resistance_ohm(0.5, 0.0)
    assert cell.out_of_map_count == 4 - 2  # the two in-map calls do not count
    cell.resistance_ohm(np.array([0.5, 0.5]), np.array([20.0, 50.0]))
    assert cell.out_of_map_count == 3
    strict = CellElectricalModel(temp_out_of_range="raise")
    with pytest.raises(OutOfMapError, match=r"55.0 degC outside the map \[0.0, 41.0\]"):
        strict.resistance_ohm(0.5, 55.0)
    with pytest.raises(OutOfMapError, match="outside the map"):
        strict.ocv_v(np.array([0.5]), np.array([-5.0]))
    for bad in (-0.01, 1.01, float("nan")):
        with pytest.raises(OutOfMapError, match="SOC"):
            cell.ocv_v(bad, 25.0)
    with pytest.raises(ValueError, match="'clamp' or 'raise'"):
        CellElectricalModel(temp_out_of_range="extrapolate")


def test_pack_wrapper_series_parallel():
    pack = PackElectricalModel.from_params(CELL, PRIUS_PHV_PACK)
    assert pack.n_cells == 56
    soc, t = 0.6, 25.0
    assert pack.ocv_v(soc, t) == pytest.approx(56 * CELL.ocv_v(soc, t))
    assert pack.resistance_ohm(soc, t) == pytest.approx(56 * CELL.resistance_ohm(soc, t))
    p = 20e3
    i_pack = pack.current_from_power(p, soc, t)
    assert i_pack == pytest.approx(CELL.current_from_power(p / 56, soc, t))
    assert pack.terminal_voltage_v(i_pack, soc, t) * i_pack == pytest.approx(p, rel=1e-10)
    # 2 in parallel: half the resistance, double the current for the same voltage
    p2 = PackElectricalModel(CELL, 10, 2)
    assert p2.resistance_ohm(soc, t) == pytest.approx(5 * CELL.resistance_ohm(soc, t))
    assert p2.capacity_ah == pytest.approx(2 * CELL.capacity_ah)
    i2 = p2.current_from_power(4000.0, soc, t)
    assert p2.terminal_voltage_v(i2, soc, t) * i2 == pytest.approx(4000.0, rel=1e-10)
    # pack energy from the map vs the 4.4 kWh rating: the map's OCV is ~3.5 % under 3.70 V
    s = np.linspace(0, 1, 1001)
    e_kwh = np.trapezoid(pack.ocv_v(s, np.full_like(s, 25.0)), s) * pack.capacity_ah / 1e3
    assert e_kwh == pytest.approx(PRIUS_PHV_PACK.energy_kwh, rel=0.05)
    with pytest.raises(ValueError, match="integers >= 1"):
        PackElectricalModel(CELL, 0)


def test_module_level_eq_3_25_handles_charge_and_rejects_overload():
    assert current_from_power(-100.0, 3.6, 0.002) < 0
    assert current_from_power(0.0, 3.6, 0.002) == 0.0
    with pytest.raises(PowerLimitError):
        current_from_power(3.6 ** 2 / (4 * 0.002), 3.6, 0.002)


def test_resistance_lookup_is_cheap():
    n = 20_000
    per_call = timeit.timeit(lambda: CELL.resistance_ohm(0.55, 31.2), number=n) / n
    assert per_call < 20e-6   # typically ~2 us
