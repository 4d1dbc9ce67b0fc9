"""``bone-cosim sweep``: run the cases of a sweep file on Dask distributed."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

NAME = "sweep"
HELP = (
    "Run a parameter sweep (a TOML file: a scenario, fixed [set] overrides, [vary] lists "
    "and/or a [sample] Latin hypercube) on Dask distributed: each case through the FMUs "
    "in DIR/cases/<id>/, one row per case in DIR/sweep.csv, figures in DIR/figures; "
    "--resume continues an interrupted sweep."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of the sub-command."""
    parser.add_argument("sweep_file", metavar="SWEEP.toml", help="the sweep file")
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes of the local Dask cluster, one thread each (default: one "
        "per core, at most one per case)",
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="use the running Dask scheduler at ADDRESS (e.g. tcp://host:8786, a cluster "
        "started with dask-jobqueue) instead of a local cluster",
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="sweep folder (default: results/<sweep file name>)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep in DIR: keep complete cases, run the others from their "
        "checkpoints",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the figures")


class _Bar:
    """One tqdm bar over the cases; prints the dashboard address when there is one."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None

    def __call__(self, ev) -> None:
        if self.quiet:
            return
        if ev.kind == "start":
            where = f", dashboard {ev.dashboard}" if ev.dashboard else ""
            if ev.dashboard and importlib.util.find_spec("bokeh") is None:
                where += " (its pages need bokeh: pip install 'bone-cosim[sweep]')"
            print(f"bone-cosim sweep: {ev.workers} Dask workers{where}", file=sys.stderr)
            from tqdm import tqdm

            self.bar = tqdm(
                total=ev.total, initial=ev.done, unit="case", file=sys.stderr, dynamic_ncols=True
            )
            return
        if self.bar is not None:
            self.bar.set_postfix({"last": f"{ev.case_id} {ev.status}", "failed": ev.failed})
            self.bar.update(ev.done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def run(args: argparse.Namespace) -> int:
    """Load and validate the sweep, run it, print where the table is (SIGTERM as Ctrl-C)."""
    from orchestrator.interrupts import sigterm_as_interrupt

    with sigterm_as_interrupt():
        return _run_sweep(args)


def _run_sweep(args: argparse.Namespace) -> int:
    from orchestrator.cli import CLIError
    from orchestrator.study import StudyError
    from orchestrator.sweep import SweepError, load_sweep
    from orchestrator.sweep_run import require_dask, run_sweep

    out = Path(args.out) if args.out else Path("results") / Path(args.sweep_file).stem
    bar = _Bar(args.quiet)
    try:
        require_dask()
        if args.workers is not None and args.workers < 1:
            raise SweepError(f"--workers: expected a whole number >= 1, got {args.workers}")
        sweep = load_sweep(args.sweep_file)
        result = run_sweep(
            sweep,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            progress=bar,
            figures=not args.no_figures,
        )
    except (SweepError, StudyError) as exc:
        raise CLIError(str(exc)) from exc
    except KeyboardInterrupt:
        bar.close()
        if not (out / "sweep.json").is_file():
            print(
                "bone-cosim sweep: interrupted before the sweep started; nothing was written",
                file=sys.stderr,
            )
            return 130
        print(
            "bone-cosim sweep: interrupted; finished cases and every case's finished steps are "
            f"kept, continue with: bone-cosim sweep {args.sweep_file} --out {out} --resume",
            file=sys.stderr,
        )
        return 130
    finally:
        bar.close()
    n = len(result.rows)
    if not args.quiet:
        skipped = n - len(result.ran)
        print(
            f"{n} cases: {n - len(result.failed)} complete, {len(result.failed)} failed"
            + (f", {skipped} complete before" if skipped else "")
            + f"; table {out / 'sweep.csv'}"
        )
        for cid in result.failed:
            row = next(r for r in result.rows if r["id"] == cid)
            print(f"  {cid} failed: {row['error']}")
    return 1 if result.failed else 0
