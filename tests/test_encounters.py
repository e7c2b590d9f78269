"""Issue 12's encounters: the library against a converged NMPC on the scenes of
``encounter_scenes``, and the same scenes with the obstacles frozen where they are
(the rule itself: ``test_encounter_rule.py``).

The converged loops are recorded (``tests/data/record_encounters.py`` says how to
regenerate them); the first test re-runs the start of two to check the recording.
"""

from __future__ import annotations

from pathlib import Path

import encounter_scenes as E
import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "encounters_nmpc.npz"
SCENES = {scene.name: scene for scene in E.SCENES}


@pytest.fixture(scope="module")
def recorded() -> dict[str, E.Run]:
    data = np.load(DATA)
    return {name: E.Run(scene, "nmpc", data[f"{name}_states"], int(data[f"{name}_failures"]),
                        int(data[f"{name}_stalled"])) for name, scene in SCENES.items()}


@pytest.mark.parametrize("name", ["crossing", "two-vehicles"])
def test_the_recorded_reference_loops_are_what_the_code_computes(name, recorded):
    # the first 1.5 s of two scenes (SLSQP is slow): the same numbers to SLSQP's precision
    scene = SCENES[name]
    fresh = E.run(scene, "nmpc", steps=15)
    np.testing.assert_allclose(fresh.states, recorded[name].states[:, :16], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def loops(recorded) -> dict[str, dict[str, E.Run]]:
    return {name: {"library": E.run(scene, "library"), "static": E.run(scene, "static"),
                   "nmpc": recorded[name]} for name, scene in SCENES.items()}


@pytest.mark.parametrize("name", list(SCENES))
def test_the_library_meets_each_encounter_as_the_converged_nmpc(name, loops):
    rows = E.summary(loops[name])
    nmpc, library = rows["nmpc"], rows["library"]
    assert nmpc["min_clearance"] > 0.0  # every scene is one the converged loop survives
    assert library["min_clearance"] > 0.0  # so: no collision
    assert library["sides"] == nmpc["sides"]  # and the same passing side(s)


def test_the_prediction_is_what_avoids_the_crossing_vessel(loops):
    # frozen at its current place every sample, the crossing vessel is hit (and passed on
    # the other side); predicted, it is passed behind as the converged loop does
    rows = E.summary(loops["crossing"])
    assert rows["static"]["min_clearance"] < 0.0
    assert rows["static"]["sides"] != rows["nmpc"]["sides"]
    assert rows["library"]["rms_vs_nmpc"] < rows["static"]["rms_vs_nmpc"]


def test_two_vehicles_pass_port_to_port_in_the_scene(loops):
    a, b = loops["two-vehicles"]["library"].states
    k = int(np.argmin(np.hypot(*(a[:, :2] - b[:, :2]).T)))
    assert a[k, 1] < 0.0 < b[k, 1]  # A heads +x, B -x: each to its own starboard
    assert E.passing_sides(loops["two-vehicles"]["library"]) == ["port", "port"]
