"""Per-step time of rti_mpc on this machine: ``python bench/step_time.py --help``."""

import sys

# the script's folder is on sys.path, so the development package beside it imports
from rti_bench.step_time import main

sys.exit(main())
