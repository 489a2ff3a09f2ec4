"""The ``eevact`` command: a thin dispatcher; each stage keeps its own command code.

Every stage module ``cli.py`` exposes ``register(subparsers)`` which adds its commands
with ``set_defaults(func=...)``; ``func(args) -> int`` is the exit code. Heavy imports
(torch, lava) happen inside the command functions so that ``--help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from eevact import __version__
from eevact.errors import InputError

#: Modules whose ``register(subparsers)`` adds commands, in the order ``--help`` lists them.
COMMAND_MODULES = (
    "eevact.eventdata.cli",
    "eevact.train.cli",
    "eevact.early.study_cli",
    "eevact.deploy.cli",
    "eevact.sim.cli",
    "eevact.sim.evaluate_cli",
    "eevact.sim.report_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eevact",
        description="Train two-stream event-based SNNs for early action recognition, quantize "
                    "them to Loihi 2 style integers, deploy them as Lava process graphs and "
                    "verify the deployment bit for bit.")
    parser.add_argument("--version", action="version", version=f"eevact {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


def export_lava_main(argv: list[str] | None = None) -> int:
    """The ``export-lava`` console script: the same as ``eevact export-lava``."""
    from eevact.deploy.cli import build_export_parser
    return run(build_export_parser(prog="export-lava"), argv)


if __name__ == "__main__":
    sys.exit(main())
