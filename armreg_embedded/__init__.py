"""armreg: identify, tune, teach and play back a 3-joint arm over CAN."""

import os
from importlib.metadata import PackageNotFoundError, version

# Before numpy loads: an idle OpenBLAS worker spins for about 0.1 s after each call, and on two
# cores that holds the drives' process up past the control loop's deadlines
# (docs/performance.md). Our matrices are small; one thread does them as fast.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

try:
    __version__ = version("armreg")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
