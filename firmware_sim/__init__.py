"""Simulated servo-drive firmware and joint physics for the armreg arm."""

import os

# Before numpy loads: an idle OpenBLAS worker spins for about 0.1 s after each call and would
# hold the host's process up (docs/performance.md, as in armreg_embedded).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
