/* Minimal C host for the native FMU binary: no Python in the process.
 * Usage: bench_driver path/to/binary.so steps step_size
 * Instantiates the co-simulation FMU, initializes it with a displaced TM, runs `steps` fmi2DoStep
 * calls with a fmi2GetReal of the six outputs after each, and prints steps per second.
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fmi2Functions.h"
#include "peterfmu_params.h"

static void logger(fmi2ComponentEnvironment e, fmi2String n, fmi2Status s, fmi2String c, fmi2String m, ...)
{
    (void)e; (void)c;
    va_list a;
    va_start(a, m);
    fprintf(stderr, "[%s %d] ", n, s);
    vfprintf(stderr, m, a);
    fprintf(stderr, "\n");
    va_end(a);
}

int main(int argc, char **argv)
{
    if (argc < 4) { fprintf(stderr, "usage: %s binary.so steps step_size\n", argv[0]); return 2; }
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "%s\n", dlerror()); return 1; }
    long steps = atol(argv[2]);
    double h = atof(argv[3]);
    fmi2InstantiateTYPE *inst = (fmi2InstantiateTYPE *)dlsym(lib, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)dlsym(lib, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)dlsym(lib, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exitm = (fmi2ExitInitializationModeTYPE *)dlsym(lib, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *setr = (fmi2SetRealTYPE *)dlsym(lib, "fmi2SetReal");
    fmi2GetRealTYPE *getr = (fmi2GetRealTYPE *)dlsym(lib, "fmi2GetReal");
    fmi2DoStepTYPE *step = (fmi2DoStepTYPE *)dlsym(lib, "fmi2DoStep");
    fmi2FreeInstanceTYPE *freei = (fmi2FreeInstanceTYPE *)dlsym(lib, "fmi2FreeInstance");
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = inst("bench", fmi2CoSimulation, "", "", &cb, fmi2False, fmi2False);
    if (!c) return 1;
    setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0);
    enter(c);
    fmi2ValueReference vr = PF_theta_start;
    double v = 1e-5;
    setr(c, &vr, 1, &v);
    if (exitm(c) != fmi2OK) return 1;
    fmi2ValueReference out[6];
    for (int i = 0; i < 6; i++) out[i] = PF_NPARAMS + 6 + i;
    double y[6], t = 0.0, sum = 0.0;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < steps; k++) {
        if (step(c, t, h, fmi2True) != fmi2OK) return 1;
        getr(c, out, 6, y);
        sum += y[1];
        t += h;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double dt = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
    printf("{\"steps\": %ld, \"seconds\": %.6f, \"steps_per_second\": %.1f, \"checksum\": %.17g}\n", steps, dt,
           steps / dt, sum);
    freei(c);
    return 0;
}
