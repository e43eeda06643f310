/* peterfmu native FMU, FMI 2.0 co-simulation and model exchange: a thin shell over peterfmu_model.c.
 *
 * Value references: parameters 0 .. PF_NPARAMS-1 (table order; paper_eq1 is the one Boolean),
 * inputs F_x .. tau_z at VR_IN .. VR_IN+5, outputs x .. phi at VR_OUT .. VR_OUT+5, and for model
 * exchange the continuous states [q, q'] at VR_STATE .. and their derivatives at VR_DER ...
 * Stepping is exact for inputs held over a step: x <- Phi(h) x + Gam(h) u, with (Phi, Gam)
 * cached by h rounded to 9 significant digits (as peterfmu.statespace does).
 * Bad parameters, non-finite inputs, negative steps and calls out of order return fmi2Error with a
 * log message naming the thing, its value and what is allowed; nothing aborts the host.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "peterfmu_model.h"

#define VR_IN PF_NPARAMS
#define VR_OUT (PF_NPARAMS + PF_INPUTS)
#define VR_STATE (VR_OUT + PF_OUTPUTS)
#define VR_DER (VR_STATE + PF_NSTATES)
#define NS (2 * PF_MAX_COORDS)

#define PF_STATE_MAGIC (0x50464d5500000000ull + 65536u * PF_NPARAMS + 256u * PF_MODEL + NS) /* an instance or state of this model */

typedef struct {
    unsigned long long magic;
    fmi2CallbackFunctions cb;
    char name[256];
    double v[PF_NPARAMS];
    int set[PF_NPARAMS];
    double u[PF_INPUTS], y[PF_OUTPUTS], x[NS];
    double A[NS * NS], B[NS * PF_INPUTS], C[PF_OUTPUTS * NS];
    double Phi[NS * NS], Gam[NS * PF_INPUTS], h_key, h_last, time;
    int ns, have_h, initialized, me, dirty;
    void (*log3)(void *env, int status, const char *category, const char *message); /* FMI 3.0 host */
    void *env3;
} Inst;

static void derivatives(const Inst *c, double *dx)
{ /* x' = A x + B u */
    for (int i = 0; i < c->ns; i++) {
        double s = 0.0;
        for (int j = 0; j < c->ns; j++) s += c->A[i * c->ns + j] * c->x[j];
        for (int j = 0; j < PF_INPUTS; j++) s += c->B[i * PF_INPUTS + j] * c->u[j];
        dx[i] = s;
    }
}

static void logf_(Inst *c, fmi2Status st, const char *fmt, ...)
{
    char msg[1024];
    va_list a;
    va_start(a, fmt);
    vsnprintf(msg, sizeof msg, fmt, a);
    va_end(a);
    if (c->log3) c->log3(c->env3, (int)st, st == fmi2OK ? "logAll" : "logStatusError", msg);
    else if (c->cb.logger) c->cb.logger(c->cb.componentEnvironment, c->name, st,
                                        st == fmi2OK ? "logAll" : "logStatusError", "%s", msg);
}

static void outputs(Inst *c)
{
    for (int i = 0; i < PF_OUTPUTS; i++) {
        double s = 0.0;
        for (int j = 0; j < c->ns; j++) s += c->C[i * c->ns + j] * c->x[j];
        c->y[i] = s;
    }
}

static int check_value(Inst *c, int i, double value)
{ /* the table's allowed range (parameters.Param.check) */
    const PfParam *p = &PF_TABLE[i];
    if (p->is_bool) return 0;
    if (!isfinite(value)) {
        logf_(c, fmi2Error, "%s: parameter %s = %g is not finite: allowed %s%g, %g%s %s", c->name, p->name, value,
              p->lower_open ? "(" : "[", p->lower, p->upper, p->upper_open ? ")" : "]", p->unit);
        return -1;
    }
    int low = p->lower_open ? value <= p->lower : value < p->lower;
    int high = p->upper_open ? value >= p->upper : value > p->upper;
    if (low || high) {
        logf_(c, fmi2Error, "%s: parameter %s = %.17g [%s] is out of range: allowed %s%g, %g%s %s", c->name, p->name,
              value, p->unit, p->lower_open ? "(" : "[", p->lower, p->upper, p->upper_open ? ")" : "]", p->unit);
        return -1;
    }
    return 0;
}

static int check_all(Inst *c)
{
    for (int i = 0; i < PF_NPARAMS; i++)
        if (check_value(c, i, c->v[i]) != 0) return -1;
    static const char *pre[2] = {"", "a_"};
    int ix[2][3] = {{PF_I11, PF_I22, PF_I33},
#ifdef PF_a_I11
                    {PF_a_I11, PF_a_I22, PF_a_I33}
#else
                    {-1, -1, -1}
#endif
    };
    static const char *nm[3] = {"I11", "I22", "I33"};
    for (int b = 0; b < 2; b++) {
        if (ix[b][0] < 0) continue;
        for (int k = 0; k < 3; k++) {
            double others = c->v[ix[b][(k + 1) % 3]] + c->v[ix[b][(k + 2) % 3]];
            if (c->v[ix[b][k]] > others * (1 + 1e-12)) {
                logf_(c, fmi2Error, "%s: parameter %s%s = %.17g [kg.m2] exceeds the sum of the other two principal "
                      "moments (%.17g): allowed %s%s <= %s%s + %s%s (a rigid body's triangle inequality)", c->name,
                      pre[b], nm[k], c->v[ix[b][k]], others, pre[b], nm[k], pre[b], nm[(k + 1) % 3], pre[b],
                      nm[(k + 2) % 3]);
                return -1;
            }
        }
    }
    if (c->v[PF_l_c] <= c->v[PF_l0]) {
        logf_(c, fmi2Error, "%s: parameter l_c = %.17g [m] is above the fibre's lower clamp: allowed l_c > l0 = %.17g m",
              c->name, c->v[PF_l_c], c->v[PF_l0]);
        return -1;
    }
    return 0;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging)
{
    (void)guid; (void)res; (void)visible; (void)logging;
    Inst *c = calloc(1, sizeof *c);
    if (c != NULL) c->magic = PF_STATE_MAGIC;
    if (!c) return NULL;
    if (cb) c->cb = *cb;
    snprintf(c->name, sizeof c->name, "%s", name ? name : "instance");
    for (int i = 0; i < PF_NPARAMS; i++) c->v[i] = PF_TABLE[i].start;
    c->ns = 2 * pf_coordinates(PF_MODEL);
    c->me = type == fmi2ModelExchange;
    return c;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[])
{
    (void)c; (void)on; (void)n; (void)cat;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1)
{
    (void)c; (void)td; (void)tol; (void)t0; (void)sd; (void)t1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }

static fmi2Status build_checked(Inst *c);

/* the model of the parameters as set, its start state and outputs; the effective l_c is kept only
 * when `commit` (initialization), so that outputs read before it leave a "follow" l_c following */
static fmi2Status build(Inst *c, int commit)
{
    int follow = c->v[PF_l_c] == 0.0;
    if (follow) c->v[PF_l_c] = c->v[PF_l0] + c->v[PF_l1]; /* 0 (its start): l_c follows l0 + l1 */
    fmi2Status st = build_checked(c);
    if (follow && !commit) c->v[PF_l_c] = 0.0;
    return st;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Inst *c = comp;
    c->initialized = 0;
    if (build(c, 1) != fmi2OK) return fmi2Error;
    c->have_h = 0;
    c->initialized = 1;
    return fmi2OK;
}

static fmi2Status build_checked(Inst *c)
{
    if (check_all(c) != 0) return fmi2Error;
    int rc = pf_assemble(PF_MODEL, c->v, c->A, c->B, c->C, NULL);
    if (rc == -2) {
        char masses[256] = "";
        static const char *const names[] = {"m", "I11", "I22", "I33", "a_m", "a_I11", "a_I22", "a_I33"};
        for (int k = 0; k < (PF_MODEL == 0 ? 4 : 8); k++)
            for (int i = 0; i < PF_NPARAMS; i++)
                if (!strcmp(PF_TABLE[i].name, names[k]))
                    snprintf(masses + strlen(masses), sizeof masses - strlen(masses), "%s%s = %g", *masses ? ", " : "",
                             names[k], c->v[i]);
        logf_(c, fmi2Error, "%s: the model is singular at these values (%s; mass matrix condition number above "
              "%g): allowed masses and inertias that keep it below", c->name, masses, PF_SINGULAR_COND);
        return fmi2Error;
    }
    if (rc != 0) {
        logf_(c, fmi2Error, "%s: no static equilibrium found near the untilted pendulum", c->name);
        return fmi2Error;
    }
    int n = c->ns / 2;
    static const char *base[4] = {"theta", "eta", "phi", "delta"};
    memset(c->x, 0, sizeof c->x);
    for (int k = 0; k < n; k++) { /* start values: coordinates, then rates (fmu.py) */
        int body = k / 4, b = k % 4;
        char q0[64], q1[64];
        snprintf(q0, sizeof q0, "%s%s_start", (n == 8 && body == 0) ? "a_" : "", base[b]);
        snprintf(q1, sizeof q1, "%s%s_dot_start", (n == 8 && body == 0) ? "a_" : "", base[b]);
        for (int i = 0; i < PF_NPARAMS; i++) {
            if (!strcmp(PF_TABLE[i].name, q0)) c->x[k] = c->v[i];
            if (!strcmp(PF_TABLE[i].name, q1)) c->x[n + k] = c->v[i];
        }
    }
    outputs(c);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component comp)
{
    Inst *c = comp;
    for (int i = 0; i < PF_NPARAMS; i++) { c->v[i] = PF_TABLE[i].start; c->set[i] = 0; }
    memset(c->u, 0, sizeof c->u);
    memset(c->x, 0, sizeof c->x);
    memset(c->y, 0, sizeof c->y);
    c->initialized = c->have_h = 0;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    Inst *c = comp;
    int built = c->initialized; /* before initialization the outputs are the start state's: built once */
    for (size_t i = 0; i < n; i++) {
        unsigned r = vr[i];
        if (r < PF_NPARAMS) value[i] = (r == PF_l_c && c->v[r] == 0.0) ? c->v[PF_l0] + c->v[PF_l1] : c->v[r];
        else if (r < VR_OUT) value[i] = c->u[r - VR_IN];
        else if (r < VR_OUT + PF_OUTPUTS) {
            if (!built) {
                if (build(c, 0) != fmi2OK) return fmi2Error;
                built = 1;
            }
            if (c->dirty) { outputs(c); c->dirty = 0; } /* model exchange: states set since */
            value[i] = c->y[r - VR_OUT];
        }
        else if (r < VR_DER) value[i] = c->x[r - VR_STATE];
        else if (r < VR_DER + PF_NSTATES) { double dx[NS]; derivatives(c, dx); value[i] = dx[r - VR_DER]; }
        else {
            logf_(c, fmi2Error, "%s: value reference %u is unknown: allowed 0 .. %d", c->name, r, VR_DER + PF_NSTATES - 1);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Real value[])
{
    Inst *c = comp;
    for (size_t i = 0; i < n; i++) {
        unsigned r = vr[i];
        if (r < PF_NPARAMS && !PF_TABLE[r].is_bool && c->initialized) {
            logf_(c, fmi2Error, "%s: %s is a fixed parameter: set it before fmi2ExitInitializationMode (or after "
                  "fmi2Reset)", c->name, PF_TABLE[r].name);
            return fmi2Error;
        } else if (r < PF_NPARAMS && !PF_TABLE[r].is_bool) {
            c->v[r] = value[i];
            c->set[r] = 1;
        } else if (r >= VR_IN && r < VR_OUT) {
            c->u[r - VR_IN] = value[i];
        } else {
            logf_(c, fmi2Error, "%s: value reference %u cannot be set as a Real", c->name, r);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[])
{
    Inst *c = comp;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= PF_NPARAMS || !PF_TABLE[vr[i]].is_bool) {
            logf_(c, fmi2Error, "%s: value reference %u is not a Boolean", c->name, vr[i]);
            return fmi2Error;
        }
        value[i] = c->v[vr[i]] != 0.0;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[])
{
    Inst *c = comp;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= PF_NPARAMS || !PF_TABLE[vr[i]].is_bool) {
            logf_(c, fmi2Error, "%s: value reference %u is not a Boolean", c->name, vr[i]);
            return fmi2Error;
        }
        if (c->initialized) {
            logf_(c, fmi2Error, "%s: %s is a fixed parameter: set it before fmi2ExitInitializationMode (or after "
                  "fmi2Reset)", c->name, PF_TABLE[vr[i]].name);
            return fmi2Error;
        }
        c->v[vr[i]] = value[i] ? 1.0 : 0.0;
        c->set[vr[i]] = 1;
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[])
{ (void)vr; (void)v; if (n) { logf_(c, fmi2Error, "%s: the FMU has no Integer variable", ((Inst *)c)->name); return fmi2Error; } return fmi2OK; }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[])
{ (void)vr; (void)v; if (n) { logf_(c, fmi2Error, "%s: the FMU has no Integer variable", ((Inst *)c)->name); return fmi2Error; } return fmi2OK; }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[])
{ (void)vr; (void)v; if (n) { logf_(c, fmi2Error, "%s: the FMU has no String variable", ((Inst *)c)->name); return fmi2Error; } return fmi2OK; }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[])
{ (void)vr; (void)v; if (n) { logf_(c, fmi2Error, "%s: the FMU has no String variable", ((Inst *)c)->name); return fmi2Error; } return fmi2OK; }

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real t, fmi2Real h, fmi2Boolean no_prior)
{
    Inst *c = comp;
    (void)no_prior;
    if (!c->initialized) {
        logf_(c, fmi2Error, "%s: fmi2DoStep called before a successful initialization", c->name);
        return fmi2Error;
    }
    if (!(h >= 0.0) || !isfinite(h)) {
        logf_(c, fmi2Error, "%s: communication step size = %g s: allowed a finite step >= 0", c->name, h);
        return fmi2Error;
    }
    for (int i = 0; i < PF_INPUTS; i++)
        if (!isfinite(c->u[i])) {
            logf_(c, fmi2Error, "%s: input %d = %g at t = %g s: allowed finite values", c->name, i, c->u[i], t);
            return fmi2Error;
        }
    if (!c->have_h || h != c->h_last) { /* a new step size, or the host's round-off of the old one */
        char key[32];
        snprintf(key, sizeof key, "%.8e", h); /* 9 significant digits, as peterfmu.statespace */
        double hk = atof(key);
        c->h_last = h;
        if (c->have_h && hk == c->h_key) goto step;
        if (pf_zoh(c->ns, c->A, c->B, h, c->Phi, c->Gam) != 0) {
            logf_(c, fmi2Error, "%s: transition matrix of step %g s failed", c->name, h);
            return fmi2Error;
        }
        c->h_key = hk;
        c->have_h = 1;
    }
step:;
    double xn[NS];
    for (int i = 0; i < c->ns; i++) {
        double s = 0.0;
        for (int j = 0; j < c->ns; j++) s += c->Phi[i * c->ns + j] * c->x[j];
        for (int j = 0; j < PF_INPUTS; j++) s += c->Gam[i * PF_INPUTS + j] * c->u[j];
        xn[i] = s;
    }
    memcpy(c->x, xn, sizeof(double) * c->ns);
    c->time = t + h;
    outputs(c);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { (void)c; (void)k; (void)v; return fmi2Discard; }

/* FMU state: a copy of the whole instance (the callbacks stay the instance's own) */
fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *s)
{
    Inst *copy = *s ? (Inst *)*s : malloc(sizeof(Inst));
    if (!copy) return fmi2Error;
    memcpy(copy, comp, sizeof(Inst));
    *s = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate s)
{
    Inst *c = comp;
    if (s == NULL || ((const Inst *)s)->magic != PF_STATE_MAGIC) {
        logf_(c, fmi2Error, "%s: not an FMU state of this model", c->name);
        return fmi2Error;
    }
    /* the state's numbers only: this instance keeps its own name and callbacks (FMI 2.0 and 3.0
     * loggers), which in a copy may belong to an instance freed since or to another process */
    fmi2CallbackFunctions cb = c->cb;
    char name[256];
    void (*log3)(void *, int, const char *, const char *) = c->log3;
    void *env3 = c->env3;
    memcpy(name, c->name, sizeof name);
    memcpy(c, s, sizeof(Inst));
    c->cb = cb;
    c->log3 = log3;
    c->env3 = env3;
    memcpy(c->name, name, sizeof name);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void)c;
    free(*s);
    *s = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { (void)c; (void)s; *n = sizeof(Inst); return fmi2OK; }

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{
    if (n < sizeof(Inst)) { logf_(c, fmi2Error, "%s: serialization buffer too small", ((Inst *)c)->name); return fmi2Error; }
    memcpy(b, s, sizeof(Inst));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
{
    if (n != sizeof(Inst)) { logf_(c, fmi2Error, "%s: serialized state of %zu bytes: allowed %zu", ((Inst *)c)->name, n, sizeof(Inst)); return fmi2Error; }
    if (((const Inst *)b)->magic != PF_STATE_MAGIC) {
        logf_(c, fmi2Error, "%s: not a serialized state of this model", ((Inst *)c)->name);
        return fmi2Error;
    }
    Inst *copy = malloc(sizeof(Inst));
    if (!copy) return fmi2Error;
    memcpy(copy, b, sizeof(Inst));
    memset(&copy->cb, 0, sizeof copy->cb); /* pointers of the process that wrote it: never used */
    copy->log3 = NULL;
    copy->env3 = NULL;
    *s = copy;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[])
{ (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; logf_(c, fmi2Error, "%s: directional derivatives are not provided", ((Inst *)c)->name); return fmi2Error; }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[])
{ (void)vr; (void)n; (void)o; (void)v; logf_(c, fmi2Error, "%s: input derivatives are not supported", ((Inst *)c)->name); return fmi2Error; }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[])
{ (void)vr; (void)n; (void)o; (void)v; logf_(c, fmi2Error, "%s: output derivatives are not supported", ((Inst *)c)->name); return fmi2Error; }

/* ---------------------------------------------------------------- model exchange */

fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info)
{
    (void)c;
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean no_prior, fmi2Boolean *enter_event,
                                       fmi2Boolean *terminate)
{
    (void)c; (void)no_prior;
    *enter_event = fmi2False;
    *terminate = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real t) { ((Inst *)comp)->time = t; return fmi2OK; }

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t n)
{
    Inst *c = comp;
    if ((int)n != c->ns) {
        logf_(c, fmi2Error, "%s: %zu continuous states set: allowed %d", c->name, n, c->ns);
        return fmi2Error;
    }
    for (size_t i = 0; i < n; i++)
        if (!isfinite(x[i])) {
            logf_(c, fmi2Error, "%s: continuous state %zu = %g: allowed finite values", c->name, i, x[i]);
            return fmi2Error;
        }
    memcpy(c->x, x, sizeof(double) * n);
    c->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real dx[], size_t n)
{
    Inst *c = comp;
    if ((int)n != c->ns) {
        logf_(c, fmi2Error, "%s: %zu derivatives asked: allowed %d", c->name, n, c->ns);
        return fmi2Error;
    }
    for (int i = 0; i < PF_INPUTS; i++)
        if (!isfinite(c->u[i])) {
            logf_(c, fmi2Error, "%s: input %d = %g: allowed finite values", c->name, i, c->u[i]);
            return fmi2Error;
        }
    derivatives(c, dx);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { (void)c; (void)z; return n ? fmi2Error : fmi2OK; }

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t n)
{
    Inst *c = comp;
    if ((int)n != c->ns) {
        logf_(c, fmi2Error, "%s: %zu continuous states asked: allowed %d", c->name, n, c->ns);
        return fmi2Error;
    }
    memcpy(x, c->x, sizeof(double) * n);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x[], size_t n)
{
    Inst *c = comp;
    if ((int)n != c->ns) {
        logf_(c, fmi2Error, "%s: %zu nominals asked: allowed %d", c->name, n, c->ns);
        return fmi2Error;
    }
    memcpy(x, PF_NOMINALS, sizeof(double) * n);  /* generated: the states' magnitudes, not 1 */
    return fmi2OK;
}
