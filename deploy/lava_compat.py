"""Make lava-nc 0.10.0 importable on Python >= 3.11, and after tqdm, without touching site-packages.

Two lava-nc modules fail at import in situations this project meets:

* ``lava.magma.compiler.var_model`` (Python >= 3.11 only): it uses instances of the plain
  ``@dataclass`` ``ByteEncoder`` as field defaults, and Python 3.11 rejects unhashable
  (mutable) defaults. Declaring that one class ``@dataclass(unsafe_hash=True)`` restores
  its 3.10 behaviour (the instances are never mutated).
* ``lava.magma.runtime.message_infrastructure.multiprocessing`` calls
  ``mp.set_start_method('fork')`` at import, which raises "context has already been set"
  once anything has fixed the start method, and tqdm does so on its first progress bar
  (it creates a ``multiprocessing.RLock``). The amendment skips the call when the method
  already is ``fork`` (Linux's default), so a progress bar before the first Lava run works.

:func:`install` puts a meta-path finder in front of the normal one that loads exactly
these modules from their original source with the amendments. The amended code is
compiled in memory and never written to ``__pycache__``, so an import without the hook
can never pick up amended bytecode.
"""
from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys

#: module -> (original text, amended text, minimum Python version needing it)
_AMENDMENTS = {
    "lava.magma.compiler.var_model": (
        "@dataclass\nclass ByteEncoder:",
        "@dataclass(unsafe_hash=True)\nclass ByteEncoder:",
        (3, 11)),
    "lava.magma.runtime.message_infrastructure.multiprocessing": (
        "    mp.set_start_method('fork')",
        "    if mp.get_start_method(allow_none=True) != 'fork':\n        mp.set_start_method('fork')",
        (3, 0)),
}


class _AmendedSourceLoader(importlib.abc.Loader):
    def __init__(self, origin: str, original: str, amended: str):
        self._origin, self._original, self._amended = origin, original, amended

    def create_module(self, spec):
        return None  # default module creation

    def exec_module(self, module) -> None:
        with open(self._origin, encoding="utf-8") as fh:
            source = fh.read()
        if self._original not in source:
            raise ImportError(f"eevact's Lava shim does not recognise {self._origin}; "
                              "it supports lava-nc 0.10.0 only")
        source = source.replace(self._original, self._amended, 1)
        exec(compile(source, self._origin, "exec"), module.__dict__)


class _LavaFinder(importlib.abc.MetaPathFinder):
    def __init__(self, amendments: dict[str, tuple[str, str]]):
        self._amendments = amendments

    def find_spec(self, fullname, path, target=None):
        if fullname not in self._amendments:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.origin is None:
            return None
        original, amended = self._amendments[fullname]
        return importlib.util.spec_from_file_location(
            fullname, spec.origin, loader=_AmendedSourceLoader(spec.origin, original, amended))


def install() -> None:
    """Install the shim (idempotent). Modules already imported are left alone."""
    if any(isinstance(f, _LavaFinder) for f in sys.meta_path):
        return
    needed = {name: (original, amended)
              for name, (original, amended, since) in _AMENDMENTS.items()
              if sys.version_info >= since and name not in sys.modules}
    if needed:
        sys.meta_path.insert(0, _LavaFinder(needed))
