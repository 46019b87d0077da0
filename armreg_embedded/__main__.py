"""``python -m armreg_embedded``: the ``armreg`` command."""

import sys

from armreg_embedded.cli import main

sys.exit(main())
