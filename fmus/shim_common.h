/*
 * bone-cosim status shims: the part shared by the FMI 2.0 shim (fmi2_status_shim.c) and the
 * FMI 3.0 shim (fmi3_status_shim.c). Both are the FMU's binary and load pythonfmu's (or
 * pythonfmu3's) unmodified wrapper, pythonfmu-export.so, next to themselves; this header
 * holds what does not depend on the FMI version: loading libpython when the host has none
 * (and telling that interpreter its home), ordering the wrapper's teardown at process exit,
 * undoing the "%%" escapes of log messages, and the refusal of serialized state bytes
 * reported by the Python slave. Included once by each shim (static functions).
 */
#ifndef BONE_COSIM_SHIM_COMMON_H
#define BONE_COSIM_SHIM_COMMON_H

#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <wchar.h>
#include <unistd.h>

static int shim_hex(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* The FMU's resources folder from a file URI (``uri``: FMI 2.0's fmuResourceLocation,
 * percent-escapes decoded; file:/, file:///, file://localhost/) or a native path (FMI 3.0's
 * resourcePath), into ``out``. Returns 0 with a message in ``msg`` where the folder is not
 * this FMU's resources, or has a path pythonfmu's wrapper cannot open: the wrapper reads
 * "%20" as a space, and crashes (FMI 2.0) or hangs (FMI 3.0) on a folder it cannot find. */
static int shim_resource_dir(const char* loc, int uri, char* out, size_t cap, char* msg,
    size_t mcap)
{
    const char* p = loc;
    if (uri) {
        if (strncmp(p, "file://localhost/", 17) == 0) p += 16;
        else if (strncmp(p, "file:///", 8) == 0) p += 7;
        else if (strncmp(p, "file:/", 6) == 0 && p[6] != '/') p += 5;
        else {
            snprintf(msg, mcap, "fmuResourceLocation '%s' is not a local file: URI", loc);
            return 0;
        }
    }
    size_t n = 0;
    for (; *p; ++p) {
        char c = *p;
        if (uri && c == '%' && shim_hex(p[1]) >= 0 && shim_hex(p[2]) >= 0) {
            c = (char)(shim_hex(p[1]) * 16 + shim_hex(p[2]));
            p += 2;
        }
        if (n + 1 >= cap) {
            snprintf(msg, mcap, "the resource location '%s' is too long", loc);
            return 0;
        }
        out[n++] = c;
    }
    while (n > 1 && out[n - 1] == '/') --n;
    out[n] = 0;
    if (strstr(out, "%20")) {
        snprintf(msg, mcap, "the FMU's folder '%s' has '%%20' in its path, which pythonfmu's "
            "wrapper reads as a space: extract the FMU to another folder", out);
        return 0;
    }
    char probe[4200];
    snprintf(probe, sizeof probe, "%s/slavemodule.txt", out);
    if (access(probe, R_OK) != 0) {
        snprintf(msg, mcap, "no resources of this FMU in '%s' (no slavemodule.txt there; "
            "the resource location '%s')", out, loc);
        return 0;
    }
    return 1;
}

#ifndef BONE_COSIM_LIBPYTHON_DEFAULT
#define BONE_COSIM_LIBPYTHON_DEFAULT "libpython3.so"
#endif
#ifndef BONE_COSIM_PYTHONHOME_DEFAULT
#define BONE_COSIM_PYTHONHOME_DEFAULT ""
#endif

static char g_error[1024] = "";
static void (*g_wrapper_finalize)(void) = NULL;

/* atexit handler: tear the wrapper's PyState down in the right order (see top). */
static void release_wrapper_at_exit(void)
{
    void (*fin)(void) = g_wrapper_finalize;
    g_wrapper_finalize = NULL;
    if (fin) fin();
}

/* Called once the wrapper is loaded (its static constructors have run, so its
 * static destructor is already registered and our later handler runs before it).
 * The shim is pinned so that the handler stays mapped after a host's dlclose and is
 * not run by dlclose (that would finalize an embedded interpreter mid-process). */
static void arrange_wrapper_teardown(void* lib, const char* self_path)
{
    void (*fin)(void) = NULL;
    *(void**)(&fin) = dlsym(lib, "finalizePythonInterpreter");
    if (!fin) return; /* another wrapper version: nothing to order */
    if (!dlopen(self_path, RTLD_NOW | RTLD_NOLOAD | RTLD_NODELETE)) return;
    g_wrapper_finalize = fin;
    if (atexit(release_wrapper_at_exit) != 0) g_wrapper_finalize = NULL;
}

/*
 * The host has no Python and the shim has just loaded libpython: tell the interpreter that
 * pythonfmu's wrapper is about to start where its home is (the building interpreter's
 * sys.base_prefix, baked in), unless PYTHONHOME is set or another libpython was chosen by
 * BONE_COSIM_LIBPYTHON. Without it the embedded interpreter derives its prefix from the
 * first "python3" on the host's PATH, which may be another installation (its standard
 * library's C modules then fail to import). Nothing is changed in the environment, so a
 * Python the host starts itself is not redirected.
 */
static void set_python_home(void* libpy, const char* loaded)
{
    static wchar_t* home = NULL; /* must stay valid while the interpreter runs */
    const char* baked = BONE_COSIM_PYTHONHOME_DEFAULT;
    if (!baked[0] || getenv("PYTHONHOME") || strcmp(loaded, BONE_COSIM_LIBPYTHON_DEFAULT) != 0)
        return;
    void (*set_home)(const wchar_t*) = NULL;
    wchar_t* (*decode)(const char*, size_t*) = NULL;
    *(void**)(&set_home) = dlsym(libpy, "Py_SetPythonHome");
    *(void**)(&decode) = dlsym(libpy, "Py_DecodeLocale");
    if (!set_home || !decode || home) return;
    home = decode(baked, NULL);
    if (home) set_home(home);
}

/*
 * Load libpython (when the host has no Python) and the wrapper pythonfmu-export.so next to
 * this library. Returns the wrapper's handle (its path in wrapper_path), or NULL with the reason in
 * g_error.
 */
static void* shim_load_wrapper(char* wrapper_path, size_t cap)
{
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") == NULL) {
        const char* py = getenv("BONE_COSIM_LIBPYTHON");
        if (!py || !*py) py = BONE_COSIM_LIBPYTHON_DEFAULT;
        void* libpy = dlopen(py, RTLD_NOW | RTLD_GLOBAL);
        if (!libpy) {
            snprintf(g_error, sizeof g_error,
                "cannot load libpython '%s' (set BONE_COSIM_LIBPYTHON, see `bone-cosim fmu-env`): %s",
                py, dlerror());
            return NULL;
        }
        set_python_home(libpy, py);
    }
    Dl_info info;
    if (!dladdr((void*)&shim_load_wrapper, &info) || !info.dli_fname) {
        snprintf(g_error, sizeof g_error, "cannot locate the FMU binary");
        return NULL;
    }
    snprintf(wrapper_path, cap, "%s", info.dli_fname);
    char* slash = strrchr(wrapper_path, '/');
    if (slash) *(slash + 1) = '\0'; else wrapper_path[0] = '\0';
    strncat(wrapper_path, "pythonfmu-export.so", cap - strlen(wrapper_path) - 1);
    void* lib = dlopen(wrapper_path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        snprintf(g_error, sizeof g_error, "cannot load '%s': %s", wrapper_path, dlerror());
        return NULL;
    }
    return lib;
}

/* Once every wrapper function is resolved: order the teardown (see the shims' top). */
static void shim_wrapper_loaded(void* lib)
{
    Dl_info info;
    if (dladdr((void*)&shim_wrapper_loaded, &info) && info.dli_fname)
        arrange_wrapper_teardown(lib, info.dli_fname);
}

/* Copy a wrapper log message: "%%" -> "%", every other character as is. */
static void copy_message(char* buf, size_t n, const char* message)
{
    size_t j = 0;
    if (!message) message = "";
    for (size_t i = 0; message[i] && j + 1 < n; ++i) {
        if (message[i] == '%' && message[i + 1] == '%') ++i;
        buf[j++] = message[i];
    }
    buf[j] = '\0';
}

/*
 * State bytes refused by the Python slave. pythonfmu's wrapper calls the slave class's
 * _fmu_state_from_bytes (no instance, so it cannot log); for bytes that are not a state
 * it calls this function, and the running DeSerializeFMUstate of this thread returns an
 * error with the message and no state. Outside such a call it does nothing.
 */
static _Thread_local int g_deser_active = 0;
static _Thread_local int g_deser_refused = 0;
static _Thread_local char g_deser_msg[512] = "";

void bone_cosim_refuse_state(const char* msg)
{
    if (!g_deser_active) return;
    g_deser_refused = 1;
    snprintf(g_deser_msg, sizeof g_deser_msg, "%s: %s", BONE_COSIM_DESERIALIZE_NAME,
        msg ? msg : "the bytes are not an FMU state");
}

#endif
