"""The encounter rule: which moving obstacles a preferred passing side is enforced on.

Seafarers' collision rules settle a meeting of two vessels by their geometry, not
by who leans where: in a head-on encounter, and to a vessel crossing from the
starboard side, each alters course to starboard and passes the other port to port
(behind the crossing one). The clearance kernel alone cannot do that: its head-on
tilt acts only while an obstacle lies within a narrow cone ahead, and two vehicles
that predict each other at constant velocity each see the other's sway as a drift
across its own path, so each leaves the cone on whichever side that noise says and
the plain tangent rows then keep it there (measured: two such vehicles head-on passed
starboard to starboard at some horizons, offsets and speeds; see
``tests/test_encounter_rule.py``). This kernel classifies each encounter once, latches the
side, and the clearance kernel then tilts every stage that has the obstacle ahead on
the wrong side, not only those inside the cone.
"""

from __future__ import annotations

import math

from numba import njit

from .geometry import _TINY

_MOVING_FRACTION = 0.01
"""An obstacle slower than this fraction of our reference speed counts as static."""


@njit(cache=True)
def encounter_sides(
    x_lin, ref, position_x, position_y, obs_a, obs_b, obs_radius, obs_active, dt, margin,
    reach, rule_side, cos_head_on, latched, sides,
):
    """The side enforced on each obstacle this sample (+1 pass left of it, -1 right, 0 none).

    Our course is the reference's direction between stages 0 and 1 (``ref`` in the
    model's layout, positions in columns ``position_x``, ``position_y``), our place
    stage 0 of ``x_lin``. An active obstacle that is a point or a circle (``obs_a ==
    obs_b`` at stage 0; segments never move) with a speed, from its stage-0 and stage-1
    positions (``obs_a`` (N+1, n, 2)), above a hundredth of ours, is an encounter when

    * it is ahead of us (its along-course offset positive),
    * it is a risk: kept on our course from where we are (``x_lin[0]`` shifted by the
      reference's way over the horizon), some stage comes within
      ``obs_radius + margin + min(reach, obs_radius)`` [m] of its predicted place,
    * and it is head-on (its velocity within ``acos(cos_head_on)`` of the reverse of our
      course) or crosses from the side ``rule_side`` points away from: for
      ``rule_side = -1`` (keep to starboard) a vessel on our right moving to our left,
      which we pass behind, keeping it on our port side.

    Such an obstacle gets ``rule_side``. A side once enforced (``latched`` (n,), the
    previous sample's ``sides``) is kept while the obstacle stays active and ahead,
    whatever its predicted velocity does meanwhile (a vehicle avoiding us sways, and
    its velocity with it). A reference that has stopped enforces nothing. Writes
    ``sides`` (n,); returns how many obstacles have a side enforced.
    """
    count = 0
    sides[:] = 0.0
    n_stages = ref.shape[0] - 1
    tx = ref[1, position_x] - ref[0, position_x]
    ty = ref[1, position_y] - ref[0, position_y]
    step = math.hypot(tx, ty)
    if step <= _TINY:
        return 0
    tx, ty = tx / step, ty / step
    lx, ly = -ty, tx
    speed = step / dt
    px, py = x_lin[0, position_x], x_lin[0, position_y]
    for o in range(obs_radius.shape[0]):
        if not obs_active[o]:
            continue
        cx, cy = obs_a[0, o, 0], obs_a[0, o, 1]
        if cx != obs_b[0, o, 0] or cy != obs_b[0, o, 1]:
            continue
        if (cx - px) * tx + (cy - py) * ty <= 0.0:
            continue  # abeam or behind: the encounter is over (or never was)
        if latched[o] != 0.0:
            sides[o] = latched[o]
            count += 1
            continue
        vx = (obs_a[1, o, 0] - cx) / dt
        vy = (obs_a[1, o, 1] - cy) / dt
        v = math.hypot(vx, vy)
        if v <= _MOVING_FRACTION * speed:
            continue
        threshold = obs_radius[o] + margin + min(reach, obs_radius[o])
        risk = False
        for k in range(n_stages + 1):
            qx = px + ref[k, position_x] - ref[0, position_x] - obs_a[k, o, 0]
            qy = py + ref[k, position_y] - ref[0, position_y] - obs_a[k, o, 1]
            if qx * qx + qy * qy < threshold * threshold:
                risk = True
                break
        if not risk:
            continue
        head_on = -(vx * tx + vy * ty) >= cos_head_on * v
        # the side it crosses from: its lateral offset's sign, moving toward the other
        lateral = (cx - px) * lx + (cy - py) * ly
        drift = vx * lx + vy * ly
        crossing = lateral * rule_side > 0.0 and drift * rule_side < 0.0
        if head_on or crossing:
            sides[o] = rule_side
            count += 1
    return count
