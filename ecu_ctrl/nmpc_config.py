"""Settings and the optimal control problem shared by every NMPC backend.

One problem, several solvers (CasADi/IPOPT, CasADi/SQP, the structure-exploiting
fast solver, RTI, C/GMRES): they must all minimise exactly this discrete problem,
so that their answers can be compared to each other.

PHEV problem at sample k (thesis eqs. 4.5, 4.26-4.28), with T_0 the measured module
temperature, T_in the inlet (cabin) air temperature held over the horizon, and the
preview currents I_0..I_{N-1} (last value held when the preview is short):

    minimise over u_0..u_{Nc-1}   J = sum_{j=0}^{N-1} l(T_{j+1}, u_j)
    T_{j+1} = T_j + dt * f(T_j, u_j, I_j, T_in)       (control_model.step_euler)
    u_j = u_{Nc-1} for j >= Nc                         (control horizon)
    eps <= u_j <= V_max                                (hard box)
    T_min <= T_{j+1} <= T_max                          (soft: quadratic penalty rho)

    tracking  (eq. 4.26): l = lam*(T - T_ref)^2 + gam*u^2 + rho*pen(T)
    adaptive  (eq. 4.27-4.28): l = (a + b*exp(T - T_ref))*T^2 + gam*u^2 + rho*pen(T)
    pen(T) = max(0, T - T_max)^2 + max(0, T_min - T)^2

The state bounds are soft because a hard X = [25, 40] is infeasible whenever the
load heats the module faster than the fan can cool it (4xUS06 at 24 m/s): a real
ECU must still return its best command then.  Below the activation temperature
T_act the controller switches the fan off (V = 0, natural convection) without
solving, as in the thesis (section 4.2.3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class NmpcConfig:
    horizon: int = 10               # prediction horizon N_p (samples)
    control_horizon: int = 0        # N_c (samples); 0 means N_c = N_p
    sample_s: float = 1.0           # controller sample time (s)
    lam: float = 10.0               # tracking weight w1 (lambda)
    gam: float = 0.001              # fan-effort weight w2 (gamma)
    cost: str = "tracking"          # "tracking" (eq. 4.26) | "adaptive" (eqs. 4.27-4.28)
    adaptive_a: float = 1.0         # a of eq. 4.28
    adaptive_b: float = 1.0         # b of eq. 4.28
    temp_ref_c: float = 25.0        # T_ref
    temp_min_c: float = 25.0        # X lower bound (soft)
    temp_max_c: float = 40.0        # X upper bound (soft)
    soft_bound_weight: float = 1e4  # rho
    temp_act_c: float = 25.0        # activation temperature T_act
    v_min_mps: float = 0.1          # epsilon: lower input bound while active (V=0 is the fan-off branch)
    v_max_mps: float = 24.0         # V_max (existing Prius fan, thesis section 3.1.4)
    max_iter: int = 100             # solver iteration limit per sample
    tol: float = 1e-8               # solver tolerance
    shooting: str = "single"        # CasADi: "single" | "multiple" (full discretisation)
    solver: str = "ipopt"           # "ipopt" | "sqp" | "fast" | "rti" | "cgmres"

    @property
    def n_c(self) -> int:
        return self.control_horizon if self.control_horizon > 0 else self.horizon

    def validate(self) -> None:
        """Raise ValueError naming the setting and its allowed range."""
        checks = [
            ("horizon", 1 <= self.horizon <= 5000, "1..5000"),
            ("control_horizon", 0 <= self.control_horizon <= self.horizon, f"0..horizon ({self.horizon})"),
            ("sample_s", 0 < self.sample_s <= 600, "(0, 600] s"),
            ("lam", self.lam >= 0, ">= 0"),
            ("gam", self.gam >= 0, ">= 0"),
            ("cost", self.cost in ("tracking", "adaptive"), "tracking | adaptive"),
            ("temp_min_c", self.temp_min_c < self.temp_max_c, "< temp_max_c"),
            ("soft_bound_weight", self.soft_bound_weight >= 0, ">= 0"),
            ("v_min_mps", 0 < self.v_min_mps < self.v_max_mps, f"(0, v_max_mps={self.v_max_mps})"),
            ("v_max_mps", 0 < self.v_max_mps <= 300, "(0, 300] m/s"),
            ("max_iter", self.max_iter >= 1, ">= 1"),
            ("tol", 0 < self.tol < 1, "(0, 1)"),
            ("shooting", self.shooting in ("single", "multiple"), "single | multiple"),
            ("solver", self.solver in ("ipopt", "sqp", "fast", "rti", "cgmres"),
             "ipopt | sqp | fast | rti | cgmres"),
        ]
        for key, ok, allowed in checks:
            if not ok:
                raise ValueError(f"nmpc.{key} = {getattr(self, key)!r} is out of range (allowed: {allowed})")


def fallback_velocity(cfg: NmpcConfig, temp0_c: float, shifted_plan) -> float:
    """The command every NMPC backend applies when its solve fails (flagged, never silent):
    V_max when the module is above T_ref or its temperature is unknown (cooling is always
    thermally safe); otherwise the first value of the shifted previous plan (or eps)."""
    if not math.isfinite(temp0_c) or temp0_c > cfg.temp_ref_c:
        return cfg.v_max_mps
    return float(shifted_plan[0]) if shifted_plan is not None else cfg.v_min_mps


def mid_range_guess(cfg: NmpcConfig):
    """Initial plan when there is no previous one: mid-range fan over the control horizon."""
    import numpy as np

    return np.full(cfg.n_c, 0.5 * (cfg.v_min_mps + cfg.v_max_mps))


def shift_plan(plan):
    """A plan shifted by one sample, last value repeated (the warm start of every backend)."""
    import numpy as np

    return None if plan is None else np.concatenate([plan[1:], plan[-1:]])

