"""Structure-exploiting NMPC for the PHEV fan: O(N) Newton, real-time iteration, C/GMRES.

It solves exactly the problem of ``nmpc_config`` (forward-Euler eq. 3.19, cost of
``cost.py``, control horizon, hard box [eps, V_max], soft state box), the same problem
as the CasADi ``Nmpc``, but with algorithms written for its structure: one state T, one
input V, a known current preview.

Why it is fast
--------------
The model is *linear in T*:  T_{j+1} = A_j T_j + b_j  with  A_j = 1 - dt*c(V_j),
c(V) = A2 V^m phi(-A3/V)  (phi = the log-mean-temperature factor), so every derivative
needed is a scalar per stage:

* gradient of the single-shooting cost J(u) by the adjoint recursion (O(N)):
      lam_N = q'(T_N),  lam_j = q'(T_j) + A_j lam_{j+1},
      dJ/du_j = 2 gam u_j + lam_{j+1} B_j,   B_j = -dt c'(V_j) (T_j - T_in)
* the exact Hessian of J in u is dense N x N, but it equals the reduced Hessian of the
  multiple-shooting Lagrangian, whose KKT matrix is banded.  A scalar Riccati
  recursion on the stage blocks
      Q_j = q''(T_j),  S_j = -dt c'(V_j) lam_{j+1},  R_j = 2 gam - dt c''(V_j)(T_j - T_in) lam_{j+1}
  therefore gives the exact Newton step in O(N) (f_TT = 0 because the model is linear
  in T).  The control horizon (u_j = u_{Nc-1} for j >= Nc) is handled exactly by a
  2-state (dT, du_{Nc-1}) Riccati over the tail.  Non-positive pivots are raised to a
  small positive value (a modified Cholesky), so the step is always a descent direction.

Solvers (``cfg.solver``)
------------------------
``fast``   projected Newton (Bertsekas 1982, SIAM J. Control Optim. 20(2)): eps-active
           set for the box, Newton on the free inputs by the Riccati recursion, the
           projected-arc Armijo line search.  Converged when the projected Newton step is
           below ``tol * (V_max - eps)`` (m/s), or when the Newton decrement theta
           (~ 2 (J - J*)) is below the rounding of J, (10 + N) eps |J|: no line search can
           then tell a better iterate from a worse one, so the full Newton step is taken
           as a final polish.  A line search that cannot decrease J with theta above that
           level is a failure (FAILED, never a silent plan).  Quadratic convergence
           (semismooth at the kinks of the soft-bound penalty); 1-3 iterations per sample
           when warm started, 2-6 from the cold mid-range guess.
``rti``    real-time iteration (Diehl et al. 2005): ONE such Newton iteration per sample
           from the shifted previous plan (the first sample after activation is solved
           to convergence, as the usual RTI initialisation).  Status OK when that step
           was below tolerance, else MAX_ITER (iterate returned, inside the box).
``cgmres`` Ohtsuka's continuation/GMRES (Automatica 40, 2004), as the thesis's HIL ECU:
           the box is turned into equalities with one dummy input per stage,
           (u - u_mid)^2 + v^2 = r^2 with the cost term -w_d v; the optimality conditions
           F(U) = 0 (U = u, v, mu) are tracked by one forward-difference GMRES Newton
           step per sample from the shifted U.  It is an *approximation*: the dummy
           term biases the optimum (inputs are pushed off the bounds where the cost
           gradient is small) and k_max GMRES iterations do not solve the linear system
           exactly.  Two safeguards, both needed on this problem: stages whose multiplier
           turns negative (the spurious branch that maximises the dummy term) are
           projected back onto the valid branch; and a
           step whose plan costs more than the shifted previous plan (one undamped
           Newton step across the soft bound's kink at 40 degC can make it much worse)
           is replaced by a converged solve and a re-initialisation (counted).  Without
           the first the closed loop can cost 2-3x the converged one (UDDS, gamma 1, N_p 20),
           without the second still +9 % (N_p 50); with both it stays within 0.1 % on
           the benchmark's scenarios, but it re-initialises on up to ~40 % of the samples
           there, so it is never cheaper than ``fast``.  The benchmark reports both.

Compiled kernel
---------------
The same algorithms exist twice: in C (``_fastnmpc/fastnmpc.c``, compiled on first use
with the system C compiler into a per-user cache and loaded with ctypes) and in pure
Python/numpy below (the fallback when no compiler is available, and the readable
reference the C code mirrors; ~100x slower).  ``backend="auto"`` takes C when it builds;
``BTMS_FASTNMPC_BACKEND=python`` forces the fallback.  The C source builds warning-free
under ``-Wall -Wextra -Werror``, checks the workspace length Python hands it (a short one
raises SolverError), and runs the agreement tests under ASan + UBSan
(tests/test_fastnmpc_kernel.py).  The C kernel does the whole solve
(preview hold, heat, iterations, plan expansion) in one call without allocation; per
sample the cost is ~8 us of Python/ctypes plus ~40 ns per stage and iteration, mostly
the V^m power and the phi series of c(V) (reused for equal consecutive inputs: the
control-horizon tail and runs at a bound).  See benchmarks/README.md for the numbers.
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from btms_schema import ConfigError, check_fields

from .control_model import ControlModelParams
from .controller import Command, Controller, Measurement, Preview, SolverStatus
from .nmpc import NmpcSolution, expand_plan, pad_preview
from .nmpc_config import (
    FAST_SOLVERS,
    FastSolverOptions,
    NmpcConfig,
    check_fast_options,
    fallback_velocity,
    mid_range_guess,
    shift_plan,
)

# internal status codes (the SolverStatus values)
_OK, _MAX_ITER, _FAILED = int(SolverStatus.OK), int(SolverStatus.MAX_ITER), int(SolverStatus.FAILED)
_STATUS = {int(s): s for s in SolverStatus}

# Armijo constants and line-search floor
_SIGMA = 1e-4
_BETA = 0.5
_ALPHA_MIN = 1e-12
_EPS_BAR = 1e-3          # eps-active set width cap, relative to the box width
# converged also when the Newton decrement theta (~ twice the remaining cost decrease) is
# below J's rounding, (10 + N) eps |J|: no line search can then tell better from worse
_EPS = float(np.finfo(float).eps)
_DEBUG = bool(os.environ.get("BTMS_FASTNMPC_DEBUG"))

# series of phi(a) = (1 - e^-a)/a = sum_k (-a)^k/(k+1)!  used for a < 1 (no cancellation)
_NSER = 18
_PHI_C = np.array([(-1.0) ** k / math.factorial(k + 1) for k in range(_NSER + 1)])
_DPHI_C = np.array([k * _PHI_C[k] for k in range(1, _NSER + 1)])
_D2PHI_C = np.array([k * (k - 1) * _PHI_C[k] for k in range(2, _NSER + 1)])


def _lmtd_phi(a: np.ndarray, order: int):
    """phi(a) = (1-exp(-a))/a and its first two derivatives in a (a > 0)."""
    small = a < 1.0
    ab = np.where(small, 1.0, a)                      # closed form evaluated on a >= 1 only
    e = np.exp(-ab)
    phi = np.where(small, np.polyval(_PHI_C[::-1], a), (1.0 - e) / ab)
    if order == 0:
        return phi, None, None
    dphi = np.where(small, np.polyval(_DPHI_C[::-1], a), (e * (1.0 + ab) - 1.0) / ab ** 2)
    if order == 1:
        return phi, dphi, None
    d2phi = np.where(small, np.polyval(_D2PHI_C[::-1], a),
                     (2.0 - e * (ab * ab + 2.0 * ab + 2.0)) / ab ** 3)
    return phi, dphi, d2phi


def conv_coeff(velocity_mps, params: ControlModelParams, order: int = 2):
    """c(V) = A2 V^m phi(-A3/V) (1/s) and dc/dV, d2c/dV2: dT/dt = N A1 I^2 - c(V) (T - T_in)."""
    v = np.asarray(velocity_mps, dtype=float)
    alpha = -params.a3
    a = alpha / v
    phi, dphi, d2phi = _lmtd_phi(a, order)
    vm = v ** params.m
    c = params.a2 * vm * phi
    if order == 0:
        return c, None, None
    da = -a / v                       # d a / dV
    phi_v = dphi * da
    g1 = params.m * vm / v            # d V^m / dV
    c1 = params.a2 * (g1 * phi + vm * phi_v)
    if order == 1:
        return c, c1, None
    d2a = 2.0 * a / (v * v)
    phi_vv = d2phi * da * da + dphi * d2a
    g2 = params.m * (params.m - 1.0) * vm / (v * v)
    c2 = params.a2 * (g2 * phi + 2.0 * g1 * phi_v + vm * phi_vv)
    return c, c1, c2


class _Problem:
    """Constants of one configured problem (shared by both kernels)."""

    def __init__(self, cfg: NmpcConfig, params: ControlModelParams):
        self.n, self.nc, self.dt = cfg.horizon, cfg.n_c, cfg.sample_s
        self.heat_coeff = params.n_cells * params.a1           # K/(A^2 s)
        self.params = params
        self.adaptive = cfg.cost == "adaptive"
        self.lam, self.gam, self.temp_ref = cfg.lam, cfg.gam, cfg.temp_ref_c
        self.ad_a, self.ad_b = cfg.adaptive_a, cfg.adaptive_b
        self.temp_min, self.temp_max, self.rho = cfg.temp_min_c, cfg.temp_max_c, cfg.soft_bound_weight
        self.lb, self.ub = cfg.v_min_mps, cfg.v_max_mps
        self.tol_u = cfg.tol * (cfg.v_max_mps - cfg.v_min_mps)

    def q_derivs(self, temp: np.ndarray):
        """Temperature part of the stage cost q(T) and q', q'' (the penalty's q'' is its
        generalized second derivative: 2 rho where violated)."""
        if self.adaptive:
            e = self.ad_b * np.exp(temp - self.temp_ref)
            w = self.ad_a + e
            q = w * temp * temp
            q1 = e * temp * temp + 2.0 * w * temp
            q2 = e * temp * temp + 4.0 * e * temp + 2.0 * w
        else:
            d = temp - self.temp_ref
            q = self.lam * d * d
            q1 = 2.0 * self.lam * d
            q2 = np.full_like(temp, 2.0 * self.lam)
        hi = np.maximum(0.0, temp - self.temp_max)
        lo = np.maximum(0.0, self.temp_min - temp)
        q = q + self.rho * (hi * hi + lo * lo)
        q1 = q1 + 2.0 * self.rho * (hi - lo)
        q2 = q2 + np.where((hi > 0.0) | (lo > 0.0), 2.0 * self.rho, 0.0)
        return q, q1, q2


# ============================================================== pure-Python kernel

class _PyKernel:
    """Reference implementation (numpy for per-stage maps, Python loops for recursions)."""

    name = "python"

    def __init__(self, prob: _Problem):
        self.p = prob

    # -- model pieces -----------------------------------------------------------------
    def _expand(self, u):
        p = self.p
        uf = np.empty(p.n)
        uf[:p.nc] = u
        uf[p.nc:] = u[p.nc - 1]
        return uf

    def _simulate(self, temp0, t_in, heat, c):
        dt = self.p.dt
        temps = [temp0] * (self.p.n + 1)
        t = temp0
        for j, (h, cj) in enumerate(zip(heat, c.tolist())):
            t = t + dt * (h - cj * (t - t_in))
            temps[j + 1] = t
        return np.array(temps)

    def _cost(self, temps, uf):
        q, _, _ = self.p.q_derivs(temps[1:])
        return float(np.sum(q) + self.p.gam * np.dot(uf, uf))

    def _adjoint(self, temps, c, q1):
        """lam_1..lam_N (index j holds lam_j; lam_0 unused)."""
        p = self.p
        a = (1.0 - p.dt * c).tolist()
        q1l = q1.tolist()
        lam = [0.0] * (p.n + 1)
        x = q1l[p.n]
        lam[p.n] = x
        for j in range(p.n - 1, 0, -1):
            x = q1l[j] + a[j] * x
            lam[j] = x
        return np.array(lam)

    def _reduce(self, gfull):
        p = self.p
        g = gfull[:p.nc].copy()
        g[p.nc - 1] = np.sum(gfull[p.nc - 1:])
        return g

    # -- Riccati ----------------------------------------------------------------------
    def _riccati(self, act, A, B, Q, R, S, gfull, p_end):
        """Newton step of the reduced problem on the free inputs (active ones fixed), and
        the (regularised) Riccati pivots h_j.  Lists in, lists out."""
        n, nc = self.p.n, self.p.nc
        k = [0.0] * nc
        K = [0.0] * nc
        h = [0.0] * nc
        P11, P12, P22, p1, p2 = p_end, 0.0, 0.0, 0.0, 0.0
        for j in range(n - 1, nc - 2, -1):                 # tail: du_j = du_{Nc-1}
            a, b = A[j], B[j]
            t = P11 * b + P12
            P22 = R[j] + b * (t + P12) + P22
            P12 = S[j] + a * t
            P11 = Q[j] + a * a * P11
            p2 = gfull[j] + b * p1 + p2
            p1 = a * p1
        j = nc - 1
        H = _regularise(P22, abs(R[j]) + abs(P22 - R[j]))
        h[j] = H
        if act[j]:
            P, p = P11, p1
        else:
            K[j] = -P12 / H
            k[j] = -p2 / H
            P = P11 - P12 * P12 / H
            p = p1 - P12 * p2 / H
        for j in range(nc - 2, -1, -1):
            a, b = A[j], B[j]
            bp = b * P
            huu = R[j] + b * bp
            hut = S[j] + bp * a
            htt = Q[j] + a * a * P
            hu = gfull[j] + b * p
            ht = a * p
            H = _regularise(huu, abs(R[j]) + b * b * abs(P))
            h[j] = H
            if act[j]:
                P, p = htt, ht
            else:
                K[j] = -hut / H
                k[j] = -hu / H
                P = htt - hut * hut / H
                p = ht - hut * hu / H
        du = [0.0] * nc
        dT = 0.0
        for j in range(nc):
            if not act[j]:
                du[j] = k[j] + K[j] * dT
            dT = A[j] * dT + B[j] * du[j]
        return np.array(du), np.array(h)

    # -- projected Newton (fast / rti) --------------------------------------------------
    def newton(self, temp0, t_in, heat, u0, max_iter, one_iteration):
        """Returns (u, temps, J, status, iterations)."""
        p = self.p
        lb, ub, tol_u = p.lb, p.ub, p.tol_u
        heat_l = heat.tolist()
        u = np.clip(np.asarray(u0, dtype=float), lb, ub)
        uf = self._expand(u)
        c, _, _ = conv_coeff(uf, p.params, 0)
        temps = self._simulate(temp0, t_in, heat_l, c)
        J = self._cost(temps, uf)
        if not math.isfinite(J):
            return u, temps, J, _FAILED, 0
        status, it = _MAX_ITER, 0
        eps_bar = _EPS_BAR * (ub - lb)
        while it < max_iter:
            it += 1
            c, c1, c2 = conv_coeff(uf, p.params, 2)
            _, q1, q2 = p.q_derivs(temps)
            lam = self._adjoint(temps, c, q1)
            lam1 = lam[1:]
            dtin = temps[:-1] - t_in
            A = 1.0 - p.dt * c
            B = -p.dt * c1 * dtin
            gfull = 2.0 * p.gam * uf + lam1 * B
            S = -p.dt * c1 * lam1
            R = 2.0 * p.gam - p.dt * c2 * dtin * lam1
            Q = q2[:-1].copy()
            Q[0] = 0.0                                     # dT_0 = 0: T_0 is measured
            g = self._reduce(gfull)
            if not np.all(np.isfinite(g)) or not np.all(np.isfinite(R)):
                return u, temps, J, _FAILED, it
            args = (A.tolist(), B.tolist(), Q.tolist(), R.tolist(), S.tolist(), gfull.tolist(),
                    float(q2[-1]))
            act = ((u <= lb) & (g > 0.0)) | ((u >= ub) & (g < 0.0))
            du, h = self._riccati(act.tolist(), *args)
            step, theta = _proj_step(u, du, g, h, act, lb, ub)
            if _DEBUG:
                print(f"it {it} J {J!r} step {step:.3e} theta {theta:.3e} theta/J {theta / (1 + abs(J)):.3e}")
            if step <= tol_u:
                status = _OK
                break
            noise = (10.0 + p.n) * _EPS * (1.0 + abs(J))       # rounding of a sum of N stage costs
            if theta <= noise:
                # the remaining decrease is below J's rounding: a line search can no longer
                # tell better from worse, and we are well inside Newton's quadratic region.
                # Take the full projected step (a "polish") and stop.
                ut = np.clip(u + np.where(act, -g / h, du), lb, ub)
                uft = self._expand(ut)
                ct, _, _ = conv_coeff(uft, p.params, 0)
                tt = self._simulate(temp0, t_in, heat_l, ct)
                Jt = self._cost(tt, uft)
                if math.isfinite(Jt) and Jt <= J + 100.0 * _EPS * (1.0 + abs(J)):
                    u, uf, temps, J = ut, uft, tt, Jt
                status = _OK
                break
            eps = min(eps_bar, step)
            act2 = ((u <= lb + eps) & (g > 0.0)) | ((u >= ub - eps) & (g < 0.0))
            if np.any(act2 != act):
                act = act2
                du, h = self._riccati(act.tolist(), *args)
            d = np.where(act, -g / h, du)
            free = ~act
            slope = float(np.dot(g[free], d[free]))         # < 0 (PD modified Hessian)
            alpha, accepted = 1.0, False
            while alpha >= _ALPHA_MIN:
                ut = np.clip(u + alpha * d, lb, ub)
                uft = self._expand(ut)
                ct, _, _ = conv_coeff(uft, p.params, 0)
                tt = self._simulate(temp0, t_in, heat_l, ct)
                Jt = self._cost(tt, uft)
                pred = -alpha * slope + float(np.dot(g[act], u[act] - ut[act]))
                if math.isfinite(Jt) and Jt <= J - _SIGMA * pred:
                    accepted = True
                    break
                alpha *= _BETA
            if not accepted or not Jt < J:
                # no decrease possible: optimal to rounding if theta is at J's noise, else a failure
                status = _OK if theta <= 1e3 * noise else _FAILED
                break
            du_taken = float(np.max(np.abs(ut - u)))
            u, uf, temps, J = ut, uft, tt, Jt
            if one_iteration:
                status = _OK if du_taken <= tol_u else _MAX_ITER
                break
            if alpha == 1.0 and du_taken <= tol_u:
                status = _OK
                break
        return u, temps, J, status, it

    # -- entry point (same as the C kernel's) ----------------------------------------------
    def run(self, mode, temp0, t_in, current, U, max_iter=0, kmax=0, w_d=0.0, zeta_dt=1.0):
        """mode 0: converged Newton, 1: one iteration, 2: C/GMRES step (U = u, v, mu), 3: evaluate.
        Returns (U, u_plan, temps, J, status, iterations, residual)."""
        p = self.p
        cur = pad_preview(current, p.n)
        nan = np.full(p.n, np.nan)
        if not (math.isfinite(temp0) and math.isfinite(t_in) and np.all(np.isfinite(cur))):
            return U.copy(), nan, np.full(p.n + 1, np.nan), math.nan, _FAILED, 0, math.inf
        heat = p.heat_coeff * cur * cur
        if mode == 2:
            u0 = self._expand(np.clip(U[:p.nc], p.lb, p.ub))
            c0, _, _ = conv_coeff(u0, p.params, 0)
            self.last_j0 = self._cost(self._simulate(temp0, t_in, heat.tolist(), c0), u0)
            Un, _, st, k, res = self.cgmres(temp0, t_in, heat, U, kmax, w_d, zeta_dt)
            if st == _FAILED:
                return U.copy(), nan, np.full(p.n + 1, np.nan), math.nan, _FAILED, k, math.inf
            uplan = self._expand(np.clip(Un[:p.nc], p.lb, p.ub))
            c, _, _ = conv_coeff(uplan, p.params, 0)
            temps = self._simulate(temp0, t_in, heat.tolist(), c)
            J = self._cost(temps, uplan)
            return Un, uplan, temps, J, (_OK if math.isfinite(J) else _FAILED), k, res
        u, temps, J, st, it = self.newton(temp0, t_in, heat, U, max_iter if mode != 3 else 0, mode == 1)
        if mode == 3 and st != _FAILED:
            st = _OK
        return u, self._expand(u), temps, J, st, it, math.inf

    # -- C/GMRES -------------------------------------------------------------------------
    def cg_residual(self, temp0, t_in, heat_l, U, w_d):
        """F(U) of the dummy-input optimality conditions, and the plan's T and J."""
        p = self.p
        nc = p.nc
        u, v, mu = U[:nc], U[nc:2 * nc], U[2 * nc:]
        umid, r = 0.5 * (p.ub + p.lb), 0.5 * (p.ub - p.lb)
        uf = self._expand(np.maximum(u, 1e-3 * p.lb))       # model guard only: u may leave the box
        c, c1, _ = conv_coeff(uf, p.params, 1)
        temps = self._simulate(temp0, t_in, heat_l, c)
        _, q1, _ = p.q_derivs(temps)
        lam = self._adjoint(temps, c, q1)
        gfull = 2.0 * p.gam * uf - lam[1:] * p.dt * c1 * (temps[:-1] - t_in)
        g = self._reduce(gfull)
        du = u - umid
        F = np.concatenate([g + 2.0 * mu * du, 2.0 * mu * v - w_d, (du * du + v * v - r * r) / (2.0 * r)])
        return F, temps, uf

    def cgmres(self, temp0, t_in, heat, U, kmax, w_d, zeta_dt):
        """One continuation step: F_U dU = -zeta_dt F by forward-difference GMRES(kmax)."""
        heat_l = heat.tolist()
        F0, _, _ = self.cg_residual(temp0, t_in, heat_l, U, w_d)
        if not np.all(np.isfinite(F0)):
            return U, None, _FAILED, 0, math.inf
        hfd = 1e-7 * (1.0 + float(np.max(np.abs(U))))

        def jv(x):
            F1, _, _ = self.cg_residual(temp0, t_in, heat_l, U + hfd * x, w_d)
            return (F1 - F0) / hfd

        dU, k = _gmres(jv, -zeta_dt * F0, kmax)
        Un = _cg_branch(U + dU, self.p, w_d)
        F1, temps, uf = self.cg_residual(temp0, t_in, heat_l, Un, w_d)
        if not np.all(np.isfinite(F1)) or not np.all(np.isfinite(temps)):
            return U, None, _FAILED, k, math.inf
        # residual relative to the iterate's size (the C kernel returns the same)
        return Un, temps, _OK, k, float(np.max(np.abs(F1))) / max(1.0, float(np.max(np.abs(Un))))


def _cg_branch(U, p: _Problem, w_d):
    """Keep C/GMRES on the valid branch of the dummy-input conditions: a Newton step that
    takes a multiplier mu through 0 lands on the spurious branch (mu v = w_d/2 with both
    negative), which *maximises* the dummy term and pulls u away from the optimum.  Such
    stages are projected back: v = max(|v|, 1e-8 r), u on the circle on its own side,
    mu = w_d / (2 v) (dF/dv = 0).  A slightly negative v with mu > 0 is left alone: at a
    saturated stage the true v is tiny (~ w_d r / |dJ/du|), Newton overshoots it and
    corrects itself next step (projecting those too made UDDS/4xUS06 worse, measured)."""
    nc = p.nc
    umid, r = 0.5 * (p.ub + p.lb), 0.5 * (p.ub - p.lb)
    vfloor = 1e-8 * r
    u, v, mu = U[:nc], U[nc:2 * nc], U[2 * nc:]
    bad = mu <= 0.0
    if np.any(bad):
        vb = np.maximum(np.abs(v[bad]), vfloor)
        side = np.where(u[bad] >= umid, 1.0, -1.0)
        u[bad] = umid + side * np.sqrt(np.maximum(r * r - vb * vb, 0.0))
        v[bad] = vb
        mu[bad] = w_d / (2.0 * vb)
    return U


def _regularise(H, scale):
    """Modified-Cholesky pivot: keep H if clearly positive, else a small positive value."""
    floor = 1e-10 * scale + 1e-14
    if H > floor:
        return H
    return max(abs(H), floor)


def _proj_step(u, du, g, h, act, lb, ub):
    """inf-norm of the projected Newton step (free inputs) and of the scaled projected
    gradient (active ones), and the Newton decrement theta (~ 2 (J - J*))."""
    un = np.where(act, u - g / h, u + du)
    dstep = np.clip(un, lb, ub) - u
    theta = -float(np.dot(g, np.where(act, dstep, du)))
    return float(np.max(np.abs(dstep))), theta


def _gmres(matvec, b, kmax):
    """GMRES(kmax) from x0 = 0 (modified Gram-Schmidt, Givens rotations)."""
    n = b.size
    beta = float(np.linalg.norm(b))
    x = np.zeros(n)
    if beta == 0.0 or not math.isfinite(beta):
        return x, 0
    kmax = min(kmax, n)
    V = np.zeros((kmax + 1, n))
    H = np.zeros((kmax + 1, kmax))
    cs, sn = np.zeros(kmax), np.zeros(kmax)
    e = np.zeros(kmax + 1)
    e[0] = beta
    V[0] = b / beta
    k_done = 0
    for k in range(kmax):
        w = matvec(V[k])
        for i in range(k + 1):
            H[i, k] = float(np.dot(w, V[i]))
            w = w - H[i, k] * V[i]
        H[k + 1, k] = float(np.linalg.norm(w))
        for i in range(k):                                  # apply previous rotations
            t = cs[i] * H[i, k] + sn[i] * H[i + 1, k]
            H[i + 1, k] = -sn[i] * H[i, k] + cs[i] * H[i + 1, k]
            H[i, k] = t
        den = math.hypot(H[k, k], H[k + 1, k])
        if den == 0.0:
            break
        cs[k], sn[k] = H[k, k] / den, H[k + 1, k] / den
        hk1 = H[k + 1, k]
        H[k, k] = den
        H[k + 1, k] = 0.0
        e[k + 1] = -sn[k] * e[k]
        e[k] = cs[k] * e[k]
        k_done = k + 1
        if hk1 <= 1e-14 * beta or abs(e[k + 1]) <= 1e-12 * beta:
            break
        V[k + 1] = w / hk1
    y = np.zeros(k_done)
    for i in range(k_done - 1, -1, -1):
        y[i] = (e[i] - float(np.dot(H[i, i + 1:k_done], y[i + 1:]))) / H[i, i]
    x = V[:k_done].T @ y
    return x, k_done


# ============================================================== controller

class FastNmpc(Controller):
    """The PHEV fan NMPC with a structure-exploiting solver (``cfg.solver``: fast | rti | cgmres).

    Same interface as ``ecu_ctrl.nmpc.Nmpc``: ``solve`` for one horizon problem,
    ``step`` per sample.  ``backend``: "auto" (compiled C when it builds, else Python),
    "c" (raise if it cannot be built) or "python".  ``gmres_kmax`` and
    ``dummy_weight`` (w_d) set the C/GMRES variant; ``zeta`` its stabilisation
    (F decays as exp(-zeta t); zeta = 1/sample_s makes each step a full Newton step);
    ``cg_reinit_rel`` its safeguard: when the continuation step's plan costs more than
    the shifted previous plan by this relative margin, the sample is re-solved by the
    converged solver and C/GMRES re-initialised from it (``cg_reinit_count`` counts
    them); None disables it (raw C/GMRES).
    """

    mode = "NMPC"

    def __init__(self, cfg: NmpcConfig, params: ControlModelParams, *, backend: str | None = None,
                 gmres_kmax: int | None = None, dummy_weight: float | None = None, zeta: float | None = None,
                 cg_reinit_rel: float | None = 1e-6):
        """A FastNmpc built in code: config and options checked by the scenario schema's rules
        (nmpc_config: NmpcConfig.validate, FastSolverOptions); the registry, whose scenario was
        validated at load, calls :meth:`validated` instead."""
        cfg.validate()
        if cfg.solver not in FAST_SOLVERS:
            raise ConfigError(f"nmpc.solver = {cfg.solver!r} is out of range for ecu_ctrl.fast_nmpc.FastNmpc "
                              f"(allowed: {' | '.join(FAST_SOLVERS)}; ipopt | sqp are ecu_ctrl.nmpc.Nmpc)")
        opts = FastSolverOptions(backend, gmres_kmax, dummy_weight, zeta)
        check_fields(opts, "fast_nmpc")
        check_fast_options(opts, cfg.solver, cfg.sample_s)
        if cg_reinit_rel is not None and not (math.isfinite(cg_reinit_rel) and cg_reinit_rel >= 0):
            raise ConfigError(f"cg_reinit_rel = {cg_reinit_rel!r} is out of range (allowed: None or >= 0)")
        self._setup(cfg, params, opts, cg_reinit_rel)

    @classmethod
    def validated(cls, cfg: NmpcConfig, params: ControlModelParams, opts: FastSolverOptions,
                  cg_reinit_rel: float | None = 1e-6) -> FastNmpc:
        """From a config the scenario schema has validated (ecu_ctrl.registry)."""
        self = cls.__new__(cls)
        self._setup(cfg, params, opts, cg_reinit_rel)
        return self

    def _setup(self, cfg: NmpcConfig, params: ControlModelParams, opts: FastSolverOptions,
               cg_reinit_rel: float | None) -> None:
        self.cg_reinit_rel = cg_reinit_rel
        gmres_kmax = 10 if opts.gmres_kmax is None else opts.gmres_kmax
        dummy_weight = 1e-3 if opts.dummy_weight is None else opts.dummy_weight
        zeta = 1.0 / cfg.sample_s if opts.zeta is None else opts.zeta
        backend = opts.backend
        self.cfg, self.params = cfg, params
        self.sample_s = cfg.sample_s
        self.preview_samples = cfg.horizon
        self.name = f"nmpc_{cfg.solver}"
        self.gmres_kmax, self.dummy_weight, self.zeta = gmres_kmax, float(dummy_weight), float(zeta)
        self._prob = _Problem(cfg, params)
        self._kernel = _make_kernel(self._prob, backend)
        self.backend = self._kernel.name
        self.last_turnaround_s = 0.0
        self.reset()

    def reset(self) -> None:
        self._plan: np.ndarray | None = None       # last u_0..u_{Nc-1}
        self._cg_state: np.ndarray | None = None   # C/GMRES: (u, v, mu), 3*Nc
        self.cg_reinit_count = 0                   # C/GMRES safeguard re-initialisations

    def default_guess(self) -> np.ndarray:
        """Initial guess when there is no previous plan: mid-range fan (as Nmpc)."""
        return mid_range_guess(self.cfg)

    def shifted_plan(self) -> np.ndarray | None:
        return shift_plan(self._plan)

    # -- one horizon problem ----------------------------------------------------------------
    def _guess(self, u_guess):
        nc = self.cfg.n_c
        if u_guess is None:
            return self.default_guess()
        u0 = np.asarray(u_guess, dtype=float).ravel()[:nc]
        if u0.size < nc:
            u0 = expand_plan(u0, nc)
        return u0                       # both kernels clip it to the box

    def _run(self, mode, temp0_c, inlet_temp_c, current_preview, U):
        """One kernel call -> (NmpcSolution, U after the call)."""
        cur = np.asarray(current_preview, dtype=float).ravel()
        if cur.size == 0:
            pad_preview(cur, self.cfg.horizon)             # raises the shared, explicit error
        U, uplan, temps, J, st, it, res = self._kernel.run(
            mode, float(temp0_c), float(inlet_temp_c), cur, U, self.cfg.max_iter,
            self.gmres_kmax, self.dummy_weight, self.zeta * self.cfg.sample_s)
        # the kernels return FAILED for any non-finite input, iterate or cost
        if st == _FAILED or not math.isfinite(J):
            n = self.cfg.horizon
            return NmpcSolution(np.full(n, np.nan), np.full(n + 1, np.nan), math.nan, SolverStatus.FAILED,
                                it), None
        if mode == 2:   # C/GMRES never "converges": OK only when the optimality residual is small
            st = _OK if res <= self.cfg.tol else _MAX_ITER
        return NmpcSolution(uplan, temps, J, _STATUS[st], it), U

    def _cg_init(self, u):
        """Dummy input and multiplier consistent with u: v on the circle, dF/dv = 0."""
        p = self._prob
        umid, r = 0.5 * (p.ub + p.lb), 0.5 * (p.ub - p.lb)
        u = np.clip(u, p.lb, p.ub)
        v = np.sqrt(np.maximum(r * r - (u - umid) ** 2, (1e-3 * r) ** 2))
        return np.concatenate([u, v, self.dummy_weight / (2.0 * v)])

    def solve(self, temp0_c: float, inlet_temp_c: float, current_preview,
              u_guess: np.ndarray | None = None) -> NmpcSolution:
        """Solve the horizon problem once from ``u_guess`` (default: mid-range fan), no side
        effect on the warm start.  fast: to convergence; rti: one Newton iteration;
        cgmres: one continuation step from the dummy state consistent with ``u_guess``.
        Non-finite inputs give status FAILED.  The wall time is left in
        ``self.last_turnaround_s``."""
        t0 = time.perf_counter()
        u0 = self._guess(u_guess)
        if self.cfg.solver == "cgmres":
            sol, _ = self._run(2, temp0_c, inlet_temp_c, current_preview, self._cg_init(u0))
        else:
            sol, _ = self._run(1 if self.cfg.solver == "rti" else 0, temp0_c, inlet_temp_c, current_preview, u0)
        self.last_turnaround_s = time.perf_counter() - t0
        return sol

    def evaluate(self, temp0_c: float, inlet_temp_c: float, current_preview, u_plan) -> NmpcSolution:
        """Cost and prediction of a given plan (box-clipped), without optimising."""
        sol, _ = self._run(3, temp0_c, inlet_temp_c, current_preview, self._guess(u_plan))
        return sol

    # -- controller step ------------------------------------------------------------------
    def _fallback_velocity(self, temp0_c: float) -> float:
        """nmpc_config.fallback_velocity: the rule shared by every backend."""
        return fallback_velocity(self.cfg, temp0_c, self.shifted_plan())

    def step(self, meas: Measurement, preview: Preview) -> Command:
        cfg = self.cfg
        temp0 = meas.module_temp_c
        if math.isfinite(temp0) and temp0 < cfg.temp_act_c:
            self._plan = self._cg_state = None   # stale once the fan is off (as Nmpc)
            self.last_turnaround_s = 0.0
            return Command(fan_velocity_mps=0.0, status=SolverStatus.INACTIVE)
        t0 = time.perf_counter()
        guess = self.shifted_plan()
        t_in, cur = meas.inlet_temp_c, preview.current_a
        if cfg.solver == "fast" or guess is None:
            # fast: always converged; rti/cgmres: converged initialisation at (re)activation
            sol, _ = self._run(0, temp0, t_in, cur, self.default_guess() if guess is None else guess)
            if cfg.solver == "cgmres" and sol.status != SolverStatus.FAILED:
                self._cg_state = self._cg_init(sol.u_plan[:cfg.n_c])
        elif cfg.solver == "rti":
            sol, _ = self._run(1, temp0, t_in, cur, guess)
        else:
            st = self._cg_state
            nc = cfg.n_c
            shifted = np.empty_like(st)                  # shift u, v and mu by one sample
            for k in range(3):
                blk = st[k * nc:(k + 1) * nc]
                shifted[k * nc:(k + 1) * nc - 1] = blk[1:]
                shifted[(k + 1) * nc - 1] = blk[-1]
            sol, U = self._run(2, temp0, t_in, cur, shifted)
            self._cg_state = U
            if (self.cg_reinit_rel is not None and sol.status != SolverStatus.FAILED
                    and not sol.cost <= self._kernel.last_j0 * (1.0 + self.cg_reinit_rel) + 1e-12):
                # safeguard: the continuation step made the plan worse than simply reusing the
                # shifted one (it happens when the soft bound's kink is crossed) -> re-initialise
                # from the converged solver, as at activation, and count it
                sol, _ = self._run(0, temp0, t_in, cur, shifted[:nc])
                if sol.status != SolverStatus.FAILED:
                    self._cg_state = self._cg_init(sol.u_plan[:nc])
                self.cg_reinit_count += 1
        turnaround = time.perf_counter() - t0
        self.last_turnaround_s = turnaround
        if sol.status != SolverStatus.FAILED:
            self._plan = sol.u_plan[:cfg.n_c].copy()
            return Command(fan_velocity_mps=float(sol.u_plan[0]), status=sol.status,
                           iterations=sol.iterations, turnaround_s=turnaround, cost=sol.cost)
        v = self._fallback_velocity(temp0)
        shifted = self.shifted_plan()
        if shifted is not None:
            self._plan = shifted
            if cfg.solver == "cgmres":
                self._cg_state = self._cg_init(shifted)
        return Command(fan_velocity_mps=v, status=SolverStatus.FAILED, iterations=sol.iterations,
                       fallback=True, turnaround_s=turnaround, cost=float("nan"))


def _make_kernel(prob: _Problem, backend: str | None):
    backend = backend or os.environ.get("BTMS_FASTNMPC_BACKEND", "auto")
    if backend not in ("auto", "c", "python"):
        raise ConfigError(f"FastNmpc backend = {backend!r} is out of range (allowed: auto | c | python)")
    if backend == "python":
        return _PyKernel(prob)
    try:
        from ._fastnmpc import CKernel
        return CKernel(prob)
    except (ImportError, OSError) as exc:
        if backend == "c":
            first = (str(exc).splitlines() or [type(exc).__name__])[0]      # one line: not the compiler's log
            raise ConfigError(f"controller.backend: FastNmpc backend 'c' is unavailable: {first} "
                              f"(allowed: auto, python)") from exc
        import warnings
        warnings.warn(f"FastNmpc: compiled kernel unavailable ({exc}); using the pure-Python kernel",
                      RuntimeWarning, stacklevel=3)
        return _PyKernel(prob)
