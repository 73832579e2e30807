"""Neural Deferred Shading studio: multi-view mesh reconstruction with a neural shader."""

import os

# Idle OpenMP threads sleep instead of spinning. The studio runs the optimization, one render
# thread per browser and the web server in one process; with spinning (GNU OpenMP's default)
# every torch op waited on descheduled spinners whenever more threads than cores were busy:
# measured on the 2-core machines, a 148k-face rasterization took 4.5-6.5 s instead of 0.18 s
# with other work running. Must be set before torch loads libgomp, hence here.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
