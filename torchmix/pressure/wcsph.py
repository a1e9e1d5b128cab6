"""Weakly compressible SPH: stiffness from the Tait equation of state at x(t), one
pressure update (Becker & Teschner 2007; kernels in :mod:`torchmix.kernels.wcsph`)."""

from __future__ import annotations

import torch

from ..kernels import wcsph as k_wcsph
from ..scene import WCSPH_CFL_MAX
from .base import PressureSolver, register


def stiffest_wcsph(scene):
    """The WCSPH scene with the stiffest equation of state its dt allows (90 % of the
    acoustic CFL limit), so that the baseline runs at the paper's dt with the least
    compression; other solvers' scenes unchanged."""
    if scene.solver != "wcsph":
        return scene
    c = 0.9 * WCSPH_CFL_MAX * scene.h / scene.dt
    return scene.replace(wcsph_compression=min((scene.speed_scale / c) ** 2, 0.1))


@register("wcsph")
class WCSPH(PressureSolver):
    needs_factor = False

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.kw = engine.pick(k_wcsph)
        self.c2 = engine.table("wcsph_c2", [sc.wcsph_sound_speed ** 2 for sc in engine.scenes])
        # the "solve" stops at once: it only records each scene's density error
        self.zero = engine.table("wcsph_zero", [0] * engine.B, torch.int32)

    def density(self, c, g, v_star, warm):
        e, t = self.e, self.e._t
        state = {}

        def equation_of_state() -> None:
            (state["kappa"], _) = c.op(self.kw.tait_kappa, [
                g["rho_hat"], g["rho0"], t["sid"], c.live, self.c2, t["pressure_floor"],
                t["rho_ref"],
                *c.err_sum()[:2],
            ], [c.new("kappa"), c.err])

        e.solve(c, "density", (self.tol_den, self.zero, self.zero), equation_of_state, None)
        (v,) = c.op(e.kp.apply_pressure, [
            g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"], state["kappa"],
            e.V0, e.h, e.sigma, e.dt, t["sid"], t["period"], t["all_active"], 0, v_star,
        ], [c.new("v_star"), c.new("kappa_sum") if c.grad else t["kappa_sum"]])[:1]
        return v, None

    def converged(self, scene, it_div, err_div, it_den, err_den) -> bool:
        return True  # no iterations: nothing to converge
