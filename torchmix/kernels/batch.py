"""Kernels of the batched solver (:mod:`torchmix.batch`): many scenes in one launch.

Every fluid particle carries its scene id ``sid`` (int32); per-scene parameters are
tables indexed by it: ``rho_k`` [B, Kmax] (phases a scene lacks are padded with a
positive density and have alpha = 0 everywhere, so they add exact zeros), ``Cm``,
``Dm``, ``nu`` (viscosity h c_s) [B], ``gravity`` [B] vectors, ``mix`` [B] (1: the
scene runs the mixture model, 0: one phase, no exchange), the domain ``lo``/``hi``
[B] and ``active`` [B] (the pressure solve of a converged scene is frozen). ``live``
[N] is 0 for the rows an emitter has not filled yet: they have no neighbours, are no
neighbours (the grid holds them in group B), and pass through the step.

Neighbours come from a *grouped* Warp hash grid (group = scene id), so a query only
visits the points of its own scene: scenes may overlap in space, stay in their own
coordinates, and see exactly the neighbour lists (same order) they see alone. The
per-particle bodies are the functions of density.py, dfsph.py, forces.py and
mixture.py, called with the scene's row of each table (``rho_k[b]``, ``gravity[b]``,
...), so a scene stepped in a batch gives the same floats as stepped alone. Forward
only (no adjoints are used).

Health counters are per scene: ``health[sid * HEALTH_SIZE + slot]``.
"""

from types import SimpleNamespace

import warp as wp

from . import density as k_density
from . import dfsph, forces, mixture
from .neighbors import HEALTH_SIZE


def build(s):
    V = wp.types.vector(3, s)
    M = wp.types.matrix((3, 3), s)
    f64 = s == wp.float64
    kd = k_density.F64 if f64 else k_density.F32
    kp = dfsph.F64 if f64 else dfsph.F32
    kf = forces.F64 if f64 else forces.F32
    km = mixture.F64 if f64 else mixture.F32
    mixture_sums, density_sum, health_slot = kd.mixture_sums, kd.density_sum, kd.health_slot
    kappa_error, pressure_sum = kp.kappa_error, kp.pressure_sum
    nonpressure_velocity = kf.nonpressure_velocity
    drift_tau, exchange_sum, write_exchange = km.drift_tau, km.exchange_sum, km.write_exchange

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
        """neighbors.neighbor_list restricted to the query's group (its scene); none for
        a row not yet emitted (``live`` 0: the grid holds those rows in group B)."""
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

    @wp.kernel
    def mixture_props(
        alpha: wp.array2d(dtype=s),
        rho_k: wp.array2d(dtype=s),
        sid: wp.array(dtype=wp.int32),
        mix: wp.array(dtype=wp.int32),
        rho0_out: wp.array(dtype=s),
        gamma_out: wp.array(dtype=s),
    ):
        """density.mixture_props with the densities of the particle's scene."""
        i = wp.tid()
        b = sid[i]
        sums = mixture_sums(alpha, rho_k[b], i)
        rho0_out[i] = sums[0]
        g = s(1.0)
        if mix[b] != 0:
            g = sums[0] * sums[1]
        gamma_out[i] = g

    @wp.kernel
    def density(
        x: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        xb: wp.array(dtype=V),
        bnbr: wp.array2d(dtype=wp.int32),
        bcount: wp.array(dtype=wp.int32),
        vol_b: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        sid: wp.array(dtype=wp.int32),
        live: wp.array(dtype=wp.int32),
        lo: wp.array(dtype=V),
        hi: wp.array(dtype=V),
        rho_hat_out: wp.array(dtype=s),
        health: wp.array(dtype=wp.int32),
    ):
        """density.density with per-scene domains and health counters (live rows)."""
        i = wp.tid()
        if live[i] == 0:
            rho_hat_out[i] = s(1.0)
            return
        b = sid[i]
        rho_hat_out[i] = density_sum(i, x, nbr, count, xb, bnbr, bcount, vol_b, V0, h, sigma)
        slot = health_slot(x[i], lo[b], hi[b])
        if slot >= 0:
            wp.atomic_add(health, b * HEALTH_SIZE + slot, 1)

    @wp.kernel
    def kappa(
        x: wp.array(dtype=V),
        v: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        xb: wp.array(dtype=V),
        vb: wp.array(dtype=V),
        bnbr: wp.array2d(dtype=wp.int32),
        bcount: wp.array(dtype=wp.int32),
        vol_b: wp.array(dtype=s),
        rho_hat: wp.array(dtype=s),
        dfsph_factor: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        divergence: int,
        sid: wp.array(dtype=wp.int32),
        live: wp.array(dtype=wp.int32),
        active: wp.array(dtype=wp.int32),
        kappa_out: wp.array(dtype=s),
        err_sum: wp.array(dtype=wp.float64),
    ):
        """dfsph.kappa for the particles of active scenes (0 for the others: their solve
        is over); each particle's error goes into its scene's float64 ``err_sum`` (read
        and cleared by :func:`converge`)."""
        i = wp.tid()
        kap = s(0.0)
        b = sid[i]
        if active[b] != 0 and live[i] != 0:
            ke = kappa_error(i, x, v, nbr, count, xb, vb, bnbr, bcount, vol_b, rho_hat,
                             dfsph_factor, V0, h, sigma, dt, divergence)
            kap = ke[0]
            wp.atomic_add(err_sum, b, wp.float64(ke[1]))
        kappa_out[i] = kap

    @wp.kernel
    def apply_pressure(
        x: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        wall: wp.array(dtype=V),
        rho0: wp.array(dtype=s),
        gamma: wp.array(dtype=s),
        kappa: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        sid: wp.array(dtype=wp.int32),
        active: wp.array(dtype=wp.int32),
        accumulate: int,
        v: wp.array(dtype=V),
        v_out: wp.array(dtype=V),
        ksum: wp.array(dtype=s),
    ):
        """dfsph.apply_pressure for the particles of active scenes (others keep v);
        with ``accumulate`` also ksum_i += kappa_i (the warm-start stiffness). In place
        (v_out may be v; ksum is read and written by its own thread only)."""
        i = wp.tid()
        if active[sid[i]] != 0:
            acc = pressure_sum(i, x, nbr, count, wall, rho0, kappa, V0, h, sigma)
            v_out[i] = v[i] - (dt * gamma[i]) * acc
            if accumulate != 0:
                ksum[i] = ksum[i] + kappa[i]
        else:
            v_out[i] = v[i]

    @wp.kernel
    def drift_stress(
        alpha: wp.array2d(dtype=s),
        accel: wp.array(dtype=V),
        rho0: wp.array(dtype=s),
        rho_k: wp.array2d(dtype=s),
        sid: wp.array(dtype=wp.int32),
        gravity: wp.array(dtype=V),
        Cm: wp.array(dtype=s),
        mix: wp.array(dtype=wp.int32),
        tau_out: wp.array(dtype=M),
    ):
        """mixture.drift_stress with the scene's densities, gravity and Cm (0 for a
        scene without the mixture model)."""
        i = wp.tid()
        b = sid[i]
        tau = M()
        if mix[b] != 0:
            tau = drift_tau(i, alpha, accel, rho0, rho_k[b], gravity[b], Cm[b])
        tau_out[i] = tau

    @wp.kernel
    def nonpressure(
        x: wp.array(dtype=V),
        v: wp.array(dtype=V),
        accel: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        xb: wp.array(dtype=V),
        vb: wp.array(dtype=V),
        bnbr: wp.array2d(dtype=wp.int32),
        bcount: wp.array(dtype=wp.int32),
        vol_b: wp.array(dtype=s),
        rho_hat: wp.array(dtype=s),
        rho0: wp.array(dtype=s),
        gamma: wp.array(dtype=s),
        tau: wp.array(dtype=M),
        sid: wp.array(dtype=wp.int32),
        gravity: wp.array(dtype=V),
        nu_h_cs: wp.array(dtype=s),
        mix: wp.array(dtype=wp.int32),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        v_star_out: wp.array(dtype=V),
    ):
        """forces.nonpressure with per-scene gravity, viscosity and mixture flag."""
        i = wp.tid()
        b = sid[i]
        v_star_out[i] = nonpressure_velocity(i, x, v, accel, nbr, count, xb, vb, bnbr, bcount,
                                             vol_b, rho_hat, rho0, gamma, tau, gravity[b],
                                             nu_h_cs[b], V0, h, sigma, dt, mix[b])

    @wp.kernel
    def phase_exchange(
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        accel_new: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        rho0: wp.array(dtype=s),
        rho_k: wp.array2d(dtype=s),
        sid: wp.array(dtype=wp.int32),
        gravity: wp.array(dtype=V),
        Cm: wp.array(dtype=s),
        Dm: wp.array(dtype=s),
        mix: wp.array(dtype=wp.int32),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        alpha_out: wp.array2d(dtype=s),
        guard_count: wp.array(dtype=wp.int32),
    ):
        """mixture.phase_exchange with per-scene densities, Cm, Dm, gravity; a scene
        without the mixture model (one phase) keeps its fractions."""
        i = wp.tid()
        b = sid[i]
        if mix[b] == 0:
            for kk in range(alpha.shape[1]):
                alpha_out[i, kk] = alpha[i, kk]
            return
        change = exchange_sum(i, x, alpha, accel_new, nbr, count, rho_hat, rho0, rho_k[b],
                              gravity[b], Cm[b], Dm[b], V0, h, sigma, dt, guard_count)
        write_exchange(i, alpha, change, alpha_out)

    @wp.kernel
    def pass_inactive(
        live: wp.array(dtype=wp.int32),
        x: wp.array(dtype=V),
        v: wp.array(dtype=V),
        accel: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        warm: int,
        x_out: wp.array(dtype=V),
        v_out: wp.array(dtype=V),
        accel_out: wp.array(dtype=V),
        alpha_out: wp.array2d(dtype=s),
        kappa_sum: wp.array(dtype=s),
    ):
        """Rows not yet emitted leave the step as they came (as the solver alone passes
        its unused rows through); their warm-start stiffness is 0."""
        i = wp.tid()
        if live[i] != 0:
            return
        x_out[i] = x[i]
        v_out[i] = v[i]
        accel_out[i] = accel[i]
        for k in range(alpha.shape[1]):
            alpha_out[i, k] = alpha[i, k]
        if warm != 0:
            kappa_sum[i] = s(0.0)

    return SimpleNamespace(neighbor_list=neighbor_list, mixture_props=mixture_props,
                           pass_inactive=pass_inactive,
                           density=density, kappa=kappa, apply_pressure=apply_pressure,
                           solve_reset=solve_reset, converge=converge,
                           drift_stress=drift_stress, nonpressure=nonpressure,
                           phase_exchange=phase_exchange, M=M)


# -- the per-scene stopping rule of the pressure solves, on the device ---------------
# One thread walks the B scenes (B is at most a few hundred), so the decisions are
# deterministic and a solve needs no host round trip per iteration: under a CUDA graph
# the whole Jacobi loop is one wp.capture_while on ``cond``.


@wp.kernel
def solve_reset(
    err_sum: wp.array(dtype=wp.float64),
    it: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    stats: wp.array2d(dtype=wp.float64),
):
    """Start a solve: every scene active, iteration 0, sums and stats 0."""
    b = wp.tid()
    err_sum[b] = wp.float64(0.0)
    active[b] = 1
    stats[0, b] = wp.float64(0.0)
    stats[1, b] = wp.float64(0.0)
    stats[2, b] = wp.float64(0.0)
    if b == 0:
        it[0] = 0


@wp.kernel
def converge(
    err_sum: wp.array(dtype=wp.float64),
    counts: wp.array(dtype=wp.float64),
    tol: wp.array(dtype=wp.float64),
    min_it: wp.array(dtype=wp.int32),
    max_it: wp.array(dtype=wp.int32),
    it: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    stats: wp.array2d(dtype=wp.float64),
    cond: wp.array(dtype=wp.int32),
):
    """After iteration ``it[0]``'s kappa: each live scene's mean error ``err_sum / count``;
    a scene meeting its rule (``it >= min_it and err <= tol`` or ``it >= max_it``), or
    whose error is not finite, stops: ``active = 0``, ``stats[0] = it``,
    ``stats[1] = err``, ``stats[2] = 1`` if not finite. Clears the sums, counts the
    iteration, and sets ``cond[0]`` to 1 while a scene is live (dim = 1)."""
    k = it[0]
    live = int(0)
    for b in range(err_sum.shape[0]):
        if active[b] != 0:
            e = err_sum[b] / wp.max(counts[b], wp.float64(1.0))
            finite = wp.isfinite(e)
            if (not finite) or (k >= min_it[b] and e <= tol[b]) or k >= max_it[b]:
                active[b] = 0
                stats[0, b] = wp.float64(k)
                stats[1, b] = e
                if not finite:
                    stats[2, b] = wp.float64(1.0)
            else:
                live = live + 1
        err_sum[b] = wp.float64(0.0)
    it[0] = k + 1
    if live > 0:
        cond[0] = 1
    else:
        cond[0] = 0


F32 = build(wp.float32)
F64 = build(wp.float64)
