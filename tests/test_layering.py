"""Dependencies point one way (docs/design.md, "Dependency direction").

From the bottom: the shared helpers of ``eevact/`` (``errors``, ``atomic``, ``paths``, ...);
``eventdata`` and ``early``; then ``train ← quantize ← deploy ← sim``; then the trigger
runtime (``trigger``) and the quantization analysis (``analysis``), which import nothing of
each other; on top the command front ends of ``eevact/`` (``cli``, ``__main__``, ``demo``).
A module may import its own package and anything below it.

Two checks per package: (a) an AST scan of every module file, imports inside functions
included, of every ``eevact`` import; (b) a fresh interpreter that imports every module of
the package and then finds no module of a package above it in ``sys.modules``.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The modules of ``eevact/`` itself, classified by what they are.
HELPERS = ("eevact", "eevact.atomic", "eevact.command", "eevact.errors", "eevact.paths",
           "eevact.width_flags")
FRONT_ENDS = ("eevact.cli", "eevact.__main__", "eevact.demo")

#: Each group's level: a group may import its own modules and those of lower levels.
LEVELS = {"helpers": 0,
          "eevact.eventdata": 1, "eevact.early": 1,
          "eevact.train": 2, "eevact.quantize": 3, "eevact.deploy": 4, "eevact.sim": 5,
          "eevact.trigger": 6, "eevact.analysis": 6,
          "front ends": 7}
#: Imports between two groups of one level that are allowed (importer, imported): the
#: early-recognition framework reads eventdata's datasets; eventdata knows nothing of it.
SAME_LEVEL = {("eevact.early", "eevact.eventdata")}

#: Upward imports still in the code, (file, module imported) — issue 21: the start-up
#: search in quantize/ runs the units' reference rules to check each start it chooses (the
#: rules at module level, the reference inside a function). Whoever removes one of them
#: removes it here too (test_known_exceptions_are_still_there says so).
KNOWN_EXCEPTIONS = {("quantize/startup.py", "eevact.sim.rules"),
                    ("quantize/startup.py", "eevact.sim.reference")}


def stages() -> dict[str, str]:
    """setup.py's ``STAGES`` (package → folder), read without running setup.py."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "STAGES" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("setup.py has no STAGES")


def module_name(package: str, folder: Path, path: Path) -> str:
    parts = list(path.relative_to(folder).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join([package, *parts])


def package_modules() -> dict[str, dict[str, Path]]:
    """Every group (``LEVELS``' keys) → its modules' names → their files."""
    groups: dict[str, dict[str, Path]] = {}
    for package, folder in stages().items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            name = module_name(package, ROOT / folder, path)
            groups.setdefault(group_of(name) if package == "eevact" else package, {})[name] = path
    return groups


def group_of(module: str) -> str:
    """The group (``LEVELS``' keys) of an ``eevact`` module name."""
    parts = module.split(".")
    package = ".".join(parts[:2])
    if package in LEVELS:
        return package
    if package in HELPERS or module == "eevact":
        return "helpers"
    if package in FRONT_ENDS:
        return "front ends"
    raise AssertionError(f"{module}: not in any group of tests/test_layering.py: classify it")


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """Every ``eevact`` module that ``source`` (the text of ``module``) imports, wherever the
    import stands (module level, functions, methods): ``(line, module named)``. ``from eevact
    import x`` names ``eevact.x`` when x is a module of ``eevact/``, since that namespace's
    modules lie at both ends of the order; a literal ``importlib.import_module("...")``
    counts as an import."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                parts = module.split(".")
                base = parts[:len(parts) - node.level + is_package]
                target = ".".join(base + ([node.module] if node.module else []))
            if target == "eevact":
                found += [(node.lineno, f"eevact.{a.name}" if (ROOT / "eevact" / f"{a.name}.py").exists()
                           else "eevact") for a in node.names]
            else:
                found.append((node.lineno, target))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return [(line, name) for line, name in found if name == "eevact" or name.startswith("eevact.")]


def is_upward(importer: str, imported: str) -> bool:
    """Whether group ``importer`` may not import module ``imported``."""
    group = group_of(imported)
    if group == importer:
        return False
    if LEVELS[group] == LEVELS[importer]:
        return (importer, group) not in SAME_LEVEL
    return LEVELS[group] > LEVELS[importer]


def scan() -> list[tuple[str, int, str]]:
    """Every upward import of the code: ``(file relative to the root, line, module)``."""
    upward = []
    for group, modules in package_modules().items():
        for name, path in modules.items():
            for line, imported in imports_of(path.read_text(), name, path.name == "__init__.py"):
                if is_upward(group, imported):
                    upward.append((path.relative_to(ROOT).as_posix(), line, imported))
    return upward


def test_every_package_and_module_has_a_level():
    groups = package_modules()
    assert set(groups) == set(LEVELS), ("a package of setup.py's STAGES without a level, or a level "
                                        "without a package")
    assert set(groups["helpers"]) | set(groups["front ends"]) == set(HELPERS) | set(FRONT_ENDS), \
        "HELPERS and FRONT_ENDS name a module that eevact/ does not have"


def test_no_upward_import_but_the_known_exceptions():
    upward = [(f, line, module) for f, line, module in scan() if (f, module) not in KNOWN_EXCEPTIONS]
    assert not upward, "upward imports (docs/design.md, 'Dependency direction'): " + ", ".join(
        f"{f}:{line} imports {module}" for f, line, module in upward)


def test_known_exceptions_are_still_there():
    found = {(f, module) for f, _, module in scan()}
    gone = KNOWN_EXCEPTIONS - found
    assert not gone, f"no longer imported, remove them from KNOWN_EXCEPTIONS: {sorted(gone)}"


def test_the_scan_finds_a_planted_upward_import():
    source = ("import numpy\nfrom eevact.quantize.ir import IntNetwork\n\n"
              "def check(net):\n    from eevact.sim.reference import run_reference\n"
              "    return run_reference\n")
    assert imports_of(source, "eevact.quantize.planted") == [(2, "eevact.quantize.ir"),
                                                             (5, "eevact.sim.reference")]
    assert [m for _, m in imports_of(source, "eevact.quantize.planted") if is_upward("eevact.quantize", m)] \
        == ["eevact.sim.reference"]
    # the root namespace's modules are told apart; relative imports and import_module count
    assert [is_upward("eevact.train", m) for _, m in imports_of(
        "from eevact import cli, errors, __version__", "eevact.train.x")] == [True, False, False]
    assert imports_of("from ..sim import reference", "eevact.analysis.report") == [(1, "eevact.sim")]
    assert imports_of("import importlib\nimportlib.import_module('eevact.analysis.report')",
                      "eevact.trigger.x") == [(2, "eevact.analysis.report")]
    assert is_upward("eevact.trigger", "eevact.analysis.report")
    assert is_upward("eevact.eventdata", "eevact.early.evaluate")
    assert not is_upward("eevact.early", "eevact.eventdata.events")


# --- (b) what importing a package loads ---------------------------------------------------------

def loaded_by(modules: list[str]) -> list[str]:
    """The ``eevact`` modules in ``sys.modules`` of a fresh interpreter that imported ``modules``."""
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}:\n    importlib.import_module(m)\n"
            "print(json.dumps(sorted(m for m in sys.modules if m == 'eevact' or m.startswith('eevact.'))))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=ROOT)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.splitlines()[-1])


def above(group: str, loaded: list[str]) -> list[str]:
    """The modules of ``loaded`` that ``group`` may not import."""
    return [m for m in loaded if is_upward(group, m)]


def test_the_fresh_interpreter_check_can_fail():
    assert above("eevact.quantize", ["eevact.quantize.ir", "eevact.sim.reference", "eevact.errors"]) \
        == ["eevact.sim.reference"]


@pytest.mark.parametrize("group", sorted(LEVELS, key=lambda g: (LEVELS[g], g)))
def test_importing_a_package_loads_nothing_above_it(group):
    files = package_modules()[group]
    # a __main__ module runs its command when imported; the scan above reads it
    loaded = set(above(group, loaded_by([m for m in files if not m.endswith("__main__")])))
    # what this package's known exceptions load, computed in a fresh interpreter of their own
    own = {path.relative_to(ROOT).as_posix() for path in files.values()}
    targets = sorted(module for f, module in KNOWN_EXCEPTIONS if f in own)
    allowed = set(above(group, loaded_by(targets))) if targets else set()
    assert not loaded - allowed, (f"importing every module of {group} loads modules above it: "
                                  f"{sorted(loaded - allowed)}")
