/* The exact (diffuse) Gaussian log-likelihood of a record by the Kalman filter: the loop over
 * samples of peterfmu.kalman.loglike. Its Python twin, the reference, is
 * peterfmu.kalman.loglike_reference (the augmented filter throughout, in numpy).
 *
 * x_{k+1} = A x_k + w_k (cov Q), y_k = C x_k + D beta + v_k (cov diag R), x_0 = X0 beta + xi,
 * xi ~ N(0, P0), beta diffuse (de Jong 1991). The first d1 columns of beta are the state's start
 * (X0's columns, D's zero), the other d - d1 constants in the readout (offsets: D's columns).
 * Phases:
 *   1. augmented: the filter carries a (n) and Am (n x d), the state's mean and its response to
 *      beta, and sums S = sum E' F^-1 E, s = sum E' F^-1 v (E = C Am + D);
 *   2. the start folded in, once its block of S is well conditioned: its posterior given the
 *      offsets (a Schur complement) goes into the state, the offsets stay augmented;
 *   3. steady state: constant gain from the Riccati solution Pinf, no covariance update. Exact
 *      from any sample k: P_k = Pinf + Ex with Ex >= 0, and since Pinf is the Riccati map's fixed
 *      point, the filter from P_k is the steady one with its predicted state offset by a Gaussian
 *      x ~ N(0, Ex): x = Ev w (Ex = Ev Ev'), w ~ N(0, I) carried as n more augmented columns of
 *      beta with a unit-precision prior (slots [d1, d1 + n) inside) and integrated out, like a
 *      fold with that prior, where the stretch ends. A barely driven mode, whose P decays as 1/k
 *      and never comes close to Pinf, so costs no covariance recursion. The switch waits only
 *      until the excess is worth little in log L (EXCESS_WORTH) and the next RUN_MIN samples are
 *      complete. The augmented columns' sums over a stretch come in closed form at its end
 *      (flush_offsets, from the stretch's standardized innovations kept in lvbuf, N x p). A
 *      sample with a missing channel returns to phase 2. With the per-sample records (innov,
 *      terms) the switch is instead taken once the steady gain changes log L by less than tol,
 *      without the excess (their innovations are then the filter's own).
 * At the end the offsets are folded in the same way. All matrices row-major. A NaN in y is a
 * missing sample of that channel: no update from it.
 *
 * centred (p, may be NULL): channels taken about their mean, returned in centre (p; 0 elsewhere);
 * with centre_given, about centre as given (a record's pf_means where centred, computed once).
 * Returns 0, or k + 1 when the innovation covariance of sample k is not positive definite, or
 * N + 1 when the record does not determine beta, or -1 on bad sizes or no memory, or -2 when the
 * steady closed loop has a unit pole (I - Phi singular) or lvbuf is missing, or -3 when the excess
 * cannot be integrated out (its block of S plus the prior's I not positive definite: round-off only).
 * out: [log det (sum log det F_k + log det S), quadratic (sum v' F^-1 v - s' S^-1 s), finite
 * samples, sample of the fold (-1: none), sample of the steady state (-1: none), samples after which the
 * steady filter forgets a stretch's start (-1: not reached or not needed)]; beta_out: the
 * offsets' posterior mean (d - d1); innov (N x p, may be NULL): each channel's innovation over its
 * own standard deviation, v_kc / sqrt(F_k,cc) (NaN where missing, and before the start is folded
 * in); terms (N, may be NULL): each sample's -1/2 (log det F_k + v_k' F_k^-1 v_k) (NaN likewise).
 *
 * The gradient's runs (peterfmu.kalman.gradient; innov and terms NULL, Pinf and lvbuf given):
 * mode 1 records the schedule into sched ([sample of the fold, J, stretches, then each stretch's
 * first and end sample]), each steady stretch's statistics into stats (a row of 1 + 2p + 4n: its
 * sum of lv'lv, sum of lv (p), z (n, see flush_offsets), the state at its end and at its start (n
 * each), and for a last stretch that ends the record the quadratic sum's derivatives by its sum of
 * lv and z (p + n, see last_weights; out[6] = 1 then)), and each steady sample's predicted state
 * into astore (N x n) and its lv into lvbuf. Mode 2 (frozen) follows sched and replaces each
 * stretch by its statistics from stats (writing the state at its start); -4 where it cannot. maxst:
 * the rows of stats. Mode 0: neither (sched, stats, astore may be NULL). out has 8 entries.
 */
#include <limits.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "pf_jacobi.h"

/* lower Cholesky factor of the m x m matrix a (in place, lower triangle); 0 if not positive definite */
static int chol(double *a, int m)
{
    for (int j = 0; j < m; j++) {
        double s = a[j * m + j];
        for (int k = 0; k < j; k++) s -= a[j * m + k] * a[j * m + k];
        if (!(s > 0.0)) return 0;
        double l = sqrt(s);
        a[j * m + j] = l;
        for (int i = j + 1; i < m; i++) {
            double t = a[i * m + j];
            for (int k = 0; k < j; k++) t -= a[i * m + k] * a[j * m + k];
            a[i * m + j] = t / l;
        }
    }
    return 1;
}

/* s += x with Kahan's compensation c: a day's 2e6 terms of one sign would otherwise lose ~1e-3 */
static inline void kadd(double *s, double *c, double x)
{
    double y = x - *c, t = *s + y;
    *c = (t - *s) - y;
    *s = t;
}

/* solve L x = b in place (b of length m, stride 1) */
static void fsub(const double *L, int m, double *b)
{
    for (int i = 0; i < m; i++) {
        double t = b[i];
        for (int k = 0; k < i; k++) t -= L[i * m + k] * b[k];
        b[i] = t / L[i * m + i];
    }
}

/* solve L' x = b in place */
static void bsub(const double *L, int m, double *b)
{
    for (int i = m - 1; i >= 0; i--) {
        double t = b[i];
        for (int k = i + 1; k < m; k++) t -= L[k * m + i] * b[k];
        b[i] = t / L[i * m + i];
    }
}

/* c (r x q) = a (r x m) b (m x q) */
static void mm(const double *a, const double *b, double *c, int r, int m, int q)
{
    for (int i = 0; i < r; i++) {
        double *ci = c + (size_t)i * q;
        for (int j = 0; j < q; j++) ci[j] = 0.0;
        for (int k = 0; k < m; k++) {
            double aik = a[(size_t)i * m + k];
            if (aik == 0.0) continue;
            const double *bk = b + (size_t)k * q;
            for (int j = 0; j < q; j++) ci[j] += aik * bk[j];
        }
    }
}


/* fold the diffuse columns [lo, mid) in, given the columns [mid, hi) (their posterior for fixed
 * others, a Schur complement of S): returns 0 if that block of S is not well conditioned (smallest
 * pivot of its equilibrated Cholesky factor below minpiv), else 1 with a, Am's columns [mid, hi),
 * P, S, s and the sums updated. work: (hi + n + 2) * hi doubles. With beta, the block's posterior
 * mean when it is the last (mid == hi). */
static int fold(int n, int d, int lo, int mid, int hi, double *S, double *s, double *a, double *Am,
                double *P, double *logdet, double *quad, double minpiv, double *work, double *beta)
{
    int b = mid - lo, r = hi - mid;
    double *Ls = work, *sc = Ls + b * b, *u = sc + b, *W = u + b, *Z = W + (size_t)b * (r > 0 ? r : 1);
    for (int i = 0; i < b; i++) {
        double t = S[(lo + i) * d + lo + i];
        if (!(t > 0.0)) return 0;
        sc[i] = sqrt(t);
    }
    for (int i = 0; i < b; i++)
        for (int j = 0; j < b; j++) Ls[i * b + j] = S[(lo + i) * d + lo + j] / (sc[i] * sc[j]);
    if (!chol(Ls, b)) return 0;
    for (int i = 0; i < b; i++)
        if (Ls[i * b + i] < minpiv) return 0;
    double uu = 0.0, ld = 0.0;
    for (int i = 0; i < b; i++) u[i] = s[lo + i] / sc[i];
    fsub(Ls, b, u);
    for (int i = 0; i < b; i++) {
        uu += u[i] * u[i];
        ld += 2.0 * log(Ls[i * b + i]) + 2.0 * log(sc[i]);
    }
    *quad -= uu;
    *logdet += ld;
    /* W = Ls^-1 D^-1 S[block, rest] (b x r), column by column */
    for (int c = 0; c < r; c++) {
        double col[256];
        for (int i = 0; i < b; i++) col[i] = S[(lo + i) * d + mid + c] / sc[i];
        fsub(Ls, b, col);
        for (int i = 0; i < b; i++) W[i * r + c] = col[i];
    }
    /* the rest: S_rr -= W'W, s_r -= W'u */
    for (int i = 0; i < r; i++) {
        double t = 0.0;
        for (int k = 0; k < b; k++) t += W[k * r + i] * u[k];
        s[mid + i] -= t;
        for (int j = 0; j < r; j++) {
            double v = 0.0;
            for (int k = 0; k < b; k++) v += W[k * r + i] * W[k * r + j];
            S[(mid + i) * d + mid + j] -= v;
        }
    }
    /* Z = Am[:, block] D^-1 Ls^-T (n x b): a += Z u, Am[:, rest] -= Z W, P += Z Z' */
    for (int i = 0; i < n; i++) {
        double *z = Z + (size_t)i * b;
        for (int j = 0; j < b; j++) z[j] = Am[(size_t)i * d + lo + j] / sc[j];
        fsub(Ls, b, z);
        double t = 0.0;
        for (int j = 0; j < b; j++) t += z[j] * u[j];
        a[i] += t;
        for (int c = 0; c < r; c++) {
            double v = 0.0;
            for (int j = 0; j < b; j++) v += z[j] * W[j * r + c];
            Am[(size_t)i * d + mid + c] -= v;
        }
    }
    for (int i = 0; i < n; i++)
        for (int j = 0; j <= i; j++) {
            double t = 0.0;
            for (int k = 0; k < b; k++) t += Z[(size_t)i * b + k] * Z[(size_t)j * b + k];
            P[i * n + j] += t;
            if (j != i) P[j * n + i] += t;
        }
    if (beta && r == 0) {
        bsub(Ls, b, u);
        for (int i = 0; i < b; i++) beta[i] = u[i] / sc[i];
    }
    return 1;
}

/* the excess w ~ N(0, I) in the slots [lo, wend) integrated out where a steady stretch ends: its
 * block of S gains the prior's unit precision, then the fold; 0 if that fails (round-off only) */
static int fold_excess(int n, int dd, int lo, int wend, double *S, double *s, double *a, double *Am, double *P,
                       double *logdet, double *quad, double *work)
{
    for (int i = lo; i < wend; i++) S[(size_t)i * dd + i] += 1.0;
    return fold(n, dd, lo, wend, dd, S, s, a, Am, P, logdet, quad, 0.0, work, NULL);
}

/* the steady gain: Linf = chol(C Pinf C' + R), AG = A Pinf C' Linf^-T; 0 if not positive definite */
static int steady_gain(int n, int p, const double *A, const double *C, const double *R, const double *Pinf,
                       double *G, double *Linf, double *AG, double *ld, double *sdinf)
{
    for (int i = 0; i < n; i++)
        for (int r = 0; r < p; r++) {
            double t = 0.0;
            for (int j = 0; j < n; j++) t += Pinf[(size_t)i * n + j] * C[(size_t)r * n + j];
            G[(size_t)i * p + r] = t;
        }
    for (int r = 0; r < p; r++)
        for (int c = 0; c <= r; c++) {
            double t = (r == c) ? R[r] : 0.0;
            for (int i = 0; i < n; i++) t += 0.5 * (C[(size_t)r * n + i] * G[(size_t)i * p + c]
                                                    + C[(size_t)c * n + i] * G[(size_t)i * p + r]);
            Linf[r * p + c] = Linf[c * p + r] = t;
        }
    for (int r = 0; r < p; r++) sdinf[r] = sqrt(Linf[r * p + r]);
    if (!chol(Linf, p)) return 0;
    *ld = 0.0;
    for (int r = 0; r < p; r++) *ld += 2.0 * log(Linf[r * p + r]);
    for (int i = 0; i < n; i++) fsub(Linf, p, G + (size_t)i * p);
    mm(A, G, AG, n, n, p);
    return 1;
}

/* out_i = init_i + s (sum_j M1_ij x1_j + sum_j M2_ij x2_j) for i < rows (M1: rows x n1, M2: rows x n2,
 * row-major; init NULL: 0; s = +1 or -1), each sum in the order of j as a plain loop row by row,
 * four rows at a time: their sums are independent chains in registers (row by row, or by columns
 * through memory, the recursion waits on each add in turn) */
static inline void rowdots(int rows, const double *M1, int n1, const double *x1, const double *M2, int n2,
                           const double *x2, const double *init, int s, double *out)
{
    int i = 0;
    for (; i + 4 <= rows; i += 4) {
        double t0 = init ? init[i] : 0.0, t1 = init ? init[i + 1] : 0.0;
        double t2 = init ? init[i + 2] : 0.0, t3 = init ? init[i + 3] : 0.0;
        const double *r0 = M1 + (size_t)i * n1, *r1 = r0 + n1, *r2 = r1 + n1, *r3 = r2 + n1;
        if (s > 0)
            for (int j = 0; j < n1; j++) { t0 += r0[j] * x1[j]; t1 += r1[j] * x1[j]; t2 += r2[j] * x1[j]; t3 += r3[j] * x1[j]; }
        else
            for (int j = 0; j < n1; j++) { t0 -= r0[j] * x1[j]; t1 -= r1[j] * x1[j]; t2 -= r2[j] * x1[j]; t3 -= r3[j] * x1[j]; }
        if (M2) {
            const double *g0 = M2 + (size_t)i * n2, *g1 = g0 + n2, *g2 = g1 + n2, *g3 = g2 + n2;
            for (int j = 0; j < n2; j++) { t0 += g0[j] * x2[j]; t1 += g1[j] * x2[j]; t2 += g2[j] * x2[j]; t3 += g3[j] * x2[j]; }
        }
        out[i] = t0; out[i + 1] = t1; out[i + 2] = t2; out[i + 3] = t3;
    }
    for (; i < rows; i++) {
        double t = init ? init[i] : 0.0;
        const double *r0 = M1 + (size_t)i * n1;
        if (s > 0)
            for (int j = 0; j < n1; j++) t += r0[j] * x1[j];
        else
            for (int j = 0; j < n1; j++) t -= r0[j] * x1[j];
        if (M2) {
            const double *g0 = M2 + (size_t)i * n2;
            for (int j = 0; j < n2; j++) t += g0[j] * x2[j];
        }
        out[i] = t;
    }
}

/* The steady recursion's products in vectors of four rows (GCC's vector extension: AVX2 where the
 * CPU has it, two SSE2 halves or plain scalars elsewhere). Each row's sum runs over j in the same
 * order as rowdots' and each lane does one multiply and one add (no fused multiply-add: -std=c99
 * contracts nothing), so the sums are rowdots' to the bit; only wider. The matrices are kept by
 * columns, each column padded to NV vectors of four (rows beyond the matrix zero). Used where
 * n <= 4 VMAX and p <= 8. */
typedef double v4d __attribute__((vector_size(32)));
#define VMAX 4
#if defined(__x86_64__) && defined(__linux__) && defined(__GNUC__) && !defined(__clang__)
#define WIDE __attribute__((target_clones("avx2", "default")))  /* (AVX2 only: no FMA, the same bits) */
#else
#define WIDE
#endif

/* acc[0..NV) (+ or - with s) = sum_j M[:, j] x_j, M by columns (ncol of them, NV vectors each) */
static inline void vdots(const int NV, int ncol, const v4d *M, const double *x, int s, v4d *acc)
{
    if (s > 0)
        for (int j = 0; j < ncol; j++) {
            const double xj = x[j];
            for (int v = 0; v < NV; v++) acc[v] += M[j * NV + v] * xj;
        }
    else
        for (int j = 0; j < ncol; j++) {
            const double xj = x[j];
            for (int v = 0; v < NV; v++) acc[v] -= M[j * NV + v] * xj;
        }
}

/* the rows x ncol row-major M into Mc by columns, NV vectors each (rows <= 4 NV) */
static void by_columns(int rows, int ncol, const double *M, int NV, v4d *Mc)
{
    memset(Mc, 0, sizeof(v4d) * (size_t)ncol * NV);
    for (int j = 0; j < ncol; j++)
        for (int i = 0; i < rows; i++) Mc[(size_t)j * NV + i / 4][i % 4] = M[(size_t)i * ncol + j];
}

/* The steady matrices by columns: C (p x n), Lis (p x p, lower: its zeros above the diagonal add
 * +-0 to a row's sum, which leaves it as it is), A (n x n), AG (n x p) */
typedef struct {
    int on, NVn, NVp;
    v4d C[4 * VMAX * 2], L[8 * 2], A[4 * VMAX * VMAX], G[8 * VMAX];
} steady_cols;

static void steady_columns(int n, int p, const double *C, const double *Lis, const double *A, const double *AG,
                           steady_cols *sc)
{
    sc->on = n <= 4 * VMAX && p <= 8;
    if (!sc->on) return;
    sc->NVn = (n + 3) / 4;
    sc->NVp = (p + 3) / 4;
    by_columns(p, n, C, sc->NVp, sc->C);
    by_columns(p, p, Lis, sc->NVp, sc->L);
    by_columns(n, n, A, sc->NVn, sc->A);
    by_columns(n, p, AG, sc->NVn, sc->G);
}

/* one steady sample's innovation v = w - C a, w = y - centre, and its whitening lv = Lis v (as
 * rowdots and the loop over Lis' rows), for a constant NVp (inlined per case: the accumulators
 * stay in registers; w is built in them, since a vector loaded from scalars just stored waits) */
static inline void vinnov(const int NVp, int n, int p, const steady_cols *sc, const double *yk, const double *centre,
                          const double *a, double *v, double *lv)
{
    v4d acc[2], buf[2];
    const double *b = (const double *)buf;
    for (int u = 0; u < NVp; u++) {
        double e[4];
        for (int l = 0; l < 4; l++) e[l] = 4 * u + l < p ? yk[4 * u + l] - centre[4 * u + l] : 0.0;
        acc[u] = (v4d){e[0], e[1], e[2], e[3]};
    }
    vdots(NVp, n, sc->C, a, -1, acc);
    for (int u = 0; u < NVp; u++) buf[u] = acc[u];
    for (int j = 0; j < p; j++) v[j] = b[j];
    for (int u = 0; u < NVp; u++) acc[u] = (v4d){0.0, 0.0, 0.0, 0.0};
    vdots(NVp, p, sc->L, b, 1, acc);
    for (int u = 0; u < NVp; u++) buf[u] = acc[u];
    for (int j = 0; j < p; j++) lv[j] = b[j];
}

/* the state's step a = A a + AG lv (as rowdots), for a constant NVn */
static inline void vadvance(const int NVn, int n, int p, const steady_cols *sc, const double *lv, double *a)
{
    v4d t[VMAX];
    for (int u = 0; u < NVn; u++) t[u] = (v4d){0.0, 0.0, 0.0, 0.0};
    vdots(NVn, n, sc->A, a, 1, t);
    vdots(NVn, p, sc->G, lv, 1, t);
    const double *tt = (const double *)t;
    for (int i = 0; i < n; i++) a[i] = tt[i];
}

static inline void steady_innov(int n, int p, const steady_cols *sc, const double *yk, const double *centre,
                                const double *a, double *v, double *lv)
{
    if (sc->NVp == 1) vinnov(1, n, p, sc, yk, centre, a, v, lv);
    else vinnov(2, n, p, sc, yk, centre, a, v, lv);
}

static inline void steady_advance(int n, int p, const steady_cols *sc, const double *lv, double *a)
{
    switch (sc->NVn) {
    case 1: vadvance(1, n, p, sc, lv, a); break;
    case 2: vadvance(2, n, p, sc, lv, a); break;
    case 3: vadvance(3, n, p, sc, lv, a); break;
    default: vadvance(4, n, p, sc, lv, a); break;
    }
}

/* r = H' lv_j + Phi' r from the sample m - 1 back to 0 (lv: m x p), as rowdots, for a constant NVn */
static inline void vback(const int NVn, int n, int p, const v4d *HTc, const v4d *PTc, const double *lvb, long m,
                         double *r)
{
    for (long j = m - 1; j >= 0; j--) {
        v4d t[VMAX];
        for (int u = 0; u < NVn; u++) t[u] = (v4d){0.0, 0.0, 0.0, 0.0};
        vdots(NVn, p, HTc, lvb + (size_t)j * p, 1, t);
        vdots(NVn, n, PTc, r, 1, t);
        const double *tt = (const double *)t;
        for (int i = 0; i < n; i++) r[i] = tt[i];
    }
}

/* the offsets' backward pass (flush_offsets) in vectors: HT = H' (n x p), PhiT = Phi' (n x n) */
WIDE static void back_sum(int n, int p, const double *HT, const double *PhiT, const double *lvb, long m, double *r)
{
    v4d HTc[8 * VMAX], PTc[4 * VMAX * VMAX];
    int NVn = (n + 3) / 4;
    by_columns(n, p, HT, NVn, HTc);
    by_columns(n, n, PhiT, NVn, PTc);
    switch (NVn) {
    case 1: vback(1, n, p, HTc, PTc, lvb, m, r); break;
    case 2: vback(2, n, p, HTc, PTc, lvb, m, r); break;
    case 3: vback(3, n, p, HTc, PTc, lvb, m, r); break;
    default: vback(4, n, p, HTc, PTc, lvb, m, r); break;
    }
}

/* Lis = Linf^-1 (lower triangular), the steady loop's whitening without divisions */
static void lower_inverse(int p, const double *Linf, double *Lis)
{
    double col[64];
    for (int j = 0; j < p; j++) {
        for (int r = 0; r < p; r++) col[r] = (r == j) ? 1.0 : 0.0;
        fsub(Linf, p, col);
        for (int r = 0; r < p; r++) Lis[r * p + j] = r >= j ? col[r] : 0.0;
    }
}

/* S[lo:, lo:] += E'E and s[lo:] += E'l for E (m x c, row stride c) */
static void accumulate(int d, int lo, int m, int c, const double *E, const double *l, double *S, double *s)
{
    for (int i = 0; i < c; i++) {
        double t = 0.0;
        for (int r = 0; r < m; r++) t += E[(size_t)r * c + i] * l[r];
        s[lo + i] += t;
        for (int j = 0; j <= i; j++) {
            double u = 0.0;
            for (int r = 0; r < m; r++) u += E[(size_t)r * c + i] * E[(size_t)r * c + j];
            S[(lo + i) * d + lo + j] += u;
            if (j != i) S[(lo + j) * d + lo + i] += u;
        }
    }
}

/* solve M X = B in place (M n x n destroyed, B n x c overwritten by X) by Gaussian elimination with
 * partial pivoting; 0 if M is singular */
static int gsolve(double *M, double *B, int n, int c)
{
    for (int k = 0; k < n; k++) {
        int piv = k;
        for (int i = k + 1; i < n; i++)
            if (fabs(M[i * n + k]) > fabs(M[piv * n + k])) piv = i;
        if (!(fabs(M[piv * n + k]) > 0.0)) return 0;
        if (piv != k) {
            for (int j = 0; j < n; j++) { double t = M[k * n + j]; M[k * n + j] = M[piv * n + j]; M[piv * n + j] = t; }
            for (int j = 0; j < c; j++) { double t = B[k * c + j]; B[k * c + j] = B[piv * c + j]; B[piv * c + j] = t; }
        }
        for (int i = k + 1; i < n; i++) {
            double f = M[i * n + k] / M[k * n + k];
            if (f == 0.0) continue;
            for (int j = k; j < n; j++) M[i * n + j] -= f * M[k * n + j];
            for (int j = 0; j < c; j++) B[i * c + j] -= f * B[k * c + j];
        }
    }
    for (int k = n - 1; k >= 0; k--)
        for (int j = 0; j < c; j++) {
            double t = B[k * c + j];
            for (int i = k + 1; i < n; i++) t -= M[k * n + i] * B[i * c + j];
            B[k * c + j] = t / M[k * n + k];
        }
    return 1;
}

/* The offsets over one stretch of steady-state samples [k0, k0 + ns), in closed form instead of
 * their response Am carried sample by sample: with the closed-loop matrix Phi = A - AG H (H =
 * Linf^-1 C) the response is Am_j = Am* + Phi^j Delta (Am* its fixed point, Delta its value at the
 * stretch's start less Am*), so lE_j = lE* + H Phi^j Delta and
 *   s   += lE*' sum lv_j + Delta' sum_j Phi'^j H' lv_j     (a backward pass over the stored lv),
 *   S   += ns lE*' lE* + lE*' H S1 Delta + (.)' + Delta' S2 Delta,
 *   Am  <- Am* + Phi^ns Delta,
 * S1 = sum_{j<ns} Phi^j, S2 = sum_{j<ns} Phi'^j H'H Phi^j by binary doubling (log2 ns products).
 * The columns are [lo, d) of Am (n x d), S (d x d), s (d); Am*, lE* hold the columns [base, d). work: 11 n^2 + 2 n c + n p + 2 n doubles. */
static void flush_offsets(int n, int p, int d, int base, int lo, long k0, long ns, long J, const double *lvbuf,
                          const double *sumlv, const double *H, const double *Phi, const double *Amstar,
                          const double *lEstar, double *Am, double *S, double *s, double *work,
                          const double *zin, double *zout)
{
    int c = d - lo, cb = d - base, o = lo - base;  /* Am*, lE*: the columns [base, d) */
    if (ns <= 0 || c <= 0) return;
    double *r = work, *r2 = r + n, *Pk = r2 + n, *A1 = Pk + n * n, *A2 = A1 + n * n, *Poff = A2 + n * n;
    double *R1 = Poff + n * n, *R2 = R1 + n * n, *T1 = R2 + n * n, *T2 = T1 + n * n, *Delta = T2 + n * n;
    double *X = Delta + n * c, *M = X + n * c, *HT = M + n * n, *PhiT = HT + n * p;  /* X: n x c, M: n x n */
    for (int i = 0; i < n; i++) {
        for (int q = 0; q < p; q++) HT[i * p + q] = H[q * n + i];
        for (int m = 0; m < n; m++) PhiT[i * n + m] = Phi[m * n + i];
    }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < c; j++) Delta[i * c + j] = Am[(size_t)i * d + lo + j] - Amstar[i * cb + o + j];
    /* z = sum_j Phi'^j H' lv_{k0+j}: r = H' lv_j + Phi' r from the last sample back; beyond J
     * samples |Phi^j| < 1e-20 (decay_length), so only the first J are stored and summed */
    memset(r, 0, sizeof(double) * n);
    if (zin) memcpy(r, zin, sizeof(double) * n);   /* (the frozen runs of the gradient: z given) */
    else if (n <= 4 * VMAX && p <= 8)
        back_sum(n, p, HT, PhiT, lvbuf + (size_t)k0 * p, ns < J ? ns : J, r);
    else for (long j = (ns < J ? ns : J) - 1; j >= 0; j--) {
        const double *lv = lvbuf + (size_t)(k0 + j) * p;
        rowdots(n, HT, p, lv, PhiT, n, r, NULL, 1, r2);  /* (HT: H', PhiT: Phi', rows contiguous) */
        for (int i = 0; i < n; i++) r[i] = r2[i];
    }
    if (zout) memcpy(zout, r, sizeof(double) * n);
    for (int i = 0; i < c; i++) {
        double t = 0.0;
        for (int q = 0; q < p; q++) t += lEstar[q * cb + o + i] * sumlv[q];
        for (int m = 0; m < n; m++) t += Delta[m * c + i] * r[m];
        s[lo + i] += t;
    }
    /* M = H'H; S1, S2 and Phi^ns by doubling over the bits of ns */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double t = 0.0;
            for (int q = 0; q < p; q++) t += H[q * n + i] * H[q * n + j];
            M[i * n + j] = t;
        }
    memcpy(Pk, Phi, sizeof(double) * n * n);
    for (int i = 0; i < n * n; i++) { A1[i] = 0.0; R1[i] = 0.0; R2[i] = 0.0; Poff[i] = 0.0; }
    for (int i = 0; i < n; i++) { A1[i * n + i] = 1.0; Poff[i * n + i] = 1.0; }
    memcpy(A2, M, sizeof(double) * n * n);
    for (long rem = ns; rem > 0; rem >>= 1) {
        if (rem & 1) {  /* the block [off, off + 2^k): R1 += Poff A1, R2 += Poff' A2 Poff, Poff = Poff Pk */
            mm(Poff, A1, T1, n, n, n);
            for (int i = 0; i < n * n; i++) R1[i] += T1[i];
            mm(A2, Poff, T1, n, n, n);
            for (int i = 0; i < n; i++)
                for (int j = 0; j < n; j++) {
                    double t = 0.0;
                    for (int m = 0; m < n; m++) t += Poff[m * n + i] * T1[m * n + j];
                    R2[i * n + j] += t;
                }
            mm(Poff, Pk, T1, n, n, n);
            memcpy(Poff, T1, sizeof(double) * n * n);
        }
        if (rem > 1) {  /* A1 += Pk A1, A2 += Pk' A2 Pk, Pk = Pk^2 */
            mm(Pk, A1, T1, n, n, n);
            for (int i = 0; i < n * n; i++) A1[i] += T1[i];
            mm(A2, Pk, T1, n, n, n);
            for (int i = 0; i < n; i++)
                for (int j = 0; j < n; j++) {
                    double t = 0.0;
                    for (int m = 0; m < n; m++) t += Pk[m * n + i] * T1[m * n + j];
                    T2[i * n + j] = t;
                }
            for (int i = 0; i < n * n; i++) A2[i] += T2[i];
            mm(Pk, Pk, T1, n, n, n);
            memcpy(Pk, T1, sizeof(double) * n * n);
        }
    }
    /* S += ns lE*'lE* + lE*' H R1 Delta + (.)' + Delta' R2 Delta */
    mm(R1, Delta, X, n, n, c);                       /* R1 Delta (n x c) */
    for (int i = 0; i < c; i++)
        for (int j = 0; j < c; j++) {
            double t = 0.0, u = 0.0, w = 0.0, v = 0.0;
            for (int q = 0; q < p; q++) t += lEstar[q * cb + o + i] * lEstar[q * cb + o + j];
            for (int q = 0; q < p; q++) {        /* (H X)_qj and (H X)_qi */
                double hx_j = 0.0, hx_i = 0.0;
                for (int m = 0; m < n; m++) { hx_j += H[q * n + m] * X[m * c + j]; hx_i += H[q * n + m] * X[m * c + i]; }
                u += lEstar[q * cb + o + i] * hx_j;
                w += lEstar[q * cb + o + j] * hx_i;
            }
            for (int m = 0; m < n; m++) {
                double t2 = 0.0;
                for (int l = 0; l < n; l++) t2 += R2[m * n + l] * Delta[l * c + j];
                v += Delta[m * c + i] * t2;
            }
            S[(lo + i) * d + lo + j] += (double)ns * t + u + w + v;
        }
    /* Am <- Am* + Phi^ns Delta */
    mm(Poff, Delta, X, n, n, c);
    for (int i = 0; i < n; i++)
        for (int j = 0; j < c; j++) Am[(size_t)i * d + lo + j] = Amstar[i * cb + o + j] + X[i * c + j];
}

/* samples J (a power of 2) after which |Phi^J| (largest entry) is below 1e-20: the closed loop has
 * forgotten a stretch's start; LONG_MAX if not within 2^40. work: 2 n^2 doubles */
static long decay_length(int n, const double *Phi, double *work)
{
    double *P = work, *T = work + (size_t)n * n;
    memcpy(P, Phi, sizeof(double) * n * n);
    for (long J = 1; J < (1L << 40); J *= 2) {
        double big = 0.0;
        for (int i = 0; i < n * n; i++) big = fmax(big, fabs(P[i]));
        if (!(big < 1e-20)) {
            if (!isfinite(big)) return LONG_MAX;
        } else {
            return J;
        }
        mm(P, P, T, n, n, n);
        memcpy(P, T, sizeof(double) * n * n);
    }
    return LONG_MAX;
}

/* the steady-state constants of the offsets: H = Linf^-1 C, Phi = A - AG H, Am* = (I - Phi)^-1 (-AG J),
 * lE* = H Am* + J, J = Linf^-1 D[:, lo:]; 0 if I - Phi is singular. work: n^2 + p doubles */
static int offset_constants(int n, int p, int d, int lo, const double *A, const double *C, const double *D,
                            const double *Linf, const double *AG, double *H, double *Phi, double *Amstar,
                            double *lEstar, double *work)
{
    int c = d - lo;
    double col[64];
    for (int i = 0; i < n; i++) {
        for (int q = 0; q < p; q++) col[q] = C[q * n + i];
        fsub(Linf, p, col);
        for (int q = 0; q < p; q++) H[q * n + i] = col[q];
    }
    for (int j = 0; j < c; j++) {
        for (int q = 0; q < p; q++) col[q] = D[q * d + lo + j];
        fsub(Linf, p, col);
        for (int q = 0; q < p; q++) lEstar[q * c + j] = col[q];   /* J for now */
    }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double t = A[i * n + j];
            for (int q = 0; q < p; q++) t -= AG[i * p + q] * H[q * n + j];
            Phi[i * n + j] = t;
        }
    double *M = work;
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) M[i * n + j] = (i == j ? 1.0 : 0.0) - Phi[i * n + j];
    for (int i = 0; i < n; i++)
        for (int j = 0; j < c; j++) {
            double t = 0.0;
            for (int q = 0; q < p; q++) t -= AG[i * p + q] * lEstar[q * c + j];
            Amstar[i * c + j] = t;
        }
    if (!gsolve(M, Amstar, n, c)) return 0;
    for (int q = 0; q < p; q++)
        for (int j = 0; j < c; j++) {
            double t = lEstar[q * c + j];
            for (int m = 0; m < n; m++) t += H[q * n + m] * Amstar[m * c + j];
            lEstar[q * c + j] = t;
        }
    return 1;
}

/* The excess over Pinf is taken into the steady phase once what it is worth in log L (the gap
 * below) is below EXCESS_WORTH: exact at any sample, but a larger excess is a regression whose sums
 * cancel a larger part of the innovations' (round-off ~ 1e-16 sqrt(N) times the part cancelled).
 * With a barely driven mode, whose excess decays as 1/k, that is after about N / EXCESS_WORTH
 * samples. RUN_MIN: complete samples ahead for a stretch (its closed-form sums cost ~ log2 of it). */
#define EXCESS_WORTH 1e3
#define RUN_MIN 64

/* whether the samples [k, k + need) (those of them before N) miss no channel */
static int complete_ahead(const double *y, int N, int p, long k, long need)
{
    for (long j = k; j < k + need && j < N; j++)
        for (int c = 0; c < p; c++)
            if (!isfinite(y[(size_t)j * p + c])) return 0;
    return 1;
}

/* The quadratic sum's derivatives by the last stretch's statistics when it ends the record: after
 * its flush only the folds of its augmented columns [lo, dd) are left (the excess [lo, wend) with
 * its unit prior), together quad -= s' M^-1 s (M = S + the prior over those columns), so
 * d quad / d s = -2 M^-1 s, and s = ... + lE*' sumlv + Delta' z gives w = (-2 lE* M^-1 s, -2 Delta
 * M^-1 s) into wout (p + n). 0 if M is not positive definite (round-off only). work: c (c + 2). */
static int last_weights(int n, int p, int dd, int base, int lo, int wend, const double *S, const double *s,
                        const double *Delta, const double *lEstar, double *wout, double *work)
{
    int c = dd - lo, cb = dd - base, o = lo - base;
    double *M = work, *g = M + (size_t)c * c;
    for (int i = 0; i < c; i++) {
        for (int j = 0; j < c; j++) M[i * c + j] = S[(size_t)(lo + i) * dd + lo + j] + (i == j && lo + i < wend ? 1.0 : 0.0);
        g[i] = s[lo + i];
    }
    if (!gsolve(M, g, c, 1)) return 0;
    for (int q = 0; q < p; q++) {
        double t = 0.0;
        for (int i = 0; i < c; i++) t += lEstar[q * cb + o + i] * g[i];
        wout[q] = -2.0 * t;
    }
    for (int m = 0; m < n; m++) {
        double t = 0.0;
        for (int i = 0; i < c; i++) t += Delta[m * c + i] * g[i];
        wout[p + m] = -2.0 * t;
    }
    return 1;
}

/* a steady stretch [k0, k) ends: in a record (mode 1) its end and sums are kept, the a at its end
 * too; in both modes the next stretch's turn. 1 if there is no room for it. */
static int end_stretch(int mode, int p, int n, long k, long *ist, long maxst, long *sched,
                       double *stats, long SW, double *qs, double *cqs, const double *sumlv, const double *a)
{
    if (!mode) return 0;
    if (*ist >= maxst) return 1;
    if (mode == 1) {
        double *st = stats + *ist * SW;
        sched[4 + 2 * *ist] = k;
        st[0] = *qs;
        memcpy(st + 1, sumlv, sizeof(double) * p);
        memset(st + 1 + p, 0, sizeof(double) * n);   /* z: set by the flush where there are columns */
        memcpy(st + 1 + p + n, a, sizeof(double) * n);
        *qs = 0.0;
        *cqs = 0.0;
    }
    (*ist)++;
    return 0;
}

/* the mean over its finite samples (0 where it has none) of each channel j with centred[j]
 * (centred NULL: every channel), 0 for the others; p <= 64 */
static void channel_means(long N, int p, const double *y, const int *centred, double *mean)
{
    double t[64];
    long cnt[64];
    for (int j = 0; j < p; j++) { t[j] = 0.0; cnt[j] = 0; }
    for (long k = 0; k < N; k++)  /* (sample by sample: each channel's sum over k in order) */
        for (int j = 0; j < p; j++)
            if ((!centred || centred[j]) && isfinite(y[(size_t)k * p + j])) { t[j] += y[(size_t)k * p + j]; cnt[j]++; }
    for (int j = 0; j < p; j++) mean[j] = cnt[j] ? t[j] / (double)cnt[j] : 0.0;
}

/* each channel's mean over its finite samples: the centre pf_kalman takes a centred channel
 * about, summed once per record (centre_given) */
int pf_means(int N, int p, const double *y, double *mean)
{
    if (p > 64) return -1;
    channel_means(N, p, y, NULL, mean);
    return 0;
}

WIDE int pf_kalman(int N, int p, int n, int d, int d1, const double *y, const double *A, const double *Q,
              const double *C, const double *R, const double *X0, const double *D, const double *P0,
              const double *Pinf, double tol, double minpiv, double *out, double *beta_out, double *innov,
              double *terms, double *lvbuf, const int *centred, double *centre, int mode, long *sched,
              long maxst, double *stats, double *astore, int centre_given)
{
    if (p > 64 || d + n > 256 || d1 > d || n <= 0) return -1;
    if (mode && (!sched || !stats || !lvbuf || !Pinf || innov || terms || (mode == 1 && !astore))) return -1;
    /* beta inside: [start (d1) | n slots for the excess w | offsets]: the columns [d1, d1 + n) carry
     * the state's excess over the steady covariance while a steady stretch runs (see the header) */
    int dd = d + n, base = d1, wend = d1 + n;
    int excess = Pinf && !innov && !terms;   /* the per-sample records want the filter's own innovations */
    size_t sz = (size_t)n * (4 + 2 * dd + 3 * n + 3 * p) + (size_t)p * (n + 2 * dd + 2 * p + 4)
                + (size_t)dd * (2 * dd + 4) + (size_t)(dd + n + 2) * dd + 64 + 4 * (size_t)dd
                + (size_t)p * n + (size_t)n * n + (size_t)n * dd + (size_t)p * dd
                + 12 * (size_t)n * n + 2 * (size_t)n * dd + (size_t)n * p + 2 * (size_t)n + (size_t)p
                + 2 * (size_t)n * dd + (size_t)p * dd + 3 * (size_t)n * n + 2 * (size_t)n
                + (size_t)p * p;
    double *mem = calloc(sz, sizeof(double));
    if (!mem) return -1;
    double *a = mem, *a2 = a + n, *Am = a2 + n, *Am2 = Am + (size_t)n * dd, *P = Am2 + (size_t)n * dd;
    double *T = P + (size_t)n * n, *G = T + (size_t)n * n, *AG = G + (size_t)n * p;
    double *Ck = AG + (size_t)n * p, *lE = Ck + (size_t)p * n, *lEf = lE + (size_t)p * dd, *F = lEf + (size_t)p * dd;
    double *Linf = F + (size_t)p * p, *lv = Linf + (size_t)p * p, *Rk = lv + p, *sumlv = Rk + p, *sdinf = sumlv + p;
    double *S = sdinf + p, *s = S + (size_t)dd * dd, *Ssum = s + dd, *work = Ssum + (size_t)dd * dd + 4 * dd;
    double *Hc = work + (size_t)(dd + n + 2) * dd + 64, *Phi = Hc + (size_t)p * n, *Amstar = Phi + (size_t)n * n;
    double *lEstar = Amstar + (size_t)n * dd, *work2 = lEstar + (size_t)p * dd;
    double *X0i = work2 + 12 * (size_t)n * n + 2 * (size_t)n * dd + (size_t)n * p + 2 * (size_t)n + (size_t)p;
    double *Di = X0i + (size_t)n * dd, *Ex = Di + (size_t)p * dd, *Ev = Ex + (size_t)n * n, *ew = Ev + (size_t)n * n;
    double *sdx = ew + n;
    double *Lis = sdx + n;  /* Linf^-1: no division in the steady recursion's path */
    int obs[64];
    steady_cols sc;
    sc.on = 0;

    for (int i = 0; i < n; i++)
        for (int j = 0; j < d; j++) X0i[(size_t)i * dd + (j < d1 ? j : j + n)] = X0[(size_t)i * d + j];
    for (int r = 0; r < p; r++)
        for (int j = 0; j < d; j++) Di[(size_t)r * dd + (j < d1 ? j : j + n)] = D[(size_t)r * d + j];
    X0 = X0i;
    D = Di;
    /* the channels whose constant is one of beta's (an offset, a drift's start) are taken about
     * their mean: log L is unchanged (it is invariant to y + X b), and the innovations with beta at
     * zero stay near the noise instead of carrying the offset, whose regression would cancel digits
     * of their sum (an offset of 100 noise sigmas: 1e-5 of log L lost) */
    if (mode != 2 && !centre_given) {  /* (a frozen run: the recorded run's centre, given) */
        if (centred) channel_means(N, p, y, centred, centre);
        else memset(centre, 0, sizeof(double) * p);
    }
    memcpy(Am, X0, sizeof(double) * n * dd);
    memcpy(P, P0, sizeof(double) * n * n);
    double logdet = 0.0, quad = 0.0, ldinf = 0.0, clog = 0.0, cquad = 0.0;
    long n_inf = 0, n_obs = 0, k_fold = -1, k_steady = -1, k0 = 0, nseg = 0, Jdecay = LONG_MAX;
    int lo = d1 > 0 ? 0 : wend;  /* first column of beta still augmented (the slots [lo, wend): the excess in use) */
    int steady = 0, have_inf = 0, have_off = 0, have_finf = 0, status = 0;
    double finf[64];
    /* the gradient's records (mode 1) and frozen runs (mode 2): stretch ist of the steady phase runs
     * over [sched[3 + 2 ist], sched[4 + 2 ist]); its stats: q (its sum of lv'lv), sumlv (p), z (n),
     * a at its end (n), a at its start (n) */
    const long SW = 1 + 2 * p + 4 * (long)n;
    int have_last = 0;
    double *dlast = mode == 1 ? malloc(sizeof(double) * (size_t)n * 64) : NULL;
    if (mode == 1 && !dlast) { free(mem); return -1; }
    long ist = 0, nsched = mode == 2 ? sched[2] : 0;
    double qs = 0.0, cqs = 0.0;
    if (mode == 2) Jdecay = sched[1] < 0 ? LONG_MAX : sched[1];

    for (int k = 0; k < N && !status; k++) {
        const double *yk = y + (size_t)k * p;
        int m = 0;
        for (int j = 0; j < p; j++)
            if (isfinite(yk[j])) obs[m++] = j;
        int c = dd - lo;   /* augmented columns */
        if (steady && m == p && mode == 2 && nseg == 0) {
            /* a frozen run: the stretch's sums as recorded, its end state as recorded */
            double *st = stats + ist * SW;
            long ns = sched[4 + 2 * ist] - k;
            memcpy(st + 1 + p + 2 * n, a, sizeof(double) * n);
            kadd(&quad, &cquad, st[0]);
            n_inf += ns;
            n_obs += p * ns;
            if (c > 0) memcpy(sumlv, st + 1, sizeof(double) * p);
            memcpy(a, st + 1 + p + n, sizeof(double) * n);
            nseg = ns;
            k += (int)ns - 1;
            continue;
        }
        if (steady && m == p) {
            /* phase 3: v = y - C a, lv = Linf^-1 v, a = A a + AG lv */
            double v[64], w[64];
            double q = 0.0;
            if (sc.on) {
                steady_innov(n, p, &sc, yk, centre, a, v, lv);
                for (int j = 0; j < p; j++) q += lv[j] * lv[j];
            } else {
                for (int j = 0; j < p; j++) w[j] = yk[j] - centre[j];
                rowdots(p, C, n, a, NULL, 0, NULL, w, -1, v);
                for (int j = 0; j < p; j++) {
                    double t = 0.0;
                    const double *lj = Lis + (size_t)j * p;
                    for (int i = 0; i <= j; i++) t += lj[i] * v[i];
                    lv[j] = t;
                    q += t * t;
                }
            }
            if (innov)
                for (int j = 0; j < p; j++) innov[(size_t)k * p + j] = v[j] / sdinf[j];
            kadd(&quad, &cquad, q);
            if (mode == 1) {
                kadd(&qs, &cqs, q);
                if (nseg == 0) memcpy(stats + ist * SW + 1 + p + 2 * n, a, sizeof(double) * n);
                memcpy(astore + (size_t)k * n, a, sizeof(double) * n);
                memcpy(lvbuf + (size_t)k * p, lv, sizeof(double) * p);
            }
            n_inf++;             /* (log det Finf added once, n_inf times, at the end) */
            n_obs += p;
            if (terms) terms[k] = -0.5 * (ldinf + q);
            if (c > 0) {  /* the augmented columns' sums at the stretch's end (flush_offsets) */
                for (int j = 0; j < p; j++) sumlv[j] += lv[j];
                if (nseg < Jdecay) {
                    double *lk = lvbuf + (size_t)k * p;
                    for (int j = 0; j < p; j++) lk[j] = lv[j];
                }
                nseg++;
            }
            if (sc.on) {
                steady_advance(n, p, &sc, lv, a);
            } else {
                rowdots(n, A, n, a, AG, p, lv, NULL, 1, a2);
                for (int i = 0; i < n; i++) a[i] = a2[i];  /* (a loop: memcpy of n doubles is a call) */
            }
            continue;
        }
        if (steady) {  /* a missing channel: the stretch's sums, the excess folded in, the covariance recursion */
            if (end_stretch(mode, p, n, k, &ist, maxst, sched, stats, SW, &qs, &cqs, sumlv, a)) { status = -4; break; }
            flush_offsets(n, p, dd, base, lo, k0, nseg, Jdecay, lvbuf, sumlv, Hc, Phi, Amstar, lEstar, Am, S, s,
                          work2, mode == 2 ? stats + (ist - 1) * SW + 1 + p : NULL,
                          mode == 1 ? stats + (ist - 1) * SW + 1 + p : NULL);
            memset(sumlv, 0, sizeof(double) * p);
            nseg = 0;
            steady = 0;
            memcpy(P, Pinf, sizeof(double) * n * n);
            if (lo < wend) {
                if (!fold_excess(n, dd, lo, wend, S, s, a, Am, P, &logdet, &quad, work)) { status = -3; break; }
                lo = wend;
                c = dd - lo;
            }
        }
        if (innov)
            for (int j = 0; j < p; j++) innov[(size_t)k * p + j] = NAN;
        if (terms) terms[k] = NAN;  /* (a sample without channels has none) */
        if (m > 0) {
            for (int r = 0; r < m; r++) {
                memcpy(Ck + (size_t)r * n, C + (size_t)obs[r] * n, sizeof(double) * n);
                Rk[r] = R[obs[r]];
            }
            /* G = P Ck' (n x m), F = Ck G + R */
            for (int i = 0; i < n; i++)
                for (int r = 0; r < m; r++) {
                    double t = 0.0;
                    const double *pi = P + (size_t)i * n, *cr = Ck + (size_t)r * n;
                    for (int j = 0; j < n; j++) t += pi[j] * cr[j];
                    G[(size_t)i * m + r] = t;
                }
            for (int r = 0; r < m; r++)
                for (int q = 0; q <= r; q++) {
                    double t = (r == q) ? Rk[r] : 0.0;
                    for (int i = 0; i < n; i++) t += 0.5 * (Ck[(size_t)r * n + i] * G[(size_t)i * m + q]
                                                            + Ck[(size_t)q * n + i] * G[(size_t)i * m + r]);
                    F[r * m + q] = F[q * m + r] = t;
                }
            for (int r = 0; r < m; r++) {
                double t = yk[obs[r]] - centre[obs[r]];
                const double *cr = Ck + (size_t)r * n;
                for (int i = 0; i < n; i++) t -= cr[i] * a[i];
                lv[r] = t;
                /* before the start is folded in there is no proper innovation (its variance is
                 * infinite along the diffuse directions): NaN */
                if (innov && !(lo == 0 && d1 > 0)) innov[(size_t)k * p + obs[r]] = t / sqrt(F[r * m + r]);
            }
            if (!chol(F, m)) { status = k + 1; break; }
            double ld = 0.0, q = 0.0;
            for (int r = 0; r < m; r++) ld += 2.0 * log(F[r * m + r]);
            fsub(F, m, lv);
            for (int r = 0; r < m; r++) q += lv[r] * lv[r];
            kadd(&logdet, &clog, ld);
            kadd(&quad, &cquad, q);
            n_obs += m;
            if (terms) terms[k] = (lo == 0 && d1 > 0) ? NAN : -0.5 * (ld + q);
            /* G <- G L^-T (rows solved against L): Kf v = G lv, P_f = P - G G' */
            for (int i = 0; i < n; i++) fsub(F, m, G + (size_t)i * m);
            for (int i = 0; i < n; i++) {
                double t = 0.0;
                for (int r = 0; r < m; r++) t += G[(size_t)i * m + r] * lv[r];
                a[i] += t;
            }
            if (c > 0) {
                /* lE = L^-1 (Ck Am + D) over the augmented columns; S, s summed; Am -= G lE */
                for (int r = 0; r < m; r++)
                    for (int j = 0; j < c; j++) {
                        double t = D[(size_t)obs[r] * dd + lo + j];
                        for (int i = 0; i < n; i++) t += Ck[(size_t)r * n + i] * Am[(size_t)i * dd + lo + j];
                        lE[(size_t)r * c + j] = t;
                    }
                for (int j = 0; j < c; j++) {
                    double col[64];
                    for (int r = 0; r < m; r++) col[r] = lE[(size_t)r * c + j];
                    fsub(F, m, col);
                    for (int r = 0; r < m; r++) lE[(size_t)r * c + j] = col[r];
                }
                accumulate(dd, lo, m, c, lE, lv, S, s);
                for (int i = 0; i < n; i++)
                    for (int j = 0; j < c; j++) {
                        double t = 0.0;
                        for (int r = 0; r < m; r++) t += G[(size_t)i * m + r] * lE[(size_t)r * c + j];
                        Am[(size_t)i * dd + lo + j] -= t;
                    }
            }
            for (int i = 0; i < n; i++)
                for (int j = 0; j <= i; j++) {
                    double t = 0.0;
                    for (int r = 0; r < m; r++) t += G[(size_t)i * m + r] * G[(size_t)j * m + r];
                    P[i * n + j] -= t;
                    if (j != i) P[j * n + i] = P[i * n + j];
                }
        }
        /* filtered -> predicted: a = A a, Am = A Am, P = A P A' + Q */
        mm(A, a, a2, n, n, 1);
        memcpy(a, a2, sizeof(double) * n);
        if (c > 0) {
            for (int i = 0; i < n; i++)
                for (int j = 0; j < c; j++) {
                    double t = 0.0;
                    for (int l = 0; l < n; l++) t += A[(size_t)i * n + l] * Am[(size_t)l * dd + lo + j];
                    Am2[(size_t)i * dd + lo + j] = t;
                }
            for (int i = 0; i < n; i++)
                memcpy(Am + (size_t)i * dd + lo, Am2 + (size_t)i * dd + lo, sizeof(double) * c);
        }
        mm(A, P, T, n, n, n);
        for (int i = 0; i < n; i++)
            for (int j = 0; j <= i; j++) {
                double t = 0.0;
                const double *ti = T + (size_t)i * n, *aj = A + (size_t)j * n;
                for (int l = 0; l < n; l++) t += ti[l] * aj[l];
                P[i * n + j] = P[j * n + i] = t + 0.5 * (Q[i * n + j] + Q[j * n + i]);
            }
        if (lo == 0 && d1 > 0 && m > 0 && n_obs >= d && (mode == 2 ? k == sched[0] : k % 8 == 0)) {
            if (fold(n, dd, 0, d1, dd, S, s, a, Am, P, &logdet, &quad, mode == 2 ? 0.0 : minpiv, work, NULL)) {
                lo = wend;
                k_fold = k;
            } else if (mode == 2) { status = -4; break; }
        }
        if ((lo > 0 || d1 == 0) && Pinf && m == p && (k % 4 == 0)) {
            /* what is left of the record times sum_c |C (P - Pinf) C'|_cc / Finf_cc: about what the
             * covariance's excess over Pinf is still worth in log L */
            if (!have_finf) {
                for (int r = 0; r < p; r++) {
                    double t = R[r];
                    for (int i = 0; i < n; i++)
                        for (int j = 0; j < n; j++) t += C[(size_t)r * n + i] * Pinf[(size_t)i * n + j] * C[(size_t)r * n + j];
                    finf[r] = t;
                }
                have_finf = 1;
            }
            double gap = 0.0;
            for (int r = 0; r < p; r++) {
                const double *cr = C + (size_t)r * n;
                double t = 0.0;
                for (int i = 0; i < n; i++) {
                    double u = 0.0;
                    for (int j = 0; j < n; j++) u += (P[(size_t)i * n + j] - Pinf[(size_t)i * n + j]) * cr[j];
                    t += cr[i] * u;
                }
                gap += fabs(t) / finf[r];
            }
            gap *= (double)(N - k);
            int close = 0, r_ex = 0;
            int frozen_switch = mode == 2 && ist < nsched && k + 1 == sched[3 + 2 * ist];
            if (excess && (mode == 2 ? frozen_switch : gap <= EXCESS_WORTH
                           && k + 1 < N && complete_ahead(y, N, p, k + 1, RUN_MIN))) {
                /* exact at any sample: P = Pinf + Ex, and the filter from P is the steady one with the
                 * predicted state offset by x ~ N(0, Ex) (Pinf is the Riccati map's fixed point),
                 * x = Ev w, w ~ N(0, I) carried in the slots. Ex >= 0 (the Riccati map is monotone and
                 * the diffuse start is above Pinf): its non-positive eigenvalues are round-off. It is
                 * equilibrated by P's diagonal. */
                for (int i = 0; i < n; i++) sdx[i] = P[(size_t)i * n + i] > 0.0 ? sqrt(P[(size_t)i * n + i]) : 1.0;
                for (int i = 0; i < n; i++)
                    for (int j = 0; j < n; j++)
                        Ex[(size_t)i * n + j] = (0.5 * (P[(size_t)i * n + j] + P[(size_t)j * n + i])
                                                 - 0.5 * (Pinf[(size_t)i * n + j] + Pinf[(size_t)j * n + i]))
                                                / (sdx[i] * sdx[j]);
                pf_jacobi(Ex, n, 1e-34, ew, Ev);
                double big = 0.0;
                for (int i = 0; i < n; i++) big = fmax(big, fabs(ew[i]));
                int bad = 0;
                for (int i = 0; i < n; i++) {
                    if (ew[i] < -1e-8 * (big > 1.0 ? big : 1.0)) bad = 1;
                    if (ew[i] > 0.0) r_ex++;
                }
                if (bad) {
                    excess = 0;  /* (never seen: the bound tol on log L's change decides from here on) */
                    if (mode) { status = -4; break; }  /* (the gradient's schedule assumes the excess) */
                } else {
                    close = 1;
                    for (int i = wend - r_ex; i < wend; i++) {  /* fresh columns: no sums yet */
                        s[i] = 0.0;
                        for (int j = 0; j < dd; j++) S[(size_t)i * dd + j] = S[(size_t)j * dd + i] = 0.0;
                    }
                    int col = wend - r_ex;
                    for (int e = 0; e < n; e++) {
                        if (!(ew[e] > 0.0)) continue;
                        double sq = sqrt(ew[e]);
                        for (int i = 0; i < n; i++) Am[(size_t)i * dd + col] = sdx[i] * Ev[(size_t)i * n + e] * sq;
                        col++;
                    }
                    lo = wend - r_ex;
                }
            } else if (!excess && mode != 2) {
                /* the steady gain alone, once what it changes in log L is below tol. (An elementwise
                 * test on P waits for directions the noise barely drives, whose P decays as 1/k, to
                 * reach their tiny steady value: never, in a record whose forcing is weak.) */
                close = gap <= tol;
            }
            if (close) {
                if (!have_inf) {
                    if (!steady_gain(n, p, A, C, R, Pinf, G, Linf, AG, &ldinf, sdinf)) { status = k + 1; break; }
                    lower_inverse(p, Linf, Lis);
                    steady_columns(n, p, C, Lis, A, AG, &sc);
                    have_inf = 1;
                }
                if (dd - lo > 0 && !have_off) {
                    if (!lvbuf || !offset_constants(n, p, dd, base, A, C, D, Linf, AG, Hc, Phi, Amstar, lEstar,
                                                    work2)) {
                        status = -2;
                        break;
                    }
                    have_off = 1;
                    if (mode != 2) Jdecay = decay_length(n, Phi, work2);  /* (frozen: as recorded) */
                }
                steady = 1;
                k0 = k + 1;
                nseg = 0;
                if (mode == 1) {
                    if (ist >= maxst) { status = -4; break; }
                    sched[3 + 2 * ist] = k0;
                }
                memset(sumlv, 0, sizeof(double) * p);
                if (k_steady < 0) k_steady = k;
            }
        }
    }
    if (!status) {
        if (steady) {
            if (end_stretch(mode, p, n, N, &ist, maxst, sched, stats, SW, &qs, &cqs, sumlv, a)) status = -4;
            int cl = dd - lo;
            if (mode == 1 && !status && cl > 0 && nseg > 0 && cl <= 64) {  /* Delta before the flush moves Am */
                for (int i = 0; i < n; i++)
                    for (int j = 0; j < cl; j++)
                        dlast[i * cl + j] = Am[(size_t)i * dd + lo + j] - Amstar[i * (dd - base) + lo - base + j];
                have_last = 1;
            }
            flush_offsets(n, p, dd, base, lo, k0, nseg, Jdecay, lvbuf, sumlv, Hc, Phi, Amstar, lEstar, Am, S, s,
                          work2, mode == 2 && !status ? stats + (ist - 1) * SW + 1 + p : NULL,
                          mode == 1 && !status ? stats + (ist - 1) * SW + 1 + p : NULL);
            memcpy(P, Pinf, sizeof(double) * n * n);
            if (have_last && !last_weights(n, p, dd, base, lo, wend, S, s, dlast, lEstar, stats + (ist - 1) * SW
                                           + 1 + p + 3 * n, work))
                have_last = 0;
        }
        if (lo >= base && lo < wend) {
            if (!fold_excess(n, dd, lo, wend, S, s, a, Am, P, &logdet, &quad, work)) status = -3;
            lo = wend;
        }
        if (!status && lo == 0 && d1 > 0) {  /* the start never folded in alone: now, then the offsets */
            if (!fold(n, dd, 0, d1, dd, S, s, a, Am, P, &logdet, &quad, 0.0, work, NULL)) status = N + 1;
            else { lo = wend; k_fold = N; }
        }
        if (!status && lo < dd) {
            /* (beta_out holds the offsets only: the columns from wend on) */
            if (!fold(n, dd, lo, dd, dd, S, s, a, Am, P, &logdet, &quad, 0.0, work, beta_out)) status = N + 1;
        }
    }
    out[0] = logdet + (double)n_inf * ldinf;
    out[1] = quad;
    out[2] = (double)n_obs;
    out[3] = (double)k_fold;
    out[4] = (double)k_steady;
    out[5] = Jdecay == LONG_MAX ? -1.0 : (double)Jdecay;
    out[6] = have_last;
    free(dlast);
    if (mode == 1 && !status) {
        sched[0] = k_fold;
        sched[1] = Jdecay == LONG_MAX ? -1 : Jdecay;
        sched[2] = ist;
    }
    free(mem);
    return status;
}

/* The reverse sweep of the gradient (peterfmu.kalman.gradient) over the steady stretches of a
 * recorded run (pf_kalman, mode 1). A stretch's contribution to the quadratic sum is a function of
 * its standardized innovations lv_k = Li (y_k - centre) - H a_k, a_{k+1} = A a_k + AG lv_k, through
 *   T = sum lv_k' lv_k + ws' sum lv_k + wz' z + wa' a_end,   z = sum_{j < Jm} Phi'^j H' lv_{k0+j}
 * (ws, wz, wa: the quadratic sum's derivatives by those statistics, from the frozen runs). The
 * adjoint lambda_k = Phi' lambda_{k+1} - H' c_k (lambda_{k1} = wa, c_k = dT/dlv_k) turns the
 * derivative of T by the steady matrices into sums over samples:
 *   dT = <M_cy, dLi> - <M_ca, dH> + <M_la, dA - AG dH> + <M_ly, AG dLi> + <M_ll, dAG>
 *        + <M_z1, dH> + <M_z2, dPhi> + lambda_k0' da_k0,
 * M_cy = sum c y~', M_ca = sum c a', M_la = sum lambda_{k+1} a', M_ly = sum lambda_{k+1} y~',
 * M_ll = sum lambda_{k+1} lv', M_z1 = sum_{j<Jm} lv u_j', M_z2 = sum_{j<Jm} r_{j+1} u_j' (u_j = Phi^j wz,
 * r_j = H' lv_j + Phi' r_{j+1}: z's own dependence on H and Phi). acc: those seven in that order,
 * summed over the stretches; lam0: lambda at each stretch's start. Returns 0, or -1 (no memory). */
int pf_adjoint(int N, int p, int n, long nst, const long *sched, long J, const double *y, const double *centre,
               const double *astore, const double *lvstore, const double *H, const double *Phi,
               const double *w, double *acc, double *lam0)
{
    long nsmax = 0;
    for (long s = 0; s < nst; s++) {
        long ns = sched[4 + 2 * s] - sched[3 + 2 * s];
        if (ns > nsmax) nsmax = ns;
    }
    long Jm_max = (J > 0 && J < nsmax) ? J : nsmax;
    double *u = malloc(sizeof(double) * ((size_t)(Jm_max > 0 ? Jm_max : 1) * n + 6 * (size_t)n + 2 * (size_t)p));
    if (!u) return -1;
    double *lam = u + (size_t)(Jm_max > 0 ? Jm_max : 1) * n, *lam2 = lam + n, *r = lam2 + n, *r2 = r + n;
    double *c = r2 + n, *yt = c + p;
    double *Mcy = acc, *Mca = Mcy + p * p, *Mla = Mca + p * n, *Mly = Mla + n * n, *Mll = Mly + n * p;
    double *Mz1 = Mll + n * p, *Mz2 = Mz1 + p * n;
    memset(acc, 0, sizeof(double) * (size_t)(p * p + 2 * p * n + n * n + 2 * n * p + n * n));
    (void)N;
    for (long s = 0; s < nst; s++) {
        long k0 = sched[3 + 2 * s], k1 = sched[4 + 2 * s], ns = k1 - k0;
        long Jm = (J > 0 && J < ns) ? J : ns;
        const double *ws = w + s * (p + 2 * (long)n), *wz = ws + p, *wa = wz + n;
        /* u_j = Phi^j wz */
        if (Jm > 0) memcpy(u, wz, sizeof(double) * n);
        for (long j = 1; j < Jm; j++)
            for (int i = 0; i < n; i++) {
                double t = 0.0;
                for (int l = 0; l < n; l++) t += Phi[i * n + l] * u[(size_t)(j - 1) * n + l];
                u[(size_t)j * n + i] = t;
            }
        memcpy(lam, wa, sizeof(double) * n);
        memset(r, 0, sizeof(double) * n);
        for (long k = k1 - 1; k >= k0; k--) {
            long j = k - k0;
            const double *ak = astore + (size_t)k * n, *lv = lvstore + (size_t)k * p;
            for (int q = 0; q < p; q++) {
                yt[q] = y[(size_t)k * p + q] - centre[q];
                double t = 2.0 * lv[q] + ws[q];
                if (j < Jm)
                    for (int l = 0; l < n; l++) t += H[q * n + l] * u[(size_t)j * n + l];
                c[q] = t;
            }
            for (int q = 0; q < p; q++) {
                for (int q2 = 0; q2 < p; q2++) Mcy[q * p + q2] += c[q] * yt[q2];
                for (int l = 0; l < n; l++) Mca[q * n + l] += c[q] * ak[l];
            }
            for (int i = 0; i < n; i++) {
                double li = lam[i];
                if (li == 0.0) continue;
                for (int l = 0; l < n; l++) Mla[i * n + l] += li * ak[l];
                for (int q = 0; q < p; q++) {
                    Mly[i * p + q] += li * yt[q];
                    Mll[i * p + q] += li * lv[q];
                }
            }
            if (j < Jm) {
                const double *uj = u + (size_t)j * n;
                for (int q = 0; q < p; q++)
                    for (int l = 0; l < n; l++) Mz1[q * n + l] += lv[q] * uj[l];
                for (int i = 0; i < n; i++)
                    for (int l = 0; l < n; l++) Mz2[i * n + l] += r[i] * uj[l];
                for (int i = 0; i < n; i++) {
                    double t = 0.0;
                    for (int q = 0; q < p; q++) t += H[q * n + i] * lv[q];
                    for (int l = 0; l < n; l++) t += Phi[l * n + i] * r[l];
                    r2[i] = t;
                }
                memcpy(r, r2, sizeof(double) * n);
            }
            for (int i = 0; i < n; i++) {
                double t = 0.0;
                for (int l = 0; l < n; l++) t += Phi[l * n + i] * lam[l];
                for (int q = 0; q < p; q++) t -= H[q * n + i] * c[q];
                lam2[i] = t;
            }
            memcpy(lam, lam2, sizeof(double) * n);
        }
        memcpy(lam0 + s * n, lam, sizeof(double) * n);
    }
    free(u);
    return 0;
}

/* ---- sum_k log det F_k of the filter that knows beta (peterfmu.kalman.known_start_logdet) ----
 * A Riccati map (A, Lg, H, c) takes the predicted covariance P over a run of samples to
 * A P (I + G P)^-1 A' + H and adds c + log det(I + G P) to the sum, G = Lg Lg' (Lg: n x r, r <= n).
 * One sample: the record's A, Lg = C_o' R_o^-1/2 of the channels present, H = Q, c = log det R_o.
 * Maps compose as in the structured doubling algorithm (Chu, Fan & Lin 2005); a run's length is
 * composed in binary powers of its one-sample map. Every determinant is that of a symmetric
 * positive definite I + Lg' X Lg, by Cholesky. */
typedef struct { double *A, *L, *H, c; int r; } rmap;

/* B (n x w, row-major) -> the same B B' with w <= n columns: Householder QR of B' (w x n),
 * B B' = R' R, B <- R' (n x n lower). work: w * n doubles */
static int compress(int n, int w, double *B, double *work)
{
    if (w <= n) return w;
    double *T = work;  /* T = B' (w x n) */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < w; j++) T[(size_t)j * n + i] = B[(size_t)i * w + j];
    for (int k = 0; k < n; k++) {  /* column k of T, rows k..w-1 */
        double nrm = 0.0;
        for (int i = k; i < w; i++) nrm += T[(size_t)i * n + k] * T[(size_t)i * n + k];
        nrm = sqrt(nrm);
        if (nrm == 0.0) continue;
        double x0 = T[(size_t)k * n + k], alpha = x0 > 0 ? -nrm : nrm;
        /* the reflector's vector x - alpha e1: v0, then column k below the diagonal */
        double v0 = x0 - alpha, vn = v0 * v0;
        for (int i = k + 1; i < w; i++) vn += T[(size_t)i * n + k] * T[(size_t)i * n + k];
        if (vn == 0.0) continue;
        for (int j = k + 1; j < n; j++) {
            double s = v0 * T[(size_t)k * n + j];
            for (int i = k + 1; i < w; i++) s += T[(size_t)i * n + k] * T[(size_t)i * n + j];
            s *= 2.0 / vn;
            T[(size_t)k * n + j] -= s * v0;
            for (int i = k + 1; i < w; i++) T[(size_t)i * n + j] -= s * T[(size_t)i * n + k];
        }
        T[(size_t)k * n + k] = alpha;
        for (int i = k + 1; i < w; i++) T[(size_t)i * n + k] = 0.0;
    }
    /* R = T's first n rows (upper); B <- R' as n x n */
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) B[(size_t)i * n + j] = j <= i ? T[(size_t)j * n + i] : 0.0;
    return n;
}

/* M = I + L' X L (r x r) for symmetric X (n x n); its Cholesky factor in M and log det into *ld;
 * 0 if not positive definite. work: n * r doubles */
static int ilxl(int n, int r, const double *L, const double *X, double *M, double *ld, double *work)
{
    mm(X, L, work, n, n, r);  /* X L */
    for (int i = 0; i < r; i++)
        for (int j = 0; j <= i; j++) {
            double t = i == j ? 1.0 : 0.0;
            for (int k = 0; k < n; k++) t += L[(size_t)k * r + i] * work[(size_t)k * r + j];
            M[i * r + j] = M[j * r + i] = t;
        }
    if (!chol(M, r)) return 0;
    double s = 0.0;
    for (int i = 0; i < r; i++) s += log(M[i * r + i]);
    *ld = 2.0 * s;
    return 1;
}

/* Z (r x n) = Lm^-1 L' Y for Y (n x n) */
static void lsolve_lt(int n, int r, const double *Lm, const double *L, const double *Y, double *Z)
{
    for (int i = 0; i < r; i++)
        for (int j = 0; j < n; j++) {
            double t = 0.0;
            for (int k = 0; k < n; k++) t += L[(size_t)k * r + i] * Y[(size_t)k * n + j];
            Z[(size_t)i * n + j] = t;
        }
    for (int j = 0; j < n; j++) {  /* forward substitution, column by column */
        for (int i = 0; i < r; i++) {
            double t = Z[(size_t)i * n + j];
            for (int k = 0; k < i; k++) t -= Lm[i * r + k] * Z[(size_t)k * n + j];
            Z[(size_t)i * n + j] = t / Lm[i * r + i];
        }
    }
}

/* out = A X A' + H (n x n), symmetrized; work: n * n */
static void axat_h(int n, const double *A, const double *X, const double *H, double *out, double *work)
{
    mm(A, X, work, n, n, n);
    for (int i = 0; i < n; i++)
        for (int j = 0; j <= i; j++) {
            double t = 0.0, u = 0.0;
            for (int k = 0; k < n; k++) { t += work[i * n + k] * A[j * n + k]; u += work[j * n + k] * A[i * n + k]; }
            out[i * n + j] = out[j * n + i] = 0.5 * (t + u) + 0.5 * (H[i * n + j] + H[j * n + i]);
        }
}

/* P <- the map applied to P, *sum += its addition; 0 if a Cholesky fails. work: 4 n^2 + n */
static int map_apply(int n, const rmap *T, double *P, double *sum, double *work)
{
    double *M = work, *Z = M + n * n, *X = Z + n * n, *w2 = X + n * n;
    double ld = 0.0;
    if (T->r > 0) {
        if (!ilxl(n, T->r, T->L, P, M, &ld, w2)) return 0;
        lsolve_lt(n, T->r, M, T->L, P, Z);  /* Lm^-1 L' P */
        for (int i = 0; i < n; i++)
            for (int j = 0; j < n; j++) {
                double t = P[i * n + j];
                for (int k = 0; k < T->r; k++) t -= Z[(size_t)k * n + i] * Z[(size_t)k * n + j];
                X[i * n + j] = t;
            }
    } else memcpy(X, P, sizeof(double) * n * n);
    axat_h(n, T->A, X, T->H, P, w2);
    *sum += T->c + ld;
    return 1;
}

/* out = T2 after T1 (out's arrays allocated by the caller, L with room for n columns); 0 if a
 * Cholesky fails. work: 6 n^2 + 2 n doubles */
static int map_compose(int n, const rmap *T1, const rmap *T2, rmap *out, double *work)
{
    double *M = work, *X = M + n * n, *Y = X + n * n, *B = Y + n * n, *w2 = B + 2 * n * n;
    int r2 = T2->r, r1 = T1->r;
    double ld = 0.0;
    if (r2 == 0) {
        mm(T2->A, T1->A, out->A, n, n, n);
        memcpy(out->L, T1->L, sizeof(double) * (size_t)n * r1);
        out->r = r1;
        axat_h(n, T2->A, T1->H, T2->H, out->H, w2);
        out->c = T1->c + T2->c;
        return 1;
    }
    if (!ilxl(n, r2, T2->L, T1->H, M, &ld, w2)) return 0;
    /* X = Lm^-1 L2' (r2 x n) */
    for (int i = 0; i < r2; i++)
        for (int j = 0; j < n; j++) X[(size_t)i * n + j] = T2->L[(size_t)j * r2 + i];
    for (int j = 0; j < n; j++)
        for (int i = 0; i < r2; i++) {
            double t = X[(size_t)i * n + j];
            for (int k = 0; k < i; k++) t -= M[i * r2 + k] * X[(size_t)k * n + j];
            X[(size_t)i * n + j] = t / M[i * r2 + i];
        }
    /* inner = I - H1 X' X; A = A2 inner A1 */
    for (int i = 0; i < n; i++)  /* w2 = H1 X' (n x r2) */
        for (int k = 0; k < r2; k++) {
            double t = 0.0;
            for (int l = 0; l < n; l++) t += T1->H[i * n + l] * X[(size_t)k * n + l];
            w2[(size_t)i * r2 + k] = t;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double t = i == j ? 1.0 : 0.0;
            for (int k = 0; k < r2; k++) t -= w2[(size_t)i * r2 + k] * X[(size_t)k * n + j];
            B[i * n + j] = t;
        }
    mm(B, T1->A, Y, n, n, n);
    mm(T2->A, Y, out->A, n, n, n);
    /* G = G1 + (X A1)' (X A1): factor [L1 | (X A1)'] */
    mm(X, T1->A, Y, r2, n, n);  /* X A1 (r2 x n) */
    int w = r1 + r2;
    for (int i = 0; i < n; i++) {
        for (int k = 0; k < r1; k++) B[(size_t)i * w + k] = T1->L[(size_t)i * r1 + k];
        for (int k = 0; k < r2; k++) B[(size_t)i * w + r1 + k] = Y[(size_t)k * n + i];
    }
    w = compress(n, w, B, w2);
    memcpy(out->L, B, sizeof(double) * (size_t)n * w);
    out->r = w;
    /* H = H2 + A2 (H1 - Z'Z) A2', Z = X H1 */
    mm(X, T1->H, Y, r2, n, n);
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double t = T1->H[i * n + j];
            for (int k = 0; k < r2; k++) t -= Y[(size_t)k * n + i] * Y[(size_t)k * n + j];
            M[i * n + j] = t;
        }
    axat_h(n, T2->A, M, T2->H, out->H, w2);
    out->c = T1->c + T2->c + ld;
    return 1;
}

/* sum_k log det F_k over the record's runs (which: each run's mask, a row of masks (nmask x p,
 * 1 where the channel is present); length: its samples) from P0, into out[0]. Returns 0, -1 (no
 * memory) or r + 1 when run r meets a matrix that is not positive definite (round-off only). */
int pf_known_logdet(int n, int p, const double *A, const double *Q, const double *C, const double *R,
                    const double *P0, int nmask, const unsigned char *masks, long nruns, const long *which,
                    const long *length, double *out)
{
    enum { MAXPOW = 64 };
    size_t nn = (size_t)n * n, per = 2 * nn + (size_t)n * (n + p);  /* A, H, L (room for n + p columns) */
    long maxlen = 1;
    for (long r = 0; r < nruns; r++) if (length[r] > maxlen) maxlen = length[r];
    int npow = 1;
    while (npow < MAXPOW - 1 && (1L << npow) <= maxlen) npow++;
    size_t wsize = 8 * nn + 4 * (size_t)n + (size_t)(2 * n + p) * n;
    double *mem = calloc((size_t)nmask * npow * per + nn + wsize, sizeof(double));
    rmap *maps = calloc((size_t)nmask * npow, sizeof(rmap));
    int *have = calloc((size_t)nmask, sizeof(int));
    if (!mem || !maps || !have) { free(mem); free(maps); free(have); return -1; }
    for (long i = 0; i < (long)nmask * npow; i++) {
        maps[i].A = mem + i * per; maps[i].H = maps[i].A + nn; maps[i].L = maps[i].H + nn;
    }
    double *P = mem + (size_t)nmask * npow * per, *work = P + nn;
    memcpy(P, P0, sizeof(double) * nn);
    double total = 0.0;
    int status = 0;
    for (long run = 0; run < nruns && !status; run++) {
        int u = (int)which[run];
        rmap *pw = maps + (size_t)u * npow;
        if (!have[u]) {  /* the one-sample map */
            const unsigned char *o = masks + (size_t)u * p;
            int r = 0;
            double c = 0.0;
            for (int q = 0; q < p; q++) if (o[q]) r++;
            for (int i = 0; i < n; i++) {
                int k = 0;
                for (int q = 0; q < p; q++)
                    if (o[q]) pw[0].L[(size_t)i * r + k++] = C[q * n + i] / sqrt(R[q]);
            }
            for (int q = 0; q < p; q++) if (o[q]) c += log(R[q]);
            memcpy(pw[0].A, A, sizeof(double) * nn);
            memcpy(pw[0].H, Q, sizeof(double) * nn);
            r = compress(n, r, pw[0].L, work);
            pw[0].r = r;
            pw[0].c = c;
            have[u] = 1;
        }
        long j = length[run];
        for (int i = 0; j; i++, j >>= 1) {
            if (i >= have[u]) {
                if (!map_compose(n, &pw[i - 1], &pw[i - 1], &pw[i], work)) { status = (int)run + 1; break; }
                have[u] = i + 1;
            }
            if ((j & 1) && !map_apply(n, &pw[i], P, &total, work)) { status = (int)run + 1; break; }
        }
    }
    out[0] = total;
    free(mem); free(maps); free(have);
    return status;
}
