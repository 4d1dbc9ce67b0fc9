"""A complete small co-simulation master for Mechanics.fmu and Biology.fmu, plain fmpy.

Usage::

    python standalone_fmpy.py Mechanics.fmu Biology.fmu T_END DT OUT.npz [--tol 1e-6]
        [--max-iterations 60] [--omega 0.5]

No project import: only fmpy and numpy, so it shows what a user's own master needs.
Per macro step ``[t, t + H]`` (load of example 2 at ``t + H``, see :func:`load`):

1. both FMUs' states are saved (``fmi2GetFMUstate``);
2. Gauss-Seidel, mechanics first: ``rho -> Mechanics -> psi -> Biology -> rho~``; the
   FMUs are rolled back (``fmi2SetFMUstate``) before every repeat of the pass;
3. the next density is the IQN-ILS quasi-Newton update of the fixed point
   ``rho = B(M(rho))`` (Degroote et al. 2009; the first update of a step is a relaxation
   with ``omega``), projected onto ``[rho_min, rho_max]`` (read from Biology.fmu), so the
   master never sends a density the mechanics must reject;
4. the step is accepted when ``max|rho~ - rho| <= tol * rho_ref`` and the change of
   ``psi`` between passes is ``<= tol * max(max|psi|, psi_ref)`` (``rho_ref`` and
   ``psi_ref`` from Biology.fmu: absolute floors, so a zero field (no load yet) converges);
5. a step that an FMU discards (``fmi2Discard``, e.g. Newton fails for an inverted element)
   or that does not converge in ``--max-iterations`` passes is rolled back and retried
   with half the step (down to DT/64), and the step grows back (x2) after a success, so
   the run still lands on every multiple of DT.

Writes ``OUT.npz`` with the final ``rho`` and ``psi``, the times ``t`` (start, then every
accepted step's end), ``H`` and ``iterations`` per accepted step, and ``rho_history``
(the density at each entry of ``t``). Errors end with one line on
stderr naming the FMU call and the FMU's message (exit status 1; 2 for bad arguments).
"""

from __future__ import annotations

import argparse
import os
import sys
from ctypes import byref

import numpy as np
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2Discard,
)
from fmpy.logging import addLoggerProxy

#: Example 2 of the paper (the shipped scenario ``example2``): 100 N ramp over [0, 0.1],
#: +250 N just after t = 0.1 (350 N on (0.1, 1]), +250 N after each unit time up to 1850 N
RAMP_FORCE, RAMP_END, STEP_FORCE, N_STEPS, ANGLE = 100.0, 0.1, 250.0, 7, -90.0


def load(t: float) -> float:
    """Head force (N) of example 2 at time ``t`` (left-continuous at the jumps)."""
    starts = [RAMP_END, *range(1, N_STEPS)]
    jumps = sum(1 for s in starts if t - s > 1e-9 * max(1.0, s))
    return RAMP_FORCE * min(max(t / RAMP_END, 0.0), 1.0) + STEP_FORCE * jumps


class MasterError(RuntimeError):
    """A failure of the run (one line for the user)."""


#: instance name -> messages of status warning and worse logged by that FMU
MESSAGES: dict[str, list[str]] = {}


def _log(env, instance, status, category, message) -> None:
    if status >= 1:  # kept for the error messages
        text = message.decode("utf-8", "replace").strip()
        MESSAGES.setdefault(instance.decode("utf-8", "replace"), []).append(text)


_CALLBACKS: list[fmi2CallbackFunctions] = []


def callbacks() -> fmi2CallbackFunctions:
    """The FMI callbacks of this process (made once, kept alive until exit).

    fmpy's C logger proxy formats the printf-style messages; it keeps the Python logger
    in one process-wide slot, so the callbacks must live as long as the process.
    """
    if not _CALLBACKS:
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(cb))
        _CALLBACKS.append(cb)
        sys.modules.setdefault("_standalone_fmpy_callbacks", type(sys)("keep")).cb = cb
    return _CALLBACKS[0]


class Unit:
    """One FMU: fmpy slave, value references by name, and its last log messages."""

    def __init__(self, path: str, name: str):
        self.name = name
        self.messages = MESSAGES.setdefault(name, [])
        md = read_model_description(path)
        if not str(md.fmiVersion).startswith("2."):
            raise MasterError(
                f"{name}: {path} is an FMI {md.fmiVersion} FMU; this master drives FMI 2.0 "
                "FMUs (build them with bone-cosim build-fmus, without --fmi-version 3)"
            )
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.n = sum(1 for k in self.vr if k.startswith("rho["))
        self.fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=extract(path),
            instanceName=name,
            modelIdentifier=md.coSimulation.modelIdentifier,
        )
        self.alive = False
        self.call("instantiate", callbacks=callbacks(), loggingOn=False)
        self.alive = True

    def call(self, fn: str, *args, **kwargs):
        """Call ``fmu.<fn>``; an FMI error becomes a MasterError naming it (discard re-raised)."""
        del self.messages[:]
        try:
            return getattr(self.fmu, fn)(*args, **kwargs)
        except FMICallException as exc:
            if exc.status == fmi2Discard:
                raise
            why = self.messages[-1].splitlines()[0] if self.messages else "no message"
            raise MasterError(f"{self.name}: {exc} {why}") from None

    def vec(self, base: str) -> list[int]:
        """Value references of the array ``base[1..N]``."""
        return [self.vr[f"{base}[{i}]"] for i in range(1, self.n + 1)]

    def get(self, name: str) -> float:
        """One Real value by name."""
        return self.call("getReal", [self.vr[name]])[0]

    def close(self) -> None:
        """Terminate and free the instance (once)."""
        if self.alive:
            self.alive = False
            try:
                self.fmu.terminate()
            finally:
                self.fmu.freeInstance()


class IQNILS:
    """IQN-ILS on the density (columns of the current step only)."""

    def __init__(self, omega: float, lo: float, hi: float, scale: float):
        self.omega, self.lo, self.hi, self.scale = omega, lo, hi, scale

    def start(self) -> None:
        """Forget the columns (at the start of a step)."""
        self.V: list[np.ndarray] = []  # residual differences
        self.W: list[np.ndarray] = []  # output differences
        self.last: tuple[np.ndarray, np.ndarray] | None = None

    def update(self, x: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        """Next input from the input ``x`` and the output ``x_out`` of a pass."""
        r = (x_out - x) / self.scale
        if self.last is not None:
            self.V.insert(0, r - self.last[0])
            self.W.insert(0, x_out - self.last[1])
        self.last = (r, x_out)
        if not self.V:
            new = x + self.omega * (x_out - x)
        else:
            V, W = np.column_stack(self.V), np.column_stack(self.W)
            c = np.linalg.lstsq(V, -r, rcond=1e-10)[0]
            new = x_out + W @ c
        return np.clip(new, self.lo, self.hi)


def run(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """Run the coupled simulation; the arrays written to OUT.npz."""
    mech = Unit(args.mechanics, "Mechanics")
    bio = Unit(args.biology, "Biology")
    try:
        missing = [k for k in ("rho[1]", "load", "load_angle", "psi[1]") if k not in mech.vr]
        missing += [k for k in ("psi[1]", "rho[1]", "rho_min", "rho_ref") if k not in bio.vr]
        if missing or mech.n != bio.n or "load" in bio.vr:
            raise MasterError(
                f"the FMUs do not fit together (Mechanics: {mech.n} nodes, Biology: {bio.n}"
                f"{', missing ' + ', '.join(missing) if missing else ''}); pass Mechanics.fmu "
                "then Biology.fmu of one `bone-cosim build-fmus` build"
            )
        for u in (mech, bio):
            u.call("setupExperiment", startTime=0.0)
            u.call("enterInitializationMode")
            u.call("exitInitializationMode")
        return _loop(mech, bio, args)
    finally:
        mech.close()
        bio.close()


def _pass(mech: Unit, bio: Unit, t: float, H: float, rho: np.ndarray):
    mech.call("setReal", mech.vec("rho"), rho.tolist())
    mech.call("setReal", [mech.vr["load"], mech.vr["load_angle"]], [load(t + H), ANGLE])
    mech.call("doStep", t, H)
    psi = np.array(mech.call("getReal", mech.vec("psi")))
    bio.call("setReal", bio.vec("psi"), psi.tolist())
    bio.call("doStep", t, H)
    return psi, np.array(bio.call("getReal", bio.vec("rho")))


def _step(mech, bio, t, H, rho, psi, acc, args):
    """One macro step by iterative Gauss-Seidel: (rho, psi, iterations), or None if failed.

    The FMUs end at ``t + H`` after a success, at ``t`` (rolled back) after a failure.
    """
    saved = (mech.call("getFMUstate"), bio.call("getFMUstate"))
    try:
        out = _iterate(mech, bio, t, H, rho, psi, acc, args, saved)
        if out is None:
            mech.call("setFMUstate", saved[0])
            bio.call("setFMUstate", saved[1])
        return out
    finally:
        mech.call("freeFMUstate", saved[0])
        bio.call("freeFMUstate", saved[1])


def _iterate(mech, bio, t, H, rho, psi, acc, args, saved):
    rho_ref, psi_ref = bio.get("rho_ref"), bio.get("psi_ref")
    acc.start()
    x, psi_prev = rho.copy(), psi.copy()
    try:
        for k in range(1, args.max_iterations + 1):
            if k > 1:
                mech.call("setFMUstate", saved[0])
                bio.call("setFMUstate", saved[1])
            psi_k, rho_k = _pass(mech, bio, t, H, x)
            d_rho = float(np.max(np.abs(rho_k - x)))
            d_psi = float(np.max(np.abs(psi_k - psi_prev)))
            psi_scale = max(float(np.max(np.abs(psi_k))), psi_ref)
            if d_rho <= args.tol * rho_ref and d_psi <= args.tol * psi_scale:
                return rho_k, psi_k, k
            psi_prev = psi_k
            x = acc.update(x, rho_k)
        print(
            f"  t={t:g} H={H:g}: no convergence in {args.max_iterations} passes "
            f"(max|drho|={d_rho:.3g}), halving the step",
            flush=True,
        )
    except FMICallException as exc:  # a discard (the other statuses are MasterErrors)
        why = (mech.messages + bio.messages or ["no message"])[-1].splitlines()[0]
        print(f"  t={t:g} H={H:g}: {exc} {why}; halving the step", flush=True)
    return None


def _loop(mech: Unit, bio: Unit, args: argparse.Namespace) -> dict[str, np.ndarray]:
    acc = IQNILS(args.omega, bio.get("rho_min"), bio.get("rho_max"), bio.get("rho_ref"))
    rho = np.array(bio.call("getReal", bio.vec("rho")))
    psi = np.array(mech.call("getReal", mech.vec("psi")))
    dt, h_min = args.dt, args.dt / 64
    n_grid = round(args.t_end / dt)
    t, H = 0.0, dt
    times, hs, its, history = [0.0], [], [], [rho]
    for i in range(1, n_grid + 1):
        t_next = i * dt
        while t < t_next:
            H = min(H, t_next - t)
            out = _step(mech, bio, t, H, rho, psi, acc, args)
            if out is None:
                H /= 2
                if H < h_min * (1 - 1e-12):
                    raise MasterError(
                        f"step at t={t:g} failed down to H={2 * H:g} (DT/64); the coupled "
                        "problem has no solution the FMUs accept here (check the load and "
                        "the FMU parameters)"
                    )
                continue
            rho, psi, k = out
            t = t_next if abs(t + H - t_next) <= 1e-9 * dt else t + H
            times.append(t)
            hs.append(H)
            its.append(k)
            history.append(rho)
            print(f"t={t:.6g} H={H:g} iterations={k}", flush=True)
            H = min(2 * H, dt)
    return {
        "rho": rho,
        "psi": psi,
        "t": np.array(times),
        "H": np.array(hs),
        "iterations": np.array(its),
        "rho_history": np.array(history),
    }


def parse_args(argv: list[str]) -> argparse.Namespace:
    """Command-line arguments (errors: usage and one line, exit status 2)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mechanics", help="Mechanics.fmu (from `bone-cosim build-fmus`)")
    p.add_argument("biology", help="Biology.fmu of the same build")
    p.add_argument("t_end", type=float, help="end time")
    p.add_argument("dt", type=float, help="macro step (T_END must be a multiple of it)")
    p.add_argument("out", help="output .npz file")
    p.add_argument("--tol", type=float, default=1e-6, help="coupling tolerance (default 1e-6)")
    p.add_argument("--max-iterations", type=int, default=60, help="passes per step (60)")
    p.add_argument("--omega", type=float, default=0.5, help="first relaxation (0.5)")
    a = p.parse_args(argv)
    if not (np.isfinite(a.dt) and a.dt > 0 and np.isfinite(a.t_end) and a.t_end > 0):
        p.error(f"T_END={a.t_end!r} and DT={a.dt!r} must be positive and finite")
    n = a.t_end / a.dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        p.error(f"T_END={a.t_end!r} is not a multiple of DT={a.dt!r}")
    if round(n) > 1_000_000:
        p.error(f"T_END/DT = {round(n)} steps is more than 1e6; choose a larger DT")
    if not (0 < a.tol < 1) or a.max_iterations < 1 or not (0 < a.omega < 2):
        p.error("--tol must be in (0, 1), --max-iterations >= 1, --omega in (0, 2)")
    if not a.out.endswith(".npz"):
        p.error(f"OUT={a.out!r} must end in .npz")
    folder = os.path.dirname(os.path.abspath(a.out))
    if not os.path.isdir(folder):  # checked now: the run's result is written at its end
        p.error(f"OUT={a.out!r}: the folder {folder!r} does not exist")
    return a


def main(argv: list[str] | None = None) -> int:
    """Entry point: 0 on success, 1 on a failed run, 2 on bad arguments."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        result = run(args)
    except MasterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a missing or broken file: one line
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    try:
        np.savez(args.out, **result)
    except OSError as exc:
        print(f"error: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
