"""The environment a host process without its own Python needs to run these FMUs.

The FMU binary (the status shim) loads libpython with ``RTLD_GLOBAL`` when the host
has not, then pythonfmu's wrapper starts an embedded interpreter. That interpreter
must find this installation's standard library and third-party packages (numpy,
scipy, scikit-fem); the project's own packages travel inside the FMU.
"""

from __future__ import annotations

import os
import sys
import sysconfig

from fmus.build import default_libpython

__all__ = ["fmu_environment", "format_environment"]


def fmu_environment() -> dict[str, str]:
    """Variables to set in a non-Python host: libpython, PYTHONHOME, PYTHONPATH.

    Returns
    -------
    dict
        ``BONE_COSIM_LIBPYTHON`` (libpython the shim loads), ``LD_LIBRARY_PATH``
        (its directory first, then the current value), ``PYTHONHOME``
        (``sys.base_prefix``) and ``PYTHONPATH`` (this environment's site-packages).
    """
    lib = default_libpython()
    libdir = os.path.dirname(lib) if lib else ""
    paths: list[str] = []
    for key in ("purelib", "platlib"):
        p = sysconfig.get_paths()[key]
        if p not in paths:
            paths.append(p)
    ld = [libdir] if libdir else []
    if os.environ.get("LD_LIBRARY_PATH"):
        ld += [p for p in os.environ["LD_LIBRARY_PATH"].split(os.pathsep) if p and p != libdir]
    return {
        "BONE_COSIM_LIBPYTHON": lib,
        "LD_LIBRARY_PATH": os.pathsep.join(ld),
        "PYTHONHOME": sys.base_prefix,
        "PYTHONPATH": os.pathsep.join(paths),
    }


def format_environment(env: dict[str, str], fmt: str = "sh") -> str:
    """Render as ``export K='V'`` lines (sh), ``K=V`` lines (dotenv) or JSON."""
    if fmt == "json":
        import json

        return json.dumps(env, indent=2)
    if fmt == "dotenv":
        return "\n".join(f"{k}={v}" for k, v in env.items())
    if fmt == "sh":
        return "\n".join(f"export {k}='{v}'" for k, v in env.items())
    raise ValueError(f"unknown format {fmt!r} (sh, dotenv, json)")
