"""Make lava-nc 0.10.0 importable on Python >= 3.11 without touching site-packages.

lava-nc declares ``Requires-Python <3.11``. On 3.11 its module
``lava.magma.compiler.var_model`` fails at import: it uses instances of the plain
``@dataclass`` ``ByteEncoder`` as field defaults, and Python 3.11 rejects unhashable
(mutable) defaults. Declaring that one class ``@dataclass(unsafe_hash=True)`` restores
its 3.10 behaviour (the instances are never mutated).

:func:`install` puts a meta-path finder in front of the normal one that loads exactly
that module from its original source with the one-line amendment. The amended code is
compiled in memory and never written to ``__pycache__``, so an import without the hook
can never pick up amended bytecode.
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys

_TARGET = "lava.magma.compiler.var_model"
_ORIGINAL = "@dataclass\nclass ByteEncoder:"
_AMENDED = "@dataclass(unsafe_hash=True)\nclass ByteEncoder:"


class _AmendedVarModelLoader(importlib.abc.Loader):
    def __init__(self, origin: str):
        self._origin = origin

    def create_module(self, spec):
        return None  # default module creation

    def exec_module(self, module) -> None:
        with open(self._origin, encoding="utf-8") as fh:
            source = fh.read()
        if _ORIGINAL not in source:
            raise ImportError(
                f"eevact's Python 3.11 shim does not recognise {self._origin}; "
                "it supports lava-nc 0.10.0 only")
        source = source.replace(_ORIGINAL, _AMENDED, 1)
        exec(compile(source, self._origin, "exec"), module.__dict__)


class _VarModelFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):
        if fullname != _TARGET:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.origin is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, spec.origin, loader=_AmendedVarModelLoader(spec.origin))


def install() -> None:
    """Install the shim (idempotent; a no-op before Python 3.11)."""
    if sys.version_info < (3, 11):
        return
    if any(isinstance(f, _VarModelFinder) for f in sys.meta_path):
        return
    if _TARGET in sys.modules:
        return  # already imported (by a fixed lava release, or a hook of the user's)
    sys.meta_path.insert(0, _VarModelFinder())
