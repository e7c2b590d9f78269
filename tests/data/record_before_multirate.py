"""Recorded once with the commit before the multi-rate re-planner (b69c05e).

Run from the repository root: python tests/data/record_before_multirate.py
(with that commit's package on the path). ``tests/test_multirate.py`` checks that a
controller whose re-planner runs at every sample (``replan_every = 1``) still gives
these runs bit for bit: the kinematic circle (one model in both layers) and the Otter
circle (a kinematic re-planner over the dynamic tracker) on their plants.
"""
import warnings

import numpy as np

import rti_mpc

out = {}
for name in ("circle", "otter-circle"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        disturbances = rti_mpc.Disturbances(current=(0.2, 0.0), substeps=10)
        result = rti_mpc.simulate(rti_mpc.load_scenario(name), disturbances=disturbances)
    for field in ("states", "inputs", "forces"):
        out[f"{name}_{field}"] = getattr(result, field)
    print(name, result.states[-1])
np.savez_compressed("tests/data/before_multirate.npz", **out)
