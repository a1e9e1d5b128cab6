"""The divergence-free mixture model (paper 4.3, 5.2, 5.4; Algorithm 2).

Drift velocity of phase k (Eq. 7), with w_i = Cm (g - a_i) and rho_m = rho0_i:
    u_mk = (rho_k - rho_m) / rho_m * w_i + Dm / alpha_k * grad alpha_k   (0 if alpha_k ~ 0)
Diffusion stress (Eq. 6), from the separation drift u_mk0 (the first term of Eq. 7):
    tau_Dm = -sum_k alpha_k u_mk0 u_mk0^T
The paper rewrites the fraction update (Eq. 8) with u_mk0 and a Fickian term because
Dm grad(alpha_k) / alpha_k is singular where a phase thins out; the same singularity
makes the stress term alpha_k |Dm grad alpha_k / alpha_k|^2 = Dm^2 |grad alpha_k|^2 /
alpha_k blow up at sharp interfaces (|grad alpha| ~ 1/h; seen as a violent explosion of
a 2D dam break at spacing 0.5 mm with Dm = 1e-3 m^2/s). We therefore build tau_Dm from
u_mk0, consistent with Eq. 8; the Fickian diffusion carries no stress.
Interphase term (Eq. 6, 9): M_m = sum_k M_k / rho_k = (1 - gamma_i) (g - a_i)
Fraction update (Eq. 8, 15) as symmetric pairwise fluxes, with the separation flux of a
pair switched off when it would make any fraction of either particle negative (5.4).

The previous-work baseline (Ren et al. 2014, ``ren_*`` kernels) uses the mass-weighted
mixture: with mass fractions c_k = alpha_k rho_k / rho_m and rho_bar = sum_k c_k rho_k,
    u_mk = Cm (rho_k - rho_bar) / rho_m (g - a) - Dm (grad alpha_k / alpha_k
           - sum_k' c_k' grad alpha_k' / alpha_k'),
which satisfies sum_k c_k u_mk = 0 but not sum_k alpha_k u_mk = 0. Fractions move by
the pairwise flux of the whole drift, Dalpha_k/Dt = -div(alpha_k u_mk) (the volume
change -alpha_k div u_m of the non-divergence-free mixture velocity is ignored, as in
that work), then negative fractions are clamped and each particle's fractions are
rescaled to sum to one, which does not conserve phase volume (paper section 3).
Its diffusion stress is tau = -sum_k c_k u_mk0 u_mk0^T and it has no M_m term.

Per-scene parameters are tables indexed by the row's scene id ``sid``: ``rho_k``
[B, K], ``gravity`` [B], ``Cm``, ``Dm`` [B] and ``mix`` [B] (0: the scene runs no
mixture model, its fractions pass through and its stress is 0).
"""

from types import SimpleNamespace

import warp as wp

from . import sph

MAX_PHASES = 8
"""Largest phase count the kernels accumulate locally (``torchmix.scene.MAX_PHASES``)."""

ALPHA_EPS = 1e-6
"""Fractions at or below this count as 'phase absent' for the drift's diffusion term."""


def build(s):
    V = wp.types.vector(3, s)
    M = wp.types.matrix((3, 3), s)
    k = sph.F32 if s == wp.float32 else sph.F64
    kernel_grad = k.kernel_grad
    image = k.image
    AV = wp.types.vector(MAX_PHASES, s)  # per-phase accumulator (K <= MAX_PHASES)

    @wp.func
    def drift_tau(i: int, alpha: wp.array2d(dtype=s), accel: wp.array(dtype=V),
                  rho0: wp.array(dtype=s), rho_k: wp.array(dtype=s), g: V, cm: s) -> M:
        """tau_Dm,i of :func:`drift_stress` with gravity ``g`` and ``Cm`` = cm."""
        w = cm * (g - accel[i])
        rm = rho0[i]
        tau = M()
        for kk in range(alpha.shape[1]):
            ak = alpha[i, kk]
            if ak > s(ALPHA_EPS):
                u = ((rho_k[kk] - rm) / rm) * w
                tau = tau - ak * wp.outer(u, u)
        return tau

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
        """tau_Dm,i = -sum_k alpha_ik u_mk0,i u_mk0,i^T (a 3x3 tensor per particle; 0 in a
        scene without the mixture model)."""
        i = wp.tid()
        b = sid[i]
        tau = M()
        if mix[b] != 0:
            tau = drift_tau(i, alpha, accel, rho0, rho_k[b], gravity[b], Cm[b])
        tau_out[i] = tau

    @wp.func
    def pair_separation_ok(
        i: int,
        j: int,
        alpha: wp.array2d(dtype=s),
        rho_k: wp.array(dtype=s),
        rmi: s,
        rmj: s,
        wi: V,
        wj: V,
        gw: V,
        vij: s,
        dt: s,
    ) -> int:
        """1 unless the separation flux of pair (i, j) makes a fraction negative (5.4)."""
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
        rho_k: wp.array(dtype=s),
        g: V,
        cm: s,
        dm: s,
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        guard_count: wp.array(dtype=wp.int32),
        per: V,
        solid: wp.array(dtype=wp.int32),
        skip_solid: int,
    ) -> AV:
        """dt * sum_j (separation + diffusion flux) per phase (entries >= K are 0); with
        ``skip_solid`` the pairs whose neighbour j is a solid row (``solid[j]`` != 0) carry
        no flux (``solid`` is read only then)."""
        K = alpha.shape[1]
        xi = x[i]
        wi = cm * (g - accel_new[i])
        rmi = rho0[i]
        eps = s(0.01) * h * h
        change = AV()
        for n in range(count[i]):
            j = nbr[i, n]
            fluid_pair = int(1)
            if skip_solid != 0:
                if solid[j] != 0:
                    fluid_pair = 0
            if fluid_pair == 1:
                d = image(xi - x[j], per)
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

    @wp.func
    def clamped_total(alpha: wp.array2d(dtype=s), i: int, change: AV, upper: int) -> s:
        """sum_k clamp(alpha_ik + change_k) with clamp to [0, 1] (upper) or [0, inf)."""
        total = s(0.0)
        for kk in range(alpha.shape[1]):
            a = wp.max(alpha[i, kk] + change[kk], s(0.0))
            if upper != 0:
                a = wp.min(a, s(1.0))
            total += a
        return total

    @wp.func
    def write_exchange(i: int, alpha: wp.array2d(dtype=s), change: AV,
                       alpha_out: wp.array2d(dtype=s)):
        """alpha_out_i = clamp(alpha_i + change, 0, 1), renormalised to sum to 1."""
        total = clamped_total(alpha, i, change, 1)
        for kk in range(alpha.shape[1]):
            a = alpha[i, kk]
            if total > s(0.0):
                a = wp.clamp(alpha[i, kk] + change[kk], s(0.0), s(1.0)) / total
            alpha_out[i, kk] = a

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
        period: wp.array(dtype=V),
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
        """alpha_out = clamp/renormalise(alpha + dt * sum_j (separation + diffusion fluxes)).

        Every pair term is computed from symmetric expressions so that the flux i<-j is
        exactly the negative of j<-i, which conserves each phase's total volume. A scene
        without the mixture model keeps its fractions.
        """
        i = wp.tid()
        b = sid[i]
        if mix[b] == 0:
            for kk in range(alpha.shape[1]):
                alpha_out[i, kk] = alpha[i, kk]
            return
        change = exchange_sum(i, x, alpha, accel_new, nbr, count, rho_hat, rho0, rho_k[b],
                              gravity[b], Cm[b], Dm[b], V0, h, sigma, dt, guard_count,
                              period[b], sid, 0)
        write_exchange(i, alpha, change, alpha_out)

    @wp.kernel
    def phase_exchange_solids(
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        accel_new: wp.array(dtype=V),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        rho0: wp.array(dtype=s),
        rho_k: wp.array2d(dtype=s),
        sid: wp.array(dtype=wp.int32),
        period: wp.array(dtype=V),
        gravity: wp.array(dtype=V),
        Cm: wp.array(dtype=s),
        Dm: wp.array(dtype=s),
        mix: wp.array(dtype=wp.int32),
        solid: wp.array(dtype=wp.int32),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        alpha_out: wp.array2d(dtype=s),
        guard_count: wp.array(dtype=wp.int32),
    ):
        """:func:`phase_exchange` in an engine with elastic solids: rows with ``solid`` [N]
        != 0 keep their (one-hot) fractions, and no pair with a solid row carries a flux
        (both sides skip it, so each phase's volume is still conserved exactly). Fluid
        rows away from solids get the same floats as :func:`phase_exchange`."""
        i = wp.tid()
        b = sid[i]
        if mix[b] == 0 or solid[i] != 0:
            for kk in range(alpha.shape[1]):
                alpha_out[i, kk] = alpha[i, kk]
            return
        change = exchange_sum(i, x, alpha, accel_new, nbr, count, rho_hat, rho0, rho_k[b],
                              gravity[b], Cm[b], Dm[b], V0, h, sigma, dt, guard_count,
                              period[b], solid, 1)
        write_exchange(i, alpha, change, alpha_out)

    GV = wp.types.vector(3, s)

    @wp.kernel
    def alpha_gradient(
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        sid: wp.array(dtype=wp.int32),
        period: wp.array(dtype=V),
        grad_out: wp.array2d(dtype=GV),
    ):
        """grad alpha_k,i = sum_j V_j (alpha_k,j - alpha_k,i) grad W_ij  [1/m], [N, K]."""
        i = wp.tid()
        xi = x[i]
        per = period[sid[i]]
        for kk in range(alpha.shape[1]):
            g = V(s(0.0), s(0.0), s(0.0))
            ak = alpha[i, kk]
            for n in range(count[i]):
                j = nbr[i, n]
                g += ((V0 / rho_hat[j]) * (alpha[j, kk] - ak)) * kernel_grad(
                    image(xi - x[j], per), h, sigma)
            grad_out[i, kk] = g

    V4 = wp.types.vector(4, s)

    @wp.func
    def ren_sums(alpha: wp.array2d(dtype=s), grad_alpha: wp.array2d(dtype=GV),
                 rho_k: wp.array(dtype=s), rm: s, i: int) -> V4:
        """(sum_k rho_k / rho_m grad alpha_k, rho_bar = sum_k c_k rho_k)."""
        rbar = s(0.0)
        mean_g = V(s(0.0), s(0.0), s(0.0))
        for kk in range(alpha.shape[1]):
            rbar += alpha[i, kk] * rho_k[kk] * rho_k[kk] / rm
            mean_g += (rho_k[kk] / rm) * grad_alpha[i, kk]
        return V4(mean_g[0], mean_g[1], mean_g[2], rbar)

    @wp.kernel
    def ren_drift(
        alpha: wp.array2d(dtype=s),
        grad_alpha: wp.array2d(dtype=GV),
        accel: wp.array(dtype=V),
        rho0: wp.array(dtype=s),
        rho_k: wp.array2d(dtype=s),
        sid: wp.array(dtype=wp.int32),
        gravity: wp.array(dtype=V),
        Cm: wp.array(dtype=s),
        Dm: wp.array(dtype=s),
        mix: wp.array(dtype=wp.int32),
        flux_out: wp.array2d(dtype=GV),
        tau_out: wp.array(dtype=M),
    ):
        """Drift fluxes alpha_k u_mk [N, K] (m/s) and tau = -sum_k c_k u_mk0 u_mk0^T
        (separation drift only, for the reason given for drift_stress).

        With c_k / alpha_k = rho_k / rho_m the flux needs no division by alpha_k:
        alpha_k u_mk = alpha_k Cm (rho_k - rho_bar) / rho_m (g - a)
                       - Dm (grad alpha_k - alpha_k sum_k' rho_k' / rho_m grad alpha_k').
        """
        i = wp.tid()
        K = alpha.shape[1]
        b = sid[i]
        if mix[b] == 0:  # no mixture model in this scene: no flux, no stress
            for kk in range(K):
                flux_out[i, kk] = GV()
            tau_out[i] = M()
            return
        rk = rho_k[b]
        rm = rho0[i]
        dm = Dm[b]
        w = Cm[b] * (gravity[b] - accel[i])
        sums = ren_sums(alpha, grad_alpha, rk, rm, i)
        rbar = sums[3]
        mean_g = V(sums[0], sums[1], sums[2])
        tau = M()
        for kk in range(K):
            ak = alpha[i, kk]
            u0 = ((rk[kk] - rbar) / rm) * w
            flux_out[i, kk] = ak * u0 - dm * (grad_alpha[i, kk] - ak * mean_g)
            tau = tau - (ak * rk[kk] / rm) * wp.outer(u0, u0)
        tau_out[i] = tau

    @wp.func
    def ren_exchange_sum(
        i: int,
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        flux: wp.array2d(dtype=GV),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        per: V,
    ) -> AV:
        """-dt div(alpha_k u_mk) per phase (pairwise, symmetric)."""
        xi = x[i]
        change = AV()
        for n in range(count[i]):
            j = nbr[i, n]
            gw = kernel_grad(image(xi - x[j], per), h, sigma)
            vij = s(0.5) * (V0 / rho_hat[i] + V0 / rho_hat[j])
            for kk in range(alpha.shape[1]):
                f = flux[i, kk] + flux[j, kk]
                change[kk] += -dt * vij * wp.dot(f, gw)
        return change

    @wp.kernel
    def ren_exchange(
        x: wp.array(dtype=V),
        alpha: wp.array2d(dtype=s),
        flux: wp.array2d(dtype=GV),
        nbr: wp.array2d(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        rho_hat: wp.array(dtype=s),
        V0: s,
        h: s,
        sigma: s,
        dt: s,
        sid: wp.array(dtype=wp.int32),
        period: wp.array(dtype=V),
        mix: wp.array(dtype=wp.int32),
        alpha_out: wp.array2d(dtype=s),
    ):
        """alpha_out = rescale(clamp(alpha - dt div(alpha u_mk))) (Ren et al. 2014); a
        scene without the mixture model keeps its fractions."""
        i = wp.tid()
        b = sid[i]
        if mix[b] == 0:
            for kk in range(alpha.shape[1]):
                alpha_out[i, kk] = alpha[i, kk]
            return
        change = ren_exchange_sum(i, x, alpha, flux, nbr, count, rho_hat, V0, h, sigma, dt,
                                  period[b])
        total = clamped_total(alpha, i, change, 0)
        for kk in range(alpha.shape[1]):
            a = alpha[i, kk]
            if total > s(0.0):
                a = wp.max(alpha[i, kk] + change[kk], s(0.0)) / total
            alpha_out[i, kk] = a

    return SimpleNamespace(drift_stress=drift_stress, phase_exchange=phase_exchange, M=M,
                           phase_exchange_solids=phase_exchange_solids,
                           alpha_gradient=alpha_gradient, ren_drift=ren_drift,
                           ren_exchange=ren_exchange, drift_tau=drift_tau,
                           exchange_sum=exchange_sum, write_exchange=write_exchange)


F32 = build(wp.float32)
F64 = build(wp.float64)
