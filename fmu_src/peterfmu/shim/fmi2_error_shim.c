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
 * always hears why a call failed.
 *
 * The host's logger is never handed to pythonfmu. pythonfmu 0.7.0 keeps the
 * pointer to the callbacks struct and can route a later instance's messages
 * through an earlier instance's callbacks; once the host has released those
 * (fmpy does when simulate_fmu raises), the next message crashes the process.
 * pythonfmu only ever sees a callbacks struct of the shim's that is never freed
 * (one small record per instantiation) and shim_logger, which lives as long as
 * the process (this library pins itself). shim_logger passes a message on only
 * to a live instance's logger, formatted and with "%s". No physics and no
 * model state live here.
 *
 * What the standard forbids is refused here, with fmi2Error and a message, before pythonfmu sees
 * it (pythonfmu raises, which is fmi2Fatal, and a corrupt state corrupted its instance): a value
 * reference the FMU does not have or of another type, a set on an output, a set of a fixed
 * parameter after initialization, and an FMU state that is not one of this model's. The variables' table and the model's tag come from
 * peterfmu_shim.h, written by peterfmu build from the modelDescription. FMU states are wrapped
 * (a magic number and the tag before pythonfmu's pointer); serialized states carry a header
 * (magic, tag, length, checksum) before pythonfmu's bytes.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#ifndef PETERFMU_INNER
#include "peterfmu_shim.h" /* written by peterfmu build beside this file (sources/): the two defines */
#endif
#ifndef PETERFMU_INNER
#error define PETERFMU_INNER, the file name of the pythonfmu library
#endif
#ifndef PETERFMU_ERROR_VR
#error define PETERFMU_ERROR_VR, the value reference of peterfmu_error
#endif

static void *inner_lib = NULL;

/* pythonfmu 0.7.0 keeps its interpreter state in a namespace-scope std::shared_ptr and resets it
 * once more from a destructor function (onLibraryUnload -> finalizePythonInterpreter). At process
 * exit the static is destroyed first (the atexit list) and the destructor function runs after it
 * (_dl_fini): it releases the freed control block again, a write into freed memory. That
 * corrupted the heap, and glibc aborted later in another library's exit code ("corrupted
 * double-linked list", rc 134 or -6, in every run whose heap happened to line up: fmpy simulate
 * of an FMU in a folder of 31-34 characters; valgrind: an invalid read in finalizePythonInterpreter
 * of a block freed in __run_exit_handlers). Reset it here first, while the static is alive: this
 * handler is registered after the library's static constructors, so it runs before their
 * destructors, and the later reset finds an empty pointer. */
static void release_interpreter_state(void)
{
    void (*finalize)(void) = inner_lib ? (void (*)(void))dlsym(inner_lib, "finalizePythonInterpreter") : NULL;
    if (finalize != NULL) finalize();
}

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
        atexit(release_interpreter_state);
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
/* live instances: what the host gave us, keyed by the record's address */
typedef struct Record {
    struct Record *next;
    fmi2CallbackFunctions mine; /* what pythonfmu gets: lives as long as the process */
    int alive;
    fmi2Component component;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment environment;
    char name[256];
    int initialized; /* after a successful fmi2ExitInitializationMode, until fmi2Reset */
} Record;

static Record *live = NULL;
static pthread_mutex_t live_lock = PTHREAD_MUTEX_INITIALIZER;

static void shim_logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                        fmi2String category, fmi2String message, ...)
{
    char text[4096];
    va_list args;
    va_start(args, message);
    vsnprintf(text, sizeof text, message ? message : "", args);
    va_end(args);
    fmi2CallbackLogger logger = NULL;
    fmi2ComponentEnvironment host_env = NULL;
    pthread_mutex_lock(&live_lock);
    Record *hit = NULL;
    for (Record *r = live; r != NULL; r = r->next)
        if ((void *)r == env && r->alive) hit = r;
    for (Record *r = live; hit == NULL && r != NULL; r = r->next)
        if (r->alive && name != NULL && strncmp(r->name, name, sizeof r->name) == 0) hit = r;
    if (hit != NULL) {
        logger = hit->logger;
        host_env = hit->environment;
    }
    pthread_mutex_unlock(&live_lock);
    if (logger != NULL)
        logger(host_env, name, status, category ? category : "", "%s", text);
    else
        fprintf(stderr, "[%s] %s\n", name ? name : "?", text);
}

static fmi2CallbackFunctions shim_callbacks = {shim_logger, calloc, free, NULL, NULL};

static Record *record_of(fmi2Component c)
{
    Record *hit = NULL;
    pthread_mutex_lock(&live_lock);
    for (Record *r = live; r != NULL && hit == NULL; r = r->next)
        if (r->alive && r->component == c) hit = r;
    pthread_mutex_unlock(&live_lock);
    return hit;
}

/* log at error status to the instance's host logger and return fmi2Error */
static fmi2Status reject(fmi2Component c, const char *fmt, ...)
{
    char text[1024];
    va_list args;
    va_start(args, fmt);
    vsnprintf(text, sizeof text, fmt, args);
    va_end(args);
    Record *r = record_of(c);
    if (r != NULL && r->logger != NULL)
        r->logger(r->environment, r->name, fmi2Error, "logStatusError", "%s", text);
    else
        fprintf(stderr, "[peterfmu] %s\n", text);
    return fmi2Error;
}

/* PF_VR_TYPE: 'R' Real, 'I' Integer, 'B' Boolean, 'S' String, 0 none; PF_VR_KIND: 'p' fixed parameter, 'i' input,
 * 'o' read only (output, local); PF_VR_NAME: the variable's name (peterfmu_shim.h) */
static fmi2Status check_vrs(fmi2Component c, const fmi2ValueReference vr[], size_t n, char type, int set,
                            const char *fn)
{
    if (c == NULL) return fmi2Error;
    if (n > 0 && vr == NULL) return reject(c, "%s: value references NULL for %zu values", fn, n);
    Record *r = set ? record_of(c) : NULL;
    for (size_t k = 0; k < n; k++) {
        if (vr[k] >= PF_NVR || PF_VR_TYPE[vr[k]] == 0)
            return reject(c, "%s: value reference %u is not a variable of this FMU: allowed 0 to %d", fn,
                          (unsigned)vr[k], PF_NVR - 1);
        if (PF_VR_TYPE[vr[k]] != type)
            return reject(c, "%s: %s (value reference %u) is a %s variable", fn, PF_VR_NAME[vr[k]],
                          (unsigned)vr[k], PF_VR_TYPE[vr[k]] == 'R' ? "Real" : PF_VR_TYPE[vr[k]] == 'I' ? "Integer"
                          : PF_VR_TYPE[vr[k]] == 'B' ? "Boolean" : "String");
        if (set && PF_VR_KIND[vr[k]] == 'o')
            return reject(c, "%s: %s is an output: allowed to set the parameters and the inputs", fn,
                          PF_VR_NAME[vr[k]]);
        if (set && PF_VR_KIND[vr[k]] == 'p' && r != NULL && r->initialized)
            return reject(c, "%s: %s is a fixed parameter: set it before fmi2ExitInitializationMode (or after "
                          "fmi2Reset)", fn, PF_VR_NAME[vr[k]]);
    }
    return fmi2OK;
}

#define CHECKED(name, ctype, type, set, cv)                                                         \
    fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, cv ctype v[])         \
    {                                                                                               \
        typedef fmi2Status (*fn_t)(fmi2Component, const fmi2ValueReference[], size_t, cv ctype[]); \
        static fn_t fn = NULL;                                                                      \
        fmi2Status st = check_vrs(c, vr, n, type, set, #name);                                      \
        if (st != fmi2OK) return st;                                                                \
        if (n == 0) return fmi2OK;                                                                  \
        if (fn == NULL) fn = (fn_t)inner(#name);                                                    \
        if (fn == NULL) return fmi2Error;                                                           \
        st = fn(c, vr, n, v);                                                                       \
        if (!(set) && type == 'R') { /* outputs before initialization: computed, may be refused */  \
            Record *rec = record_of(c);                                                             \
            if (rec != NULL && !rec->initialized) return raised(c, st);                             \
        }                                                                                           \
        return st;                                                                                  \
    }

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging)
{
    static fmi2InstantiateTYPE *fn = NULL;
    static int pinned = 0;
    if (!pinned) { /* keep shim_logger mapped even after the host unloads this library */
        Dl_info info;
        if (dladdr((void *)&shim_logger, &info) != 0 && info.dli_fname != NULL)
            pinned = dlopen(info.dli_fname, RTLD_NOW | RTLD_NOLOAD | RTLD_NODELETE) != NULL;
    }
    if (fn == NULL) fn = (fmi2InstantiateTYPE *)inner("fmi2Instantiate");
    if (fn == NULL) return NULL;
    Record *r = calloc(1, sizeof *r);
    if (r == NULL) return NULL;
    r->logger = cb ? cb->logger : NULL;
    r->environment = cb ? cb->componentEnvironment : NULL;
    snprintf(r->name, sizeof r->name, "%s", name ? name : "");
    r->mine = shim_callbacks;
    r->mine.componentEnvironment = r;
    r->alive = 1;
    pthread_mutex_lock(&live_lock);
    r->next = live;
    live = r;
    pthread_mutex_unlock(&live_lock);
    fmi2Component c = fn(name, type, guid, res, &r->mine, visible, fmi2True);
    pthread_mutex_lock(&live_lock);
    r->component = c;
    r->alive = c != NULL;
    pthread_mutex_unlock(&live_lock);
    return c;
}

void fmi2FreeInstance(fmi2Component c)
{
    static fmi2FreeInstanceTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2FreeInstanceTYPE *)inner("fmi2FreeInstance");
    if (fn != NULL && c != NULL) fn(c);
    pthread_mutex_lock(&live_lock);
    for (Record *r = live; r != NULL; r = r->next)
        if (r->alive && r->component == c) r->alive = 0; /* kept: pythonfmu may still point at it */
    pthread_mutex_unlock(&live_lock);
}

FORWARD(fmi2Status, fmi2Error, fmi2SetupExperiment,
        (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1),
        (c, td, tol, t0, sd, t1))
FORWARD(fmi2Status, fmi2Error, fmi2EnterInitializationMode, (fmi2Component c), (c))
FORWARD(fmi2Status, fmi2Error, fmi2Terminate, (fmi2Component c), (c))
fmi2Status fmi2Reset(fmi2Component c)
{
    static fmi2ResetTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2ResetTYPE *)inner("fmi2Reset");
    if (fn == NULL) return fmi2Error;
    fmi2Status st = fn(c);
    Record *r = record_of(c);
    if (r != NULL && (st == fmi2OK || st == fmi2Warning)) r->initialized = 0;
    return st;
}
CHECKED(fmi2GetReal, fmi2Real, 'R', 0, )
CHECKED(fmi2GetInteger, fmi2Integer, 'I', 0, )
CHECKED(fmi2GetBoolean, fmi2Boolean, 'B', 0, )
CHECKED(fmi2GetString, fmi2String, 'S', 0, )
CHECKED(fmi2SetReal, fmi2Real, 'R', 1, const)
CHECKED(fmi2SetInteger, fmi2Integer, 'I', 1, const)
CHECKED(fmi2SetBoolean, fmi2Boolean, 'B', 1, const)
CHECKED(fmi2SetString, fmi2String, 'S', 1, const)
/* FMU states: a wrapper of pythonfmu's pointer, and a header before its serialized bytes */
#define STATE_MAGIC 0x5045544552464d55ull /* "PETERFMU" */
typedef struct {
    unsigned long long magic, tag;
    fmi2FMUstate inner;
} State;
typedef struct {
    unsigned long long magic, tag, length, checksum;
} Header;

static unsigned long long checksum(const fmi2Byte *b, size_t n)
{
    unsigned long long h = 1469598103934665603ull; /* FNV-1a */
    for (size_t k = 0; k < n; k++) h = (h ^ (unsigned char)b[k]) * 1099511628211ull;
    return h;
}

static fmi2Status unwrap(fmi2Component c, fmi2FMUstate s, State **out, const char *fn)
{
    State *w = s;
    if (c == NULL) return fmi2Error;
    if (w == NULL || w->magic != STATE_MAGIC) return reject(c, "%s: not an FMU state of a peterfmu FMU", fn);
    if (w->tag != PETERFMU_MODEL_TAG)
        return reject(c, "%s: an FMU state of another model (this is %s)", fn, PETERFMU_MODEL_NAME);
    *out = w;
    return fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    static fmi2GetFMUstateTYPE *fn = NULL;
    if (c == NULL || s == NULL) return fmi2Error;
    if (fn == NULL) fn = (fmi2GetFMUstateTYPE *)inner("fmi2GetFMUstate");
    if (fn == NULL) return fmi2Error;
    State *w = *s; /* an existing state of ours is updated in place (FMI 2.0) */
    fmi2FMUstate in = NULL;
    if (w != NULL) {
        if (unwrap(c, w, &w, "fmi2GetFMUstate") != fmi2OK) return fmi2Error;
        in = w->inner;
    }
    fmi2Status st = fn(c, &in);
    if (st != fmi2OK && st != fmi2Warning) return st;
    if (w == NULL) {
        w = calloc(1, sizeof *w);
        if (w == NULL) return reject(c, "fmi2GetFMUstate: out of memory");
        w->magic = STATE_MAGIC;
        w->tag = PETERFMU_MODEL_TAG;
    }
    w->inner = in;
    *s = w;
    return st;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s)
{
    static fmi2SetFMUstateTYPE *fn = NULL;
    State *w;
    if (unwrap(c, s, &w, "fmi2SetFMUstate") != fmi2OK) return fmi2Error;
    if (fn == NULL) fn = (fmi2SetFMUstateTYPE *)inner("fmi2SetFMUstate");
    return fn == NULL ? fmi2Error : raised(c, fn(c, w->inner));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    static fmi2FreeFMUstateTYPE *fn = NULL;
    State *w;
    if (s == NULL || *s == NULL) return fmi2OK;
    if (unwrap(c, *s, &w, "fmi2FreeFMUstate") != fmi2OK) return fmi2Error;
    if (fn == NULL) fn = (fmi2FreeFMUstateTYPE *)inner("fmi2FreeFMUstate");
    fmi2Status st = fn == NULL ? fmi2Error : fn(c, &w->inner);
    w->magic = 0;
    free(w);
    *s = NULL;
    return st;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{
    static fmi2SerializedFMUstateSizeTYPE *fn = NULL;
    State *w;
    if (n == NULL) return fmi2Error;
    if (unwrap(c, s, &w, "fmi2SerializedFMUstateSize") != fmi2OK) return fmi2Error;
    if (fn == NULL) fn = (fmi2SerializedFMUstateSizeTYPE *)inner("fmi2SerializedFMUstateSize");
    if (fn == NULL) return fmi2Error;
    fmi2Status st = fn(c, w->inner, n);
    *n += sizeof(Header);
    return st;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{
    static fmi2SerializeFMUstateTYPE *fn = NULL;
    State *w;
    if (unwrap(c, s, &w, "fmi2SerializeFMUstate") != fmi2OK) return fmi2Error;
    if (b == NULL || n < sizeof(Header))
        return reject(c, "fmi2SerializeFMUstate: %zu bytes given: allowed fmi2SerializedFMUstateSize's", n);
    if (fn == NULL) fn = (fmi2SerializeFMUstateTYPE *)inner("fmi2SerializeFMUstate");
    if (fn == NULL) return fmi2Error;
    fmi2Status st = fn(c, w->inner, b + sizeof(Header), n - sizeof(Header));
    if (st != fmi2OK && st != fmi2Warning) return st;
    Header h = {STATE_MAGIC, PETERFMU_MODEL_TAG, n - sizeof(Header), 0};
    h.checksum = checksum(b + sizeof(Header), n - sizeof(Header));
    memcpy(b, &h, sizeof h);
    return st;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
{
    static fmi2DeSerializeFMUstateTYPE *fn = NULL;
    Header h;
    if (c == NULL || s == NULL) return fmi2Error;
    if (b == NULL || n < sizeof h)
        return reject(c, "fmi2DeSerializeFMUstate: %zu bytes: not a serialized state of a peterfmu FMU", n);
    memcpy(&h, b, sizeof h);
    if (h.magic != STATE_MAGIC)
        return reject(c, "fmi2DeSerializeFMUstate: not a serialized state of a peterfmu FMU");
    if (h.tag != PETERFMU_MODEL_TAG)
        return reject(c, "fmi2DeSerializeFMUstate: a serialized state of another model (this is %s)",
                      PETERFMU_MODEL_NAME);
    if (h.length != n - sizeof h || h.checksum != checksum(b + sizeof h, n - sizeof h))
        return reject(c, "fmi2DeSerializeFMUstate: the serialized state is damaged (its length or checksum "
                      "differs): allowed the bytes fmi2SerializeFMUstate wrote");
    if (fn == NULL) fn = (fmi2DeSerializeFMUstateTYPE *)inner("fmi2DeSerializeFMUstate");
    if (fn == NULL) return fmi2Error;
    fmi2FMUstate in = NULL;
    fmi2Status st = fn(c, b + sizeof h, n - sizeof h, &in);
    if (st != fmi2OK && st != fmi2Warning) return st;
    State *w = calloc(1, sizeof *w);
    if (w == NULL) return reject(c, "fmi2DeSerializeFMUstate: out of memory");
    w->magic = STATE_MAGIC;
    w->tag = PETERFMU_MODEL_TAG;
    w->inner = in;
    *s = w;
    return st;
}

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
    fmi2Status st = raised(c, fn(c));
    Record *r = record_of(c);
    if (r != NULL && (st == fmi2OK || st == fmi2Warning)) r->initialized = 1;
    return st;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_set_prior)
{
    static fmi2DoStepTYPE *fn = NULL;
    if (fn == NULL) fn = (fmi2DoStepTYPE *)inner("fmi2DoStep");
    if (fn == NULL) return fmi2Error;
    fmi2Status st = fn(c, t, h, no_set_prior);
    /* a rejected step comes back as fmi2Discard (do_step returned False): only then ask for the
     * flag, which costs a round trip into Python; a good step stays one call */
    return st == fmi2Discard ? raised(c, st) : st;
}
