/* The modes' line shapes at the bins (peterfmu.spectral._kernels in closed form; the numpy
 * function _kernels_numpy computes the same and is the reference the tests compare with).
 *
 * For a mode with discrete-time pole mu at DFT bin b of segments of L samples, Hann-windowed
 * (w_n = sum_k C_k theta_k^n, theta_k = exp(2 pi i K_k / L), K = -1, 0, 1, C = -1/4, 1/2, -1/4):
 *   z = mu exp(-2 pi i b / L), zl = z^(L-1) (and the same for the mirror pole conj(mu)),
 *   A_k = C_k / (1 - z theta_k), S = sum_k A_k,
 *   D = (1 - z zl) S                     (amplitude per unit carried-in amplitude),
 *   driven(z1, z2) = L sum_k A1_k conj(A2_k) - S1 conj(S2) - conj(S2) sum_k A1_k g(conj(z2 theta_k))
 *                    - S1 conj(sum_k A2_k g(conj(z1 theta_k))) + S1 conj(S2) g(z1 conj(z2)),
 * with g(r) = sum_{m=1}^{L-1} r^m = r (1 - r^(L-1)) / (1 - r). Why C: a line-core nuisance fit
 * needs the kernels of 4 modes at ~100 bins, where numpy's ~200 calls, not arithmetic, set the time
 * (0.7 ms for 344 numbers).
 */
#include <complex.h>
#include <math.h>
#include <stddef.h>

static const double PI = 3.14159265358979323846;
static const double HANN_C[3] = {-0.25, 0.5, -0.25};
static const double HANN_K[3] = {-1.0, 0.0, 1.0};

/* sum_{m=1}^{L-1} r^m given rl = r^(L-1) */
static double complex geo(double complex r, double complex rl, double L)
{
    const double complex one_minus = 1.0 - r;
    const double n2 = creal(one_minus) * creal(one_minus) + cimag(one_minus) * cimag(one_minus);
    if (n2 < 1e-26) return L - 1.0;  /* |1 - r| < 1e-13 */
    return r * (1.0 - rl) * conj(one_minus) / n2;
}

typedef struct { double complex A[3], S; } hann_t;

static hann_t hann(double complex z, const double complex *theta)
{
    hann_t h;
    h.S = 0.0;
    for (int k = 0; k < 3; ++k) {
        double complex den = 1.0 - z * theta[k];
        double n2 = creal(den) * creal(den) + cimag(den) * cimag(den);
        if (n2 < 1e-24) { den = 1e-12; n2 = 1e-24; }  /* a pole exactly on a bin: step off by round-off */
        h.A[k] = HANN_C[k] * conj(den) / n2;
        h.S += h.A[k];
    }
    return h;
}

/* sum_{n=1}^{L-1} H_n(z1) conj(H_n(z2)) (see spectral._driven) */
static double complex driven(double complex z1, double complex l1, const hann_t *h1, double complex z2,
                             double complex l2, const hann_t *h2, const double complex *theta, double L, int same)
{
    double complex t1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (int k = 0; k < 3; ++k) {
        t1 += h1->A[k] * conj(h2->A[k]);
        s2 += h1->A[k] * geo(conj(z2 * theta[k]), conj(l2 * conj(theta[k])), L);  /* |theta| = 1 */
        if (!same) s3 += h2->A[k] * geo(conj(z1 * theta[k]), conj(l1 * conj(theta[k])), L);
    }
    t1 = L * t1 - h1->S * conj(h2->S);
    const double complex t2 = conj(h2->S) * s2;
    const double complex t3 = same ? conj(t2) : h1->S * conj(s3);
    const double complex t4 = h1->S * conj(h2->S) * geo(z1 * conj(z2), l1 * conj(l2), L);
    return t1 - t2 - t3 + t4;
}

/* mu: nb x m poles (interleaved complex; a pole may differ from bin to bin), b: nb bins (may be
 * fractional), L: samples per segment. Out, each nb x m: ring, ring_image, drv, drv_image (real),
 * cross, ring_cross, amp, amp_image (interleaved complex). */
void pf_kernels(int nb, int m, const double *mu, const double *b, int L, double *ring, double *ring_image,
                double *drv, double *drv_image, double *cross, double *ring_cross, double *amp, double *amp_image)
{
    const double Ld = (double)L;
    double complex theta[3];
    for (int k = 0; k < 3; ++k) theta[k] = cexp(2.0 * PI * I * HANN_K[k] / Ld);
    for (int i = 0; i < nb; ++i) {
        const double complex rot = cexp(-2.0 * PI * I * b[i] / Ld);
        const double complex rot_last = cexp(-2.0 * PI * I * b[i] * ((Ld - 1.0) / Ld));
        for (int j = 0; j < m; ++j) {
            const size_t e = (size_t)i * m + j;
            const double complex p = mu[2 * e] + I * mu[2 * e + 1];
            const double complex z1 = p * rot, z2 = conj(p) * rot;
            /* p^(L-1) in polar form */
            const double rad = exp((Ld - 1.0) * log(cabs(p))), arg = (Ld - 1.0) * carg(p);
            const double complex pl = rad * (cos(arg) + I * sin(arg));
            const double complex l1 = pl * rot_last, l2 = conj(pl) * rot_last;
            const hann_t h1 = hann(z1, theta), h2 = hann(z2, theta);
            const double complex a1 = (1.0 - z1 * l1) * h1.S, a2 = (1.0 - z2 * l2) * h2.S;
            const double d1 = fmax(creal(driven(z1, l1, &h1, z1, l1, &h1, theta, Ld, 1)), 0.0);
            const double d2 = fmax(creal(driven(z2, l2, &h2, z2, l2, &h2, theta, Ld, 1)), 0.0);
            double complex x = driven(z1, l1, &h1, z2, l2, &h2, theta, Ld, 0);
            /* within Cauchy-Schwarz: |cross|^2 <= d1 d2 holds exactly, kept against round-off */
            const double bound = sqrt(d1 * d2), ax = cabs(x);
            if (ax > bound) x = x / fmax(ax, 1e-300) * bound;
            const double complex rc = a1 * conj(a2);
            ring[e] = creal(a1) * creal(a1) + cimag(a1) * cimag(a1);
            ring_image[e] = creal(a2) * creal(a2) + cimag(a2) * cimag(a2);
            drv[e] = d1;
            drv_image[e] = d2;
            cross[2 * e] = creal(x); cross[2 * e + 1] = cimag(x);
            ring_cross[2 * e] = creal(rc); ring_cross[2 * e + 1] = cimag(rc);
            amp[2 * e] = creal(a1); amp[2 * e + 1] = cimag(a1);
            amp_image[2 * e] = creal(a2); amp_image[2 * e + 1] = cimag(a2);
        }
    }
}
