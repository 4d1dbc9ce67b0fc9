"""The README's plain-fmpy master (orchestrator/examples/standalone_fmpy.py) on femur FMUs.

The FMUs are those of ``bone-cosim build-fmus --variant hf`` (example 2, coarse), as the
README says. The default test runs the script over one macro step of 0.1 that the
mechanics FMU discards at full length (Newton meets J <= 0 in an iterate), so it
exercises the rollback through FMU states, the halving and the iterative convergence; the
converged result is checked as a fixed point of the coupled step with fresh FMUs.
"""

from __future__ import annotations

import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.fmu

SCRIPT = Path(__file__).parents[2] / "orchestrator" / "examples" / "standalone_fmpy.py"


@pytest.fixture(scope="module")
def femur_fmus(tmp_path_factory) -> dict[str, Path]:
    from orchestrator.cli import main

    out = tmp_path_factory.mktemp("femur_fmus")
    assert main(["build-fmus", "--variant", "hf", "--out", str(out)]) == 0
    return {"Mechanics": out / "Mechanics.fmu", "Biology": out / "Biology.fmu"}


def _script(*args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_script_load_is_example_2():
    from mechanics.activities import LoadConfig, load_at

    script_load = runpy.run_path(str(SCRIPT), run_name="standalone")["load"]
    cfg = LoadConfig(kind="growth")
    for t in (0.0, 0.03, 0.1, 0.10001, 0.5, 1.0, 1.0 + 1e-6, 3.5, 6.0, 6.5, 7.0, 9.0):
        assert script_load(t) == pytest.approx(load_at(t, cfg)[0], rel=1e-12, abs=1e-12), t
    assert script_load(0.5) == 350.0


def test_script_rolls_back_discarded_step_and_converges_on_femur(femur_fmus, tmp_path):
    out = tmp_path / "out.npz"
    tol = 1e-7
    r = _script(femur_fmus["Mechanics"], femur_fmus["Biology"], 0.1, 0.1, out, "--tol", tol)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "discard" in r.stdout  # the full step was discarded, rolled back and halved
    got = np.load(out)
    np.testing.assert_allclose(got["H"], [0.05, 0.05])
    np.testing.assert_allclose(got["t"], [0.0, 0.05, 0.1])
    assert np.all(got["iterations"] >= 3)
    rho1 = got["rho_history"][1]
    assert np.ptp(rho1) > 50.0  # the density moved
    assert rho1.min() >= 10.0 - 1e-9  # within the Biology FMU's bounds

    # fixed point of the first step: one pass from rho1 with fresh FMUs returns rho1 (in a
    # subprocess: the script's FMI callbacks are meant to live as long as its process)
    np.save(tmp_path / "rho1.npy", rho1)
    check = f"""
import runpy, numpy as np
ns = runpy.run_path({str(SCRIPT)!r}, run_name="standalone")
mech = ns["Unit"]({str(femur_fmus["Mechanics"])!r}, "Mechanics")
bio = ns["Unit"]({str(femur_fmus["Biology"])!r}, "Biology")
for u in (mech, bio):
    u.call("setupExperiment", startTime=0.0)
    u.call("enterInitializationMode")
    u.call("exitInitializationMode")
_, rho_out = ns["_pass"](mech, bio, 0.0, 0.05, np.load({str(tmp_path / "rho1.npy")!r}))
np.save({str(tmp_path / "rho_out.npy")!r}, rho_out)
mech.close()
bio.close()
"""
    subprocess.run([sys.executable, "-c", check], check=True, timeout=600, capture_output=True)
    rho_out = np.load(tmp_path / "rho_out.npy")
    # the script stops at max|rho~ - rho| <= tol rho_ref; the pass repeats that residual
    assert np.max(np.abs(rho_out - rho1)) <= 2 * tol * 800.0
    assert np.max(np.abs(rho_out - got["rho_history"][0])) > 1e4 * tol * 800.0  # not trivial


def test_script_refuses_bad_arguments_in_one_line(tmp_path):
    for args, msg in (
        (("M.fmu", "B.fmu", "1.0", "0.3", "o.npz"), "not a multiple of DT"),
        (("M.fmu", "B.fmu", "1.0", "-0.1", "o.npz"), "must be positive"),
        (("M.fmu", "B.fmu", "1.0", "1e-9", "o.npz"), "more than 1e6"),
        (("M.fmu", "B.fmu", "1.0", "0.1", "o.txt"), "must end in .npz"),
        # checked before the run (its result was lost at the end, with a traceback)
        (("M.fmu", "B.fmu", "1.0", "0.1", str(tmp_path / "nodir" / "o.npz")), "does not exist"),
    ):
        r = _script(*args, timeout=60)
        assert r.returncode == 2, r.stderr
        assert msg in r.stderr.strip().splitlines()[-1]
        assert "Traceback" not in r.stderr


def test_script_names_mismatched_or_missing_fmus(femur_fmus, tmp_path):
    r = _script(femur_fmus["Mechanics"], tmp_path / "nope.fmu", 0.1, 0.1, tmp_path / "o.npz")
    assert r.returncode == 1
    assert r.stderr.startswith("error: ") and "Traceback" not in r.stderr
    assert not (tmp_path / "o.npz").exists()
    # two Mechanics FMUs: the second has no rho outputs to couple
    r = _script(femur_fmus["Mechanics"], femur_fmus["Mechanics"], 0.1, 0.1, tmp_path / "o.npz")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "error: " in r.stderr and "Traceback" not in r.stderr
