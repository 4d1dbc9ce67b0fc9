"""Loose Gauss-Seidel coupling of Mechanics.fmu and Biology.fmu with plain fmpy.

Usage: python standalone_fmpy.py Mechanics.fmu Biology.fmu T_END DT OUT.npz
"""

import sys

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave


def load(t):
    """Growth example: 100 N ramp on [0, 0.1], 250 N to t = 1, +250 N per unit time."""
    return 1000.0 * t if t <= 0.1 else 250.0 * (1.0 + np.floor(t + 1e-9))


def open_fmu(path):
    """Instantiate and initialize an FMU; its value references and rho/psi arrays."""
    md = read_model_description(path)
    fmu = FMU2Slave(
        guid=md.guid,
        unzipDirectory=extract(path),
        instanceName=path,
        modelIdentifier=md.coSimulation.modelIdentifier,
    )
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    n = sum(1 for k in vr if k.startswith("rho["))
    return fmu, vr, lambda name: [vr[f"{name}[{i}]"] for i in range(1, n + 1)]


if __name__ == "__main__":
    t_end, dt = float(sys.argv[3]), float(sys.argv[4])
    mech, mvr, mvec = open_fmu(sys.argv[1])  # input rho[i], output psi[i]
    bio, _, bvec = open_fmu(sys.argv[2])  # input psi[i], output rho[i]
    rho = bio.getReal(bvec("rho"))
    for k in range(round(t_end / dt)):
        t = k * dt
        mech.setReal(mvec("rho"), rho)
        mech.setReal([mvr["load"], mvr["load_angle"]], [load(t + dt), -90.0])
        mech.doStep(t, dt)
        psi = mech.getReal(mvec("psi"))
        bio.setReal(bvec("psi"), psi)
        bio.doStep(t, dt)
        rho = bio.getReal(bvec("rho"))
    np.savez(sys.argv[5], rho=np.array(rho), psi=np.array(psi))
    for fmu in (mech, bio):
        fmu.terminate()
        fmu.freeInstance()
