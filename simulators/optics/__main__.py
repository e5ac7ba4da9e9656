"""``python -m simulators.optics``: render datasets, write the true cell calibration files, time it."""

from __future__ import annotations

import sys

from simulators.optics.cli import main

if __name__ == "__main__":
    sys.exit(main())
