"""Forced convection across a staggered tube bank (thesis eqs. 3.9-3.17, Table 3.2).

The module's cells are treated as a staggered bank of cylinders (Yuksel's model,
thesis section 3.1.3).  Nusselt number by Zukauskas' correlation

    Nu = C * Re_max^m * Pr^0.36 * (Pr/Pr_s)^(1/4)                         (eq. 3.12)

with C, m by Reynolds band (Table 3.2).  For 10^2 < Re < 10^3 the thesis (after
Incropera) says "isolated cylinder approximation": we use Churchill-Bernstein's
correlation for a single cylinder in cross flow, with the same (Pr/Pr_s)^(1/4)
property correction.

Table 3.2's bands do not meet: at Re = 10^3 the bank law 0.40 Re^0.6 gives ~40 %
more than the isolated cylinder, and at 2x10^5 the two bank laws differ by ~5 %.
A jump in h makes the fixed-step integrator chatter when the fan sits at a band
edge and breaks gradient-based identification, so log(Nu) is blended with a
smoothstep over +-0.05 decades (+-12 % in Re) around each boundary.  Outside the
blend zones the correlations are used unchanged.
"""
from __future__ import annotations

import math

# (lower Re edge of band, C, m) for the tube-bank bands; None marks the isolated-cylinder band.
_BANDS = (
    (0.0, 0.90, 0.40),        # 10 - 10^2 (also used below Re = 10, where Nu -> 0 as Re^0.4)
    (1.0e2, None, None),      # 10^2 - 10^3: isolated cylinder (Churchill-Bernstein)
    (1.0e3, 0.40, 0.60),      # 10^3 - 2x10^5
    (2.0e5, 0.022, 0.84),     # 2x10^5 - 2x10^6 (and beyond, extrapolated)
)
_EDGES = (1.0e2, 1.0e3, 2.0e5)
_BLEND_DECADES = 0.05


def max_velocity_gain(transverse_pitch_m: float, diagonal_pitch_m: float, diameter_m: float) -> float:
    """V_max / V of a staggered bank (eq. 3.17): S_T / max(S_T - D, 2 (S_D - D)).

    For S_T = 1.4 d with 2 (S_D - D) < (S_T - D) this is 3.5, the thesis's gain.
    """
    gap = max(transverse_pitch_m - diameter_m, 2.0 * (diagonal_pitch_m - diameter_m))
    if gap <= 0.0:
        raise ValueError("tube-bank pitches must exceed the cell diameter")
    return transverse_pitch_m / gap


def churchill_bernstein(re: float, pr: float) -> float:
    """Average Nu of a single cylinder in cross flow (Churchill & Bernstein 1977), Re*Pr > 0.2."""
    return 0.3 + (0.62 * math.sqrt(re) * pr ** (1.0 / 3.0)
                  / (1.0 + (0.4 / pr) ** (2.0 / 3.0)) ** 0.25
                  * (1.0 + (re / 282000.0) ** 0.625) ** 0.8)


def _band_nusselt(band: int, re: float, pr: float) -> float:
    _, c, m = _BANDS[band]
    if c is None:
        return churchill_bernstein(re, pr)
    return c * re ** m * pr ** 0.36


def nusselt(re: float, pr: float, pr_s: float) -> float:
    """Average Nusselt number of the bank at Re_max (continuous in Re, see module doc)."""
    if re <= 0.0:
        return 0.0
    correction = (pr / pr_s) ** 0.25
    lg = math.log10(re)
    for i, edge in enumerate(_EDGES):
        le = math.log10(edge)
        if abs(lg - le) < _BLEND_DECADES:
            s = (lg - le + _BLEND_DECADES) / (2.0 * _BLEND_DECADES)
            s = s * s * (3.0 - 2.0 * s)                       # smoothstep 0..1
            lo = math.log(_band_nusselt(i, re, pr))
            hi = math.log(_band_nusselt(i + 1, re, pr))
            return math.exp(lo + s * (hi - lo)) * correction
    band = sum(1 for edge in _EDGES if re >= edge)
    return _band_nusselt(band, re, pr) * correction


def reynolds(velocity_mps: float, diameter_m: float, kinematic_viscosity_m2ps: float) -> float:
    """Re = V d / nu (eq. 3.14)."""
    return velocity_mps * diameter_m / kinematic_viscosity_m2ps


def log_mean_temp_difference(temp_diff_in_k: float, ntu: float) -> float:
    """Log-mean temperature difference (eq. 3.10) for a bank with T - T_out = (T - T_in) e^-NTU.

    Eq. 3.10 with (T - T_out)/(T - T_in) = exp(-NTU) (eq. 3.15) is (T - T_in)(1 - e^-NTU)/NTU,
    evaluated with expm1 so that it is exact for NTU -> 0 and never 0/0 when T = T_in.
    """
    if ntu < 1e-12:
        return temp_diff_in_k
    return temp_diff_in_k * (-math.expm1(-ntu)) / ntu
