"""Checks of the output paths a command is given, made before it does any work.

Every command checks its output flags with these first, so that a path that cannot be
written (an output file that is an existing folder, an output folder that is an existing
file, a path below a file) ends the command with one :class:`~eevact.errors.InputError`
line naming the flag and the path, and nothing is written. :func:`eevact.atomic.atomic_path`
makes the same checks (without the flag) as a safety net for paths no flag names.
"""
from __future__ import annotations

import os
from pathlib import Path

from eevact.errors import InputError


def _prefix(flag: str | None, path: Path) -> str:
    return f"{flag} {path}" if flag else f"output {path}"


def _check_parents(path: Path, flag: str | None) -> None:
    """InputError when the nearest existing folder above ``path`` is not a folder."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{_prefix(flag, path)}: {parent} is not a directory")
            return


def check_output_file(path: str | os.PathLike, flag: str | None = None) -> Path:
    """``path`` as a Path, when a file can be written there (it may exist and is then
    replaced): InputError when it is an existing folder or lies below a file."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{_prefix(flag, path)} is a directory, expected a file path")
    _check_parents(path, flag)
    return path


def check_output_dir(path: str | os.PathLike, flag: str | None = None,
                     files: tuple[str, ...] = ()) -> Path:
    """``path`` as a Path, when it is a folder or can be created as one: InputError when it
    exists and is not a folder, lies below a file, or holds a folder named like one of the
    ``files`` the command writes into it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{_prefix(flag, path)} exists and is not a directory")
    _check_parents(path, flag)
    for name in files:
        if (path / name).is_dir():
            raise InputError(f"{_prefix(flag, path)}: {path / name} is a directory, "
                             "expected a file path")
    return path
