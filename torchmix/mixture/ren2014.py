"""The previous-work baseline (Ren et al. 2014): mass-weighted mixture, the volume
change ignored in the exchange, fractions clamped and rescaled (so phase volume is not
conserved, on purpose: the paper's comparison). Kernels ``ren_*`` and
``alpha_gradient`` of :mod:`torchmix.kernels.mixture`."""

from __future__ import annotations

from .base import MixtureModel, register


@register("ren2014")
class Ren2014(MixtureModel):
    def __init__(self, engine) -> None:
        super().__init__(engine)
        engine.buffer("grad_alpha", engine.N, engine.K, 3)
        engine.buffer("drift", engine.N, engine.K, 3)

    def flags(self, scene) -> tuple[int, int]:
        on = int(scene.phase_count > 1 and scene.mixture == self.name)
        return 0, on  # no gamma: the mass-weighted mixture

    def _drift(self, c, g, accel):
        e, t, tabs = self.e, self.e._t, g["tabs"]
        return c.op(e.km.ren_drift, [
            g["alpha"], g["grad_alpha"], accel, g["rho0"], tabs["rho_k"], t["sid"],
            tabs["gravity"], tabs["Cm"], tabs["Dm"], t["mix"],
        ], [c.new("drift"), c.new("tau")])

    def stress(self, c, g):
        e = self.e
        (g["grad_alpha"],) = c.op(e.km.alpha_gradient, [
            g["x"], g["alpha"], g["nbr"], g["count"], g["rho_hat"], e.V0, e.h, e.sigma,
            e._t["sid"], e._t["period"],
        ], [c.new("grad_alpha")])
        return self._drift(c, g, g["accel"])[1]

    def exchange(self, c, g, accel_new):
        e, t = self.e, self.e._t
        drift = self._drift(c, g, accel_new)[0]
        (alpha_new,) = c.op(e.km.ren_exchange, [
            g["x"], g["alpha"], drift, g["nbr"], g["count"], g["rho_hat"], e.V0, e.h,
            e.sigma, e.dt, t["sid"], t["period"], t["mix"],
        ], [c.new("alpha_new")])
        return alpha_new
