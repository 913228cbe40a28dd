"""The ``dm4d`` command line. Top layer of the pipeline package.

Each subcommand lives in its own module with ``register(subparsers)``; it sets
``func(args) -> int`` on its parser. Modules are imported lazily-enough (heavy imports
inside ``func``) that ``dm4d --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from importlib.metadata import entry_points

# torch and numba each run an OpenMP pool; busy-waiting threads of one starve the other on
# small machines (measured 2-3x slower refine steps). Must be set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# Subcommand modules, in the order ``dm4d --help`` lists them.
_COMMANDS = ["synth", "run", "render", "inspect", "export"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dm4d",
        description=(
            "dm4d turns a monocular video of one moving object into an animated 3D asset "
            "(a deforming mesh with surface-bound Gaussian splats), after DreamMesh4D."
        ),
        epilog="Run 'dm4d COMMAND --help' for the options of one command.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        importlib.import_module(f"pipeline.cli.{name}").register(sub)
    # Commands of the service and worker packages arrive as plugins (entry-point group
    # "dm4d.commands" in pyproject.toml), so the pipeline never imports them.
    for ep in sorted(entry_points(group="dm4d.commands"), key=lambda e: e.name):
        try:
            ep.load()(sub)
        except ImportError as exc:  # a slim install may lack a part; say so, keep going
            logging.getLogger(__name__).debug("command %s unavailable: %s", ep.name, exc)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
