"""eevact.deploy: Lava processes for our units, IR -> Lava graph, the export artifact."""
from eevact.deploy.lava_compat import install as _install_lava_compat

_install_lava_compat()
