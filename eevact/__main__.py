import sys

from eevact.cli import main

sys.exit(main())
