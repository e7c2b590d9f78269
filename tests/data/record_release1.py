"""Recorded once on the first release (commit 973bc56).

Run from the repository root: python tests/data/record_release1.py
"""
import sys

import numpy as np

import rti_mpc

sys.path.insert(0, "tests")
from closed_loop import simulate

out = {}
for name in ("circle", "polyline"):
    r = simulate(rti_mpc.load_scenario(name))
    out[f"{name}_states"] = np.asarray(r["states"])
    out[f"{name}_inputs"] = np.asarray(r["inputs"])
    print(name, r["states"][-1], int(np.asarray(r["fallback"]).sum()))
np.savez_compressed("tests/data/release1_closed_loops.npz", **out)
