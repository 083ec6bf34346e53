/* Compiled kernel of ecu_ctrl.fast_nmpc: the same algorithms as its _PyKernel
 * (projected Newton with an O(N) Riccati step, one-iteration RTI, C/GMRES with dummy
 * inputs), written for one state and one input.  Read the Python module's docstring
 * for the mathematics; every function here has a Python twin of the same name.
 *
 * No allocation: the caller passes a workspace of fn_work_size() doubles and its length;
 * fn_run refuses (FN_BAD_WORK) a workspace or a call that does not fit, before writing.
 * Built on first use by ecu_ctrl/_fastnmpc/__init__.py (cc -O2 -std=c11 -Wall -Wextra
 * -Wshadow -Wsign-conversion -Werror -shared -fPIC; a sanitizer build adds
 * -fsanitize=address,undefined).
 */
#include <math.h>
#include <float.h>
#include <stddef.h>
#include <string.h>

typedef struct {
    int n, nc, adaptive, pad_;
    double dt, lam, gam, tref, ad_a, ad_b, tmin, tmax, rho, lb, ub, tol_u;
    double a2, alpha, m;   /* c(V) = a2 V^m phi(alpha/V), alpha = -A3 > 0 */
    double hc;             /* N*A1: heat term hc * I^2 (K/s) */
} fn_prob;

/* one call: inputs, buffers and outputs (the ctypes side keeps one of these per kernel) */
typedef struct {
    const fn_prob *prob;
    const double *cur;     /* m preview currents (A), the last one held */
    double *u;             /* nc (modes 0,1,3) or 3 nc (mode 2: u, v, mu) in/out */
    double *uplan;         /* n out: the plan, box-clipped and expanded */
    double *T;             /* n+1 out: its temperature prediction */
    double *work;          /* work_len doubles, at least fn_work_size(n, nc, kmax) */
    double T0, Tin, w_d, zeta_dt;
    double J, res;         /* out: plan cost; C/GMRES residual max|F|/max(1,max|U|) after the step */
    double J0;             /* out (mode 2): cost of the box-clipped input plan before the step */
    int m, mode, max_iter, kmax;   /* mode 0 converged, 1 one iteration, 2 C/GMRES step, 3 evaluate */
    int iters, status;     /* out */
    int work_len;          /* in: doubles available at work */
} fn_call;

/* FN_OK .. FN_FAILED are SolverStatus values; FN_BAD_WORK (a caller bug: workspace too
   small, or sizes outside the problem's) is not, so the Python side raises on it */
enum { FN_OK = 0, FN_MAX_ITER = 2, FN_FAILED = 4, FN_BAD_WORK = -1 };

/* byte count of k doubles (k >= 0 everywhere it is used) */
static inline size_t nbytes(int k) { return sizeof(double) * (size_t)k; }

#define NSER 18
static double PHI[NSER + 1], DPHI[NSER], D2PHI[NSER - 1];
static int ser_ready = 0;

static void init_series(void)
{
    if (ser_ready) return;
    double f = 1.0;
    for (int k = 0; k <= NSER; k++) { f *= (double)(k + 1); PHI[k] = ((k % 2) ? -1.0 : 1.0) / f; }
    for (int k = 1; k <= NSER; k++) DPHI[k - 1] = k * PHI[k];
    for (int k = 2; k <= NSER; k++) D2PHI[k - 2] = k * (k - 1) * PHI[k];
    ser_ready = 1;
}

static inline double horner(const double *c, int deg, double x)
{
    double y = c[deg];
    for (int i = deg - 1; i >= 0; i--) y = y * x + c[i];
    return y;
}

/* c(V) and its first two derivatives (conv_coeff) */
static inline void conv(const fn_prob *P, double v, int order, double *c, double *c1, double *c2)
{
    double a = P->alpha / v, phi, dphi = 0.0, d2phi = 0.0;
    /* truncation below 1e-18 relative: degree 9 for a < 0.06 (V > 0.08 m/s with the
       thesis's A3), 13 for a < 0.3, 18 for a < 1; closed form beyond */
    int deg = a < 0.06 ? 9 : (a < 0.3 ? 13 : NSER);
    if (a < 1.0) {
        phi = horner(PHI, deg, a);
        if (order >= 1) dphi = horner(DPHI, deg - 1, a);
        if (order >= 2) d2phi = horner(D2PHI, deg - 2, a);
    } else {
        double e = exp(-a);
        phi = (1.0 - e) / a;
        dphi = (e * (1.0 + a) - 1.0) / (a * a);
        d2phi = (2.0 - e * (a * a + 2.0 * a + 2.0)) / (a * a * a);
    }
    double vm = pow(v, P->m);
    *c = P->a2 * vm * phi;
    if (order == 0) return;
    double da = -a / v, phiv = dphi * da, g1 = P->m * vm / v;
    *c1 = P->a2 * (g1 * phi + vm * phiv);
    if (order == 1) return;
    double d2a = 2.0 * a / (v * v), phivv = d2phi * da * da + dphi * d2a;
    double g2 = P->m * (P->m - 1.0) * vm / (v * v);
    *c2 = P->a2 * (g2 * phi + 2.0 * g1 * phiv + vm * phivv);
}

/* temperature part of the stage cost and q', q'' (q_derivs) */
static inline double qfun(const fn_prob *P, double T, double *q1, double *q2)
{
    double q, d1, d2;
    if (P->adaptive) {
        double e = P->ad_b * exp(T - P->tref), w = P->ad_a + e;
        q = w * T * T;
        d1 = e * T * T + 2.0 * w * T;
        d2 = e * T * T + 4.0 * e * T + 2.0 * w;
    } else {
        double d = T - P->tref;
        q = P->lam * d * d;
        d1 = 2.0 * P->lam * d;
        d2 = 2.0 * P->lam;
    }
    double hi = T - P->tmax, lo = P->tmin - T;
    if (hi > 0.0) { q += P->rho * hi * hi; d1 += 2.0 * P->rho * hi; d2 += 2.0 * P->rho; }
    else if (lo > 0.0) { q += P->rho * lo * lo; d1 -= 2.0 * P->rho * lo; d2 += 2.0 * P->rho; }
    if (q1) *q1 = d1;
    if (q2) *q2 = d2;
    return q;
}

static inline void expand(const fn_prob *P, const double *u, double *uf, double floor_v)
{
    for (int j = 0; j < P->n; j++) {
        double x = u[j < P->nc ? j : P->nc - 1];
        uf[j] = x > floor_v ? x : floor_v;
    }
}

/* c_j (and c'_j, c''_j when order 2), T_0..T_N and J of a full-length plan (_simulate + _cost) */
static double simulate2(const fn_prob *P, double T0, double Tin, const double *heat, const double *uf,
                        int order, double *c, double *c1, double *c2, double *T)
{
    double t = T0, J = 0.0, dummy;
    T[0] = T0;
    for (int j = 0; j < P->n; j++) {
        if (j > 0 && uf[j] == uf[j - 1]) {                   /* tail / runs at a bound */
            c[j] = c[j - 1];
            if (order) { c1[j] = c1[j - 1]; c2[j] = c2[j - 1]; }
        } else if (order) conv(P, uf[j], 2, &c[j], &c1[j], &c2[j]);
        else conv(P, uf[j], 0, &c[j], &dummy, &dummy);
        t = t + P->dt * (heat[j] - c[j] * (t - Tin));
        T[j + 1] = t;
        J += qfun(P, t, NULL, NULL) + P->gam * uf[j] * uf[j];
    }
    return J;
}

static double simulate(const fn_prob *P, double T0, double Tin, const double *heat, const double *uf,
                       double *c, double *T)
{
    return simulate2(P, T0, Tin, heat, uf, 0, c, NULL, NULL, T);
}

static inline double regularise(double H, double scale)
{
    double floor_v = 1e-10 * scale + 1e-14;
    if (H > floor_v) return H;
    return fabs(H) > floor_v ? fabs(H) : floor_v;
}

/* Newton step on the free inputs and the pivots h (_riccati) */
static void riccati(const fn_prob *P, const int *act, const double *A, const double *B, const double *Q,
                    const double *R, const double *S, const double *gf, double p_end,
                    double *k, double *K, double *h, double *du)
{
    int n = P->n, nc = P->nc;
    double P11 = p_end, P12 = 0.0, P22 = 0.0, p1 = 0.0, p2 = 0.0, Pv, pv, H;
    for (int j = n - 1; j >= nc - 1; j--) {
        double a = A[j], b = B[j], t = P11 * b + P12;
        P22 = R[j] + b * (t + P12) + P22;
        P12 = S[j] + a * t;
        P11 = Q[j] + a * a * P11;
        p2 = gf[j] + b * p1 + p2;
        p1 = a * p1;
    }
    int j = nc - 1;
    H = regularise(P22, fabs(R[j]) + fabs(P22 - R[j]));
    h[j] = H;
    k[j] = K[j] = 0.0;
    if (act[j]) { Pv = P11; pv = p1; }
    else {
        K[j] = -P12 / H; k[j] = -p2 / H;
        Pv = P11 - P12 * P12 / H; pv = p1 - P12 * p2 / H;
    }
    for (j = nc - 2; j >= 0; j--) {
        double a = A[j], b = B[j], bp = b * Pv;
        double huu = R[j] + b * bp, hut = S[j] + bp * a, htt = Q[j] + a * a * Pv;
        double hu = gf[j] + b * pv, ht = a * pv;
        H = regularise(huu, fabs(R[j]) + b * b * fabs(Pv));
        h[j] = H;
        k[j] = K[j] = 0.0;
        if (act[j]) { Pv = htt; pv = ht; }
        else {
            K[j] = -hut / H; k[j] = -hu / H;
            Pv = htt - hut * hut / H; pv = ht - hut * hu / H;
        }
    }
    double dT = 0.0;
    for (j = 0; j < nc; j++) {
        du[j] = act[j] ? 0.0 : k[j] + K[j] * dT;
        dT = A[j] * dT + B[j] * du[j];
    }
}

static inline double clip(double x, double lb, double ub) { return x < lb ? lb : (x > ub ? ub : x); }

/* doubles of workspace fn_run needs (kmax: the C/GMRES Krylov dimension, 0 for Newton) */
int fn_work_size(int n, int nc, int kmax)
{
    int nw = 22 * (n + 1) + 12 * nc + 16;   /* heat + Newton arrays (or the C/GMRES plan check) */
    int n3 = 3 * nc;
    int ncg = (kmax + 1) * n3 + (kmax + 1) * kmax + 4 * (kmax + 1) + 5 * n3 + 16;
    return nw + ncg;
}

/* projected Newton / RTI (newton).  u: nc in/out, T: n+1 out.  Returns the status. */
int fn_newton(const fn_prob *P, double T0, double Tin, const double *heat, double *u, double *T,
              double *J_out, int max_iter, int one_iteration, double *work, int *iters_out)
{
    init_series();
    int n = P->n, nc = P->nc;
    double lb = P->lb, ub = P->ub, tol_u = P->tol_u;
    double *w = work;
    double *uf = w; w += n + 1;
    double *c = w; w += n + 1;
    double *c1 = w; w += n + 1;
    double *c2 = w; w += n + 1;
    double *lam = w; w += n + 1;
    double *A = w; w += n + 1;
    double *B = w; w += n + 1;
    double *Q = w; w += n + 1;
    double *R = w; w += n + 1;
    double *S = w; w += n + 1;
    double *gf = w; w += n + 1;
    double *uft = w; w += n + 1;
    double *ct = w; w += n + 1;
    double *c1t = w; w += n + 1;
    double *c2t = w; w += n + 1;
    double *Tt = w; w += n + 1;
    double *Tc = w; w += n + 1;          /* current iterate's T (copied to T at the end) */
    double *g = w; w += nc;
    double *du = w; w += nc;
    double *h = w; w += nc;
    double *kk = w; w += nc;
    double *KK = w; w += nc;
    double *d = w; w += nc;
    double *ut = w; w += nc;
    int *act = (int *)w; w += nc;        /* nc ints fit in nc doubles */
    int *act2 = (int *)w; w += nc;

    for (int j = 0; j < nc; j++) u[j] = clip(u[j], lb, ub);
    expand(P, u, uf, 0.0);
    double J = simulate2(P, T0, Tin, heat, uf, max_iter > 0, c, c1, c2, Tc);
    *iters_out = 0;
    *J_out = J;
    if (!isfinite(J)) { memcpy(T, Tc, nbytes(n + 1)); return FN_FAILED; }
    int status = FN_MAX_ITER, it = 0;
    double eps_bar = 1e-3 * (ub - lb);
    while (it < max_iter) {
        it++;
        double q2N = 0.0, x = 0.0;
        /* stage data (c, c1, c2 of the current iterate are at hand) and adjoint */
        for (int j = n; j >= 1; j--) {
            double q1, q2;
            qfun(P, Tc[j], &q1, &q2);
            if (j == n) { x = q1; q2N = q2; }
            else x = q1 + (1.0 - P->dt * c[j]) * x;
            lam[j] = x;
            if (j < n) Q[j] = q2;
        }
        Q[0] = 0.0;
        int finite_ok = 1;
        for (int j = 0; j < n; j++) {
            double dtin = Tc[j] - Tin, l1 = lam[j + 1];
            A[j] = 1.0 - P->dt * c[j];
            B[j] = -P->dt * c1[j] * dtin;
            gf[j] = 2.0 * P->gam * uf[j] + l1 * B[j];
            S[j] = -P->dt * c1[j] * l1;
            R[j] = 2.0 * P->gam - P->dt * c2[j] * dtin * l1;
            if (!isfinite(gf[j]) || !isfinite(R[j])) finite_ok = 0;
        }
        for (int j = 0; j < nc - 1; j++) g[j] = gf[j];
        double gs = 0.0;
        for (int j = nc - 1; j < n; j++) gs += gf[j];
        g[nc - 1] = gs;
        if (!finite_ok || !isfinite(gs)) { status = FN_FAILED; break; }
        for (int j = 0; j < nc; j++) act[j] = (u[j] <= lb && g[j] > 0.0) || (u[j] >= ub && g[j] < 0.0);
        riccati(P, act, A, B, Q, R, S, gf, q2N, kk, KK, h, du);
        double step = 0.0, theta = 0.0;
        for (int j = 0; j < nc; j++) {
            double un = act[j] ? u[j] - g[j] / h[j] : u[j] + du[j];
            double ds = clip(un, lb, ub) - u[j];
            theta -= g[j] * (act[j] ? ds : du[j]);
            if (fabs(ds) > step) step = fabs(ds);
            ut[j] = u[j] + ds;
        }
        if (step <= tol_u) { status = FN_OK; break; }
        double noise = (10.0 + n) * DBL_EPSILON * (1.0 + fabs(J));   /* rounding of a sum of N costs */
        if (theta <= noise) {
            /* below J's rounding: full projected step as a polish, then stop */
            expand(P, ut, uft, 0.0);
            double Jp = simulate(P, T0, Tin, heat, uft, ct, Tt);
            if (isfinite(Jp) && Jp <= J + 100.0 * DBL_EPSILON * (1.0 + fabs(J))) {
                memcpy(u, ut, nbytes(nc));
                memcpy(Tc, Tt, nbytes(n + 1));
                J = Jp;
            }
            status = FN_OK;
            break;
        }
        double eps = step < eps_bar ? step : eps_bar;
        int changed = 0;
        for (int j = 0; j < nc; j++) {
            act2[j] = (u[j] <= lb + eps && g[j] > 0.0) || (u[j] >= ub - eps && g[j] < 0.0);
            if (act2[j] != act[j]) changed = 1;
        }
        if (changed) {
            int *tmp = act; act = act2; act2 = tmp;
            riccati(P, act, A, B, Q, R, S, gf, q2N, kk, KK, h, du);
        }
        double slope = 0.0;
        for (int j = 0; j < nc; j++) {
            d[j] = act[j] ? -g[j] / h[j] : du[j];
            if (!act[j]) slope += g[j] * d[j];
        }
        double alpha = 1.0, Jt = 0.0, pred = 0.0;
        int accepted = 0;
        while (alpha >= 1e-12) {
            double pa = 0.0;
            for (int j = 0; j < nc; j++) {
                ut[j] = clip(u[j] + alpha * d[j], lb, ub);
                if (act[j]) pa += g[j] * (u[j] - ut[j]);
            }
            expand(P, ut, uft, 0.0);
            Jt = simulate2(P, T0, Tin, heat, uft, !one_iteration, ct, c1t, c2t, Tt);
            pred = -alpha * slope + pa;
            if (isfinite(Jt) && Jt <= J - 1e-4 * pred) { accepted = 1; break; }
            alpha *= 0.5;
        }
        if (!accepted || !(Jt < J)) {
            /* no decrease possible: optimal to rounding if theta is at J's noise, else a failure */
            status = theta <= 1e3 * noise ? FN_OK : FN_FAILED;
            break;
        }
        double taken = 0.0;
        for (int j = 0; j < nc; j++) {
            double s = fabs(ut[j] - u[j]);
            if (s > taken) taken = s;
            u[j] = ut[j];
        }
        double *tmp;                                    /* the trial becomes the iterate */
        tmp = uf; uf = uft; uft = tmp;
        tmp = c; c = ct; ct = tmp;
        tmp = c1; c1 = c1t; c1t = tmp;
        tmp = c2; c2 = c2t; c2t = tmp;
        tmp = Tc; Tc = Tt; Tt = tmp;
        J = Jt;
        if (one_iteration) { status = taken <= tol_u ? FN_OK : FN_MAX_ITER; break; }
        if (alpha == 1.0 && taken <= tol_u) { status = FN_OK; break; }
    }
    memcpy(T, Tc, nbytes(n + 1));
    *iters_out = it;
    *J_out = J;
    return status;
}

/* F(U) of the dummy-input optimality conditions (cg_residual).  ws: 4(n+1) doubles. */
static void cg_residual(const fn_prob *P, double T0, double Tin, const double *heat, const double *U,
                        double w_d, double *F, double *T, double *ws)
{
    int n = P->n, nc = P->nc;
    double *uf = ws, *c = ws + (n + 1), *c1 = ws + 2 * (n + 1), *gf = ws + 3 * (n + 1);
    const double *u = U, *v = U + nc, *mu = U + 2 * nc;
    double umid = 0.5 * (P->ub + P->lb), r = 0.5 * (P->ub - P->lb), dummy;
    expand(P, u, uf, 1e-3 * P->lb);
    double t = T0;
    T[0] = T0;
    for (int j = 0; j < n; j++) {
        if (j > 0 && uf[j] == uf[j - 1]) { c[j] = c[j - 1]; c1[j] = c1[j - 1]; }
        else conv(P, uf[j], 1, &c[j], &c1[j], &dummy);
        t = t + P->dt * (heat[j] - c[j] * (t - Tin));
        T[j + 1] = t;
    }
    double x = 0.0;
    for (int j = n; j >= 1; j--) {
        double q1;
        qfun(P, T[j], &q1, NULL);
        x = (j == n) ? q1 : q1 + (1.0 - P->dt * c[j]) * x;
        /* stage j-1 uses lam_j */
        gf[j - 1] = 2.0 * P->gam * uf[j - 1] - x * P->dt * c1[j - 1] * (T[j - 1] - Tin);
    }
    double gs = 0.0;
    for (int j = nc - 1; j < n; j++) gs += gf[j];
    for (int j = 0; j < nc; j++) {
        double g = (j == nc - 1) ? gs : gf[j], duj = u[j] - umid;
        F[j] = g + 2.0 * mu[j] * duj;
        F[nc + j] = 2.0 * mu[j] * v[j] - w_d;
        F[2 * nc + j] = (duj * duj + v[j] * v[j] - r * r) / (2.0 * r);
    }
}

/* One C/GMRES continuation step (cgmres).  U: 3nc in/out, T: n+1 out.  Returns the status. */
int fn_cgmres(const fn_prob *P, double T0, double Tin, const double *heat, double *U, double *T,
              int kmax, double w_d, double zeta_dt, double *work, int *k_out, double *res_out)
{
    init_series();
    int n = P->n, n3 = 3 * P->nc;
    double *w = work;
    double *ws = w; w += 4 * (n + 1);
    double *F0 = w; w += n3;
    double *F1 = w; w += n3;
    double *Ut = w; w += n3;
    double *wv = w; w += n3;
    double *xv = w; w += n3;
    if (kmax > n3) kmax = n3;
    double *V = w; w += (kmax + 1) * n3;
    double *H = w; w += (kmax + 1) * kmax;
    double *cs = w; w += kmax + 1;
    double *sn = w; w += kmax + 1;
    double *e = w; w += kmax + 1;
    double *y = w; w += kmax + 1;

    *k_out = 0;
    *res_out = INFINITY;
    cg_residual(P, T0, Tin, heat, U, w_d, F0, T, ws);
    double beta = 0.0, umax = 0.0;
    for (int i = 0; i < n3; i++) {
        if (!isfinite(F0[i])) return FN_FAILED;
        beta += F0[i] * F0[i] * zeta_dt * zeta_dt;
        if (fabs(U[i]) > umax) umax = fabs(U[i]);
    }
    beta = sqrt(beta);
    double hfd = 1e-7 * (1.0 + umax);
    int kd = 0;
    memset(xv, 0, nbytes(n3));
    if (beta > 0.0) {
        for (int i = 0; i < n3; i++) V[i] = -zeta_dt * F0[i] / beta;
        memset(e, 0, nbytes(kmax + 1));
        e[0] = beta;
        for (int k = 0; k < kmax; k++) {
            double *vk = V + k * n3;
            for (int i = 0; i < n3; i++) Ut[i] = U[i] + hfd * vk[i];
            cg_residual(P, T0, Tin, heat, Ut, w_d, F1, T, ws);
            for (int i = 0; i < n3; i++) wv[i] = (F1[i] - F0[i]) / hfd;
            for (int i = 0; i <= k; i++) {
                double *vi = V + i * n3, s = 0.0;
                for (int l = 0; l < n3; l++) s += wv[l] * vi[l];
                H[i * kmax + k] = s;
                for (int l = 0; l < n3; l++) wv[l] -= s * vi[l];
            }
            double hk1 = 0.0;
            for (int l = 0; l < n3; l++) hk1 += wv[l] * wv[l];
            hk1 = sqrt(hk1);
            for (int i = 0; i < k; i++) {
                double t = cs[i] * H[i * kmax + k] + sn[i] * H[(i + 1) * kmax + k];
                H[(i + 1) * kmax + k] = -sn[i] * H[i * kmax + k] + cs[i] * H[(i + 1) * kmax + k];
                H[i * kmax + k] = t;
            }
            H[(k + 1) * kmax + k] = hk1;
            double den = hypot(H[k * kmax + k], hk1);
            if (den == 0.0) break;
            cs[k] = H[k * kmax + k] / den;
            sn[k] = hk1 / den;
            H[k * kmax + k] = den;
            H[(k + 1) * kmax + k] = 0.0;
            e[k + 1] = -sn[k] * e[k];
            e[k] = cs[k] * e[k];
            kd = k + 1;
            if (hk1 <= 1e-14 * beta || fabs(e[k + 1]) <= 1e-12 * beta) break;
            double *vn = V + (k + 1) * n3;
            for (int l = 0; l < n3; l++) vn[l] = wv[l] / hk1;
        }
        for (int i = kd - 1; i >= 0; i--) {
            double s = e[i];
            for (int l = i + 1; l < kd; l++) s -= H[i * kmax + l] * y[l];
            y[i] = s / H[i * kmax + i];
        }
        for (int i = 0; i < kd; i++)
            for (int l = 0; l < n3; l++) xv[l] += V[i * n3 + l] * y[i];
    }
    for (int i = 0; i < n3; i++) Ut[i] = U[i] + xv[i];
    /* stay on the valid branch (_cg_branch): mu > 0, else project the stage back */
    {
        int nc = P->nc;
        double umid = 0.5 * (P->ub + P->lb), r = 0.5 * (P->ub - P->lb), vfloor = 1e-8 * r;   /* only sign flips: see _cg_branch */
        for (int j = 0; j < nc; j++) {
            double *uj = &Ut[j], *vj = &Ut[nc + j], *mj = &Ut[2 * nc + j];
            if (*mj <= 0.0) {
                double vb = fabs(*vj) > vfloor ? fabs(*vj) : vfloor, rr = r * r - vb * vb;
                *uj = umid + (*uj >= umid ? 1.0 : -1.0) * sqrt(rr > 0.0 ? rr : 0.0);
                *vj = vb;
                *mj = w_d / (2.0 * vb);
            }
        }
    }
    cg_residual(P, T0, Tin, heat, Ut, w_d, F1, T, ws);
    double res = 0.0, un = 1.0;
    for (int i = 0; i < n3; i++) {
        if (!isfinite(F1[i]) || !isfinite(Ut[i])) { *k_out = kd; return FN_FAILED; }
        if (fabs(F1[i]) > res) res = fabs(F1[i]);
        if (fabs(Ut[i]) > un) un = fabs(Ut[i]);
    }
    res /= un;                       /* max|F| relative to max(1, max|U|) */
    for (int i = 0; i <= n; i++) if (!isfinite(T[i])) { *k_out = kd; return FN_FAILED; }
    memcpy(U, Ut, nbytes(n3));
    *k_out = kd;
    *res_out = res;
    return FN_OK;
}

/* entry point: heat from the held preview, dispatch, plan expansion */
int fn_run(fn_call *C)
{
    const fn_prob *P = C->prob;
    int n = P->n, nc = P->nc;
    /* the caller's sizes first: a call that does not fit is refused before any write */
    if (n < 1 || nc < 1 || nc > n || C->m > n || C->mode < 0 || C->mode > 3
        || (C->mode == 2 && C->kmax < 1)
        || C->work_len < fn_work_size(n, nc, C->mode == 2 ? C->kmax : 0))
        return C->status = FN_BAD_WORK;
    int ok = isfinite(C->T0) && isfinite(C->Tin) && C->m >= 1;
    double *heat = C->work, *w = C->work + (n + 1);
    C->iters = 0;
    C->J = NAN;
    C->res = INFINITY;
    for (int j = 0; j < n && ok; j++) {
        double i = C->cur[j < C->m ? j : C->m - 1];
        heat[j] = P->hc * i * i;
        if (!isfinite(heat[j])) ok = 0;
    }
    if (!ok) return C->status = FN_FAILED;
    int st;
    if (C->mode == 2) {
        for (int j = 0; j < n; j++) C->uplan[j] = clip(C->u[j < nc ? j : nc - 1], P->lb, P->ub);
        C->J0 = simulate(P, C->T0, C->Tin, heat, C->uplan, w, C->T);
        st = fn_cgmres(P, C->T0, C->Tin, heat, C->u, C->T, C->kmax, C->w_d, C->zeta_dt, w, &C->iters, &C->res);
        if (st == FN_FAILED) return C->status = st;
        /* the applied plan is the box-clipped one: report its own prediction and cost */
        for (int j = 0; j < n; j++) C->uplan[j] = clip(C->u[j < nc ? j : nc - 1], P->lb, P->ub);
        C->J = simulate(P, C->T0, C->Tin, heat, C->uplan, w, C->T);
        if (!isfinite(C->J)) return C->status = FN_FAILED;
    } else {
        int mode = C->mode;
        st = fn_newton(P, C->T0, C->Tin, heat, C->u, C->T, &C->J, mode == 3 ? 0 : C->max_iter, mode == 1, w,
                       &C->iters);
        if (mode == 3 && st != FN_FAILED) st = FN_OK;
        for (int j = 0; j < n; j++) C->uplan[j] = C->u[j < nc ? j : nc - 1];
    }
    return C->status = st;
}
