"""Identification of the control-oriented model (thesis section 3.1.5, eqs. 3.19-3.22).

Input: a recorded run (CSV with columns time_s, current_a, velocity_mps, inlet_temp_c,
module_temp_c) -- the ECU side never imports the plant.  The control-oriented model is
simulated over the recording exactly as the ECU uses it (forward Euler, inputs held over
each recording interval, started at the first recorded temperature) and its parameters
minimise eq. 3.20, the sum of squared temperature errors, by
``scipy.optimize.least_squares`` (trust-region reflective).  The thesis used Matlab's
fminsearch; a least-squares solver with a Jacobian converges to the same minimiser
far faster.

Variants:
  "three"  A1, A2, A3 (m fixed at 0.6 unless ``fit_m``), the thesis's eq. 3.21 fit;
  "five"   plus the fan-off branch dT/dt = N A1 I^2 - (T - T_amb)/(A4 A5).  Only the
           product A4*A5 (the module's thermal time constant) enters that branch, so A5
           (m*c_p, J/K) is held at a physical estimate and A4 (R_th, K/W) is fitted;
           the data must contain fan-off samples (V = 0).

Parameters are optimised as ratios to the initial guess (all O(1)), which makes the
problem well scaled although A1 ~ 5e-6 and A3 ~ -5e-3.  A3 has little leverage at high
fan speed (the log-mean factor (1 - e^{-a})/a with a = -A3/V is within 0.1 % of 1 above
V ~ 2.5 m/s), so the excitation must include low fan speeds for A3 to be identifiable.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from btms_schema import ConfigError

from .control_model import ControlModelParams, temp_rate

COLUMNS = ("time_s", "current_a", "velocity_mps", "inlet_temp_c", "module_temp_c")
VARIANTS = ("three", "five")
#: A5 estimate for the five-parameter fit: 3 cells x ~0.8 kg (21.5 Ah PHEV cell) x ~1000 J/kgK [E]
DEFAULT_A5_J_PER_K = 3 * 0.8 * 1000.0
#: A4 start value when the initial parameters have none: R_th of natural convection and
#: conduction of a module, order 1 K/W [E] (time constant A4*A5 ~ 40 min)
DEFAULT_A4_K_PER_W = 1.0


@dataclass
class Recording:
    time_s: np.ndarray
    current_a: np.ndarray
    velocity_mps: np.ndarray
    inlet_temp_c: np.ndarray
    module_temp_c: np.ndarray
    #: experiment number per sample (optional): several runs fitted jointly, the model
    #: restarted at each run's first recorded temperature (multi-experiment identification)
    segment: np.ndarray | None = None

    def __post_init__(self):
        arrs = [np.asarray(getattr(self, c), dtype=float).ravel() for c in COLUMNS]
        n = arrs[0].size
        for c, a in zip(COLUMNS, arrs):
            if a.size != n:
                raise ConfigError(f"recording column {c} has {a.size} samples, time_s has {n}")
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"recording column {c} contains non-finite values")
            setattr(self, c, a)
        if n < 3:
            raise ConfigError(f"recording has {n} samples; at least 3 are needed")
        if np.any(np.diff(self.time_s) <= 0):
            raise ConfigError("recording time_s must be strictly increasing")
        if np.any(self.velocity_mps < 0):
            raise ConfigError("recording velocity_mps must be >= 0 (0 = fan off)")
        if np.any(self.module_temp_c == 0.0):      # else relative_error_pct's ValueError, a traceback
            raise ConfigError("recording module_temp_c reads exactly 0 degC at some sample: eq. 3.22's "
                              "relative error divides by the temperature in degC (allowed: nonzero temperatures)")
        if self.segment is not None:
            seg = np.asarray(self.segment).ravel()
            if seg.size != n or np.any(np.diff(seg) < 0):
                raise ConfigError("recording segment must have one non-decreasing entry per sample")
            self.segment = seg.astype(int)

    def segments(self) -> list[slice]:
        """Sample ranges of the recording's experiments (one when ``segment`` is absent)."""
        if self.segment is None:
            return [slice(0, self.time_s.size)]
        cut = np.flatnonzero(np.diff(self.segment)) + 1
        edges = [0, *cut.tolist(), self.time_s.size]
        return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def load_recording(path: str | Path) -> Recording:
    """Read a recorded run (CSV with a header naming at least the five COLUMNS)."""
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ConfigError(f"{path}: empty recording (expected header {','.join(COLUMNS)})") from None
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise ConfigError(f"{path}: recording lacks column(s) {missing} (needs {','.join(COLUMNS)})")
        cols = COLUMNS + (("segment",) if "segment" in header else ())
        idx = [header.index(c) for c in cols]
        rows = []
        for line_no, r in enumerate(reader, start=2):
            if not r or not any(x.strip() for x in r):
                continue
            try:
                rows.append([float(r[i]) for i in idx])
            except (ValueError, IndexError):
                raise ConfigError(f"{path}:{line_no}: non-numeric or missing value") from None
    data = np.asarray(rows, dtype=float).reshape(-1, len(cols))
    return Recording(*(data[:, i] for i in range(len(cols))))


def simulate(params: ControlModelParams, time_s, current_a, velocity_mps, inlet_temp_c,
             temp0_c: float) -> np.ndarray:
    """Control-oriented model over a recording: forward Euler with the inputs of sample k
    held until sample k+1; returns T at every recorded time (T[0] = temp0_c)."""
    t = np.asarray(time_s, dtype=float)
    dt = np.diff(t)
    i = np.asarray(current_a, dtype=float)[:-1]
    v = np.asarray(velocity_mps, dtype=float)[:-1]
    tin = np.asarray(inlet_temp_c, dtype=float)[:-1]
    # eq. 3.19 is affine in T for fixed inputs: T' = T + dt (h - c (T - T_in))
    heat = temp_rate(0.0, v, i, 0.0, params)                 # h: rate at T = T_in = 0
    cool = heat - temp_rate(1.0, v, i, 0.0, params)          # c: the rate's slope in T
    a = (1.0 - dt * cool).tolist()
    b = (dt * (heat + cool * tin)).tolist()
    out = [float(temp0_c)]
    x = out[0]
    for ak, bk in zip(a, b):
        x = ak * x + bk
        out.append(x)
    return np.asarray(out)


def simulate_recording(params: ControlModelParams, rec: Recording) -> np.ndarray:
    """:func:`simulate` over each experiment of ``rec``, restarted at its first temperature."""
    return np.concatenate([simulate(params, rec.time_s[s], rec.current_a[s], rec.velocity_mps[s],
                                    rec.inlet_temp_c[s], rec.module_temp_c[s][0]) for s in rec.segments()])


def relative_error_pct(model_temp, valid_temp) -> float:
    """Eq. 3.22: mean of |T_i - T_valid,i| / T_valid,i x 100 (temperatures in degC, as the
    thesis)."""
    m = np.asarray(model_temp, dtype=float).ravel()
    v = np.asarray(valid_temp, dtype=float).ravel()
    if m.shape != v.shape or m.size == 0:
        raise ValueError(f"relative_error_pct: model_temp ({m.size}) and valid_temp ({v.size}) "
                         f"must be non-empty and equally long")
    if np.any(v == 0):
        raise ValueError("relative_error_pct: valid_temp contains 0 degC (eq. 3.22 divides by it)")
    return float(np.mean(np.abs(m - v) / np.abs(v)) * 100.0)


#: a parameter whose relative standard error exceeds this is "not determined by the data"
UNDETERMINED_REL_SE = 0.5
#: ratio bounds of the free parameters (to the initial guess): they only keep the signs of
#: eq. 3.21 (A1, A2, A4 > 0, A3 < 0); a fit that ends near one is not a result (see below)
RATIO_BOUNDS = (1e-6, 1e6)


@dataclass
class FitResult:
    params: ControlModelParams
    sse: float                 # eq. 3.20 at the optimum (K^2)
    rmse_k: float
    error_pct: float           # eq. 3.22 on the training data
    success: bool
    message: str
    nfev: int
    #: standard errors of the free parameters (physical units), s^2 (J^T J)^-1 at the optimum
    stderr: dict = field(default_factory=dict)
    #: parameters held fixed and why ("by request", "not determinable: ...")
    fixed: dict = field(default_factory=dict)
    #: 95 % profile-likelihood interval of a parameter the data do not determine (lo, hi)
    interval: dict = field(default_factory=dict)

    def report(self) -> str:
        lines = []
        for n in ("a1", "a2", "a3", "m", "a4"):
            v = getattr(self.params, n)
            if n in self.stderr:
                se = self.stderr[n]
                lines.append(f"  {n} = {v:.6g} +- {se:.3g} (1 s.e., {100 * se / abs(v):.2f} %)")
            elif n in self.fixed:
                iv = self.interval.get(n)
                extra = ""
                if iv:
                    inside = iv[0] <= v <= iv[1]
                    extra = (f"; 95 % profile interval [{iv[0]:.3g}, {iv[1]:.3g}]"
                             + ("" if inside else ", which excludes the held value"))
                lines.append(f"  {n} = {v:.6g} fixed ({self.fixed[n]}{extra})")
        return "\n".join(lines)


def _free_names(variant: str, fit_m: bool) -> list[str]:
    names = ["a1", "a2", "a3"]
    if fit_m:
        names.append("m")
    if variant == "five":
        names.append("a4")
    return names


def _prepare(rec: Recording, variant: str, initial, a5_j_per_k):
    if variant not in VARIANTS:
        raise ConfigError(f"identification variant = {variant!r} is out of range (allowed: three | five)")
    p0 = initial or ControlModelParams()
    if variant == "five":
        if not np.any(rec.velocity_mps[:-1] == 0.0):
            raise ConfigError("five-parameter fit needs fan-off samples (velocity_mps == 0) in the recording")
        a5 = a5_j_per_k if a5_j_per_k is not None else (p0.a5 if math.isfinite(p0.a5) else DEFAULT_A5_J_PER_K)
        a4 = p0.a4 if math.isfinite(p0.a4) else DEFAULT_A4_K_PER_W
        if not (a5 > 0 and a4 > 0):
            raise ConfigError(f"five-parameter fit needs A4 > 0 and A5 > 0 (got {a4}, {a5})")
        return replace(p0, a4=float(a4), a5=float(a5))
    return replace(p0, a4=float("nan"), a5=float("nan"))   # V = 0: no cooling (eq. 3.19 as is)


def _least_squares(rec: Recording, p0: ControlModelParams, names: list[str]):
    """Minimise eq. 3.20 over ``names`` (ratios to p0); returns (params, solution, residual, J)."""
    from scipy.optimize import least_squares

    scale = np.array([getattr(p0, n) for n in names], dtype=float)
    if np.any(scale == 0) or not np.all(np.isfinite(scale)):
        raise ConfigError(f"initial parameters {dict(zip(names, scale))} must be finite and non-zero")

    def params_of(x):
        return replace(p0, **{n: float(v) for n, v in zip(names, x * scale)})

    def resid(x):
        return simulate_recording(params_of(x), rec) - rec.module_temp_c

    lb = np.full(len(names), RATIO_BOUNDS[0])
    ub = np.full(len(names), RATIO_BOUNDS[1])
    if "m" in names:
        k = names.index("m")
        lb[k], ub[k] = 0.1 / scale[k], 2.0 / scale[k]
    sol = least_squares(resid, np.ones(len(names)), bounds=(lb, ub), method="trf",
                        jac="3-point", x_scale=1.0, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    return params_of(sol.x), sol, resid(sol.x), sol.jac, scale, (lb, ub)


def _stderr(r: np.ndarray, jac_ratio: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """1-sigma standard errors (physical units) from the Jacobian: s^2 (J^T J)^-1, s^2 = SSE/(n-p),
    inflated by sqrt((1 + rho)/(1 - rho)) for the lag-1 autocorrelation rho of the residuals
    (a simulated temperature's errors are strongly correlated; white-noise s.e. would be far
    too small).  Still an approximation: the model error is not noise."""
    n, p = jac_ratio.shape
    s2 = float(r @ r) / max(n - p, 1)
    rho = float(np.clip(np.dot(r[1:], r[:-1]) / max(float(r @ r), 1e-300), 0.0, 0.999))
    # (J^T J)^-1 by the SVD of J; a direction the data do not see (singular value ~0) has an
    # infinite variance - a pseudo-inverse would silently report it as exactly known
    _, sv, vt = np.linalg.svd(jac_ratio, full_matrices=False)
    inv = np.where(sv > sv.max() * 1e-10, 1.0 / np.maximum(sv, 1e-300), np.inf) if sv.size else sv
    with np.errstate(invalid="ignore"):
        terms = np.where(np.abs(vt.T) < 1e-15, 0.0, (vt.T * inv[None, :]) ** 2)
    var = np.sum(terms, axis=1)
    return np.sqrt(s2 * var * (1.0 + rho) / (1.0 - rho)) * np.abs(scale)


def profile_interval(rec: Recording, p0: ControlModelParams, name: str, others: list[str],
                     grid_ratios: np.ndarray | None = None) -> tuple[float, float]:
    """95 % profile-likelihood interval of ``name`` over ``initial x grid_ratios`` (the other
    free parameters re-fitted at each point): the values whose SSE stays below
    SSE_min (1 + 3.84/(n - p)).  An interval that reaches the grid's small end is open
    towards 0 (returned as 0.0), one that reaches its large end is unbounded (+-inf)."""
    v0 = getattr(p0, name)
    grid = np.sort(np.asarray(np.logspace(-3, 3, 13) if grid_ratios is None else grid_ratios, dtype=float))
    sses = []
    for g in grid:
        _, _, r, *_ = _least_squares(rec, replace(p0, **{name: float(v0 * g)}), others)
        sses.append(float(r @ r))
    sses = np.asarray(sses)
    thresh = sses.min() * (1.0 + 3.84 / max(rec.time_s.size - len(others) - 1, 1))
    ok = np.flatnonzero(sses <= thresh)
    lo_mag = 0.0 if ok.min() == 0 else abs(v0) * grid[ok.min()]
    hi_mag = math.inf if ok.max() == grid.size - 1 else abs(v0) * grid[ok.max()]
    return (lo_mag, hi_mag) if v0 > 0 else (-hi_mag, -lo_mag)


def fit_control_model(rec: Recording, variant: str = "three", fit_m: bool = False,
                      initial: ControlModelParams | None = None,
                      a5_j_per_k: float | None = None, fix: tuple[str, ...] = (),
                      profile: tuple[str, ...] = ()) -> FitResult:
    """Least squares of eq. 3.20 over a recording (see module docstring).

    m stays at ``initial.m`` (the thesis's 0.6) unless ``fit_m``; names in ``fix`` stay at
    ``initial``.  A parameter the data do not determine - it ends within a factor 10 of its
    sign-keeping bound, or its relative standard error exceeds UNDETERMINED_REL_SE - is not
    reported as a result: it is held at its initial value (the thesis's, by default), the
    others are re-fitted, and its 95 % profile interval is reported instead.  ``profile``
    names fixed parameters whose profile interval is wanted too (it costs ~13 fits each)."""
    p0 = _prepare(rec, variant, initial, a5_j_per_k)
    fixed = {n: "by request" for n in fix}
    if not fit_m:
        fixed.setdefault("m", "by request (thesis: m = 0.6)")
    names = [n for n in _free_names(variant, fit_m) if n not in fixed]
    interval = {}
    while True:
        params, sol, r, jac, scale, (lb, ub) = _least_squares(rec, p0, names)
        se = _stderr(r, jac, scale)
        vals = np.array([getattr(params, n) for n in names])
        rel = se / np.abs(vals)
        near_bound = (sol.x < 10 * lb) | (sol.x > ub / 10)
        if "m" in names:
            k = names.index("m")
            near_bound[k] = not (0.1 + 1e-3 < params.m < 2.0 - 1e-3)
        bad = [(n, rel[k], near_bound[k]) for k, n in enumerate(names) if near_bound[k] or rel[k] > UNDETERMINED_REL_SE]
        if not bad:
            break
        n, rk, nb = max(bad, key=lambda b: (b[2], b[1]))
        why = "ended at its bound" if nb else f"relative s.e. {rk:.0%}"
        fixed[n] = f"not determinable from the data ({why}); held at {getattr(p0, n):.4g}"
        others = [x for x in names if x != n]
        interval[n] = profile_interval(rec, p0, n, others)
        names = others
        if not names:
            raise ConfigError("identification: no parameter is determined by the recording")
    for n in profile:
        if n in fixed and n not in interval and n != "m":
            interval[n] = profile_interval(rec, p0, n, names)
    sim = r + rec.module_temp_c
    return FitResult(params, float(r @ r), float(math.sqrt(r @ r / r.size)),
                     relative_error_pct(sim, rec.module_temp_c), bool(sol.success), str(sol.message),
                     int(sol.nfev), dict(zip(names, se.tolist())), fixed, interval)


def fit_from_csv(path: str | Path, variant: str = "three", fit_m: bool = False,
                 initial: ControlModelParams | None = None, out_path: str | Path | None = None,
                 a5_j_per_k: float | None = None) -> ControlModelParams:
    """Fit from a recorded CSV; write the parameters (ControlModelParams.save) if ``out_path``."""
    res = fit_control_model(load_recording(path), variant, fit_m, initial, a5_j_per_k)
    if not res.success:
        raise RuntimeError(f"{path}: identification did not converge ({res.message})")
    if out_path is not None:
        res.params.save(out_path)
    return res.params


def validation_error_pct(params: ControlModelParams, path: str | Path) -> float:
    """Eq. 3.22 of the model against a recorded validation run (simulated from its first
    temperature with its recorded inputs)."""
    rec = load_recording(path)
    sim = simulate(params, rec.time_s, rec.current_a, rec.velocity_mps, rec.inlet_temp_c, rec.module_temp_c[0])
    return relative_error_pct(sim, rec.module_temp_c)
