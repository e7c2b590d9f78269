"""Recorded once on the first release (commit 973bc56): python tests/data/record_release1.py from the repository root."""
import numpy as np, rti_mpc, sys
sys.path.insert(0, "tests")
from closed_loop import simulate
out = {}
for name in ("circle", "polyline"):
    r = simulate(rti_mpc.load_scenario(name))
    out[f"{name}_states"] = np.asarray(r["states"])
    out[f"{name}_inputs"] = np.asarray(r["inputs"])
    print(name, r["states"][-1], int(np.asarray(r["fallback"]).sum()))
np.savez_compressed("tests/data/release1_closed_loops.npz", **out)
