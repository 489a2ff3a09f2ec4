"""Running one parsed command: its exit code, whatever it raises.

0 success, 2 bad input (:class:`~eevact.errors.InputError`: one line
``eevact: error: ...``), 130 on Ctrl-C (SIGINT) and 143 on SIGTERM (128 + the signal
number, as a shell reports a process killed by it); both interruptions print the one line
``eevact: interrupted`` and no traceback. The ``eevact`` dispatcher (:mod:`eevact.cli`) and
``python -m eevact.train`` both run their commands here.
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading

from eevact.errors import InputError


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
        _close_progress_bars()
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return EXIT_SIGTERM if isinstance(exc, Terminated) else EXIT_SIGINT


def _close_progress_bars() -> None:
    """Closes the tqdm bars an interrupt left open (one raised before a bar's ``with`` block
    took it over): each ends its line, so ``interrupted`` gets a line of its own."""
    tqdm = sys.modules.get("tqdm")
    if tqdm is not None:
        for bar in list(getattr(tqdm.tqdm, "_instances", ())):
            bar.close()
