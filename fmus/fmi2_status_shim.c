/*
 * bone-cosim FMI 2.0 status shim.
 *
 * Why: pythonfmu 0.7.0's C++ wrapper can only return fmi2OK, fmi2Discard (do_step
 * returned False) or fmi2Fatal (any Python exception; the wrapper then releases the
 * Python instance but keeps using its pointer). An FMU that must answer a bad input
 * with fmi2Error and stay usable therefore needs the status decided outside Python.
 *
 * What: this library is the FMU's binaries/<platform>/<modelIdentifier>.so. It loads
 * the unmodified pythonfmu wrapper (pythonfmu-export.so next to it) and forwards every
 * FMI call. The Python slave never raises; it logs a message with status error or
 * discard. The shim passes its own logger to the wrapper (debug logging always on),
 * remembers the worst status logged during a call, and returns
 * max(wrapper status, worst logged status) capped at fmi2Error. After an fmi2Fatal the
 * instance is marked dead and never touched again (no use-after-free in the wrapper).
 * It also loads libpython with RTLD_GLOBAL when the host has no Python of its own
 * (BONE_COSIM_LIBPYTHON, else the path baked in at build time), and it serves
 * fmi2GetReal/fmi2SetReal through two callbacks the Python slave registers while it is
 * instantiated, without the wrapper's Python lists (see bone_cosim_register_fast), and
 * fmi2GetDirectionalDerivative, which the wrapper lacks, through a third callback
 * (bone_cosim_register_derivative).
 *
 * Process exit: the wrapper keeps its interpreter guard in a namespace-scope
 * std::shared_ptr<PyState> and also resets it from an ELF destructor
 * (onLibraryUnload -> finalizePythonInterpreter: pyState = nullptr). At exit() the
 * C++ static destructor (a __cxa_atexit handler) runs first and frees the PyState
 * control block, then _dl_fini runs the ELF destructor, which releases the freed
 * block a second time: a write into freed heap memory at every process exit (valgrind:
 * "Invalid read ... in finalizePythonInterpreter ... block of size 128 free'd"),
 * which aborts the host ("corrupted double-linked list") when that chunk sits in a
 * malloc bin. The shim therefore pins itself (RTLD_NODELETE) and registers an atexit
 * handler after the wrapper is loaded, so it runs before the wrapper's static
 * destructor and calls finalizePythonInterpreter() while the shared_ptr is alive;
 * both later teardown steps then see an empty pointer.
 *
 * Log messages: the wrapper passes its text as the format with no arguments, so the
 * shim never formats it (a stray conversion in an exception text would read bogus
 * varargs); it only undoes "%%" (fmus.base escapes '%' that way).
 */
#define BONE_COSIM_DESERIALIZE_NAME "fmi2DeSerializeFMUstate"
#include "shim_common.h"

#include "fmi2Functions.h"

#include <math.h>
#include <pthread.h>

/* Fast Real exchange (see bone_cosim_register_fast): 0 = done, else the message in msg. */
typedef int FastGet(const fmi2ValueReference* vr, size_t nvr, fmi2Real* value, char* msg,
    size_t cap);
typedef int FastSet(const fmi2ValueReference* vr, size_t nvr, const fmi2Real* value, char* msg,
    size_t cap);
/* Directional derivative (see bone_cosim_register_derivative): dv_unknown = J dv_known. */
typedef int FastDerivative(const fmi2ValueReference* unknown, size_t n_unknown,
    const fmi2ValueReference* known, size_t n_known, const fmi2Real* dv_known,
    fmi2Real* dv_unknown, char* msg, size_t cap);

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;
    fmi2CallbackFunctions mine;
    fmi2Status worst;
    int host_logging;
    int dead;
    char name[256];
    FastGet* fast_get;
    FastSet* fast_set;
    FastDerivative* derivative;
    /* the slave's value buffer (see bone_cosim_register_buffer) */
    const fmi2Real* buffer;
    size_t n_buffer;
    const unsigned char* direct;
    const volatile int* current;
    /* the stop time of fmi2SetupExperiment, when defined (pythonfmu's wrapper passes
     * only the start time to the slave) */
    int stop_defined;
    double stop_time;
} Shim;

static void* g_lib = NULL;
/* The instance whose wrapper fmi2Instantiate (or fmi2Reset) is running in this thread:
 * its Python slave, constructed by the wrapper in the same thread, registers here. */
static _Thread_local Shim* g_pending = NULL;

#define X(fn) static fn##TYPE* p_##fn = NULL;
#define FMI2_ALL(X) \
    X(fmi2SetDebugLogging) X(fmi2Instantiate) X(fmi2FreeInstance) X(fmi2SetupExperiment) \
    X(fmi2EnterInitializationMode) X(fmi2ExitInitializationMode) X(fmi2Terminate) \
    X(fmi2Reset) X(fmi2GetReal) X(fmi2GetInteger) X(fmi2GetBoolean) X(fmi2GetString) \
    X(fmi2SetReal) X(fmi2SetInteger) X(fmi2SetBoolean) X(fmi2SetString) \
    X(fmi2GetFMUstate) X(fmi2SetFMUstate) X(fmi2FreeFMUstate) \
    X(fmi2SerializedFMUstateSize) X(fmi2SerializeFMUstate) X(fmi2DeSerializeFMUstate) \
    X(fmi2DoStep) X(fmi2GetRealStatus)
FMI2_ALL(X)
#undef X

static int load_inner(void)
{
    if (g_lib) return 1;
    char path[4096];
    void* lib = shim_load_wrapper(path, sizeof path);
    if (!lib) return 0;
#define X(fn) p_##fn = (fn##TYPE*)dlsym(lib, #fn); \
    if (!p_##fn) { snprintf(g_error, sizeof g_error, "missing %s in %s", #fn, path); return 0; }
    FMI2_ALL(X)
#undef X
    g_lib = lib;
    shim_wrapper_loaded(lib);
    return 1;
}

static void shim_logger(fmi2ComponentEnvironment env, fmi2String instanceName,
    fmi2Status status, fmi2String category, fmi2String message, ...)
{
    Shim* s = (Shim*)env;
    char buf[8192];
    copy_message(buf, sizeof buf, message); /* the wrapper passes no varargs */
    if (!s) return;
    if (status > s->worst) s->worst = status;
    if (s->host.logger && (s->host_logging || status >= fmi2Warning)) {
        s->host.logger(s->host.componentEnvironment, instanceName ? instanceName : s->name,
            status, category ? category : "logAll", "%s", buf);
    }
}

static void host_log(Shim* s, fmi2Status st, const char* msg)
{
    if (s && s->host.logger)
        s->host.logger(s->host.componentEnvironment, s->name, st, "logStatusError", "%s", msg);
}

static fmi2Status merge(Shim* s, fmi2Status st)
{
    if (st == fmi2Fatal || st == fmi2Pending) {
        s->dead = 1;
        return st;
    }
    fmi2Status w = s->worst > fmi2Error ? fmi2Error : s->worst;
    return w > st ? w : st;
}

#define SHIM(c) Shim* s = (Shim*)(c); \
    if (!s) return fmi2Error; \
    if (s->dead) { host_log(s, fmi2Error, "instance is unusable after a fatal error"); return fmi2Error; } \
    s->worst = fmi2OK;

const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
    fmi2String fmuResourceLocation, const fmi2CallbackFunctions* functions,
    fmi2Boolean visible, fmi2Boolean loggingOn)
{
    Shim* s = (Shim*)calloc(1, sizeof(Shim));
    if (!s) return NULL;
    if (functions) s->host = *functions;
    s->host_logging = loggingOn ? 1 : 0;
    snprintf(s->name, sizeof s->name, "%s", instanceName ? instanceName : "");
    if (fmuType != fmi2CoSimulation) {
        host_log(s, fmi2Error, "this FMU supports co-simulation only");
        free(s);
        return NULL;
    }
    if (!fmuResourceLocation) {
        host_log(s, fmi2Error, "fmuResourceLocation is NULL");
        free(s);
        return NULL;
    }
    if (!instanceName) {
        host_log(s, fmi2Error, "instanceName is NULL");
        free(s);
        return NULL;
    }
    /* the folder checked, and handed on as the file:/// URI pythonfmu's wrapper reads (it
     * strips file:// and turns %20 into a space, nothing else) */
    char dir[4096], msg[8400], uri[8192];
    if (!shim_resource_dir(fmuResourceLocation, 1, dir, sizeof dir, msg, sizeof msg)) {
        host_log(s, fmi2Error, msg);
        free(s);
        return NULL;
    }
    size_t k = (size_t)snprintf(uri, sizeof uri, "file://");
    for (const char* q = dir; *q && k + 4 < sizeof uri; ++q) {
        if (*q == ' ') { memcpy(uri + k, "%20", 3); k += 3; }
        else uri[k++] = *q;
    }
    uri[k] = 0;
    if (!load_inner()) {
        host_log(s, fmi2Error, g_error);
        free(s);
        return NULL;
    }
    s->mine = s->host;
    s->mine.logger = shim_logger;
    s->mine.componentEnvironment = s;
    g_pending = s;
    s->inner = p_fmi2Instantiate(instanceName, fmuType, fmuGUID, uri,
        &s->mine, visible, fmi2True);
    g_pending = NULL;
    if (!s->inner) {
        free(s);
        return NULL;
    }
    return s;
}

void fmi2FreeInstance(fmi2Component c)
{
    Shim* s = (Shim*)c;
    if (!s) return;
    if (!s->dead && s->inner) p_fmi2FreeInstance(s->inner);
    free(s);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n,
    const fmi2String categories[])
{
    SHIM(c)
    (void)n; (void)categories;
    s->host_logging = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol,
    fmi2Real start, fmi2Boolean stopDef, fmi2Real stop)
{
    SHIM(c)
    if (!isfinite(start)) {
        /* refused here: pythonfmu's wrapper would keep it as the last successful time */
        char msg[128];
        snprintf(msg, sizeof msg, "fmi2SetupExperiment: start time %.17g must be finite", start);
        host_log(s, fmi2Error, msg);
        return fmi2Error;
    }
    if (stopDef && !(isfinite(stop) && stop >= start)) {
        char msg[256];
        snprintf(msg, sizeof msg,
            "fmi2SetupExperiment: stop time %.17g must be finite and not before the start time %.17g",
            stop, start);
        host_log(s, fmi2Error, msg);
        return fmi2Error;
    }
    fmi2Status r = merge(s, p_fmi2SetupExperiment(s->inner, tolDef, tol, start, stopDef, stop));
    if (r < fmi2Error) {
        s->stop_defined = stopDef ? 1 : 0;
        s->stop_time = stop;
    }
    return r;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    SHIM(c) return merge(s, p_fmi2EnterInitializationMode(s->inner));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    SHIM(c) return merge(s, p_fmi2ExitInitializationMode(s->inner));
}

fmi2Status fmi2Terminate(fmi2Component c) { SHIM(c) return merge(s, p_fmi2Terminate(s->inner)); }
fmi2Status fmi2Reset(fmi2Component c)
{
    SHIM(c)
    /* the wrapper makes a new Python slave: drop the callbacks of the old one (they die
     * with it) and let the new one register its own */
    s->fast_get = NULL;
    s->fast_set = NULL;
    s->derivative = NULL;
    s->buffer = NULL;
    s->direct = NULL;
    s->current = NULL;
    s->n_buffer = 0;
    s->stop_defined = 0;
    g_pending = s;
    fmi2Status r = p_fmi2Reset(s->inner);
    g_pending = NULL;
    return merge(s, r);
}

/*
 * Fast Real exchange. pythonfmu's wrapper turns every fmi2GetReal/fmi2SetReal into Python
 * lists (one object per value: about 1 ms for the 13k node values of a paper-size mesh,
 * several times per coupling iteration). The project's slaves (fmus.base.VectorSlave)
 * call this function from their constructor, that is while the wrapper's fmi2Instantiate
 * runs, with two ctypes callbacks that take the C arrays as they are; the instance being
 * instantiated then calls them for its Real get/set instead of the wrapper. The callbacks
 * run the slave's own checks (the same messages); a failure comes back as a nonzero
 * return with the message, logged here with fmi2Error, and nothing is stored. Returns 1
 * if registered, 0 if no instantiation of this library is under way.
 */
int bone_cosim_register_fast(FastGet* get, FastSet* set)
{
    if (!g_pending || !get || !set) return 0;
    g_pending->fast_get = get;
    g_pending->fast_set = set;
    return 1;
}

/*
 * Directional derivatives. pythonfmu 0.7.0 has no fmi2GetDirectionalDerivative (its
 * wrapper exports the function and always returns fmi2Error). A slave that provides them
 * registers one ctypes callback here while it is instantiated, as for the fast exchange;
 * the shim then answers fmi2GetDirectionalDerivative through it. Returns 1 if registered.
 */
int bone_cosim_register_derivative(FastDerivative* derivative)
{
    if (!g_pending || !derivative) return 0;
    g_pending->derivative = derivative;
    return 1;
}

/*
 * Scalar gets without Python. A host that reads one value per fmi2GetReal (the FMU
 * Compliance Checker, many tools' variable-by-variable access) paid a ctypes callback per
 * call: the GIL, a Python frame and a few numpy operations, tens of microseconds. The
 * slave registers its Real value buffer (never reallocated), a byte per value reference
 * saying whether the buffer holds that value itself (0 for values computed when read), and
 * a flag it keeps at 1 only while no output is stale (it updates the flag at the end of
 * every call into Python). While the flag is 1 and every requested value reference is in
 * range and direct, fmi2GetReal copies from the buffer here; otherwise it goes to Python.
 * FMI forbids concurrent calls on one instance, so no Python code of this instance runs
 * meanwhile. Returns 1 if registered.
 */
int bone_cosim_register_buffer(const fmi2Real* buffer, size_t n, const unsigned char* direct,
    const volatile int* current)
{
    if (!g_pending || !buffer || !direct || !current) return 0;
    g_pending->buffer = buffer;
    g_pending->n_buffer = n;
    g_pending->direct = direct;
    g_pending->current = current;
    return 1;
}

static int from_buffer(const Shim* s, const fmi2ValueReference* vr, size_t nvr, fmi2Real* value)
{
    if (!s->buffer || !*s->current) return 0;
    for (size_t i = 0; i < nvr; ++i)
        if (vr[i] >= s->n_buffer || !s->direct[vr[i]]) return 0;
    for (size_t i = 0; i < nvr; ++i) value[i] = s->buffer[vr[i]];
    return 1;
}

static fmi2Status fast_status(Shim* s, int rc, const char* msg)
{
    if (rc == 0) return fmi2OK;
    host_log(s, fmi2Error, msg[0] ? msg : "fast Real exchange failed");
    return fmi2Error;
}

/* fmi2GetReal / fmi2SetReal: through the registered callback if there is one. A get is
 * answered from the value buffer when it can be (see bone_cosim_register_buffer); a set
 * never is (the checks and the slave's reactions to new inputs live in Python). */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    fmi2Real value[])
{
    SHIM(c) if (nvr == 0) return fmi2OK;
    if (!vr || !value) { host_log(s, fmi2Error, "fmi2GetReal: NULL array"); return fmi2Error; }
    if (from_buffer(s, vr, nvr, value)) return fmi2OK;
    if (s->fast_get) {
        char msg[2048] = "";
        return fast_status(s, s->fast_get(vr, nvr, value, msg, sizeof msg), msg);
    }
    return merge(s, p_fmi2GetReal(s->inner, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
    const fmi2Real value[])
{
    SHIM(c) if (nvr == 0) return fmi2OK;
    if (!vr || !value) { host_log(s, fmi2Error, "fmi2SetReal: NULL array"); return fmi2Error; }
    if (s->fast_set) {
        char msg[2048] = "";
        return fast_status(s, s->fast_set(vr, nvr, value, msg, sizeof msg), msg);
    }
    return merge(s, p_fmi2SetReal(s->inner, vr, nvr, value));
}

#define GETSET(fn, T) \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, T value[]) \
    { SHIM(c) if (nvr == 0) return fmi2OK; \
      if (!vr || !value) { host_log(s, fmi2Error, #fn ": NULL array"); return fmi2Error; } \
      return merge(s, p_##fn(s->inner, vr, nvr, value)); }
GETSET(fmi2GetInteger, fmi2Integer)
GETSET(fmi2GetBoolean, fmi2Boolean)
GETSET(fmi2GetString, fmi2String)
GETSET(fmi2SetInteger, const fmi2Integer)
GETSET(fmi2SetBoolean, const fmi2Boolean)
GETSET(fmi2SetString, const fmi2String)

/* The states handed to hosts and not freed yet, for all instances of this process: fmusim
 * 0.0.39 passes the state itself to fmi2FreeFMUstate instead of its address (FMIUtil.c,
 * FMISaveFMUStateToFile and FMIRestoreFMUStateFromFile), which made the wrapper read the
 * Python object's reference count as an object pointer (a segmentation fault). A pointer
 * that is one of these states is therefore freed as that state. Process-wide (and under a
 * lock) because FMI 2.0 hosts may free a state through another instance of the FMU. */
static pthread_mutex_t g_states_lock = PTHREAD_MUTEX_INITIALIZER;
static void** g_states = NULL;
static size_t g_n_states = 0, g_cap_states = 0;

static long find_state_locked(const void* st)
{
    for (size_t i = 0; i < g_n_states; ++i)
        if (g_states[i] == st) return (long)i;
    return -1;
}

static int is_state(const void* st)
{
    pthread_mutex_lock(&g_states_lock);
    int found = st && find_state_locked(st) >= 0;
    pthread_mutex_unlock(&g_states_lock);
    return found;
}

static void remember_state(void* st)
{
    if (!st) return;
    pthread_mutex_lock(&g_states_lock);
    if (find_state_locked(st) < 0) {
        if (g_n_states == g_cap_states) {
            size_t cap = g_cap_states ? 2 * g_cap_states : 8;
            void** grown = (void**)realloc(g_states, cap * sizeof(void*));
            if (grown) { g_states = grown; g_cap_states = cap; }
        }
        if (g_n_states < g_cap_states) g_states[g_n_states++] = st;
    }
    pthread_mutex_unlock(&g_states_lock);
}

static void forget_state(const void* st)
{
    pthread_mutex_lock(&g_states_lock);
    long i = st ? find_state_locked(st) : -1;
    if (i >= 0) g_states[i] = g_states[--g_n_states];
    pthread_mutex_unlock(&g_states_lock);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate* st)
{
    SHIM(c)
    if (!st) { host_log(s, fmi2Error, "fmi2GetFMUstate: NULL argument"); return fmi2Error; }
    fmi2FMUstate fresh = NULL;
    if (*st && is_state(*st)) { /* FMI: overwrite the given state */
        forget_state(*st);
        p_fmi2FreeFMUstate(s->inner, st);
    } /* a pointer that is no live state (freed already) is not freed again */
    fmi2Status r = merge(s, p_fmi2GetFMUstate(s->inner, &fresh));
    *st = fresh;
    if (r < fmi2Error) remember_state(fresh);
    return r;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st)
{
    SHIM(c)
    if (!st) { host_log(s, fmi2Error, "fmi2SetFMUstate: NULL state"); return fmi2Error; }
    if (!is_state(st)) {
        host_log(s, fmi2Error, "fmi2SetFMUstate: not a state of this FMU (freed, or never handed out)");
        return fmi2Error;
    }
    return merge(s, p_fmi2SetFMUstate(s->inner, st));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate* st)
{
    SHIM(c)
    if (!st) return fmi2OK;
    if (is_state(st)) {
        /* the host passed the state itself, not its address (see g_states) */
        fmi2FMUstate own = (fmi2FMUstate)st;
        forget_state(own);
        return merge(s, p_fmi2FreeFMUstate(s->inner, &own));
    }
    if (!*st) return fmi2OK;
    if (!is_state(*st)) {
        /* freed already (or never handed out): freeing it again would release memory
         * that is no longer the state's */
        host_log(s, fmi2Error, "fmi2FreeFMUstate: not a state of this FMU (freed already, or never handed out)");
        return fmi2Error;
    }
    forget_state(*st);
    fmi2Status r = merge(s, p_fmi2FreeFMUstate(s->inner, st));
    *st = NULL;
    return r;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t* size)
{
    SHIM(c)
    if (!st || !size) { host_log(s, fmi2Error, "fmi2SerializedFMUstateSize: NULL argument"); return fmi2Error; }
    if (!is_state(st)) {
        host_log(s, fmi2Error, "fmi2SerializedFMUstateSize: not a state of this FMU (freed, or never handed out)");
        return fmi2Error;
    }
    return merge(s, p_fmi2SerializedFMUstateSize(s->inner, st, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t n)
{
    SHIM(c)
    if (!st || (n && !b)) { host_log(s, fmi2Error, "fmi2SerializeFMUstate: NULL argument"); return fmi2Error; }
    if (!is_state(st)) {
        host_log(s, fmi2Error, "fmi2SerializeFMUstate: not a state of this FMU (freed, or never handed out)");
        return fmi2Error;
    }
    return merge(s, p_fmi2SerializeFMUstate(s->inner, st, b, n));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
    fmi2FMUstate* st)
{
    SHIM(c)
    if (!b || !st) { host_log(s, fmi2Error, "fmi2DeSerializeFMUstate: NULL argument"); return fmi2Error; }
    g_deser_active = 1;
    g_deser_refused = 0;
    fmi2Status r = merge(s, p_fmi2DeSerializeFMUstate(s->inner, b, n, st));
    g_deser_active = 0;
    if (r == fmi2Fatal || r == fmi2Pending) return r;
    if (g_deser_refused) {
        host_log(s, fmi2Error, g_deser_msg);
        r = fmi2Error;
    }
    if (r >= fmi2Error && *st) {
        /* refused bytes (garbage, truncated, another FMU's): no state for the host */
        p_fmi2FreeFMUstate(s->inner, st);
        *st = NULL;
    }
    if (r < fmi2Error) remember_state(*st);
    return r;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference unknown[],
    size_t n_unknown, const fmi2ValueReference known[], size_t n_known, const fmi2Real dv_known[],
    fmi2Real dv_unknown[])
{
    SHIM(c)
    if (!s->derivative) {
        host_log(s, fmi2Error, "fmi2GetDirectionalDerivative is not supported by this FMU");
        return fmi2Error;
    }
    if (n_unknown == 0) return fmi2OK;
    if (!unknown || !dv_unknown || (n_known > 0 && (!known || !dv_known))) {
        host_log(s, fmi2Error, "fmi2GetDirectionalDerivative: NULL array");
        return fmi2Error;
    }
    char msg[2048] = "";
    return fast_status(s, s->derivative(unknown, n_unknown, known, n_known, dv_known, dv_unknown,
        msg, sizeof msg), msg);
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
    size_t nvr, const fmi2Integer order[], const fmi2Real value[])
{
    SHIM(c) (void)vr; (void)nvr; (void)order; (void)value;
    host_log(s, fmi2Error, "fmi2SetRealInputDerivatives is not supported");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
    size_t nvr, const fmi2Integer order[], fmi2Real value[])
{
    SHIM(c) (void)vr; (void)nvr; (void)order; (void)value;
    host_log(s, fmi2Error, "fmi2GetRealOutputDerivatives is not supported");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior)
{
    SHIM(c)
    if (s->stop_defined && isfinite(t) && isfinite(h)) {
        /* FMI 2.0, fmi2SetupExperiment: a step past a defined stop time is an error
         * (within round-off of the communication points) */
        double a = s->stop_time < 0 ? -s->stop_time : s->stop_time, b = h < 0 ? -h : h;
        double scale = a > b ? a : b;
        double end = t + h, tol = 1e-9 * (scale > 1.0 ? scale : 1.0);
        if (end > s->stop_time + tol) {
            char msg[256];
            snprintf(msg, sizeof msg,
                "fmi2DoStep: the step from %.17g by %.17g ends past the stop time %.17g "
                "given to fmi2SetupExperiment", t, h, s->stop_time);
            host_log(s, fmi2Error, msg);
            return fmi2Error;
        }
    }
    return merge(s, p_fmi2DoStep(s->inner, t, h, noSetPrior));
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    SHIM(c) host_log(s, fmi2Error, "fmi2CancelStep: doStep is synchronous");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status* v)
{
    SHIM(c) (void)k; (void)v;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real* v)
{
    SHIM(c) return merge(s, p_fmi2GetRealStatus(s->inner, k, v));
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer* v)
{
    SHIM(c) (void)k; (void)v;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean* v)
{
    SHIM(c) (void)k; (void)v;
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String* v)
{
    SHIM(c) (void)k; (void)v;
    return fmi2Discard;
}
