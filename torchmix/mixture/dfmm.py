"""The divergence-free mixture model (the paper: 4.3, 5.2, 5.4, Algorithm 2): drift
stress tau_Dm and M_m in the forces, the conservative pairwise phase exchange with the
negative-fraction guard (kernels in :mod:`torchmix.kernels.mixture`)."""

from __future__ import annotations

from .base import MixtureModel, register


@register("dfmm")
class DFMM(MixtureModel):
    def stress(self, c, g):
        e, t, tabs = self.e, self.e._t, g["tabs"]
        (tau,) = c.op(e.km.drift_stress, [
            g["alpha"], g["accel"], g["rho0"], tabs["rho_k"], t["sid"], tabs["gravity"],
            tabs["Cm"], t["mix"],
        ], [c.new("tau")])
        return tau

    def exchange(self, c, g, accel_new):
        e, t, tabs = self.e, self.e._t, g["tabs"]
        common = [g["x"], g["alpha"], accel_new, g["nbr"], g["count"], g["rho_hat"],
                  g["rho0"], tabs["rho_k"], t["sid"], t["period"], tabs["gravity"],
                  tabs["Cm"], tabs["Dm"], t["mix"]]
        if e.solid_bodies:  # solid rows keep their phase, pairs with them carry no flux
            kernel, inputs = e.km.phase_exchange_solids, common + [t["solid"]]
        else:
            kernel, inputs = e.km.phase_exchange, common
        (alpha_new, _) = c.op(kernel, inputs + [e.V0, e.h, e.sigma, e.dt],
                              [c.new("alpha_new"), t["guard"]])
        return alpha_new
