"""The ``eevact`` command: a thin dispatcher; each stage keeps its own command code.

Every stage module ``cli.py`` exposes ``register(subparsers)`` which adds its commands
with ``set_defaults(func=...)``; ``func(args) -> int`` is the exit code. Heavy imports
(torch, lava) happen inside the command functions so that ``--help`` stays fast.

Exit codes: 0 success, 2 bad input, 130 on Ctrl-C and 143 on SIGTERM (:func:`eevact.command.run`,
which ``python -m eevact.train`` shares).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from eevact import __version__
from eevact.command import run

#: Modules whose ``register(subparsers)`` adds commands, in the order ``--help`` lists them.
COMMAND_MODULES = (
    "eevact.eventdata.cli",
    "eevact.train.cli",
    "eevact.train.study_cli",
    "eevact.deploy.cli",
    "eevact.deploy.nir_cli",
    "eevact.deploy.netx_cli",
    "eevact.sim.resources_cli",
    "eevact.sim.cli",
    "eevact.sim.evaluate_cli",
    "eevact.analysis.report_cli",
    "eevact.analysis.finetune_cli",
    "eevact.trigger.stream_cli",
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


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


def export_lava_main(argv: list[str] | None = None) -> int:
    """The ``export-lava`` console script: the same as ``eevact export-lava``."""
    from eevact.deploy.cli import build_export_parser
    return run(build_export_parser(prog="export-lava"), argv)


if __name__ == "__main__":
    sys.exit(main())
