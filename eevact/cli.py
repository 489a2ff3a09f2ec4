"""The ``eevact`` command: a thin dispatcher; each stage keeps its own command code.

Every stage module ``cli.py`` exposes ``register(subparsers)`` which adds its commands
with ``set_defaults(func=...)``; ``func(args) -> int`` is the exit code. Heavy imports
(torch, lava) happen inside the command functions so that ``--help`` stays fast.

Exit codes: 0 success, 2 bad input (:class:`~eevact.errors.InputError`: one line
``eevact: error: ...``), 130 on Ctrl-C (SIGINT) and 143 on SIGTERM (128 + the signal
number, as a shell reports a process killed by it); both interruptions print the one line
``eevact: interrupted`` and no traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
import threading

from eevact import __version__
from eevact.errors import InputError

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


#: Exit codes of an interrupted command: 128 + the signal's number.
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt, so that the same
    cleanup runs (``finally`` blocks, Lava's shutdown in :mod:`eevact.sim.lava_runner`)."""


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _sigterm_raises():
    """While a command runs, SIGTERM raises :class:`Terminated`; the old handler after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        with _sigterm_raises():
            return int(args.func(args) or 0)
    except InputError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return EXIT_SIGTERM if isinstance(exc, Terminated) else EXIT_SIGINT


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


def export_lava_main(argv: list[str] | None = None) -> int:
    """The ``export-lava`` console script: the same as ``eevact export-lava``."""
    from eevact.deploy.cli import build_export_parser
    return run(build_export_parser(prog="export-lava"), argv)


if __name__ == "__main__":
    sys.exit(main())
