"""Record the converged (SLSQP) reference loops of the encounter scenes.

The NMPC loop of ``tests/encounter_scenes.py`` takes minutes for all six scenes, so
``tests/test_encounters.py`` compares the library with these recorded states (and
re-runs the first samples of each scene to check the recording still matches the
code). Run again after changing a scene or the reference loop, from the repository
root:

    python tests/data/record_encounters.py

It writes ``tests/data/encounters_nmpc.npz``: per scene ``<name>_states`` (vehicles,
n+1, 3), ``<name>_failures`` and ``<name>_stalled`` (see ``encounter_scenes.Run``).
"""

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent.parent), str(HERE.parent)]  # this checkout's rti_mpc, tests/
import encounter_scenes as E  # noqa: E402

out = {}
for scene in E.SCENES:
    result = E.run(scene, "nmpc")
    out[f"{scene.name}_states"] = result.states
    out[f"{scene.name}_failures"] = np.array(result.failures)
    out[f"{scene.name}_stalled"] = np.array(result.stalled)
    print(f"{scene.name}: {result.seconds:.1f} s, {result.failures} infeasible, "
          f"{result.stalled} stalled samples", flush=True)
np.savez_compressed(HERE / "encounters_nmpc.npz", **out)
