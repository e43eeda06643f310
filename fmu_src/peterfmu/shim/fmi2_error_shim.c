/* peterfmu: FMI 2.0 co-simulation shim in front of the pythonfmu binary.
 *
 * pythonfmu 0.7.0 turns every Python exception into fmi2Fatal, and a failed
 * do_step into fmi2Discard. A rejected parameter, input or step size is an
 * fmi2Error in the FMI 2.0 standard (the instance may be reset or freed). The
 * Python slave therefore never raises: it logs the reason at error status and
 * sets its Boolean variable "peterfmu_error" (value reference PETERFMU_ERROR_VR).
 * This shim forwards every call to the pythonfmu library next to it
 * (PETERFMU_INNER, loaded once and never unloaded) and, after
 * fmi2ExitInitializationMode and fmi2DoStep, turns a raised flag into fmi2Error.
 * pythonfmu passes the slave's messages to the host only while debug logging is
 * on; the slave logs nothing but rejections, so the shim keeps it on: a host
 * always hears why a call failed. No physics and no state live here.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#ifndef PETERFMU_INNER
#error define PETERFMU_INNER, the file name of the pythonfmu library
#endif
#ifndef PETERFMU_ERROR_VR
#error define PETERFMU_ERROR_VR, the value reference of peterfmu_error
#endif

static void *inner_lib = NULL;

static void *inner(const char *name)
{
    if (inner_lib == NULL) {
        Dl_info info;
        char path[4096];
        if (dladdr((void *)&inner, &info) == 0 || info.dli_fname == NULL) return NULL;
        const char *slash = strrchr(info.dli_fname, '/');
        size_t dir = slash ? (size_t)(slash - info.dli_fname + 1) : 0;
        if (dir + strlen(PETERFMU_INNER) + 1 > sizeof path) return NULL;
        memcpy(path, info.dli_fname, dir);
        strcpy(path + dir, PETERFMU_INNER);
        /* RTLD_NODELETE: the embedded interpreter is finalized once, at process exit */
        inner_lib = dlopen(path, RTLD_NOW | RTLD_LOCAL | RTLD_NODELETE);
        if (inner_lib == NULL) {
            fprintf(stderr, "peterfmu shim: cannot load %s: %s\n", path, dlerror());
            return NULL;
        }
    }
    return dlsym(inner_lib, name);
}

#define FORWARD(ret, fail, name, params, args)                     \
    ret name params                                                \
    {                                                              \
        typedef ret (*fn_t) params;                                \
        static fn_t fn = NULL;                                     \
        if (fn == NULL) fn = (fn_t)inner(#name);                   \
        if (fn == NULL) return fail;                               \
        return fn args;                                            \
    }

static fmi2Status raised(fmi2Component c, fmi2Status status)
{
    static fmi2GetBooleanTYPE *get = NULL;
    const fmi2ValueReference vr = PETERFMU_ERROR_VR;
    fmi2Boolean flag = fmi2False;
    if (status != fmi2OK && status != fmi2Discard) return status;
    if (get == NULL) get = (fmi2GetBooleanTYPE *)inner("fmi2GetBoolean");
    if (get == NULL || get(c, &vr, 1, &flag) != fmi2OK) return fmi2Error;
    return flag ? fmi2Error : status;
}

FORWARD(const char *, "default", fmi2GetTypesPlatform, (void), ())
FORWARD(const char *, "2.0", fmi2GetVersion, (void), ())
FORWARD(fmi2Status, fmi2Error, fmi2SetDebugLogging,
        (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]), (c, fmi2True, n, cat))
FORWARD(fmi2Component, NULL, fmi2Instantiate,
        (fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
         const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging),
        (name, type, guid, res, cb, visible, fmi2True))

void fmi2FreeInstance(fmi2Component c)
{
    static fmi2FreeInstanceTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2FreeInstanceTYPE *)inner("fmi2FreeInstance");
    if (fn != NULL && c != NULL) fn(c);
}

FORWARD(fmi2Status, fmi2Error, fmi2SetupExperiment,
        (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1),
        (c, td, tol, t0, sd, t1))
FORWARD(fmi2Status, fmi2Error, fmi2EnterInitializationMode, (fmi2Component c), (c))
FORWARD(fmi2Status, fmi2Error, fmi2Terminate, (fmi2Component c), (c))
FORWARD(fmi2Status, fmi2Error, fmi2Reset, (fmi2Component c), (c))
FORWARD(fmi2Status, fmi2Error, fmi2GetReal,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetInteger,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetBoolean,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetString,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2SetReal,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2SetInteger,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2SetBoolean,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2SetString,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]), (c, vr, n, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))
FORWARD(fmi2Status, fmi2Error, fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (c, s))
FORWARD(fmi2Status, fmi2Error, fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))
FORWARD(fmi2Status, fmi2Error, fmi2SerializedFMUstateSize,
        (fmi2Component c, fmi2FMUstate s, size_t *n), (c, s, n))
FORWARD(fmi2Status, fmi2Error, fmi2SerializeFMUstate,
        (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n), (c, s, b, n))
FORWARD(fmi2Status, fmi2Error, fmi2DeSerializeFMUstate,
        (fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s), (c, b, n, s))
FORWARD(fmi2Status, fmi2Error, fmi2GetDirectionalDerivative,
        (fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz,
         const fmi2Real dv[], fmi2Real dz[]), (c, u, nu, z, nz, dv, dz))
FORWARD(fmi2Status, fmi2Error, fmi2SetRealInputDerivatives,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]),
        (c, vr, n, o, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetRealOutputDerivatives,
        (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]),
        (c, vr, n, o, v))
FORWARD(fmi2Status, fmi2Error, fmi2CancelStep, (fmi2Component c), (c))
FORWARD(fmi2Status, fmi2Error, fmi2GetStatus,
        (fmi2Component c, const fmi2StatusKind k, fmi2Status *v), (c, k, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetRealStatus,
        (fmi2Component c, const fmi2StatusKind k, fmi2Real *v), (c, k, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetIntegerStatus,
        (fmi2Component c, const fmi2StatusKind k, fmi2Integer *v), (c, k, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetBooleanStatus,
        (fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v), (c, k, v))
FORWARD(fmi2Status, fmi2Error, fmi2GetStringStatus,
        (fmi2Component c, const fmi2StatusKind k, fmi2String *v), (c, k, v))

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    static fmi2ExitInitializationModeTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2ExitInitializationModeTYPE *)inner("fmi2ExitInitializationMode");
    if (fn == NULL) return fmi2Error;
    return raised(c, fn(c));
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_set_prior)
{
    static fmi2DoStepTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2DoStepTYPE *)inner("fmi2DoStep");
    if (fn == NULL) return fmi2Error;
    return raised(c, fn(c, t, h, no_set_prior));
}
