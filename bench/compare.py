"""rti_mpc beside the tools users would pick instead: ``python bench/compare.py --help``."""

import sys

from rti_mpc.bench.compare import main

sys.exit(main())
