/* The Whittle likelihood's inner loop over bins, for peterfmu.likelihood (loaded with ctypes by
 * peterfmu.fastlik; the numpy path computes the same and is the reference the tests compare with).
 *
 * Per bin b the expected Welch matrix is S_b = V M_b V^H with V the basis (nc x nv: each mode's
 * readout c_m, its conjugate, the unit vectors of the channels) and M_b given by its nonzero
 * entries (row, column, value). With the Cholesky factor S = L L^H:
 *   log det S = 2 sum log L_ii,   tr(S^-1 P) = tr(Q),   Q = L^-1 P L^-H,
 * and for each nuisance parameter k with dS_k = V dM_k V^H (entries again)
 *   K_k = L^-1 dS_k L^-H,   tr(G dS_k) = <I - Q, K_k>,   tr(S^-1 dS_k S^-1 dS_l) = <K_k, K_l>,
 * (G = S^-1 - S^-1 P S^-1, <A, B> = Re tr(A B) for Hermitian A, B). The Hermitian matrices are
 * written as real vectors of nc^2 numbers (the diagonal, then sqrt 2 Re and sqrt 2 Im of each
 * upper element), so that <A, B> is their dot product: the gradient and the Fisher information
 * are then one matrix-vector and one matrix-matrix product (BLAS, in numpy).
 */
#include <complex.h>
#include <math.h>
#include <string.h>

typedef double complex cplx;
#define NCMAX 16
#define NVMAX 64

static int cholesky(int n, cplx *S, cplx *L)
{ /* S: lower triangle used; L lower, row-major n x n */
    for (int j = 0; j < n; ++j) {
        double d = creal(S[j * n + j]);
        for (int k = 0; k < j; ++k)
            d -= creal(L[j * n + k]) * creal(L[j * n + k]) + cimag(L[j * n + k]) * cimag(L[j * n + k]);
        if (!(d > 0.0)) return 1;
        double ljj = sqrt(d);
        L[j * n + j] = ljj;
        for (int i = j + 1; i < n; ++i) {
            cplx s = S[i * n + j];
            for (int k = 0; k < j; ++k) s -= L[i * n + k] * conj(L[j * n + k]);
            L[i * n + j] = s / ljj;
        }
        for (int k = j + 1; k < n; ++k) L[j * n + k] = 0.0;
    }
    return 0;
}

static void forward(int n, const cplx *L, const cplx *x, cplx *y)
{ /* y = L^-1 x */
    for (int i = 0; i < n; ++i) {
        cplx s = x[i];
        for (int k = 0; k < i; ++k) s -= L[i * n + k] * y[k];
        y[i] = s / creal(L[i * n + i]);
    }
}

/* Returns 0, or 1 + the bin where S was not positive definite.
 * V: nc x nv; entries of M: mr, mc (nent), mval (nb x nent); P: nb x nc x nc;
 * out: terms[b] = log det S_b + tr(S_b^-1 P_b).
 * With nd > 0 also the derivatives: dk, dr, dc (nd), dval (nb x nd), npar parameters:
 * kr (npar x nb x nc^2) the K_k as real vectors, q (nb x nc^2) I - Q likewise; the derivative
 * entries sorted by parameter, then column (each run of one (k, c) is one outer product). */
int pf_whittle(int nb, int nc, int nv, const cplx *V, int nent, const int *mr, const int *mc,
               const cplx *mval, const cplx *P, double *terms, int nd, int npar, const int *dk,
               const int *dr, const int *dc, const cplx *dval, double *kr, double *q)
{
    if (nc > NCMAX || nv > NVMAX) return -1;
    const int nc2 = nc * nc;
    const double r2 = sqrt(2.0);
    cplx S[NCMAX * NCMAX], L[NCMAX * NCMAX], Y[NCMAX * NCMAX], Q[NCMAX * NCMAX];
    cplx col[NCMAX], tmp[NCMAX], Vt[NVMAX * NCMAX], A[NVMAX * NCMAX]; /* Vt[r * nc + i] = (L^-1 V)[i, r] */
    if (nd > 0) memset(kr, 0, sizeof(double) * (size_t)npar * nb * nc2);
    for (int b = 0; b < nb; ++b) {
        const cplx *mv = mval + (size_t)b * nent;
        /* S = sum_c a_c v_c^H with a_c = sum over the entries (r, c) of M_rc v_r */
        for (int i = 0; i < nv * nc; ++i) A[i] = 0.0;
        for (int e = 0; e < nent; ++e) {
            const cplx w = mv[e];
            const int r = mr[e];
            cplx *a = A + mc[e] * nc;
            for (int i = 0; i < nc; ++i) a[i] += w * V[i * nv + r];
        }
        for (int i = 0; i < nc2; ++i) S[i] = 0.0;
        for (int c = 0; c < nv; ++c) {
            const cplx *a = A + c * nc;
            for (int i = 0; i < nc; ++i)
                for (int j = 0; j <= i; ++j) S[i * nc + j] += a[i] * conj(V[j * nv + c]);
        }
        if (cholesky(nc, S, L)) return 1 + b;
        double logdet = 0.0;
        for (int i = 0; i < nc; ++i) logdet += 2.0 * log(creal(L[i * nc + i]));
        /* Y = L^-1 P (column by column), Q = L^-1 Y^H */
        const cplx *Pb = P + (size_t)b * nc2;
        for (int j = 0; j < nc; ++j) {
            for (int i = 0; i < nc; ++i) col[i] = Pb[i * nc + j];
            forward(nc, L, col, tmp);
            for (int i = 0; i < nc; ++i) Y[i * nc + j] = tmp[i];
        }
        for (int j = 0; j < nc; ++j) {
            for (int i = 0; i < nc; ++i) col[i] = conj(Y[j * nc + i]);
            forward(nc, L, col, tmp);
            for (int i = 0; i < nc; ++i) Q[i * nc + j] = tmp[i];
        }
        double quad = 0.0;
        for (int i = 0; i < nc; ++i) quad += creal(Q[i * nc + i]);
        terms[b] = logdet + quad;
        if (nd <= 0) continue;
        double *qb = q + (size_t)b * nc2;
        int t = 0;
        for (int i = 0; i < nc; ++i)
            for (int j = i; j < nc; ++j) {
                if (i == j) qb[t++] = 1.0 - creal(Q[i * nc + i]);
                else { qb[t++] = -r2 * creal(Q[i * nc + j]); qb[t++] = -r2 * cimag(Q[i * nc + j]); }
            }
        for (int r = 0; r < nv; ++r) {
            for (int i = 0; i < nc; ++i) col[i] = V[i * nv + r];
            forward(nc, L, col, Vt + r * nc);
        }
        /* K_k = sum_c a_c vt_c^H, a_c = sum over k's entries (r, c) of dM_rc vt_r (vt = L^-1 v);
         * the entries come sorted by parameter, then column */
        const cplx *dv = dval + (size_t)b * nd;
        for (int e0 = 0; e0 < nd;) {
            int e1 = e0;
            for (int i = 0; i < nc; ++i) col[i] = 0.0;
            for (; e1 < nd && dk[e1] == dk[e0] && dc[e1] == dc[e0]; ++e1) {
                const cplx w = dv[e1], *x = Vt + dr[e1] * nc;
                for (int i = 0; i < nc; ++i) col[i] += w * x[i];
            }
            const cplx *y = Vt + dc[e0] * nc;
            double *kb = kr + ((size_t)dk[e0] * nb + b) * nc2;
            t = 0;
            for (int i = 0; i < nc; ++i)
                for (int j = i; j < nc; ++j) {
                    const cplx z = col[i] * conj(y[j]);
                    if (i == j) kb[t++] += creal(z);
                    else { kb[t++] += r2 * creal(z); kb[t++] += r2 * cimag(z); }
                }
            e0 = e1;
        }
    }
    return 0;
}
