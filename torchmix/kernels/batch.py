"""Kernels of the batched solver (:mod:`torchmix.batch`): many scenes in one launch.

Every fluid particle carries its scene id ``sid`` (int32); per-scene parameters are
tables indexed by it: ``rho_k`` [B, Kmax] (phases a scene lacks are padded with a
positive density and have alpha = 0 everywhere, so they add exact zeros), ``Cm``,
``Dm``, ``nu`` (viscosity h c_s) [B], ``gravity`` [B] vectors, ``mix`` [B] (1: the
scene runs the mixture model, 0: one phase, no exchange), the domain ``lo``/``hi``
[B] and ``active`` [B] (the pressure solve of a converged scene is frozen).

Neighbours come from a *grouped* Warp hash grid (group = scene id), so a query only
visits the points of its own scene: scenes may overlap in space, stay in their own
coordinates, and see exactly the neighbour lists (same order) they see alone. The
expressions below are those of density.py, dfsph.py, forces.py and mixture.py,
term by term in the same order, so a scene stepped in a batch gives the same floats
as stepped alone. Forward only (no adjoints are used).

Health counters are per scene: ``health[sid * HEALTH_SIZE + slot]``.
"""

from types import SimpleNamespace

import warp as wp

from . import dfsph, sph
from .mixture import ALPHA_EPS, MAX_PHASES
from .neighbors import HEALTH_NONFINITE, HEALTH_OUTSIDE, HEALTH_SIZE


def build(s):
    V = wp.types.vector(3, s)
    M = wp.types.matrix((3, 3), s)
    AV = wp.types.vector(MAX_PHASES, s)
    k = sph.F32 if s == wp.float32 else sph.F64
    kp = dfsph.F32 if s == wp.float32 else dfsph.F64
    kernel_w, kernel_grad = k.kernel_w, k.kernel_grad
    pressure_sum = kp.pressure_sum

    @wp.kernel
    def neighbor_list(
        grid: wp.uint64,
        x_query: wp.array(dtype=V),
        x_points: wp.array(dtype=V),
        sid: wp.array(dtype=wp.int32),
        h: s,
        exclude_self: int,
        health_slot: int,
        nbr_out: wp.array2d(dtype=wp.int32),
        count_out: wp.array(dtype=wp.int32),
        health: wp.array(dtype=wp.int32),
    ):
        """neighbors.neighbor_list restricted to the query's group (its scene)."""
        i = wp.tid()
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
        i = wp.tid()
        b = sid[i]
        r0 = s(0.0)
        inv = s(0.0)
        for kk in range(alpha.shape[1]):
            a = alpha[i, kk]
            r0 += a * rho_k[b, kk]
            inv += a / rho_k[b, kk]
        rho0_out[i] = r0
        g = s(1.0)
        if mix[b] != 0:
            g = r0 * inv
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
        lo: wp.array(dtype=V),
        hi: wp.array(dtype=V),
        rho_hat_out: wp.array(dtype=s),
        health: wp.array(dtype=wp.int32),
    ):
        """density.density with per-scene domains and health counters."""
        i = wp.tid()
        b = sid[i]
        xi = x[i]
        acc = kernel_w(s(0.0), h, sigma)
        for n in range(count[i]):
            j = nbr[i, n]
            acc += kernel_w(wp.length(xi - x[j]), h, sigma)
        rho = V0 * acc
        for n in range(bcount[i]):
            bb = bnbr[i, n]
            rho += vol_b[bb] * kernel_w(wp.length(xi - xb[bb]), h, sigma)
        rho_hat_out[i] = rho
        l = lo[b]
        u = hi[b]
        if not (wp.isfinite(xi[0]) and wp.isfinite(xi[1]) and wp.isfinite(xi[2])):
            wp.atomic_add(health, b * HEALTH_SIZE + HEALTH_NONFINITE, 1)
        elif (xi[0] < l[0] or xi[1] < l[1] or xi[2] < l[2]
              or xi[0] > u[0] or xi[1] > u[1] or xi[2] > u[2]):
            wp.atomic_add(health, b * HEALTH_SIZE + HEALTH_OUTSIDE, 1)

    density_rate = kp.density_rate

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
        active: wp.array(dtype=wp.int32),
        kappa_out: wp.array(dtype=s),
        err_out: wp.array(dtype=s),
    ):
        """dfsph.kappa for the particles of active scenes; 0 (kappa and error) for the
        others (their solve is over: nothing reads them)."""
        i = wp.tid()
        e = s(0.0)
        kap = s(0.0)
        if active[sid[i]] != 0:
            rate = density_rate(i, x, v, nbr, count, xb, vb, bnbr, bcount, vol_b, V0, h,
                                sigma)
            if divergence == 0:
                e = wp.max(rho_hat[i] + dt * rate - s(1.0), s(0.0))
                kap = e * dfsph_factor[i] / (dt * dt)
            else:
                e = dt * wp.max(rate, s(0.0))
                kap = e * dfsph_factor[i] / (dt * dt)
        kappa_out[i] = kap
        err_out[i] = e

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
        i = wp.tid()
        b = sid[i]
        tau = M()
        if mix[b] != 0:
            w = Cm[b] * (gravity[b] - accel[i])
            rm = rho0[i]
            for kk in range(alpha.shape[1]):
                ak = alpha[i, kk]
                if ak > s(ALPHA_EPS):
                    u = ((rho_k[b, kk] - rm) / rm) * w
                    tau = tau - ak * wp.outer(u, u)
        tau_out[i] = tau

    @wp.func
    def pi_visc(vij: V, d: V, rho_sum: s, nu_h_cs: s, eps: s) -> s:
        vx = wp.dot(vij, d)
        return -s(2.0) * nu_h_cs / rho_sum * wp.min(vx, s(0.0)) / (wp.dot(d, d) + eps)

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
        use_mixture = mix[b]
        g = gravity[b]
        nu = nu_h_cs[b]
        xi = x[i]
        vi = v[i]
        rhoi = rho0[i] * rho_hat[i]
        eps = s(0.01) * h * h
        a = g
        for n in range(count[i]):
            j = nbr[i, n]
            d = xi - x[j]
            gw = kernel_grad(d, h, sigma)
            rhoj = rho0[j] * rho_hat[j]
            p = pi_visc(vi - v[j], d, rhoi + rhoj, nu, eps)
            a -= (V0 * rho0[j] * p) * gw
            if use_mixture != 0:
                a += (V0 / rho_hat[j]) * ((tau[i] + tau[j]) * gw)
        for n in range(bcount[i]):
            bb = bnbr[i, n]
            d = xi - xb[bb]
            gw = kernel_grad(d, h, sigma)
            p = pi_visc(vi - vb[bb], d, s(2.0) * rhoi, nu, eps)
            a -= (rho0[i] * vol_b[bb] * p) * gw
        if use_mixture != 0:
            a += (s(1.0) - gamma[i]) * (g - accel[i])
        v_star_out[i] = vi + dt * a

    @wp.func
    def pair_separation_ok(i: int, j: int, alpha: wp.array2d(dtype=s), rho_k: AV, rmi: s,
                           rmj: s, wi: V, wj: V, gw: V, vij: s, dt: s) -> int:
        ok = int(1)
        for kk in range(alpha.shape[1]):
            ai = alpha[i, kk]
            aj = alpha[j, kk]
            fi = (ai * (rho_k[kk] - rmi) / rmi) * wi
            fj = (aj * (rho_k[kk] - rmj) / rmj) * wj
            sflux = dt * vij * wp.dot(fi + fj, gw)
            if ai - sflux < s(0.0) or aj + sflux < s(0.0):
                ok = 0
        return ok

    @wp.func
    def exchange_sum(
        i: int,
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        accel_new: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        rho0: wp.array(dtype=s),
        rho_k: AV,
        g: V,
        cm: s,
        dm: s,
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        guard_count: wp.array(dtype=wp.int32),
    ) -> AV:
        K = alpha.shape[1]
        xi = x[i]
        wi = cm * (g - accel_new[i])
        rmi = rho0[i]
        eps = s(0.01) * h * h
        change = AV()
        for n in range(count[i]):
            j = nbr[i, n]
            d = xi - x[j]
            gw = kernel_grad(d, h, sigma)
            vij = s(0.5) * (V0 / rho_hat[i] + V0 / rho_hat[j])
            wj = cm * (g - accel_new[j])
            rmj = rho0[j]
            sep_ok = pair_separation_ok(i, j, alpha, rho_k, rmi, rmj, wi, wj, gw, vij, dt)
            if sep_ok == 0:
                wp.atomic_add(guard_count, 0, 1)
            lap = s(2.0) * dm * vij * wp.dot(d, gw) / (wp.dot(d, d) + eps)
            for kk in range(K):
                ai = alpha[i, kk]
                aj = alpha[j, kk]
                delta = dt * lap * (ai - aj)
                if sep_ok == 1:
                    fi = (ai * (rho_k[kk] - rmi) / rmi) * wi
                    fj = (aj * (rho_k[kk] - rmj) / rmj) * wj
                    delta -= dt * vij * wp.dot(fi + fj, gw)
                change[kk] += delta
        return change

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
        K = alpha.shape[1]
        if mix[b] == 0:
            for kk in range(K):
                alpha_out[i, kk] = alpha[i, kk]
            return
        rk = AV()
        for kk in range(K):
            rk[kk] = rho_k[b, kk]
        change = exchange_sum(i, x, alpha, accel_new, nbr, count, rho_hat, rho0, rk,
                              gravity[b], Cm[b], Dm[b], V0, h, sigma, dt, guard_count)
        total = s(0.0)
        for kk in range(K):
            total += wp.min(wp.max(alpha[i, kk] + change[kk], s(0.0)), s(1.0))
        for kk in range(K):
            a = alpha[i, kk]
            if total > s(0.0):
                a = wp.clamp(alpha[i, kk] + change[kk], s(0.0), s(1.0)) / total
            alpha_out[i, kk] = a

    return SimpleNamespace(neighbor_list=neighbor_list, mixture_props=mixture_props,
                           density=density, kappa=kappa, apply_pressure=apply_pressure,
                           drift_stress=drift_stress, nonpressure=nonpressure,
                           phase_exchange=phase_exchange, M=M)


F32 = build(wp.float32)
F64 = build(wp.float64)
