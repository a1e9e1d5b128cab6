"""Fixed-capacity neighbour lists from a grouped Warp hash grid (rebuilt every step).

The engine stacks B >= 1 scenes into one set of arrays; every fluid row carries its
scene id ``sid``. The grid is *grouped* by scene id, so a query visits only its own
scene's points: scenes may overlap in space and keep their own coordinates, and each
gets exactly the lists (same order) it gets alone. Rows an emitter has not filled yet
(``live`` 0) sit in group B: no neighbours, never a neighbour.

Health counters are per scene: ``health[sid * HEALTH_SIZE + slot]``.
"""

from types import SimpleNamespace

import warp as wp

HEALTH_FLUID_OVERFLOW = 0
HEALTH_BOUNDARY_OVERFLOW = 1
HEALTH_NONFINITE = 2
HEALTH_OUTSIDE = 3
HEALTH_OUT_NONFINITE = 4  # the step's output positions (checked before it returns)
HEALTH_OUT_OUTSIDE = 5
HEALTH_SIZE = 6


def build(s):
    V = wp.types.vector(3, s)

    @wp.kernel
    def to_vec3f(x: wp.array(dtype=V), out: wp.array(dtype=wp.vec3)):
        i = wp.tid()
        p = x[i]
        out[i] = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))

    @wp.kernel
    def neighbor_list(
        grid: wp.uint64,
        x_query: wp.array(dtype=V),
        x_points: wp.array(dtype=V),
        sid: wp.array(dtype=wp.int32),
        live: wp.array(dtype=wp.int32),
        h: s,
        exclude_self: int,
        health_slot: int,
        nbr_out: wp.array2d(dtype=wp.int32),
        count_out: wp.array(dtype=wp.int32),
        health: wp.array(dtype=wp.int32),
    ):
        """Indices j of the query's own scene (grid group ``sid[i]``) with
        |x_query[i] - x_points[j]| < h into nbr_out[i, :capacity]; none for a row not
        yet emitted (``live`` 0)."""
        i = wp.tid()
        if live[i] == 0:
            count_out[i] = 0
            return
        p = x_query[i]
        b = sid[i]
        cap = nbr_out.shape[1]
        pf = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
        query = wp.hash_grid_query(grid, pf, wp.float32(h), int(b))
        j = int(0)
        c = int(0)
        h2 = h * h
        while wp.hash_grid_query_next(query, j):
            if exclude_self == 0 or j != i:
                d = p - x_points[j]
                if wp.dot(d, d) < h2:
                    if c < cap:
                        nbr_out[i, c] = wp.int32(j)
                    c += 1
        if c > cap:
            wp.atomic_add(health, b * HEALTH_SIZE + health_slot, 1)
            c = cap
        count_out[i] = wp.int32(c)

    return SimpleNamespace(to_vec3f=to_vec3f, neighbor_list=neighbor_list)


F32 = build(wp.float32)
F64 = build(wp.float64)
