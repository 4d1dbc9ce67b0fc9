/*
 * bone-cosim FMI 3.0 status shim: the FMI 3.0 counterpart of fmi2_status_shim.c.
 *
 * pythonfmu3 0.3.4's C++ wrapper has the failure modes of pythonfmu's FMI 2.0 wrapper (a
 * Python exception becomes fmi3Fatal and releases the Python instance; the statuses a
 * slave logs are not returned), and a few of its own: every function it does not
 * implement (fmi3GetFloat32, the other integer widths, clocks, binaries, variable
 * dependencies, ...) throws a C++ exception out of an extern "C" function, which
 * terminates the host; fmi3EnterInitializationMode drops the start time; fmi3DoStep leaves
 * eventHandlingNeeded and earlyReturn unset; fmi3InstantiateScheduledExecution throws.
 *
 * So this library is the FMU's binary binaries/x86_64-linux/<modelIdentifier>.so: it loads
 * the unmodified wrapper (pythonfmu-export.so next to it), forwards the calls the wrapper
 * implements for co-simulation, answers every other one itself (fmi3Error and a message,
 * or fmi3OK where FMI 3.0 allows an empty answer), and returns the worse of the wrapper's
 * status and the statuses logged during the call, capped at fmi3Error (as the FMI 2.0
 * shim). The Python slave (fmus.fmi3_slave.Fmi3Interface) registers callbacks while it is
 * instantiated: Float64 get/set on the host's C arrays (arrays expanded by value reference
 * in the slave), the experiment's start and stop time (given to the slave before the
 * wrapper's fmi3EnterInitializationMode), the directional derivative, and its value buffer
 * with the element offsets of each Float64 variable, so that gets are answered in C while
 * no output is stale. The common part (libpython, teardown, log text, refused states) is
 * shim_common.h.
 */
#define BONE_COSIM_DESERIALIZE_NAME "fmi3DeserializeFMUState"
#include "shim_common.h"

#include <stdint.h>

#include "fmi3Functions.h"

/* Callbacks of the Python slave: 0 = done, else the message in msg. */
typedef int Fast3Get(const fmi3ValueReference* vr, size_t nvr, fmi3Float64* values,
    size_t n_values, char* msg, size_t cap);
typedef int Fast3Set(const fmi3ValueReference* vr, size_t nvr, const fmi3Float64* values,
    size_t n_values, char* msg, size_t cap);
typedef int Fast3Start(int start_defined, double start, int stop_defined, double stop,
    char* msg, size_t cap);
typedef int Fast3Derivative(const fmi3ValueReference* unknowns, size_t n_unknowns,
    const fmi3ValueReference* knowns, size_t n_knowns, const fmi3Float64* seed, size_t n_seed,
    fmi3Float64* sensitivity, size_t n_sensitivity, char* msg, size_t cap);

typedef struct {
    fmi3Instance inner;
    fmi3InstanceEnvironment host_env;
    fmi3LogMessageCallback host_log;
    fmi3Status worst;
    int host_logging;
    int dead;
    char name[256];
    Fast3Get* fast_get;
    Fast3Set* fast_set;
    Fast3Start* start;
    Fast3Derivative* derivative;
    /* the slave's value buffer: Float64 variable vr (1..n_vars) holds the elements
     * buffer[offsets[vr-1] .. offsets[vr]-1]; vr 0 is time (never served here) */
    const fmi3Float64* buffer;
    size_t n_buffer;
    const unsigned char* direct;
    const volatile int* current;
    const uint64_t* offsets;
    size_t n_vars;
    /* the states handed to the host and not freed yet (see fmi3FreeFMUState) */
    void** states;
    size_t n_states, cap_states;
} Shim;

static void* g_lib = NULL;
/* the instance whose wrapper instantiation (or reset) runs in this thread */
static _Thread_local Shim* g_pending = NULL;

#define X(fn) static fn##TYPE* p_##fn = NULL;
#define FMI3_FORWARDED(X) \
    X(fmi3InstantiateCoSimulation) X(fmi3FreeInstance) X(fmi3EnterInitializationMode) \
    X(fmi3ExitInitializationMode) X(fmi3EnterConfigurationMode) X(fmi3ExitConfigurationMode) \
    X(fmi3Terminate) X(fmi3Reset) X(fmi3GetFloat64) X(fmi3SetFloat64) X(fmi3GetInt32) \
    X(fmi3SetInt32) X(fmi3GetInt64) X(fmi3SetInt64) X(fmi3GetUInt64) X(fmi3SetUInt64) \
    X(fmi3GetBoolean) X(fmi3SetBoolean) X(fmi3GetString) X(fmi3SetString) \
    X(fmi3GetFMUState) X(fmi3SetFMUState) X(fmi3FreeFMUState) X(fmi3SerializedFMUStateSize) \
    X(fmi3SerializeFMUState) X(fmi3DeserializeFMUState) X(fmi3DoStep)
FMI3_FORWARDED(X)
#undef X

static int load_inner(void)
{
    if (g_lib) return 1;
    char path[4096];
    void* lib = shim_load_wrapper(path, sizeof path);
    if (!lib) return 0;
#define X(fn) p_##fn = (fn##TYPE*)dlsym(lib, #fn); \
    if (!p_##fn) { snprintf(g_error, sizeof g_error, "missing %s in the wrapper", #fn); return 0; }
    FMI3_FORWARDED(X)
#undef X
    g_lib = lib;
    shim_wrapper_loaded(lib);
    return 1;
}

static void shim_logger(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category,
    fmi3String message)
{
    Shim* s = (Shim*)env;
    char buf[8192];
    copy_message(buf, sizeof buf, message);
    if (!s) return;
    if (status > s->worst) s->worst = status;
    if (s->host_log && (s->host_logging || status >= fmi3Warning))
        s->host_log(s->host_env, status, category ? category : "logAll", buf);
}

static void host_log(Shim* s, fmi3Status st, const char* msg)
{
    if (s && s->host_log) s->host_log(s->host_env, st, "logStatusError", msg);
}

static fmi3Status merge(Shim* s, fmi3Status st)
{
    if (st == fmi3Fatal) {
        s->dead = 1;
        return st;
    }
    fmi3Status w = s->worst > fmi3Error ? fmi3Error : s->worst;
    return w > st ? w : st;
}

#define SHIM(c) Shim* s = (Shim*)(c); \
    if (!s) return fmi3Error; \
    if (s->dead) { host_log(s, fmi3Error, "instance is unusable after a fatal error"); return fmi3Error; } \
    s->worst = fmi3OK;

static fmi3Status refuse(Shim* s, const char* what)
{
    char msg[256];
    snprintf(msg, sizeof msg, "%s is not supported by this FMU (co-simulation, Float64 and "
        "Int32 variables only)", what);
    host_log(s, fmi3Error, msg);
    return fmi3Error;
}

static fmi3Status fast_status(Shim* s, int rc, const char* msg)
{
    if (rc == 0) return fmi3OK;
    host_log(s, fmi3Error, msg[0] ? msg : "the slave refused the call");
    return fmi3Error;
}

const char* fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t n,
    const fmi3String categories[])
{
    SHIM(c) (void)n; (void)categories;
    s->host_logging = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String token,
    fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
    fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment env,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate)
{
    Shim* s = (Shim*)calloc(1, sizeof(Shim));
    if (!s) return NULL;
    s->host_env = env;
    s->host_log = logMessage;
    s->host_logging = loggingOn ? 1 : 0;
    snprintf(s->name, sizeof s->name, "%s", instanceName ? instanceName : "");
    (void)intermediateUpdate;
    if (eventModeUsed) {
        host_log(s, fmi3Error, "this FMU has no event mode (eventModeUsed must be false)");
        free(s);
        return NULL;
    }
    if (!resourcePath) {
        host_log(s, fmi3Error, "resourcePath is NULL");
        free(s);
        return NULL;
    }
    {
        char dir[4096], msg[8400];
        if (!shim_resource_dir(resourcePath, 0, dir, sizeof dir, msg, sizeof msg)) {
            host_log(s, fmi3Error, msg);
            free(s);
            return NULL;
        }
    }
    if (!load_inner()) {
        host_log(s, fmi3Error, g_error);
        free(s);
        return NULL;
    }
    g_pending = s;
    s->inner = p_fmi3InstantiateCoSimulation(instanceName, token, resourcePath, visible,
        fmi3True, fmi3False, earlyReturnAllowed, requiredIntermediateVariables,
        nRequiredIntermediateVariables, s, shim_logger, NULL);
    g_pending = NULL;
    if (!s->inner) {
        free(s);
        return NULL;
    }
    return s;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String token,
    fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
    fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage)
{
    (void)instanceName; (void)token; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(env, fmi3Error, "logStatusError",
        "this FMU supports co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String token,
    fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
    fmi3InstanceEnvironment env, fmi3LogMessageCallback logMessage,
    fmi3ClockUpdateCallback clockUpdate, fmi3LockPreemptionCallback lock,
    fmi3UnlockPreemptionCallback unlock)
{
    (void)instanceName; (void)token; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lock; (void)unlock;
    if (logMessage) logMessage(env, fmi3Error, "logStatusError",
        "this FMU supports co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance c)
{
    Shim* s = (Shim*)c;
    if (!s) return;
    if (!s->dead && s->inner) p_fmi3FreeInstance(s->inner);
    free(s->states);
    free(s);
}

/* ---------------------------------------------------------------- registration */
int bone_cosim_register_fast3(Fast3Get* get, Fast3Set* set, Fast3Start* start)
{
    if (!g_pending || !get || !set || !start) return 0;
    g_pending->fast_get = get;
    g_pending->fast_set = set;
    g_pending->start = start;
    return 1;
}

int bone_cosim_register_derivative3(Fast3Derivative* derivative)
{
    if (!g_pending || !derivative) return 0;
    g_pending->derivative = derivative;
    return 1;
}

int bone_cosim_register_buffer3(const fmi3Float64* buffer, size_t n, const unsigned char* direct,
    const volatile int* current, const uint64_t* offsets, size_t n_vars)
{
    if (!g_pending || !buffer || !direct || !current || !offsets) return 0;
    g_pending->buffer = buffer;
    g_pending->n_buffer = n;
    g_pending->direct = direct;
    g_pending->current = current;
    g_pending->offsets = offsets;
    g_pending->n_vars = n_vars;
    return 1;
}

/* A get answered from the value buffer: every vr a Float64 variable held there, the
 * element count equal to n_values, no output stale. */
static int from_buffer(const Shim* s, const fmi3ValueReference* vr, size_t nvr,
    fmi3Float64* values, size_t n_values)
{
    if (!s->buffer || !*s->current) return 0;
    size_t total = 0;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] == 0 || vr[i] > s->n_vars) return 0;
        uint64_t lo = s->offsets[vr[i] - 1], hi = s->offsets[vr[i]];
        if (hi > s->n_buffer) return 0;
        for (uint64_t k = lo; k < hi; ++k)
            if (!s->direct[k]) return 0;
        total += (size_t)(hi - lo);
    }
    if (total != n_values) return 0;
    size_t j = 0;
    for (size_t i = 0; i < nvr; ++i) {
        uint64_t lo = s->offsets[vr[i] - 1], hi = s->offsets[vr[i]];
        memcpy(values + j, s->buffer + lo, (size_t)(hi - lo) * sizeof(fmi3Float64));
        j += (size_t)(hi - lo);
    }
    return 1;
}

/* ---------------------------------------------------------------- modes */
fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean tolDef, fmi3Float64 tol,
    fmi3Float64 start, fmi3Boolean stopDef, fmi3Float64 stop)
{
    SHIM(c)
    if (s->start) {
        /* the wrapper drops the start time: give it to the slave first */
        char msg[2048] = "";
        if (fast_status(s, s->start(1, start, stopDef ? 1 : 0, stop, msg, sizeof msg), msg)
            != fmi3OK)
            return fmi3Error;
    }
    return merge(s, p_fmi3EnterInitializationMode(s->inner, tolDef, tol, start, stopDef, stop));
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c)
{
    SHIM(c) return merge(s, p_fmi3ExitInitializationMode(s->inner));
}

fmi3Status fmi3EnterEventMode(fmi3Instance c) { SHIM(c) return refuse(s, "fmi3EnterEventMode"); }
fmi3Status fmi3EnterStepMode(fmi3Instance c) { SHIM(c) return refuse(s, "fmi3EnterStepMode"); }
fmi3Status fmi3EnterConfigurationMode(fmi3Instance c)
{
    SHIM(c) return refuse(s, "fmi3EnterConfigurationMode (no structural parameters)");
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance c)
{
    SHIM(c) return refuse(s, "fmi3ExitConfigurationMode (no structural parameters)");
}

fmi3Status fmi3Terminate(fmi3Instance c) { SHIM(c) return merge(s, p_fmi3Terminate(s->inner)); }

fmi3Status fmi3Reset(fmi3Instance c)
{
    SHIM(c)
    /* the wrapper makes a new Python slave: forget the old one's callbacks */
    s->fast_get = NULL;
    s->fast_set = NULL;
    s->start = NULL;
    s->derivative = NULL;
    s->buffer = NULL;
    s->direct = NULL;
    s->current = NULL;
    s->offsets = NULL;
    s->n_buffer = s->n_vars = 0;
    g_pending = s;
    fmi3Status r = p_fmi3Reset(s->inner);
    g_pending = NULL;
    return merge(s, r);
}

/* ---------------------------------------------------------------- values */
fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3Float64 values[], size_t nValues)
{
    SHIM(c) if (nvr == 0) return fmi3OK;
    if (!vr || (nValues && !values)) { host_log(s, fmi3Error, "fmi3GetFloat64: NULL array"); return fmi3Error; }
    if (from_buffer(s, vr, nvr, values, nValues)) return fmi3OK;
    if (s->fast_get) {
        char msg[2048] = "";
        return fast_status(s, s->fast_get(vr, nvr, values, nValues, msg, sizeof msg), msg);
    }
    return merge(s, p_fmi3GetFloat64(s->inner, vr, nvr, values, nValues));
}

fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3Float64 values[], size_t nValues)
{
    SHIM(c) if (nvr == 0) return fmi3OK;
    if (!vr || (nValues && !values)) { host_log(s, fmi3Error, "fmi3SetFloat64: NULL array"); return fmi3Error; }
    if (s->fast_set) {
        char msg[2048] = "";
        return fast_status(s, s->fast_set(vr, nvr, values, nValues, msg, sizeof msg), msg);
    }
    return merge(s, p_fmi3SetFloat64(s->inner, vr, nvr, values, nValues));
}

/* Scalar-only types through the wrapper (its list of nValues items: must equal nvr). */
#define GETSET(fn, T) \
    fmi3Status fn(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, T values[], \
        size_t nValues) \
    { SHIM(c) if (nvr == 0) return fmi3OK; \
      if (!vr || !values) { host_log(s, fmi3Error, #fn ": NULL array"); return fmi3Error; } \
      if (nValues != nvr) { host_log(s, fmi3Error, #fn ": nValues differs from the number " \
          "of value references (the variables of this type are scalars)"); return fmi3Error; } \
      return merge(s, p_##fn(s->inner, vr, nvr, values, nValues)); }
GETSET(fmi3GetInt32, fmi3Int32)
GETSET(fmi3SetInt32, const fmi3Int32)
GETSET(fmi3GetInt64, fmi3Int64)
GETSET(fmi3SetInt64, const fmi3Int64)
GETSET(fmi3GetUInt64, fmi3UInt64)
GETSET(fmi3SetUInt64, const fmi3UInt64)
GETSET(fmi3GetBoolean, fmi3Boolean)
GETSET(fmi3SetBoolean, const fmi3Boolean)
GETSET(fmi3GetString, fmi3String)
GETSET(fmi3SetString, const fmi3String)

/* Types the wrapper does not implement (it would throw through C): refused here. */
#define REFUSED(fn, T) \
    fmi3Status fn(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, T values[], \
        size_t nValues) \
    { SHIM(c) (void)vr; (void)values; (void)nValues; if (nvr == 0) return fmi3OK; \
      return refuse(s, #fn); }
REFUSED(fmi3GetFloat32, fmi3Float32)
REFUSED(fmi3SetFloat32, const fmi3Float32)
REFUSED(fmi3GetInt8, fmi3Int8)
REFUSED(fmi3SetInt8, const fmi3Int8)
REFUSED(fmi3GetUInt8, fmi3UInt8)
REFUSED(fmi3SetUInt8, const fmi3UInt8)
REFUSED(fmi3GetInt16, fmi3Int16)
REFUSED(fmi3SetInt16, const fmi3Int16)
REFUSED(fmi3GetUInt16, fmi3UInt16)
REFUSED(fmi3SetUInt16, const fmi3UInt16)
REFUSED(fmi3GetUInt32, fmi3UInt32)
REFUSED(fmi3SetUInt32, const fmi3UInt32)

fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    size_t sizes[], fmi3Binary values[], size_t nValues)
{
    SHIM(c) (void)vr; (void)sizes; (void)values; (void)nValues;
    return nvr ? refuse(s, "fmi3GetBinary") : fmi3OK;
}

fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const size_t sizes[], const fmi3Binary values[], size_t nValues)
{
    SHIM(c) (void)vr; (void)sizes; (void)values; (void)nValues;
    return nvr ? refuse(s, "fmi3SetBinary") : fmi3OK;
}

fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3Clock values[])
{
    SHIM(c) (void)vr; (void)values;
    return nvr ? refuse(s, "fmi3GetClock") : fmi3OK;
}

fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3Clock values[])
{
    SHIM(c) (void)vr; (void)values;
    return nvr ? refuse(s, "fmi3SetClock") : fmi3OK;
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr,
    size_t* n)
{
    SHIM(c) (void)vr; (void)n;
    return refuse(s, "fmi3GetNumberOfVariableDependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent,
    size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
    size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
    size_t nDependencies)
{
    SHIM(c) (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    return refuse(s, "fmi3GetVariableDependencies");
}

/* ---------------------------------------------------------------- states */
/* The states of an instance are remembered until freed, so that a state pointer from the
 * host is checked before the wrapper dereferences it: fmusim 0.0.39 passes the state
 * itself to fmi3FreeFMUState instead of its address (FMIUtil.c, FMISaveFMUStateToFile),
 * which made the wrapper read the Python object's reference count as an object pointer. */
static long find_state(const Shim* s, const void* st)
{
    for (size_t i = 0; i < s->n_states; ++i)
        if (s->states[i] == st) return (long)i;
    return -1;
}

static void remember_state(Shim* s, void* st)
{
    if (!st || find_state(s, st) >= 0) return;
    if (s->n_states == s->cap_states) {
        size_t cap = s->cap_states ? 2 * s->cap_states : 8;
        void** grown = (void**)realloc(s->states, cap * sizeof(void*));
        if (!grown) return;
        s->states = grown;
        s->cap_states = cap;
    }
    s->states[s->n_states++] = st;
}

static void forget_state(Shim* s, const void* st)
{
    long i = find_state(s, st);
    if (i >= 0) s->states[i] = s->states[--s->n_states];
}

fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState* st)
{
    SHIM(c)
    if (!st) { host_log(s, fmi3Error, "fmi3GetFMUState: NULL argument"); return fmi3Error; }
    fmi3FMUState fresh = NULL;
    if (*st && find_state(s, *st) >= 0) { /* FMI: overwrite the given state */
        forget_state(s, *st);
        p_fmi3FreeFMUState(s->inner, st);
    }
    fmi3Status r = merge(s, p_fmi3GetFMUState(s->inner, &fresh));
    *st = fresh;
    if (r < fmi3Error) remember_state(s, fresh);
    return r;
}

fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState st)
{
    SHIM(c)
    if (!st) { host_log(s, fmi3Error, "fmi3SetFMUState: NULL state"); return fmi3Error; }
    if (find_state(s, st) < 0) {
        host_log(s, fmi3Error, "fmi3SetFMUState: not a state of this instance (or freed)");
        return fmi3Error;
    }
    return merge(s, p_fmi3SetFMUState(s->inner, st));
}

fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState* st)
{
    SHIM(c)
    if (!st) return fmi3OK;
    if (find_state(s, st) >= 0) {
        /* the host passed the state itself, not its address (see find_state) */
        fmi3FMUState own = (fmi3FMUState)st;
        forget_state(s, own);
        return merge(s, p_fmi3FreeFMUState(s->inner, &own));
    }
    if (!*st) return fmi3OK;
    if (find_state(s, *st) < 0) {
        host_log(s, fmi3Error, "fmi3FreeFMUState: not a state of this instance (or freed)");
        return fmi3Error;
    }
    forget_state(s, *st);
    fmi3Status r = merge(s, p_fmi3FreeFMUState(s->inner, st));
    *st = NULL;
    return r;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState st, size_t* size)
{
    SHIM(c)
    if (!st || !size) { host_log(s, fmi3Error, "fmi3SerializedFMUStateSize: NULL argument"); return fmi3Error; }
    if (find_state(s, st) < 0) { host_log(s, fmi3Error, "fmi3SerializedFMUStateSize: not a state of this instance"); return fmi3Error; }
    return merge(s, p_fmi3SerializedFMUStateSize(s->inner, st, size));
}

fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState st, fmi3Byte b[], size_t n)
{
    SHIM(c)
    if (!st || (n && !b)) { host_log(s, fmi3Error, "fmi3SerializeFMUState: NULL argument"); return fmi3Error; }
    if (find_state(s, st) < 0) { host_log(s, fmi3Error, "fmi3SerializeFMUState: not a state of this instance"); return fmi3Error; }
    return merge(s, p_fmi3SerializeFMUState(s->inner, st, b, n));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte b[], size_t n,
    fmi3FMUState* st)
{
    SHIM(c)
    if (!b || !st) { host_log(s, fmi3Error, "fmi3DeserializeFMUState: NULL argument"); return fmi3Error; }
    g_deser_active = 1;
    g_deser_refused = 0;
    fmi3Status r = merge(s, p_fmi3DeserializeFMUState(s->inner, b, n, st));
    g_deser_active = 0;
    if (r == fmi3Fatal) return r;
    if (g_deser_refused) {
        host_log(s, fmi3Error, g_deser_msg);
        r = fmi3Error;
    }
    if (r >= fmi3Error && *st) {
        p_fmi3FreeFMUState(s->inner, st);
        *st = NULL;
    }
    if (r < fmi3Error) remember_state(s, *st);
    return r;
}

/* ---------------------------------------------------------------- derivatives */
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference unknowns[],
    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
    const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    SHIM(c)
    if (!s->derivative) return refuse(s, "fmi3GetDirectionalDerivative");
    if (nUnknowns == 0) return fmi3OK;
    if (!unknowns || (nSensitivity && !sensitivity) || (nKnowns && !knowns) || (nSeed && !seed)) {
        host_log(s, fmi3Error, "fmi3GetDirectionalDerivative: NULL array");
        return fmi3Error;
    }
    char msg[2048] = "";
    return fast_status(s, s->derivative(unknowns, nUnknowns, knowns, nKnowns, seed, nSeed,
        sensitivity, nSensitivity, msg, sizeof msg), msg);
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference unknowns[],
    size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
    const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    SHIM(c) (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed;
    (void)nSeed; (void)sensitivity; (void)nSensitivity;
    return refuse(s, "fmi3GetAdjointDerivative");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3Int32 order[], fmi3Float64 values[], size_t nValues)
{
    SHIM(c) (void)vr; (void)nvr; (void)order; (void)values; (void)nValues;
    return refuse(s, "fmi3GetOutputDerivatives");
}

/* ---------------------------------------------------------------- stepping */
fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean noSetPrior,
    fmi3Boolean* eventHandlingNeeded, fmi3Boolean* terminateSimulation,
    fmi3Boolean* earlyReturn, fmi3Float64* lastSuccessfulTime)
{
    SHIM(c)
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        host_log(s, fmi3Error, "fmi3DoStep: NULL output argument");
        return fmi3Error;
    }
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = t;
    fmi3Status r = merge(s, p_fmi3DoStep(s->inner, t, h, noSetPrior, eventHandlingNeeded,
        terminateSimulation, earlyReturn, lastSuccessfulTime));
    if (r != fmi3OK && r != fmi3Warning) *lastSuccessfulTime = t;
    return r;
}

/* ---------------------------------------------------------------- not co-simulation */
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean* a, fmi3Boolean* b,
    fmi3Boolean* d, fmi3Boolean* e, fmi3Boolean* f, fmi3Float64* g)
{
    SHIM(c) (void)a; (void)b; (void)d; (void)e; (void)f; (void)g;
    return refuse(s, "fmi3UpdateDiscreteStates");
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c)
{
    SHIM(c) return refuse(s, "fmi3EvaluateDiscreteStates");
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c)
{
    SHIM(c) return refuse(s, "fmi3EnterContinuousTimeMode");
}
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSetPrior,
    fmi3Boolean* enterEventMode, fmi3Boolean* terminateSimulation)
{
    SHIM(c) (void)noSetPrior; (void)enterEventMode; (void)terminateSimulation;
    return refuse(s, "fmi3CompletedIntegratorStep");
}
fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 time)
{
    SHIM(c) (void)time;
    return refuse(s, "fmi3SetTime");
}
fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t n)
{
    SHIM(c) (void)x; (void)n;
    return refuse(s, "fmi3SetContinuousStates");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 d[], size_t n)
{
    SHIM(c) (void)d; (void)n;
    return refuse(s, "fmi3GetContinuousStateDerivatives");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 e[], size_t n)
{
    SHIM(c) (void)e; (void)n;
    return refuse(s, "fmi3GetEventIndicators");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n)
{
    SHIM(c) (void)x; (void)n;
    return refuse(s, "fmi3GetContinuousStates");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n)
{
    SHIM(c) (void)x; (void)n;
    return refuse(s, "fmi3GetNominalsOfContinuousStates");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t* n)
{
    SHIM(c) if (n) *n = 0;
    return fmi3OK;
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t* n)
{
    SHIM(c) if (n) *n = 0;
    return fmi3OK;
}

/* ---------------------------------------------------------------- clocks */
fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3Float64 intervals[], fmi3IntervalQualifier q[])
{
    SHIM(c) (void)vr; (void)nvr; (void)intervals; (void)q;
    return refuse(s, "fmi3GetIntervalDecimal");
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier q[])
{
    SHIM(c) (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)q;
    return refuse(s, "fmi3GetIntervalFraction");
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3Float64 shifts[])
{
    SHIM(c) (void)vr; (void)nvr; (void)shifts;
    return refuse(s, "fmi3GetShiftDecimal");
}
fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    fmi3UInt64 counters[], fmi3UInt64 resolutions[])
{
    SHIM(c) (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return refuse(s, "fmi3GetShiftFraction");
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3Float64 intervals[])
{
    SHIM(c) (void)vr; (void)nvr; (void)intervals;
    return refuse(s, "fmi3SetIntervalDecimal");
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    SHIM(c) (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return refuse(s, "fmi3SetIntervalFraction");
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3Float64 shifts[])
{
    SHIM(c) (void)vr; (void)nvr; (void)shifts;
    return refuse(s, "fmi3SetShiftDecimal");
}
fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
    const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    SHIM(c) (void)vr; (void)nvr; (void)counters; (void)resolutions;
    return refuse(s, "fmi3SetShiftFraction");
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clock,
    fmi3Float64 activationTime)
{
    SHIM(c) (void)clock; (void)activationTime;
    return refuse(s, "fmi3ActivateModelPartition");
}
