"""rti_mpc beside the tools users would pick instead: ``python bench/compare.py --help``."""

import sys

# the script's folder is on sys.path, so the development package beside it imports
from rti_bench.compare import main

sys.exit(main())
