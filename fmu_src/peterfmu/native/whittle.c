/* The Whittle likelihood's inner loop over bins, for peterfmu.likelihood (loaded with ctypes by
 * peterfmu.fastlik; the numpy path computes the same and is the reference the tests compare with).
 *
 * Per bin b the expected Welch matrix is S_b = V M_b V^H with V the basis (nc x nv: each mode's
 * readout c_m, its conjugate, the unit vectors of the channels) and M_b given by its nonzero
 * entries (row, column, value), each value a coefficient times a column of a per-bin table of line
 * shapes. With the Cholesky factor S = L L^H:
 *   log det S = 2 sum log L_ii,   tr(S^-1 P) = tr(Q),   Q = L^-1 P L^-H,
 * and for each nuisance parameter k with dS_k = V dM_k V^H (entries again)
 *   K_k = L^-1 dS_k L^-H,   tr(G dS_k) = <I - Q, K_k>,   tr(S^-1 dS_k S^-1 dS_l) = <K_k, K_l>,
 * (G = S^-1 - S^-1 P S^-1, <A, B> = Re tr(A B) for Hermitian A, B). The Hermitian matrices are
 * written as real vectors of nc^2 numbers (the diagonal, then sqrt 2 Re and sqrt 2 Im of each
 * upper element), so that <A, B> is their dot product: the gradient and the Fisher information
 * are then one matrix-vector and one matrix-matrix product (BLAS, in numpy).
 *
 * The bins are independent: NL of them go through the same arithmetic side by side (each number
 * below is an array over those lanes, real and imaginary parts apart), so that the compiler can
 * use the vector unit; the lanes of a last, partial block repeat its last bin.
 */
#include <math.h>
#include <string.h>
#include <complex.h>

#define NCMAX 16
#define NVMAX 64
#define NL 4
#define LANES for (int l = 0; l < NL; ++l)

typedef struct { double re[NL], im[NL]; } cv; /* one complex number per lane */

static inline void cv_zero(cv *a) { LANES { a->re[l] = 0.0; a->im[l] = 0.0; } }

/* a += w * (x + i y), w per lane, x + i y the same in every lane */
static inline void cv_axpy_s(cv *a, const cv *w, double x, double y)
{
    LANES { a->re[l] += w->re[l] * x - w->im[l] * y; a->im[l] += w->re[l] * y + w->im[l] * x; }
}

/* a -= u * conj(v) */
static inline void cv_sub_uvc(cv *a, const cv *u, const cv *v)
{
    LANES { a->re[l] -= u->re[l] * v->re[l] + u->im[l] * v->im[l]; a->im[l] -= u->im[l] * v->re[l] - u->re[l] * v->im[l]; }
}

/* a -= u * v */
static inline void cv_sub_uv(cv *a, const cv *u, const cv *v)
{
    LANES { a->re[l] -= u->re[l] * v->re[l] - u->im[l] * v->im[l]; a->im[l] -= u->re[l] * v->im[l] + u->im[l] * v->re[l]; }
}

/* w = an entry's value in each lane's bin: its coefficient coef (complex) times column k of the
 * kernel table kt (nb x nk, complex) */
static inline void entry(cv *w, const double *coef, const double *kt, int nk, int k, const int *lane_bin)
{
    const double cr = coef[0], ci = coef[1];
    LANES {
        const double *z = kt + 2 * ((size_t)lane_bin[l] * nk + k);
        w->re[l] = cr * z[0] - ci * z[1];
        w->im[l] = cr * z[1] + ci * z[0];
    }
}

/* y = L^-1 x (L lower, its diagonal real and inverted in dinv) */
static void forward(int n, const cv *L, const double (*dinv)[NL], const cv *x, cv *y)
{
    for (int i = 0; i < n; ++i) {
        cv s = x[i];
        for (int k = 0; k < i; ++k) cv_sub_uv(&s, &L[i * n + k], &y[k]);
        LANES { y[i].re[l] = s.re[l] * dinv[i][l]; y[i].im[l] = s.im[l] * dinv[i][l]; }
    }
}

/* Returns 0, or 1 + the bin where S was not positive definite (-1: too many channels or modes).
 * V: nc x nv (interleaved complex); entries of M: mr, mc (nent), their values a coefficient times a
 * column of the kernel table kt (nb x nk): mcoef[e] kt[b, mk[e]]; P: nb x nc x nc;
 * out: terms[b] = log det S_b + tr(S_b^-1 P_b).
 * With nd > 0 also the derivatives: dk, dr, dc (nd), values dcoef[e] kt[b, dkk[e]], npar parameters:
 * kr (npar x nb x nc^2) the K_k as real vectors, q (nb x nc^2) I - Q likewise; the derivative
 * entries sorted by parameter, then column (each run of one (k, c) is one outer product). */
int pf_whittle(int nb, int nc, int nv, const double *V, int nent, const int *mr, const int *mc,
               const double *kt, int nk, const int *mk, const double *mcoef, const double *P, double *terms,
               int nd, int npar, const int *dk, const int *dr, const int *dc, const int *dkk,
               const double *dcoef, double *kr, double *q)
{
    if (nc > NCMAX || nv > NVMAX) return -1;
    const int nc2 = nc * nc;
    const double r2 = sqrt(2.0);
    cv S[NCMAX * NCMAX], L[NCMAX * NCMAX], Y[NCMAX * NCMAX], Q[NCMAX * NCMAX];
    cv A[NVMAX * NCMAX], Vt[NVMAX * NCMAX], col[NCMAX], x[NCMAX];
    double dinv[NCMAX][NL], Kloc[NCMAX * NCMAX][NL];
    int lane_bin[NL], tpos[NCMAX * NCMAX];
    for (int i = 0, t = 0; i < nc; ++i)  /* where element (i, j >= i) of a Hermitian matrix sits in its real vector */
        for (int j = i; j < nc; ++j) { tpos[i * nc + j] = t; t += i == j ? 1 : 2; }
    /* each (k, bin) of kr is written once (the entries of k are one run); the rows of parameters
     * without entries are zero */
    for (int k = 0; k < npar && nd > 0; ++k) {
        int has = 0;
        for (int e = 0; e < nd && !has; ++e) has = dk[e] == k;
        if (!has) memset(kr + (size_t)k * nb * nc2, 0, sizeof(double) * (size_t)nb * nc2);
    }
    for (int b0 = 0; b0 < nb; b0 += NL) {
        LANES lane_bin[l] = b0 + l < nb ? b0 + l : nb - 1;
        const int nl = nb - b0 < NL ? nb - b0 : NL;
        /* S = sum_c a_c v_c^H with a_c = sum over the entries (r, c) of M_rc v_r */
        for (int i = 0; i < nv * nc; ++i) cv_zero(&A[i]);
        for (int e = 0; e < nent; ++e) {
            cv w;
            entry(&w, mcoef + 2 * e, kt, nk, mk[e], lane_bin);
            const int r = mr[e];
            cv *a = A + mc[e] * nc;
            for (int i = 0; i < nc; ++i) cv_axpy_s(&a[i], &w, V[2 * (i * nv + r)], V[2 * (i * nv + r) + 1]);
        }
        for (int i = 0; i < nc2; ++i) cv_zero(&S[i]);
        for (int c = 0; c < nv; ++c) {
            const cv *a = A + c * nc;
            for (int i = 0; i < nc; ++i)
                for (int j = 0; j <= i; ++j) {
                    /* S_ij += a_i conj(v_jc) */
                    const double vr = V[2 * (j * nv + c)], vi = -V[2 * (j * nv + c) + 1];
                    cv_axpy_s(&S[i * nc + j], &a[i], vr, vi);
                }
        }
        /* Cholesky S = L L^H, lane by lane in step */
        for (int j = 0; j < nc; ++j) {
            double d[NL];
            LANES d[l] = S[j * nc + j].re[l];
            for (int k = 0; k < j; ++k)
                LANES d[l] -= L[j * nc + k].re[l] * L[j * nc + k].re[l] + L[j * nc + k].im[l] * L[j * nc + k].im[l];
            for (int l = 0; l < nl; ++l)
                if (!(d[l] > 0.0)) return 1 + b0 + l;
            LANES { double s = sqrt(d[l] > 0.0 ? d[l] : 1.0); L[j * nc + j].re[l] = s; L[j * nc + j].im[l] = 0.0; dinv[j][l] = 1.0 / s; }
            for (int i = j + 1; i < nc; ++i) {
                cv s = S[i * nc + j];
                for (int k = 0; k < j; ++k) cv_sub_uvc(&s, &L[i * nc + k], &L[j * nc + k]);
                LANES { L[i * nc + j].re[l] = s.re[l] * dinv[j][l]; L[i * nc + j].im[l] = s.im[l] * dinv[j][l]; }
            }
            for (int k = j + 1; k < nc; ++k) cv_zero(&L[j * nc + k]);
        }
        double logdet[NL];
        LANES logdet[l] = 0.0;
        for (int i = 0; i < nc; ++i)
            for (int l = 0; l < nl; ++l) logdet[l] += 2.0 * log(L[i * nc + i].re[l]);
        /* Y = L^-1 P (column by column), Q = L^-1 Y^H */
        for (int j = 0; j < nc; ++j) {
            for (int i = 0; i < nc; ++i)
                LANES { const double *z = P + 2 * ((size_t)lane_bin[l] * nc2 + i * nc + j); x[i].re[l] = z[0]; x[i].im[l] = z[1]; }
            forward(nc, L, dinv, x, col);
            for (int i = 0; i < nc; ++i) Y[i * nc + j] = col[i];
        }
        for (int j = 0; j < nc; ++j) {
            for (int i = 0; i < nc; ++i) LANES { x[i].re[l] = Y[j * nc + i].re[l]; x[i].im[l] = -Y[j * nc + i].im[l]; }
            forward(nc, L, dinv, x, col);
            for (int i = 0; i < nc; ++i) Q[i * nc + j] = col[i];
        }
        for (int l = 0; l < nl; ++l) {
            double quad = 0.0;
            for (int i = 0; i < nc; ++i) quad += Q[i * nc + i].re[l];
            terms[b0 + l] = logdet[l] + quad;
        }
        if (nd <= 0) continue;
        for (int l = 0; l < nl; ++l) {
            double *qb = q + (size_t)(b0 + l) * nc2;
            int t = 0;
            for (int i = 0; i < nc; ++i)
                for (int j = i; j < nc; ++j) {
                    if (i == j) qb[t++] = 1.0 - Q[i * nc + i].re[l];
                    else { qb[t++] = -r2 * Q[i * nc + j].re[l]; qb[t++] = -r2 * Q[i * nc + j].im[l]; }
                }
        }
        for (int r = 0; r < nv; ++r) {
            for (int i = 0; i < nc; ++i) LANES { x[i].re[l] = V[2 * (i * nv + r)]; x[i].im[l] = V[2 * (i * nv + r) + 1]; }
            forward(nc, L, dinv, x, Vt + r * nc);
        }
        /* K_k = sum_c a_c vt_c^H, a_c = sum over k's entries (r, c) of dM_rc vt_r (vt = L^-1 v),
         * summed in Kloc over the runs of one k, then written to kr */
        for (int e0 = 0; e0 < nd;) {
            const int k = dk[e0];
            memset(Kloc, 0, sizeof(double) * NL * nc2);
            while (e0 < nd && dk[e0] == k) {
                int e1 = e0;
                for (int i = 0; i < nc; ++i) cv_zero(&col[i]);
                for (; e1 < nd && dk[e1] == k && dc[e1] == dc[e0]; ++e1) {
                    cv w;
                    entry(&w, dcoef + 2 * e1, kt, nk, dkk[e1], lane_bin);
                    const cv *xr = Vt + dr[e1] * nc;
                    for (int i = 0; i < nc; ++i) {
                        LANES {
                            col[i].re[l] += w.re[l] * xr[i].re[l] - w.im[l] * xr[i].im[l];
                            col[i].im[l] += w.re[l] * xr[i].im[l] + w.im[l] * xr[i].re[l];
                        }
                    }
                }
                const cv *y = Vt + dc[e0] * nc;
                for (int i = 0; i < nc; ++i) {
                    const cv *u = &col[i];
                    double *kd = Kloc[tpos[i * nc + i]];
                    LANES kd[l] += u->re[l] * y[i].re[l] + u->im[l] * y[i].im[l];
                    for (int j = i + 1; j < nc; ++j) {  /* sqrt 2 (Re, Im) of col_i conj(y_j) */
                        double *kre = Kloc[tpos[i * nc + j]], *kim = Kloc[tpos[i * nc + j] + 1];
                        LANES {
                            kre[l] += r2 * (u->re[l] * y[j].re[l] + u->im[l] * y[j].im[l]);
                            kim[l] += r2 * (u->im[l] * y[j].re[l] - u->re[l] * y[j].im[l]);
                        }
                    }
                }
                e0 = e1;
            }
            for (int l = 0; l < nl; ++l) {
                double *kb = kr + ((size_t)k * nb + b0 + l) * nc2;
                for (int t = 0; t < nc2; ++t) kb[t] = Kloc[t][l];
            }
        }
    }
    return 0;
}

/* The coefficients of M's entries (and of dM/dx_k's) from the nuisance, in the order of
 * peterfmu.likelihood._entry_index (the Python docstrings of Whittle._entries and _PAIR_ENTRIES
 * give the layout). x = NuisanceFit.vector(): log p (nm), log s2 (nm), log noise (nc), the phases
 * u (nm) and v (nm), the pairs' chi (npair) and psi (npair); kappa (nm, complex), wp: the
 * window power; members: the paired modes (i, j of each pair in turn). M's entries (8 nm + nc +
 * 16 npair): ringdown p on c c^H and conj(c) c^T (unpaired modes; a pair's carried-in power enters
 * through its latent vectors), driven s2 likewise, kappa s2 and r on c c^T, their conjugates on
 * conj(c) c^H, the sensor noise, each pair's p u u^H entries. With order != NULL also dM/dx_k's
 * (12 nm + nc + 48 npair before ordering: d/dlog p, d/dlog s2, d/dlog noise, d/du, d/dv, then the
 * members' d/dlog p, d/dchi, d/dpsi of the pair entries), written as dcoef[j] = d[order[j]]. */
static void coherent(double p, double u, double v, double complex *r, double complex *du, double complex *dv)
{
    /* r = p (u + i v) / sqrt(1 + u^2 + v^2) and its derivatives */
    const double s = sqrt(1.0 + u * u + v * v), s3 = s * s * s;
    *r = p * (u + I * v) / s;
    *du = p * ((1.0 + v * v) - I * u * v) / s3;
    *dv = p * (-u * v + I * (1.0 + u * u)) / s3;
}

static void put(double *out, int k, double complex z) { out[2 * k] = creal(z); out[2 * k + 1] = cimag(z); }

int pf_coefficients(int nm, int nc, int npair, const double *x, const double *kappa, double wp,
                    const int *members, const int *order, double *mcoef, double *dcoef)
{
    static const int X[8] = {0, 0, 1, 1, 2, 2, 3, 3}, Y[8] = {0, 1, 0, 1, 2, 3, 2, 3};  /* _PAIR_ENTRIES */
    if (nm > NVMAX || nc > NCMAX || 2 * npair > nm) return -1;
    const double *lp = x, *ls = x + nm, *ln = x + 2 * nm, *pu = x + 2 * nm + nc, *pv = pu + nm;
    const double *chi = pv + nm, *psi = chi + npair;
    double p[NVMAX], solo[NVMAX];
    for (int m = 0; m < nm; ++m) { p[m] = exp(lp[m]); solo[m] = 1.0; }
    for (int k = 0; k < 2 * npair; ++k) solo[members[k]] = 0.0;
    const int nd = 12 * nm + nc + 48 * npair;
    double d[2 * (12 * NVMAX + NCMAX + 48 * NVMAX)];
    for (int m = 0; m < nm; ++m) {
        const double ps = p[m] * solo[m], s2 = exp(ls[m]);
        const double complex ks2 = (kappa[2 * m] + I * kappa[2 * m + 1]) * s2;
        double complex r, du, dv;
        coherent(p[m], pu[m], pv[m], &r, &du, &dv);
        put(mcoef, m, ps); put(mcoef, nm + m, ps); put(mcoef, 2 * nm + m, s2); put(mcoef, 3 * nm + m, s2);
        put(mcoef, 4 * nm + m, ks2); put(mcoef, 5 * nm + m, r); put(mcoef, 6 * nm + m, conj(ks2));
        put(mcoef, 7 * nm + m, conj(r));
        put(d, m, ps); put(d, nm + m, ps); put(d, 2 * nm + m, r); put(d, 3 * nm + m, conj(r));
        put(d, 4 * nm + m, s2); put(d, 5 * nm + m, s2); put(d, 6 * nm + m, ks2); put(d, 7 * nm + m, conj(ks2));
        const int o = 8 * nm + nc;
        put(d, o + m, du); put(d, o + nm + m, conj(du)); put(d, o + 2 * nm + m, dv); put(d, o + 3 * nm + m, conj(dv));
    }
    for (int i = 0; i < nc; ++i) {
        const double noise = exp(ln[i]) * wp;
        put(mcoef, 8 * nm + i, noise);
        put(d, 8 * nm + i, noise);
    }
    /* pair k's latent vectors: column 2k + col is coef[0][col] D_i c_i + coef[1][col] D_j c_j and its
     * mirror (conj coef); u = (a, b, conj a, conj b) over the 2 npair columns, p u[X] conj(u[Y]) */
    const int w = 2 * npair, m0 = 8 * nm + nc, d0 = 12 * nm + nc;
    for (int k = 0; k < npair; ++k) {
        const double c = cos(chi[k]), s = sin(chi[k]);
        const double complex e = cexp(I * psi[k]);
        /* coef[row][col]: row 0 mode i, row 1 mode j; col 0 latent a (power p_i), 1 latent b (p_j) */
        const double complex cf[3][2][2] = {{{c, -s / e}, {e * s, c}},                 /* the pair angles */
                                            {{-s, -c / e}, {e * c, -s}},                /* d/dchi */
                                            {{0.0, I * s / e}, {I * e * s, 0.0}}};      /* d/dpsi */
        for (int col = 0; col < 2; ++col) {
            const int n = 2 * k + col;
            const double pc = p[members[n]];
            double complex u[3][4];
            for (int t = 0; t < 3; ++t) {
                u[t][0] = cf[t][0][col]; u[t][1] = cf[t][1][col];
                u[t][2] = conj(cf[t][0][col]); u[t][3] = conj(cf[t][1][col]);
            }
            for (int t = 0; t < 8; ++t) {
                const double complex z = pc * (u[0][X[t]] * conj(u[0][Y[t]]));
                put(mcoef, m0 + t * w + n, z);
                put(d, d0 + t * w + n, z);  /* the member's d/dlog p */
                for (int a = 1; a < 3; ++a)
                    put(d, d0 + (8 * a + t) * w + n,
                        pc * (u[a][X[t]] * conj(u[0][Y[t]]) + u[0][X[t]] * conj(u[a][Y[t]])));
            }
        }
    }
    if (order != NULL)
        for (int j = 0; j < nd; ++j) { dcoef[2 * j] = d[2 * order[j]]; dcoef[2 * j + 1] = d[2 * order[j] + 1]; }
    return 0;
}
