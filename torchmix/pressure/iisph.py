"""IISPH (Ihmsen et al. 2014) as relaxed Jacobi on kappa with the multiphase factor
(paper Algorithm 1), at least ``Scene.min_iterations`` iterations (kernels in
:mod:`torchmix.kernels.iisph`); no divergence solve."""

from __future__ import annotations

from ..kernels import iisph as k_iisph
from .base import PressureSolver, register


@register("iisph")
class IISPH(PressureSolver):
    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.ki = engine.pick(k_iisph)
        engine.buffer("rho_adv", engine.N)
        engine.buffer("kappa_next", engine.N)
        engine.buffer("a_p", engine.N, 3)
        self.omega = engine.table("iisph_omega", [sc.iisph_omega for sc in engine.scenes])

    def density(self, c, g, v_star, warm):
        e, ki, kp = self.e, self.ki, self.e.kp
        t, dt = e._t, e.dt
        geo = g["geo"]
        rho_adv, kappa = c.op(ki.advected_density, [
            g["x"], v_star, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"], g["bcount"],
            g["vol_b"], g["rho_hat"], e.V0, e.h, e.sigma, dt, t["sid"], t["period"],
        ], [c.new("rho_adv"), c.new("kappa")])
        state = {"kappa": kappa, "next": None, "a_p": None}

        def pressure_and_jacobi() -> None:
            (state["a_p"],) = c.op(kp.pressure_accel, [
                g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"],
                state["kappa"], e.V0, e.h, e.sigma, t["sid"], t["period"],
            ], [c.new("a_p")])
            (state["next"], _) = c.op(ki.jacobi, geo + [
                state["a_p"], rho_adv, g["factor"], state["kappa"], e.V0, e.h, e.sigma, dt,
                self.omega, t["sid"], t["period"], c.live, c.active(),
                *c.err_sum()[:2],
            ], [c.new("kappa_next"), c.err])

        def iteration() -> None:
            # the scenes still iterating take the update the test did not stop
            (state["kappa"],) = c.op(ki.adopt, [
                t["sid"], c.active(), state["next"], state["kappa"],
            ], [c.new("kappa")])
            pressure_and_jacobi()

        e.solve(c, "density", (self.tol_den, self.min_den, self.max_it), pressure_and_jacobi,
                iteration)
        if c.grad:
            return v_star + dt * state["a_p"], None
        v_star.add_(t["a_p"], alpha=dt)  # (a replayed graph runs no closure: the buffer)
        return v_star, None
