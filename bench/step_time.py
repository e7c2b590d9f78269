"""Per-step time of rti_mpc on this machine: ``python bench/step_time.py --help``."""

import sys

from rti_mpc.bench.step_time import main

sys.exit(main())
