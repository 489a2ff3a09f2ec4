"""A built wheel holds every package of the stage folders and the package data.

setup.py discovers subpackages (a new ``deploy/<unit>/`` needs no packaging edit); this
builds a real wheel from the working tree and looks inside it.
"""
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_contains_every_subpackage_and_the_class_list(tmp_path):
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                          "-q", "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    (wheel,) = tmp_path.glob("eevact-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    folders = {"eevact": "eevact", "eventdata": "eevact/eventdata", "early": "eevact/early",
               "train": "eevact/train", "quantize": "eevact/quantize", "deploy": "eevact/deploy",
               "sim": "eevact/sim", "trigger": "eevact/trigger",
               "analysis": "eevact/analysis"}
    expected = set()
    for folder, package_path in folders.items():
        for source in (ROOT / folder).rglob("*.py"):
            if "__pycache__" not in source.parts:
                expected.add(f"{package_path}/{source.relative_to(ROOT / folder).as_posix()}")
    assert "eevact/deploy/readout/models.py" in expected  # a subpackage is among them
    assert expected <= names, sorted(expected - names)
    assert "eevact/eventdata/thu_eact_50_classes.txt" in names
