"""Control-oriented PHEV module model (thesis section 3.1.5, eq. 3.19).

Three parameters (A1, A2, A3) and the exponent m:

    T_o   = T - (T - T_amb) * exp(A3 / V)
    dT    = log-mean temperature difference of (T - T_amb) and (T - T_o)
    dT/dt = N * A1 * I^2 - A2 * V^m * dT                      (N = 3 in the thesis)

With (T - T_o) = (T - T_amb) * exp(A3/V) the log-mean difference has the closed
form dT = (T - T_amb) * (1 - exp(-a)) / a with a = -A3/V > 0, computed with expm1
so that it never evaluates 0/0 (a -> 0 gives dT -> T - T_amb).

The five-parameter variant adds the fan-off branch (V = 0) of the Autonomie model:
    dT/dt = N * A1 * I^2 - (T - T_amb) / (A4 * A5)      A4 = R_th (K/W), A5 = m*c_p (J/K)

The ECU integrates it with forward Euler at the controller sample time; the
thermal time constant (~10^3 s) is three orders above the 1 s sample, so Euler's
error is far below the model error.  The numpy and CasADi forms below are the
same expressions, so every solver optimises the same discrete model.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml


@dataclass(frozen=True)
class ControlModelParams:
    """Parameters of eq. 3.19; defaults are the thesis's identified values (eq. 3.21)."""

    a1: float = 4.65001845538083e-6     # K/(A^2 s) per cell
    a2: float = 204.191388712604e-6     # 1/(s (m/s)^m)
    a3: float = -4.75823397492004e-3    # m/s (negative)
    m: float = 0.6                      # Zukauskas exponent for Re 1e3..2e5
    n_cells: int = 3                    # cells per module (the thesis's N)
    a4: float = float("nan")            # R_th fan off (K/W), five-parameter variant
    a5: float = float("nan")            # module heat capacity m*c_p (J/K)

    @property
    def has_fan_off_branch(self) -> bool:
        return bool(np.isfinite(self.a4) and np.isfinite(self.a5))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump({k: float(v) if k != "n_cells" else int(v)
                                              for k, v in asdict(self).items()}, sort_keys=False))

    @classmethod
    def load(cls, path: str | Path) -> "ControlModelParams":
        """Read a parameter file; a missing, malformed or physically impossible one is a
        ConfigError naming the file and the parameter (the NMPC would otherwise fall back on
        every sample without a word)."""
        from btms_schema import from_mapping, load_yaml

        data = load_yaml(path, what="control-model file")
        for key in ("a4", "a5"):       # .nan = "no fan-off branch" (the three-parameter model)
            if isinstance(data.get(key), float) and np.isnan(data[key]):
                del data[key]
        return from_mapping(cls, data, str(path))

    def check(self) -> None:
        from btms_schema import ConfigError

        rules = (("a1", self.a1 > 0, "> 0 (Joule heating)"), ("a2", self.a2 > 0, "> 0 (forced convection)"),
                 ("a3", self.a3 <= 0, "<= 0 (outlet below module temperature)"),
                 ("m", 0 < self.m <= 2, "(0, 2] (Reynolds exponent)"),
                 ("n_cells", 1 <= self.n_cells <= 1000, "1..1000"))
        for key, ok, allowed in rules:
            value = getattr(self, key)
            if not (np.isfinite(value) and ok):
                raise ConfigError(f"{key}: {value!r} is out of range (allowed: {allowed})")
        if np.isfinite(self.a4) != np.isfinite(self.a5) or (np.isfinite(self.a4) and not (self.a4 > 0 and self.a5 > 0)):
            raise ConfigError(f"a4: a4 = {self.a4!r} and a5 = {self.a5!r} must both be > 0 (the fan-off branch) "
                              f"or both left out (allowed: both > 0, or neither)")


def _lmtd_factor(velocity_mps, a3):
    """(1 - exp(-a))/a with a = -A3/V, numerically safe for a -> 0 (numpy)."""
    a = -a3 / np.maximum(velocity_mps, 1e-9)
    small = np.abs(a) < 1e-8
    a_safe = np.where(small, 1.0, a)
    return np.where(small, 1.0 - 0.5 * a, -np.expm1(-a_safe) / a_safe)


def temp_rate(temp_c, velocity_mps, current_a, inlet_temp_c, p: ControlModelParams):
    """dT/dt (K/s) of eq. 3.19 (numpy, broadcasting).  V = 0 uses the fan-off branch
    when A4/A5 are set, else the forced-convection law at V -> 0 (no cooling)."""
    temp_c = np.asarray(temp_c, dtype=float)
    velocity_mps = np.asarray(velocity_mps, dtype=float)
    heat = p.n_cells * p.a1 * np.asarray(current_a, dtype=float) ** 2
    d = temp_c - inlet_temp_c
    forced = p.a2 * np.maximum(velocity_mps, 0.0) ** p.m * d * _lmtd_factor(velocity_mps, p.a3)
    if p.has_fan_off_branch:
        natural = d / (p.a4 * p.a5)
        cooling = np.where(velocity_mps > 0.0, forced, natural)
    else:
        cooling = np.where(velocity_mps > 0.0, forced, 0.0)
    return heat - cooling


def step_euler(temp_c, velocity_mps, current_a, inlet_temp_c, p: ControlModelParams, dt_s: float):
    """One forward-Euler step of eq. 3.19: the ECU's discrete model x(k+1) = f(x(k), u(k))."""
    return temp_c + dt_s * temp_rate(temp_c, velocity_mps, current_a, inlet_temp_c, p)


def casadi_temp_rate(temp, velocity, current, inlet_temp, p: ControlModelParams):
    """The same dT/dt as a CasADi expression (forced-convection branch; V >= eps > 0)."""
    import casadi as ca

    a = -p.a3 / velocity
    lmtd = -ca.expm1(-a) / a if hasattr(ca, "expm1") else (1 - ca.exp(-a)) / a
    return p.n_cells * p.a1 * current ** 2 - p.a2 * velocity ** p.m * (temp - inlet_temp) * lmtd
