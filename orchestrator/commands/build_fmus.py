"""``bone-cosim build-fmus [SCENARIO] --out DIR``: write Mechanics.fmu and Biology.fmu."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "build-fmus"
HELP = (
    "Build Mechanics.fmu and Biology.fmu (FMI 2.0 co-simulation, linux64) for the model "
    "of a scenario: geometry variant and mesh size, materials, biology parameters. The "
    "mesh and the configuration go into the FMUs' resources, so they run from any "
    "directory; a host without Python needs the environment of `bone-cosim fmu-env`."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    parser.add_argument(
        "scenario",
        nargs="?",
        default=None,
        help="scenario TOML file or shipped scenario name (default: the default scenario)",
    )
    parser.add_argument("--out", type=Path, default=Path("."), help="output directory (default: .)")
    parser.add_argument(
        "--variant",
        choices=("hf", "fp"),
        default=None,
        help="build only this femur (default: every variant of the scenario; with "
        "several, each goes to OUT/<variant>/)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value, e.g. --set geometry.size=medium (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    """Build the FMUs and print their paths and interface sizes."""
    from orchestrator.cli import CLIError

    try:
        from fmus.build import BuildError, build_fmus
    except ImportError as exc:  # pragma: no cover - broken installation
        raise CLIError(f"cannot import the FMU builder: {exc}") from None
    try:
        built = build_fmus(args.scenario, args.out, args.overrides, variant=args.variant)
    except ModuleNotFoundError as exc:
        raise CLIError(f"missing module {exc.name!r} needed to build the FMUs") from None
    except (BuildError, ValueError, OSError) as exc:
        raise CLIError(str(exc)) from None
    for variant, paths in built.items():
        for name, path in paths.items():
            print(f"{variant} {name}: {path}")
    return 0
