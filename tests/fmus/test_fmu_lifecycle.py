"""Host processes survive every FMU life cycle, including exit without fmi2FreeInstance.

Regression for the "corrupted double-linked list" abort at the exit of fmpy hosts:
pythonfmu 0.7.0's wrapper destroys its static ``shared_ptr<PyState>`` in a
``__cxa_atexit`` handler and afterwards assigns ``nullptr`` to it from an ELF
destructor, releasing the freed control block a second time (a write into freed heap
memory at every exit; it only aborts when the chunk sits in a malloc bin, ~1 run in 8).
The status shim now runs the wrapper's teardown first, from its own atexit handler.

The crash is made deterministic with a preloaded ``operator delete`` that never frees
and fills the block with 32-bit ones: a second release of a freed control block then
reads ``use_count == 1`` and calls through a poisoned vtable (SIGSEGV).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.fmu

POISON_C = r"""
#include <malloc.h>
#include <stdint.h>
#include <stddef.h>
static void poison(void* p)
{
    if (!p) return;
    size_t n = malloc_usable_size(p) / sizeof(uint32_t);
    uint32_t* w = (uint32_t*)p;
    for (size_t i = 0; i < n; ++i) w[i] = 1u;
}
void _ZdlPv(void* p) { poison(p); }              /* operator delete(void*) */
void _ZdlPvm(void* p, size_t n) { (void)n; poison(p); } /* sized delete */
"""

HOST = textwrap.dedent(
    """
    import sys
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi1 import FMICallException

    mode, mech_fmu, mech_dir, bio_fmu, bio_dir = sys.argv[1:6]

    def open_fmu(path, unzipdir):
        md = read_model_description(path)
        s = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, instanceName="lifecycle",
                      modelIdentifier=md.coSimulation.modelIdentifier)
        s.instantiate()
        return s, {v.name: v.valueReference for v in md.modelVariables}

    mech, mvr = open_fmu(mech_fmu, mech_dir)
    bio, bvr = open_fmu(bio_fmu, bio_dir)
    if mode in ("discard", "free"):
        for s in (mech, bio):
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
        mech.setInteger([mvr["newton.max_iter"], mvr["newton.max_substeps"]], [2, 1])
        for s in (mech, bio):
            s.exitInitializationMode()
        mech.setReal([mvr["load"]], [3.0e5])
        try:
            mech.doStep(0.0, 0.05)  # Newton fails: fmi2Discard
        except FMICallException as e:
            assert e.status == 2, e.status
        else:
            raise SystemExit("expected fmi2Discard")
        try:
            bio.setReal([bvr["psi[1]"]], [-1.0])  # refused: fmi2Error
        except FMICallException as e:
            assert e.status == 3, e.status
        else:
            raise SystemExit("expected fmi2Error")
        bio.doStep(0.0, 0.05)
    if mode == "free":
        for s in (mech, bio):
            s.terminate()
            s.freeInstance()
    print("host done", flush=True)
    """
)


@pytest.fixture(scope="module")
def poison_lib(tmp_path_factory) -> Path:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        pytest.skip("no C compiler")
    d = tmp_path_factory.mktemp("poison")
    (d / "poison.c").write_text(POISON_C)
    out = d / "poison.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O1", str(d / "poison.c"), "-o", str(out)], check=True)
    return out


def _run_host(built, tmp_path: Path, mode: str, preload: Path | None):
    script = tmp_path / "host.py"
    script.write_text(HOST)
    env = dict(os.environ)
    if preload is not None:
        env["LD_PRELOAD"] = str(preload)
    args = [
        sys.executable,
        str(script),
        mode,
        str(built.mechanics),
        str(built.unzipped["Mechanics"]),
        str(built.biology),
        str(built.unzipped["Biology"]),
    ]
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=120, check=False)


def _assert_clean_exit(proc, what: str) -> None:
    err = proc.stderr.lower()
    assert proc.returncode == 0, f"{what}: exit code {proc.returncode}\n{proc.stderr[-3000:]}"
    assert "host done" in proc.stdout, f"{what}: host did not finish\n{proc.stderr[-3000:]}"
    for bad in ("corrupted", "double free", "free(): invalid", "malloc():"):
        assert bad not in err, f"{what}: heap error {bad!r} in stderr\n{proc.stderr[-3000:]}"


@pytest.mark.parametrize("mode", ["bare", "discard", "free"])
def test_exit_never_touches_freed_wrapper_state(built, poison_lib, tmp_path, mode):
    """Exit after instantiate only / after a discard and an error (no free) / after free."""
    proc = _run_host(built, tmp_path, mode, poison_lib)
    _assert_clean_exit(proc, f"{mode} (poisoned delete)")


def test_exit_after_discard_without_free_repeated(built, tmp_path):
    """The reported pattern, plain allocator, several times."""
    for i in range(2):
        proc = _run_host(built, tmp_path, "discard", None)
        _assert_clean_exit(proc, f"discard run {i}")
