/* A small FMI 2.0 co-simulation host for the tests: loads an FMU's platform binary, runs it through
 * calls the standard forbids, and prints each call's status ("name status"), then steps it. */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...)
{
    (void)env; (void)category;
    va_list args;
    va_start(args, message);
    printf("log %s %d: ", name ? name : "?", (int)status);
    vprintf(message, args);
    printf("\n");
    va_end(args);
}

#define LOAD(name) name##TYPE *name = (name##TYPE *)dlsym(lib, #name); if (!name) { printf("missing %s\n", #name); return 2; }

int main(int argc, char **argv)
{
    if (argc != 6) { fprintf(stderr, "usage: fmi2_host BINARY RESOURCES_URI GUID VR_OUTPUT VR_FIXED_PARAMETER\n"); return 2; }
    void *lib = dlopen(argv[1], RTLD_NOW);
    if (!lib) { printf("dlopen: %s\n", dlerror()); return 2; }
    LOAD(fmi2Instantiate) LOAD(fmi2SetupExperiment) LOAD(fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationMode) LOAD(fmi2GetReal) LOAD(fmi2SetReal) LOAD(fmi2SetInteger) LOAD(fmi2GetString)
    LOAD(fmi2DeSerializeFMUstate) LOAD(fmi2SetFMUstate) LOAD(fmi2DoStep) LOAD(fmi2Terminate) LOAD(fmi2FreeInstance)
    fmi2ValueReference out = (fmi2ValueReference)atoi(argv[4]), fixed = (fmi2ValueReference)atoi(argv[5]);
    fmi2ValueReference unknown = 99999;
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("host", fmi2CoSimulation, argv[3], argv[2], &cb, fmi2False, fmi2True);
    if (!c) { printf("instantiate failed\n"); return 2; }
    fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0);
    fmi2EnterInitializationMode(c);
    printf("exit_initialization %d\n", fmi2ExitInitializationMode(c));
    fmi2Real v = 1.0;
    fmi2Integer iv = 1;
    fmi2String sv = NULL;
    printf("get_unknown %d\n", fmi2GetReal(c, &unknown, 1, &v));
    printf("set_unknown %d\n", fmi2SetReal(c, &unknown, 1, &v));
    printf("set_output %d\n", fmi2SetReal(c, &out, 1, &v));
    printf("set_fixed_after_init %d\n", fmi2SetReal(c, &fixed, 1, &v));
    printf("set_integer %d\n", fmi2SetInteger(c, &out, 1, &iv));
    printf("get_string %d\n", fmi2GetString(c, &out, 1, &sv));
    char garbage[300];
    for (int k = 0; k < (int)sizeof garbage; k++) garbage[k] = (char)(k * 37 + 11);
    fmi2FMUstate s = NULL;
    for (int k = 0; k < 3; k++) printf("deserialize_garbage %d\n", fmi2DeSerializeFMUstate(c, garbage, sizeof garbage, &s));
    int fake[16] = {0};
    printf("set_foreign_state %d\n", fmi2SetFMUstate(c, (fmi2FMUstate)fake));
    fmi2Status st = fmi2OK;
    for (int k = 0; k < 25 && st == fmi2OK; k++) st = fmi2DoStep(c, 0.04 * k, 0.04, fmi2True);
    printf("steps %d\n", st);
    printf("get_output %d\n", fmi2GetReal(c, &out, 1, &v));
    fmi2Terminate(c);
    fmi2FreeInstance(c);
    printf("done\n");
    return 0;
}
