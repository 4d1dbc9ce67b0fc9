"""Compiled element kernels (``_kernels.c``) for the residual, the tangent and psi.

The C source is compiled on first use with the system C compiler (``$CC``, ``cc`` or
``gcc``; the FMU build needs one too) into a shared library kept in a cache
directory, named by a hash of the source, the flags and the machine, so every
process and every unpacked FMU of this version shares one build:

- ``$BONE_COSIM_CACHE`` if set, else ``$XDG_CACHE_HOME/bone-cosim`` (default
  ``~/.cache/bone-cosim``), else a per-user folder in the temporary directory.

The library is written to a temporary name and renamed, so concurrent processes
never see half a file. Without a compiler (or when the build fails),
:func:`load` raises :class:`KernelUnavailable` with the compiler's message and the
solver falls back to the numpy kernels (``MechanicsConfig.kernels = "auto"``) or
reports it (``"c"``). The numpy path in :mod:`mechanics.materials` and
:mod:`mechanics.solver` is the reference the tests compare with.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("_kernels.c")
_FLAGS = ["-O3", "-std=c99", "-fPIC", "-shared", "-fno-fast-math"]
_lib: ctypes.CDLL | None = None
_error: str | None = None


class KernelUnavailable(RuntimeError):
    """The C kernels could not be built or loaded (the message says why)."""


def _cache_dirs() -> list[Path]:
    env = os.environ.get("BONE_COSIM_CACHE")
    if env:
        return [Path(env)]
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return [base / "bone-cosim", Path(tempfile.gettempdir()) / f"bone-cosim-{uid}"]


def _library_name(cc: str) -> str:
    h = hashlib.sha256()
    h.update(SOURCE.read_bytes())
    h.update(" ".join([cc, *_FLAGS, platform.machine(), sys.platform]).encode())
    return f"kernels-{h.hexdigest()[:16]}.so"


def _build(cc: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        cmd = [cc, *_FLAGS, "-o", tmp, str(SOURCE), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise KernelUnavailable(
                f"compiling the C kernels failed ({' '.join(cmd)}): {proc.stderr.strip()}"
            )
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    lib.bc_assemble.argtypes = [i64, i64, p, p, p, p, p, p, p, p, i32, p, p, p, p, p]
    lib.bc_assemble.restype = i32
    lib.bc_reweight.argtypes = [i64, i64, p, p, p, p, p, p]
    lib.bc_reweight.restype = i32
    lib.bc_energy.argtypes = [i64, i64, p, p, p, p, p, p, p, i32, p]
    lib.bc_energy.restype = i32


def load() -> ctypes.CDLL:
    """The compiled kernels (built on first use); :class:`KernelUnavailable` if impossible."""
    global _lib, _error
    if _lib is not None:
        return _lib
    if _error is not None:
        raise KernelUnavailable(_error)
    try:
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if not cc:
            raise KernelUnavailable("no C compiler found (set CC, or install cc/gcc)")
        name = _library_name(cc)
        errors = []
        for d in _cache_dirs():
            path = d / name
            try:
                if not path.exists():
                    _build(cc, path)
                lib = ctypes.CDLL(str(path))
            except KernelUnavailable:
                raise
            except OSError as exc:  # cache folder not writable, or a bad file: next one
                errors.append(f"{d}: {exc}")
                continue
            _declare(lib)
            _lib = lib
            return lib
        raise KernelUnavailable("no usable cache folder for the C kernels: " + "; ".join(errors))
    except KernelUnavailable as exc:
        _error = str(exc)
        raise


def available() -> bool:
    """True if the C kernels can be used (builds them on the first call)."""
    try:
        load()
    except KernelUnavailable:
        return False
    return True


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


class ElementKernels:
    """The compiled kernels bound to one mesh's element data.

    Parameters
    ----------
    edofs
        (E, 12) int64 element dofs (local index ``2 s + a``).
    dN
        (E, 6, 2, Q) shape function gradients at the quadrature points (used in
        place if C-contiguous float, as ``MechanicsSolver`` keeps them).
    wdx
        (E, Q) thickness times quadrature weight times |det J|.
    kind
        (E,) 0 neo-Hookean, 1 Saint Venant-Kirchhoff.
    lam, mu
        (E,) Lame parameters.
    plane_stress
        Plane stress (True) or plane strain.
    n_dofs
        Number of displacement dofs.
    """

    def __init__(self, edofs, dN, wdx, kind, lam, mu, plane_stress: bool, n_dofs: int) -> None:
        self.lib = load()
        self.edofs = np.ascontiguousarray(edofs, dtype=np.int64)
        self.dN = np.ascontiguousarray(dN, dtype=float)
        self.wdx = np.ascontiguousarray(wdx, dtype=float)
        self.kind = np.ascontiguousarray(kind, dtype=np.int8)
        self.lam = np.ascontiguousarray(lam, dtype=float)
        self.mu = np.ascontiguousarray(mu, dtype=float)
        self.n_el, self.n_q = self.wdx.shape
        self.plane_stress = int(bool(plane_stress))
        self.n_dofs = int(n_dofs)
        if self.edofs.shape != (self.n_el, 12) or self.dN.shape != (self.n_el, 6, 2, self.n_q):
            raise ValueError("ElementKernels: inconsistent element array shapes")

    def _weights(self, w: np.ndarray) -> np.ndarray:
        w = np.ascontiguousarray(w, dtype=float)
        if w.shape != (self.n_el, self.n_q):
            raise ValueError(f"density weights must be ({self.n_el}, {self.n_q}), got {w.shape}")
        return w

    def _out(self, a: np.ndarray | None, shape: tuple[int, ...], name: str) -> int | None:
        if a is None:
            return None
        if a.shape != shape or a.dtype != float or not a.flags.c_contiguous:
            raise ValueError(f"{name} must be a C-contiguous float array {shape}")
        return _ptr(a)

    def internal_force(
        self,
        u: np.ndarray,
        w: np.ndarray,
        psi: np.ndarray | None = None,
        P: np.ndarray | None = None,
    ) -> tuple[np.ndarray, int]:
        """Internal force (n_dofs,) and the status (0 ok, 1 inadmissible, 2 non-finite).

        In the same pass, optionally: the unweighted strain energy density at the
        quadrature points into ``psi`` (E, Q), and the unweighted stress into ``P``
        (E, Q, 4) for :meth:`reweighted_force`.
        """
        u = np.ascontiguousarray(u, dtype=float)
        w = self._weights(w)
        pp = self._out(psi, (self.n_el, self.n_q), "psi")
        pP = self._out(P, (self.n_el, self.n_q, 4), "P")
        f = np.zeros(self.n_dofs)
        st = self.lib.bc_assemble(
            self.n_el, self.n_q, _ptr(u), _ptr(self.edofs), _ptr(self.dN), _ptr(self.wdx),
            _ptr(self.kind), _ptr(self.lam), _ptr(self.mu), _ptr(w), self.plane_stress,
            _ptr(f), None, None, pp, pP,
        )  # fmt: skip
        return f, int(st)

    def reweighted_force(self, P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, int]:
        """Internal force from a stored unweighted stress ``P`` with new weights ``w``."""
        w = self._weights(w)
        pP = self._out(P, (self.n_el, self.n_q, 4), "P")
        f = np.zeros(self.n_dofs)
        st = self.lib.bc_reweight(
            self.n_el, self.n_q, _ptr(self.edofs), _ptr(self.dN), _ptr(self.wdx), _ptr(w), pP,
            _ptr(f),
        )  # fmt: skip
        return f, int(st)

    def force_and_tangent(
        self, u: np.ndarray, w: np.ndarray, kmap: np.ndarray, nnz: int
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Internal force, tangent values ``data[kmap[e, i, j]] += k_e[i, j]`` and the status.

        ``kmap`` (E, 12, 12) int32; entries < 0 are not stored (fixed dofs).
        """
        u = np.ascontiguousarray(u, dtype=float)
        w = self._weights(w)
        shape = (self.n_el, 12, 12)
        if kmap.dtype != np.int32 or kmap.shape != shape or not kmap.flags.c_contiguous:
            raise ValueError("kmap must be a C-contiguous int32 array (E, 12, 12)")
        f = np.zeros(self.n_dofs)
        data = np.zeros(int(nnz))
        st = self.lib.bc_assemble(
            self.n_el, self.n_q, _ptr(u), _ptr(self.edofs), _ptr(self.dN), _ptr(self.wdx),
            _ptr(self.kind), _ptr(self.lam), _ptr(self.mu), _ptr(w), self.plane_stress,
            _ptr(f), _ptr(data), _ptr(kmap), None, None,
        )  # fmt: skip
        return f, data, int(st)

    def energy(self, u: np.ndarray, elements: np.ndarray) -> tuple[np.ndarray, int]:
        """Unweighted psi (len(elements), Q) at the quadrature points of ``elements``."""
        u = np.ascontiguousarray(u, dtype=float)
        sel = np.ascontiguousarray(elements, dtype=np.int64)
        psi = np.empty((sel.size, self.n_q))
        st = self.lib.bc_energy(
            sel.size, self.n_q, _ptr(sel), _ptr(u), _ptr(self.edofs), _ptr(self.dN),
            _ptr(self.kind), _ptr(self.lam), _ptr(self.mu), self.plane_stress, _ptr(psi),
        )  # fmt: skip
        return psi, int(st)
