/* peterfmu native model: see peterfmu_model.c. Matrices are row-major. */
#ifndef PETERFMU_MODEL_H
#define PETERFMU_MODEL_H

#include "peterfmu_params.h"

#define PF_MAX_COORDS 8
#define PF_INPUTS 6  /* F_x F_y F_z tau_x tau_y tau_z */
#define PF_OUTPUTS 6 /* x y z theta eta phi */

/* number of generalized coordinates of model 0 (single) or 1 (double) */
int pf_coordinates(int model);

#define PF_SINGULAR_COND 1e12 /* the mass matrix's condition number beyond which the model is refused
                                (peterfmu.model.SINGULAR_COND) */

/* state-space matrices A (2n x 2n), Bs (2n x 6), Cs (6 x 2n) for parameter values v (indexed as in
 * peterfmu_params.h) and the equilibrium q_eq (n, may be NULL); 0 on success, -1 where no
 * equilibrium is found, -2 where the mass matrix is singular (condition number > PF_SINGULAR_COND) */
int pf_assemble(int model, const double *v, double *A, double *Bs, double *Cs, double *q_eq);

/* exact zero-order-hold transition matrices of one step h: Phi (ns x ns), Gam (ns x 6) */
int pf_zoh(int ns, const double *A, const double *B, double h, double *Phi, double *Gam);

#endif
