"""Checks of the output paths a command is given, made before it does any work.

Every command checks its output flags with these first, so that a path that cannot be
written (an output file that is an existing folder, an output folder that is an existing
file, a path below a file) ends the command with one :class:`~eevact.errors.InputError`
line naming the flag and the path, and nothing is written. :func:`eevact.atomic.atomic_path`
makes the same checks (without the flag) as a safety net for paths no flag names.

A command also names its inputs (``inputs``: ``(name, path)`` pairs, e.g. ``("MODEL",
args.model)``), so that an output that would replace one of them is refused the same way:
an output file that is an input file (the same path, or the same file through a link), or
that lies inside an input folder (a folder input is read whole: nothing may be written in
it). For a dataset or stream folder, of which a command reads only its index files, name
those files (:func:`eevact.eventdata.formats.dataset_inputs`) rather than the folder.
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

#: ``(name, path)`` pairs: what a command reads, by the flag or argument that names it
Inputs = Iterable[tuple[str, "str | os.PathLike | None"]]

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


def _same_file(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _inside(path: Path, folder: Path) -> bool:
    """``path`` is ``folder`` or lies below it (through links too)."""
    return path.resolve().is_relative_to(folder.resolve())


def _check_not_an_input(path: Path, flag: str | None, inputs: Inputs, shown: Path | None = None) -> None:
    """InputError when writing the file ``path`` would replace one of ``inputs``."""
    for name, source in inputs:
        if source is None:
            continue
        source = Path(source)
        if source.is_dir():
            if _inside(path, source):
                raise InputError(f"{_prefix(flag, shown or path)} is inside the input {name} {source}: "
                                 "write the output elsewhere")
        elif _same_file(path, source):
            raise InputError(f"{_prefix(flag, shown or path)} would replace the input {name} {source}: "
                             "write the output elsewhere")


def check_output_file(path: str | os.PathLike, flag: str | None = None, inputs: Inputs = ()) -> Path:
    """``path`` as a Path, when a file can be written there (it may exist and is then
    replaced): InputError when it is an existing folder, lies below a file, or would replace
    one of ``inputs`` (module docstring)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{_prefix(flag, path)} is a directory, expected a file path")
    _check_parents(path, flag)
    _check_not_an_input(path, flag, list(inputs))
    return path


def check_output_dir(path: str | os.PathLike, flag: str | None = None,
                     files: tuple[str, ...] = (), inputs: Inputs = ()) -> Path:
    """``path`` as a Path, when it is a folder or can be created as one: InputError when it
    exists and is not a folder, lies below a file, holds a folder named like one of the
    ``files`` the command writes into it, lies inside an input folder, or one of those
    ``files`` would replace an input file (module docstring)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{_prefix(flag, path)} exists and is not a directory")
    _check_parents(path, flag)
    for name in files:
        if (path / name).is_dir():
            raise InputError(f"{_prefix(flag, path)}: {path / name} is a directory, "
                             "expected a file path")
    inputs = list(inputs)
    for name, source in inputs:
        if source is not None and Path(source).is_dir() and _inside(path, Path(source)):
            raise InputError(f"{_prefix(flag, path)} is inside the input {name} {source}: "
                             "write the output elsewhere")
    for name in files:
        _check_not_an_input(path / name, flag, inputs, shown=path)
    return path


def recorded_path(path: str | os.PathLike) -> str:
    """``path`` as an output records it: relative to the working directory when it lies
    inside it (so that a committed report or model names ``data/synth``, not the folder of
    the machine that made it), else absolute."""
    path = Path(path).absolute()
    cwd = Path.cwd()
    return path.relative_to(cwd).as_posix() if path.is_relative_to(cwd) else str(path)

