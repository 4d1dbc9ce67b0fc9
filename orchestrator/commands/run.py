"""``bone-cosim run``: run a scenario (example 2 by default) and write results and figures."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from orchestrator.commands import add_scenario_arguments

NAME = "run"
HELP = (
    "Run a scenario (a TOML file, or a shipped one: 'example1', 'example2', 'clinical', "
    "'architecture'; default example2) through the FMUs, writing a ParaView time series, "
    "zones.csv, coupling.csv, summary.json and figures into the output directory; --resume "
    "continues a killed run."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of the sub-command."""
    add_scenario_arguments(
        parser,
        "scenario TOML file or shipped name (example1, example2, clinical, architecture); "
        "default example2",
        "override a scenario field, e.g. --set time.t_end=2 --set geometry.size=medium "
        "(repeatable; the value is read as TOML)",
        metavar="SCENARIO",
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="output directory (default: results/<scenario name>)",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--in-process",
        action="store_true",
        help="run the solvers in this process instead of through the FMUs",
    )
    parser.add_argument(
        "--fmi-version",
        type=int,
        choices=(2, 3),
        default=None,
        help="FMI version of the FMUs the run builds and drives: 2 (default) or 3",
    )
    parser.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the interrupted run in DIR from its last saved step",
    )
    parser.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    parser.add_argument(
        "--jobs",
        "-j",
        type=int,
        default=None,
        metavar="N",
        help="worker processes running the femurs (example 1: femur x activity) at the same "
        "time (default: one per core, at most one per femur/unit; 1: one after the other in "
        "this process)",
    )


class _Bar:
    """tqdm progress bar: femur, time, coupling iterations and residual of the last step.

    When several units run at the same time (``--jobs``), the bar shows the last step of
    each unit still running, e.g. ``hf t=0.350 7/20 it=5 res=1.2e-07 | fp t=0.300 6/20 ...``.
    """

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None
        self.running: dict[str, object] = {}  # unit -> its last event (units not finished)

    def __call__(self, ev) -> None:
        if self.quiet:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=ev.total,
                initial=ev.done_before - 1,
                unit="step",
                file=sys.stderr,
                dynamic_ncols=True,
            )
        self.running[ev.unit] = ev
        shown = dict(self.running)
        for u, e in list(self.running.items()):
            if e.step >= e.n_steps:
                del self.running[u]  # finished: shown once more, then dropped
        if len(shown) > 1:
            self.bar.set_postfix_str(" | ".join(_short(e) for e in shown.values()), refresh=False)
        else:
            post = {"femur": ev.unit, "t": f"{ev.t:.3f}", "step": f"{ev.step}/{ev.n_steps}"}
            if not math.isnan(ev.residual):
                post["it"] = ev.iterations
                post["res"] = f"{ev.residual:.1e}"
            self.bar.set_postfix(post, refresh=False)
        self.bar.update(ev.done_before - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _short(ev) -> str:
    """One unit's last step for the bar: ``hf t=0.350 7/20 it=5 res=1.2e-07``."""
    s = f"{ev.unit} t={ev.t:.3f} {ev.step}/{ev.n_steps}"
    if not math.isnan(ev.residual):
        s += f" it={ev.iterations} res={ev.residual:.1e}"
    return s


def _jacobian_note(cfg) -> None:
    """One line when the scenario's local initial Jacobian does not act (Jacobi, biology first)."""
    if cfg.mode == "iterative" and cfg.initial_jacobian == "local" and (
        cfg.scheme != "gauss_seidel" or cfg.order != "mechanics_first"
    ):
        print(
            "bone-cosim run: note: coupling.initial_jacobian = 'local' acts only with "
            "scheme = 'gauss_seidel' and order = 'mechanics_first'; this run's "
            f"{cfg.acceleration} goes without it (on example 2 Jacobi and the biology first "
            "diverge in the first step: docs/coupling.md)",
            file=sys.stderr,
        )


def _loose_note(scenario) -> None:
    """One line on the loose staggering's stability bound (docs/coupling.md)."""
    from orchestrator.stability import loose_stability_report

    h = loose_stability_report(scenario.biology)["step_at_rest"]
    if not math.isfinite(h):
        return
    what = (
        "the step control shrinks the step below it where needed"
        if scenario.coupling.step_control == "doubling"
        else 'larger steps diverge (coupling.step_control = "doubling" controls the step)'
    )
    print(
        f"bone-cosim run: loose coupling: the explicit staggering is stable for steps below "
        f"2 rho / ((3n - m) c S) at a node of density rho and stimulus S: {h:.3g} at rest "
        f"(rho*, psi*), less where the stimulus is higher (after a load jump); "
        f"dt = {scenario.time.dt:g}; {what}",
        file=sys.stderr,
    )


def run(args: argparse.Namespace) -> int:
    """Run (or resume) the study, then draw the figures."""
    import warnings

    from orchestrator.checkpoints import CheckpointWarning

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        if issubclass(category, CheckpointWarning):
            print(f"bone-cosim run: warning: {message}", file=sys.stderr)
        else:
            default_show(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        default_show = warnings.showwarning
        warnings.showwarning = one_line
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from orchestrator.interrupts import sigterm_as_interrupt

    with sigterm_as_interrupt():  # a batch system's stop, as Ctrl-C
        return _run_study(args)


def _run_study(args: argparse.Namespace) -> int:
    from orchestrator.cli import CLIError
    from orchestrator.scenario import ConfigError
    from orchestrator.study import StudyError, load_run_scenario, resume_study, run_study

    bar = _Bar(args.quiet)
    out = None
    try:
        if args.resume is not None:
            if (
                args.scenario is not None
                or args.overrides
                or args.in_process
                or args.fmi_version
                or args.out
            ):
                raise CLIError(
                    "--resume DIR continues the run stored in DIR: do not give a scenario, "
                    "--set, --in-process, --fmi-version or --out with it"
                )
            out = Path(args.resume)
            summary = resume_study(out, progress=bar, jobs=args.jobs)
            scenario = load_run_scenario(out)
        else:
            from orchestrator.scenario import load_scenario

            try:
                scenario = load_scenario(args.scenario, args.overrides)
            except (ConfigError, ValueError) as exc:
                raise CLIError(str(exc)) from exc
            out = Path(args.out) if args.out else Path("results") / scenario.name
            if scenario.coupling.mode == "loose" and not args.quiet:
                _loose_note(scenario)
            if not args.quiet:
                _jacobian_note(scenario.coupling)
            summary = run_study(
                scenario,
                out,
                in_process=args.in_process,
                progress=bar,
                jobs=args.jobs,
                fmi_version=args.fmi_version or 2,
            )
        bar.close()
        if scenario.output.figures and not args.no_figures:
            from orchestrator.plots import make_figures
            from orchestrator.results import atomic_write_json

            try:
                figs = make_figures(out)
            except (ConfigError, ValueError) as exc:
                raise CLIError(f"the run is complete, its figures failed: {exc}") from exc
            summary["figures"] = [str(p.relative_to(out)) for p in figs]
            atomic_write_json(out / "summary.json", summary)
    except StudyError as exc:
        raise CLIError(str(exc)) from exc
    except KeyboardInterrupt:
        bar.close()
        where = f"; every finished step is kept, continue with: bone-cosim run --resume {out}"
        print(f"bone-cosim run: interrupted{where if out is not None else ''}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    if not args.quiet:
        print(f"results in {out} (run time {summary['run_time_s']:.1f} s)")
        print(f"mechanics kernels: {summary.get('kernels', 'unknown')}")
    return 0
