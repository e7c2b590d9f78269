"""Test set-up: the development-only benchmark package (bench/rti_bench) is importable."""

import sys
from pathlib import Path

# bench/rti_bench is not installed with rti_mpc; its tests import it from the checkout
BENCH = Path(__file__).resolve().parents[1] / "bench"
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))
