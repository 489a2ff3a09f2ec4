"""``python -m eevact.train``: the same flags as ``eevact train``, and the entry point for
``torchrun --nproc_per_node=N -m eevact.train ...`` (DistributedDataParallel training,
:mod:`eevact.train.training`). Exit status 2 for bad input, as the ``eevact`` command."""
import sys

from eevact.command import run
from eevact.train.cli import build_parser

if __name__ == "__main__":
    sys.exit(run(build_parser(), sys.argv[1:]))
