"""Package discovery for the stage folders (``pyproject.toml`` holds everything else).

Each top-level folder is one package of the ``eevact`` namespace (``train/`` is
``eevact.train``); every folder below it with an ``__init__.py`` is a subpackage, found here
so that a new unit's folder (``deploy/<unit>/``) needs no packaging edit.
"""
from pathlib import Path

from setuptools import setup

STAGES = {"eevact": "eevact", "eevact.eventdata": "eventdata", "eevact.early": "early",
          "eevact.train": "train", "eevact.quantize": "quantize", "eevact.deploy": "deploy",
          "eevact.sim": "sim", "eevact.trigger": "trigger",
          "eevact.analysis": "analysis"}


def packages() -> list[str]:
    root = Path(__file__).parent
    found = []
    for package, folder in STAGES.items():
        for init in sorted((root / folder).rglob("__init__.py")):
            found.append(".".join([package, *init.parent.relative_to(root / folder).parts]))
    return found


setup(packages=packages(), package_dir=STAGES)
