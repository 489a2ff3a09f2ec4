"""The Python 3.11 shim makes lava-nc importable without touching site-packages.

The project venv is Python 3.11 (Makefile), where lava-nc 0.10.0 does not import unaided.
"""
import subprocess
import sys



def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_plain_lava_import_fails_on_311_so_the_shim_is_needed():
    # Pins the upstream defect the shim exists for; if a fixed lava ever lands, this fails
    # and the shim can go.
    run = _python("import lava.magma.compiler.var_model")
    assert run.returncode != 0
    assert "mutable default" in run.stderr and "ByteEncoder" in run.stderr


def test_shim_makes_lava_importable_and_byte_encoder_hashable():
    run = _python(
        "import eevact.deploy\n"
        "from lava.magma.compiler.var_model import ByteEncoder\n"
        "from lava.proc.lif.process import LIF\n"
        "print(hash(ByteEncoder()) == hash(ByteEncoder()))\n")
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "True"


def test_shim_leaves_no_amended_bytecode_behind():
    # After an import through the shim, a plain import must still see the original source.
    first = _python("import eevact.deploy; import lava.magma.compiler.var_model")
    assert first.returncode == 0, first.stderr
    again = _python("import lava.magma.compiler.var_model")
    assert again.returncode != 0 and "ByteEncoder" in again.stderr


def test_lava_runs_after_a_progress_bar_fixed_the_start_method():
    # tqdm's first bar creates a multiprocessing lock, which fixes the start method; plain
    # lava then fails at import with "context has already been set".
    prefix = "from tqdm import tqdm\nfor _ in tqdm(range(2), disable=True): pass\n"
    plain = _python(prefix + "import eevact.deploy.lava_compat as c; import sys\n"
                    "sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, c._LavaFinder)]\n"
                    "import lava.magma.runtime.message_infrastructure.multiprocessing\n")
    assert plain.returncode != 0 and "context has already been set" in plain.stderr
    shimmed = _python(prefix + "import eevact.deploy\n"
                      "import lava.magma.runtime.message_infrastructure.multiprocessing\n"
                      "import multiprocessing as mp; print(mp.get_start_method())\n")
    assert shimmed.returncode == 0, shimmed.stderr
    assert shimmed.stdout.strip() == "fork"
