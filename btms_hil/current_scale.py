"""Which current scales the thesis's own contrasts admit, against the currents the car draws.

The thermal scale is the thesis's (eq. 3.21, the ``thesis`` parameter set); the currents come
from the powertrain as the Prius Plug-in drives (plant_sim.vehicle).  Each of the thesis's
open-loop contrasts is a threshold on one scale factor k of the trip's cell current (the Joule
heat goes with k^2): "the thermostat exceeds 40 degC on Calgary-Vancouver" holds for k above some
k*, "the fan always on at 8 m/s holds 40 degC" for k below another.  A cycle's contrasts can all
hold only inside the intersection of their intervals; k = 1 is the car.  This is the measurement
behind every Calgary-Vancouver finding that does not reproduce: if k = 1 lies outside the window
(or the window is empty), no fan controller on this plant can show the thesis's contrast, and the
gap is the currents' size (or shape), not the controllers.

Each threshold is found by bisection on k in [0, K_MAX] for the peak module temperature crossing
its level (40 degC; 35 degC for "the thermostat switches on"), with the policies of
``btms findings`` (plant runs at 1 s).  The peak is monotone in k for these open-loop policies
(more heat, hotter everywhere); each bracket's ends are checked and a threshold outside the bracket
is reported as such (``<= 0`` or ``> K_MAX``), never extrapolated.
"""
from __future__ import annotations

import functools
import math

K_MAX = 4.0
K_TOL = 0.005
LIMIT_C = 40.0
SWITCH_ON_C = 35.0

#: (id, cycle, policy, fan m/s, level degC, side): side "above" = the thesis's claim needs the peak
#: above the level (so k above the threshold), "below" = at or below it
CONTRASTS = (
    ("cv_thermostat_exceeds", "calgary_vancouver", "thermostat", 24.0, LIMIT_C, "above"),
    ("cv_always24_holds", "calgary_vancouver", "always", 24.0, LIMIT_C, "below"),
    ("cv_always8_holds", "calgary_vancouver", "always", 8.0, LIMIT_C, "below"),
    ("us06_always50_exceeds", "4xus06", "always", 50.0, LIMIT_C, "above"),
    ("us06_always100_holds", "4xus06", "always", 100.0, LIMIT_C, "below"),
    ("udds_thermostat_switches_on", "udds", "off", 0.0, SWITCH_ON_C, "above"),
    ("udds_no_fan_exceeds", "udds", "off", 0.0, LIMIT_C, "above"),
    ("udds_thermostat_holds", "udds", "thermostat", 24.0, LIMIT_C, "below"),
)
ENERGY_MANAGEMENTS = ("charge_sustaining", "cd_then_cs")
EM_LABEL = {"charge_sustaining": "HV (charge-sustaining)", "cd_then_cs": "EV mode, then HV"}
MARK = "current_scale"


def _peak(parameters: str, cycle: str, policy: str, velocity_mps: float, em: str, k: float) -> float:
    from .plant_runs import plant_run

    r = plant_run(parameters, cycle, policy, velocity_mps=velocity_mps or 24.0, energy_management=em,
                  current_scale=k)
    return math.inf if r["stopped_at_95c"] else r["peak_temp_c"]


def threshold(peak_at, level_c: float, k_max: float = K_MAX, tol: float = K_TOL) -> float:
    """The scale k* at which ``peak_at(k)`` crosses ``level_c`` (peak <= level below k*):
    0.0 when even k = 0 is above the level, inf when k_max is still at or below it."""
    if peak_at(0.0) > level_c:
        return 0.0
    if peak_at(k_max) <= level_c:
        return math.inf
    lo, hi = 0.0, k_max
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if peak_at(mid) > level_c:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def probe(parameters: str = "thesis") -> dict:
    """Every contrast's threshold for each energy management, and each cycle's admissible window."""
    rows = []
    for em in ENERGY_MANAGEMENTS:
        for cid, cycle, policy, v, level, side in CONTRASTS:
            k = threshold(functools.partial(_peak, parameters, cycle, policy, v, em), level)
            rows.append({"id": cid, "cycle": cycle, "energy_management": em, "policy": policy, "velocity_mps": v,
                         "level_c": level, "side": side, "k_threshold": k,
                         "holds_at_k1": (1.0 > k) if side == "above" else (1.0 <= k)})
    windows = []
    for em in ENERGY_MANAGEMENTS:
        for cycle in dict.fromkeys(c[1] for c in CONTRASTS):
            sel = [r for r in rows if r["energy_management"] == em and r["cycle"] == cycle]
            lo = max([r["k_threshold"] for r in sel if r["side"] == "above"], default=0.0)
            hi = min([r["k_threshold"] for r in sel if r["side"] == "below"], default=math.inf)
            windows.append({"cycle": cycle, "energy_management": em, "k_low": lo, "k_high": hi,
                            "empty": not lo < hi, "car_inside": lo < 1.0 <= hi})
    return {"parameters": parameters, "k_max": K_MAX, "k_tol": K_TOL, "contrasts": rows, "windows": windows}


def _k(x: float) -> str:
    if x == math.inf:
        return f"> {K_MAX:g}"
    return "<= 0" if x == 0.0 else f"{x:.2f}"


def markdown(data: dict) -> str:
    """The generated table (in the findings block of the README)."""
    lines = [f"Which scale k of the car's cell current the thesis's contrasts admit (`{data['parameters']}` set, "
             f"eq. 3.21's thermal scale; k = 1 is the powertrain as the car drives; bisection to "
             f"{data['k_tol']:g}; `btms_hil.current_scale`):", "",
             "| cycle | energy management | thresholds (the claim holds for k ...) | admissible k | the car (k = 1) |",
             "|---|---|---|---|---|"]
    for w in data["windows"]:
        sel = [r for r in data["contrasts"] if r["cycle"] == w["cycle"]
               and r["energy_management"] == w["energy_management"]]
        th = "; ".join(f"{r['id']} {'>' if r['side'] == 'above' else '<='} {_k(r['k_threshold'])}" for r in sel)
        win = "**empty**" if w["empty"] else f"{_k(w['k_low'])} < k <= {_k(w['k_high'])}"
        car = "inside" if w["car_inside"] else "**outside**: " + ", ".join(
            r["id"] for r in sel if not r["holds_at_k1"])
        lines.append(f"| {w['cycle']} | {EM_LABEL[w['energy_management']]} | {th} | {win} "
                     f"| {car} |")
    return "\n".join(lines)
