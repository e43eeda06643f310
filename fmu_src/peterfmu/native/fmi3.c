/* peterfmu native FMU, FMI 3.0 co-simulation: the FMI 2.0 implementation (fmi2.c, included here
 * so that both share one instance type and one code path) behind the FMI 3.0 API. Value
 * references are those of the FMI 2.0 FMU; VR_TIME is the independent variable FMI 3.0 requires.
 * Functions of the FMI 3.0 API this co-simulation FMU has no use for return fmi3Error with a message.
 */
#include "fmi2.c"

#include "fmi3Functions.h"

#define VR_TIME (VR_DER + PF_NSTATES)

typedef void (*log3_t)(void *, int, const char *, const char *);

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance i, fmi3Boolean on, size_t n, const fmi3String cat[])
{ (void)i; (void)on; (void)n; (void)cat; return fmi3OK; }

fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                          fmi3Boolean logging, fmi3InstanceEnvironment env, fmi3LogMessageCallback log)
{
    (void)token; (void)res; (void)visible; (void)logging;
    if (log) log(env, fmi3Error, "logStatusError", "this FMI 3.0 FMU implements co-simulation only");
    (void)name;
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                         fmi3Boolean logging, fmi3Boolean event_mode, fmi3Boolean early_return,
                                         const fmi3ValueReference req[], size_t nreq, fmi3InstanceEnvironment env,
                                         fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback update)
{
    (void)token; (void)req; (void)nreq; (void)update; (void)early_return;
    if (event_mode) {
        if (log) log(env, fmi3Error, "logStatusError", "event mode is not supported: allowed eventModeUsed = false");
        return NULL;
    }
    Inst *c = fmi2Instantiate(name, fmi2CoSimulation, "", res, NULL, visible, logging);
    if (!c) return NULL;
    c->log3 = (log3_t)log;
    c->env3 = env;
    return c;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                               fmi3Boolean logging, fmi3InstanceEnvironment env, fmi3LogMessageCallback log,
                                               fmi3ClockUpdateCallback cu, fmi3LockPreemptionCallback lp,
                                               fmi3UnlockPreemptionCallback up)
{
    (void)name; (void)token; (void)res; (void)visible; (void)logging; (void)cu; (void)lp; (void)up;
    if (log) log(env, fmi3Error, "logStatusError", "scheduled execution is not supported");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance i) { fmi2FreeInstance(i); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance i, fmi3Boolean td, fmi3Float64 tol, fmi3Float64 t0,
                                       fmi3Boolean sd, fmi3Float64 t1)
{
    (void)td; (void)tol; (void)sd; (void)t1;
    ((Inst *)i)->time = t0;
    return (fmi3Status)fmi2EnterInitializationMode(i);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance i) { return (fmi3Status)fmi2ExitInitializationMode(i); }
fmi3Status fmi3Terminate(fmi3Instance i) { return (fmi3Status)fmi2Terminate(i); }
fmi3Status fmi3Reset(fmi3Instance i) { return (fmi3Status)fmi2Reset(i); }

fmi3Status fmi3GetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Float64 v[], size_t nv)
{
    if (nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) {
        if (vr[k] == VR_TIME) v[k] = ((Inst *)i)->time;
        else if (fmi2GetReal(i, &vr[k], 1, &v[k]) != fmi2OK) return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Float64 v[], size_t nv)
{
    if (nv != n) return fmi3Error;
    return (fmi3Status)fmi2SetReal(i, vr, n, v);
}

fmi3Status fmi3GetBoolean(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Boolean v[], size_t nv)
{
    if (nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) {
        fmi2Boolean b;
        if (fmi2GetBoolean(i, &vr[k], 1, &b) != fmi2OK) return fmi3Error;
        v[k] = b != fmi2False;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Boolean v[], size_t nv)
{
    if (nv != n) return fmi3Error;
    for (size_t k = 0; k < n; k++) {
        fmi2Boolean b = v[k] ? fmi2True : fmi2False;
        if (fmi2SetBoolean(i, &vr[k], 1, &b) != fmi2OK) return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3DoStep(fmi3Instance i, fmi3Float64 t, fmi3Float64 h, fmi3Boolean no_prior, fmi3Boolean *event,
                      fmi3Boolean *terminate, fmi3Boolean *early, fmi3Float64 *last)
{
    fmi2Status s = fmi2DoStep(i, t, h, no_prior);
    *event = fmi3False;
    *terminate = fmi3False;
    *early = fmi3False;
    *last = s == fmi2OK ? t + h : t;
    return (fmi3Status)s;
}

fmi3Status fmi3GetFMUState(fmi3Instance i, fmi3FMUState *s) { return (fmi3Status)fmi2GetFMUstate(i, s); }
fmi3Status fmi3SetFMUState(fmi3Instance i, fmi3FMUState s) { return (fmi3Status)fmi2SetFMUstate(i, s); }
fmi3Status fmi3FreeFMUState(fmi3Instance i, fmi3FMUState *s) { return (fmi3Status)fmi2FreeFMUstate(i, s); }
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance i, fmi3FMUState s, size_t *n)
{ return (fmi3Status)fmi2SerializedFMUstateSize(i, s, n); }
fmi3Status fmi3SerializeFMUState(fmi3Instance i, fmi3FMUState s, fmi3Byte b[], size_t n)
{ return (fmi3Status)fmi2SerializeFMUstate(i, s, (fmi2Byte *)b, n); }
fmi3Status fmi3DeserializeFMUState(fmi3Instance i, const fmi3Byte b[], size_t n, fmi3FMUState *s)
{ return (fmi3Status)fmi2DeSerializeFMUstate(i, (const fmi2Byte *)b, n, s); }

static fmi3Status unsupported(fmi3Instance i, const char *what)
{
    logf_((Inst *)i, fmi2Error, "%s: %s is not supported by this co-simulation FMU", ((Inst *)i)->name, what);
    return fmi3Error;
}

#define NOT_TYPED(T, name) \
    fmi3Status name(fmi3Instance i, const fmi3ValueReference vr[], size_t n, T v[], size_t nv) \
    { (void)vr; (void)n; (void)v; (void)nv; return unsupported(i, #name); }
NOT_TYPED(fmi3Float32, fmi3GetFloat32)
NOT_TYPED(fmi3Int8, fmi3GetInt8)
NOT_TYPED(fmi3UInt8, fmi3GetUInt8)
NOT_TYPED(fmi3Int16, fmi3GetInt16)
NOT_TYPED(fmi3UInt16, fmi3GetUInt16)
NOT_TYPED(fmi3Int32, fmi3GetInt32)
NOT_TYPED(fmi3UInt32, fmi3GetUInt32)
NOT_TYPED(fmi3Int64, fmi3GetInt64)
NOT_TYPED(fmi3UInt64, fmi3GetUInt64)
NOT_TYPED(fmi3String, fmi3GetString)
NOT_TYPED(const fmi3Float32, fmi3SetFloat32)
NOT_TYPED(const fmi3Int8, fmi3SetInt8)
NOT_TYPED(const fmi3UInt8, fmi3SetUInt8)
NOT_TYPED(const fmi3Int16, fmi3SetInt16)
NOT_TYPED(const fmi3UInt16, fmi3SetUInt16)
NOT_TYPED(const fmi3Int32, fmi3SetInt32)
NOT_TYPED(const fmi3UInt32, fmi3SetUInt32)
NOT_TYPED(const fmi3Int64, fmi3SetInt64)
NOT_TYPED(const fmi3UInt64, fmi3SetUInt64)
NOT_TYPED(const fmi3String, fmi3SetString)

fmi3Status fmi3GetBinary(fmi3Instance i, const fmi3ValueReference vr[], size_t n, size_t sizes[], fmi3Binary v[], size_t nv)
{ (void)vr; (void)n; (void)sizes; (void)v; (void)nv; return unsupported(i, "fmi3GetBinary"); }
fmi3Status fmi3SetBinary(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const size_t sizes[],
                         const fmi3Binary v[], size_t nv)
{ (void)vr; (void)n; (void)sizes; (void)v; (void)nv; return unsupported(i, "fmi3SetBinary"); }
fmi3Status fmi3GetClock(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Clock v[])
{ (void)vr; (void)n; (void)v; return unsupported(i, "fmi3GetClock"); }
fmi3Status fmi3SetClock(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Clock v[])
{ (void)vr; (void)n; (void)v; return unsupported(i, "fmi3SetClock"); }
fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance i, fmi3ValueReference vr, size_t *n)
{ (void)vr; (void)n; return unsupported(i, "fmi3GetNumberOfVariableDependencies"); }
fmi3Status fmi3GetVariableDependencies(fmi3Instance i, fmi3ValueReference dep, size_t ei[], fmi3ValueReference in[],
                                       size_t ii[], fmi3DependencyKind k[], size_t n)
{ (void)dep; (void)ei; (void)in; (void)ii; (void)k; (void)n; return unsupported(i, "fmi3GetVariableDependencies"); }
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance i, const fmi3ValueReference u[], size_t nu, const fmi3ValueReference k[],
                                        size_t nk, const fmi3Float64 s[], size_t ns, fmi3Float64 d[], size_t nd)
{ (void)u; (void)nu; (void)k; (void)nk; (void)s; (void)ns; (void)d; (void)nd; return unsupported(i, "fmi3GetDirectionalDerivative"); }
fmi3Status fmi3GetAdjointDerivative(fmi3Instance i, const fmi3ValueReference u[], size_t nu, const fmi3ValueReference k[],
                                    size_t nk, const fmi3Float64 s[], size_t ns, fmi3Float64 d[], size_t nd)
{ (void)u; (void)nu; (void)k; (void)nk; (void)s; (void)ns; (void)d; (void)nd; return unsupported(i, "fmi3GetAdjointDerivative"); }
fmi3Status fmi3EnterConfigurationMode(fmi3Instance i) { return unsupported(i, "configuration mode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance i) { return unsupported(i, "configuration mode"); }
fmi3Status fmi3GetIntervalDecimal(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Float64 iv[],
                                  fmi3IntervalQualifier q[])
{ (void)vr; (void)n; (void)iv; (void)q; return unsupported(i, "clocks"); }
fmi3Status fmi3GetIntervalFraction(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3UInt64 c[], fmi3UInt64 r[],
                                   fmi3IntervalQualifier q[])
{ (void)vr; (void)n; (void)c; (void)r; (void)q; return unsupported(i, "clocks"); }
fmi3Status fmi3GetShiftDecimal(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3Float64 s[])
{ (void)vr; (void)n; (void)s; return unsupported(i, "clocks"); }
fmi3Status fmi3GetShiftFraction(fmi3Instance i, const fmi3ValueReference vr[], size_t n, fmi3UInt64 c[], fmi3UInt64 r[])
{ (void)vr; (void)n; (void)c; (void)r; return unsupported(i, "clocks"); }
fmi3Status fmi3SetIntervalDecimal(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Float64 iv[])
{ (void)vr; (void)n; (void)iv; return unsupported(i, "clocks"); }
fmi3Status fmi3SetIntervalFraction(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3UInt64 c[],
                                   const fmi3UInt64 r[])
{ (void)vr; (void)n; (void)c; (void)r; return unsupported(i, "clocks"); }
fmi3Status fmi3SetShiftDecimal(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Float64 s[])
{ (void)vr; (void)n; (void)s; return unsupported(i, "clocks"); }
fmi3Status fmi3SetShiftFraction(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3UInt64 c[],
                                const fmi3UInt64 r[])
{ (void)vr; (void)n; (void)c; (void)r; return unsupported(i, "clocks"); }
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance i) { return unsupported(i, "event mode"); }
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance i, fmi3Boolean *a, fmi3Boolean *b, fmi3Boolean *c, fmi3Boolean *d,
                                    fmi3Boolean *e, fmi3Float64 *f)
{ (void)a; (void)b; (void)c; (void)d; (void)e; (void)f; return unsupported(i, "event mode"); }
fmi3Status fmi3EnterEventMode(fmi3Instance i) { return unsupported(i, "event mode"); }
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance i) { return unsupported(i, "model exchange"); }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance i, fmi3Boolean np, fmi3Boolean *e, fmi3Boolean *t)
{ (void)np; (void)e; (void)t; return unsupported(i, "model exchange"); }
fmi3Status fmi3SetTime(fmi3Instance i, fmi3Float64 t) { (void)t; return unsupported(i, "model exchange"); }
fmi3Status fmi3SetContinuousStates(fmi3Instance i, const fmi3Float64 x[], size_t n)
{ (void)x; (void)n; return unsupported(i, "model exchange"); }
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance i, fmi3Float64 d[], size_t n)
{ (void)d; (void)n; return unsupported(i, "model exchange"); }
fmi3Status fmi3GetEventIndicators(fmi3Instance i, fmi3Float64 z[], size_t n)
{ (void)z; (void)n; return unsupported(i, "model exchange"); }
fmi3Status fmi3GetContinuousStates(fmi3Instance i, fmi3Float64 x[], size_t n)
{ (void)x; (void)n; return unsupported(i, "model exchange"); }
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance i, fmi3Float64 x[], size_t n)
{ (void)x; (void)n; return unsupported(i, "model exchange"); }
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance i, size_t *n) { *n = 0; (void)i; return fmi3OK; }
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance i, size_t *n) { *n = 0; (void)i; return fmi3OK; }
fmi3Status fmi3EnterStepMode(fmi3Instance i) { return unsupported(i, "event mode"); }
fmi3Status fmi3GetOutputDerivatives(fmi3Instance i, const fmi3ValueReference vr[], size_t n, const fmi3Int32 o[],
                                    fmi3Float64 v[], size_t nv)
{ (void)vr; (void)n; (void)o; (void)v; (void)nv; return unsupported(i, "output derivatives"); }
fmi3Status fmi3ActivateModelPartition(fmi3Instance i, fmi3ValueReference c, fmi3Float64 t)
{ (void)c; (void)t; return unsupported(i, "scheduled execution"); }
