/* Eigen-decomposition of a symmetric matrix by cyclic Jacobi rotations, shared by the native model
 * (the mass matrix's condition) and the likelihood's loop (the covariance's excess). */
#ifndef PF_JACOBI_H
#define PF_JACOBI_H

#include <math.h>

/* a (m x m, row-major, destroyed) = V diag(w) V': w its eigenvalues, V (may be NULL) their
 * orthonormal eigenvectors as columns; sweeps until the off-diagonal squares are below tol times
 * the diagonal's */
static void pf_jacobi(double *a, int m, double tol, double *w, double *V)
{
    if (V) {
        for (int i = 0; i < m * m; i++) V[i] = 0.0;
        for (int i = 0; i < m; i++) V[i * m + i] = 1.0;
    }
    for (int sweep = 0; sweep < 60; sweep++) {
        double off = 0.0, diag = 0.0;
        for (int i = 0; i < m; i++) {
            diag += a[i * m + i] * a[i * m + i];
            for (int j = i + 1; j < m; j++) off += a[i * m + j] * a[i * m + j];
        }
        if (!(off > tol * diag)) break;
        for (int p = 0; p < m; p++)
            for (int q = p + 1; q < m; q++) {
                double apq = a[p * m + q];
                if (apq == 0.0) continue;
                double theta = (a[q * m + q] - a[p * m + p]) / (2.0 * apq);
                double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
                double c = 1.0 / sqrt(t * t + 1.0), sn = t * c;
                for (int k = 0; k < m; k++) { /* columns p, q */
                    double akp = a[k * m + p], akq = a[k * m + q];
                    a[k * m + p] = c * akp - sn * akq;
                    a[k * m + q] = sn * akp + c * akq;
                }
                for (int k = 0; k < m; k++) { /* rows p, q */
                    double apk = a[p * m + k], aqk = a[q * m + k];
                    a[p * m + k] = c * apk - sn * aqk;
                    a[q * m + k] = sn * apk + c * aqk;
                }
                if (V)
                    for (int k = 0; k < m; k++) {
                        double vkp = V[k * m + p], vkq = V[k * m + q];
                        V[k * m + p] = c * vkp - sn * vkq;
                        V[k * m + q] = sn * vkp + c * vkq;
                    }
            }
    }
    for (int i = 0; i < m; i++) w[i] = a[i * m + i];
}

#endif
