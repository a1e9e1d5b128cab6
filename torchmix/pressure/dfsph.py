"""DFSPH (Bender & Koschier 2015) with the multiphase factor gamma (paper 4.2): a
divergence solve on v(t) and a density solve on the predicted velocity, Jacobi
iterations on the stiffness kappa = p / rho^2 (kernels in :mod:`torchmix.kernels.dfsph`).
"""

from __future__ import annotations

import torch

from .base import PressureSolver, register

WARM_START_SCALE = 0.5
"""Fraction of the previous step's stiffness a warm-started density solve starts from,
where the fluid is compressed (as in SPlisHSPlasH's DFSPH). The Jacobi iterations only
add pressure, so an overshoot is never taken back: the full value (1.0) left the fluid
expanded and needed more divergence iterations in a 2D dam break, 0.5 halved the
density iterations at the accuracy of the cold solve."""


@register("dfsph")
class DFSPH(PressureSolver):
    def __init__(self, engine) -> None:
        super().__init__(engine)
        engine.buffer("kappa_div", engine.N)

    def divergence(self, c, g, v):
        e = self.e
        if c.grad:
            v_div = v
        else:
            v_div = e._t["v_div"]
            v_div.copy_(v)
        return self._solve(c, g, v_div, "v_div", True, None)[0]

    def density(self, c, g, v_star, warm):
        # Only the density solve is warm-started: the divergence solve stops after its
        # one required iteration almost always, and a warm start of it (tried) left
        # stale pressure on splashing particles that blew up a 2D dam break.
        return self._solve(c, g, v_star, "v_star", False, warm)

    def _solve(self, c, g, v, out_name: str, divergence: bool, warm):
        """The Jacobi solve from ``v``; returns (v, accumulated stiffness or None).
        ``pressure_gradient="recompute"`` runs it under a checkpoint."""
        if not (c.grad and c.pressure_gradient == "recompute"):
            return self._jacobi(c, g, v, out_name, divergence, warm)
        names = ("x", "rho_hat", "factor", "rho0", "gamma", "xb", "vb", "wall")

        def solve(v_in, warm_in, *tensors):
            inner = c.recompute()
            g2 = {**g, **dict(zip(names, tensors, strict=True))}
            return self._jacobi(inner, g2, v_in, out_name, divergence, warm_in)

        return torch.utils.checkpoint.checkpoint(solve, v, warm, *[g[k] for k in names],
                                                 use_reentrant=False)

    def _jacobi(self, c, g, v, out_name: str, divergence: bool, warm):
        e = self.e
        t, kp = e._t, e.kp
        key = "divergence" if divergence else "density"
        kap_in = [g["x"], None, g["nbr"], g["count"], g["xb"], g["vb"], g["bnbr"],
                  g["bcount"], g["vol_b"], g["rho_hat"], g["factor"], e.V0, e.h, e.sigma,
                  e.dt]
        press = [g["x"], g["nbr"], g["count"], g["wall"], g["rho0"], g["gamma"]]
        sid, period = t["sid"], t["period"]
        ksum = None
        accumulate = 0
        scratch_name = "kappa_sum"
        if divergence and not c.grad:
            # the divergence solve's stiffness of the step, kept for reading (part of
            # the step's pressure: torchmix.validate.pressure); it only adds a sum
            t["kappa_div"].zero_()
            accumulate, scratch_name = 1, "kappa_div"
        if e.warm and not divergence:
            ksum = c.new("kappa_sum")
            if not c.grad:
                ksum.zero_()
                accumulate = 1
            if warm is not None:
                # where the fluid is compressed now (a mask: no gradient), the previous
                # stiffness, scaled; then one pressure update with it
                kap_in[1] = v
                (ksum,) = c.op(kp.warm_kappa, kap_in + [warm, WARM_START_SCALE, sid, period],
                               [ksum])
                (v,) = c.op(kp.apply_pressure, press + [
                    ksum, e.V0, e.h, e.sigma, e.dt, sid, period, t["all_active"], 0, v,
                ], [c.new(out_name), c.new("kappa_sum") if c.grad else t["kappa"]])[:1]
        state = {"v": v, "kappa": None, "ksum": ksum}

        def kappa_test() -> None:
            kap_in[1] = state["v"]
            (state["kappa"], _) = c.op(kp.kappa, kap_in + [
                int(divergence), sid, period, c.live, c.active(), *c.err_sum()[:2],
            ], [c.new("kappa"), c.err])

        def iteration() -> None:
            scratch = c.new("kappa_sum") if c.grad else t[scratch_name]
            (state["v"],) = c.op(kp.apply_pressure, press + [
                state["kappa"], e.V0, e.h, e.sigma, e.dt, sid, period, c.active(), accumulate,
                state["v"],
            ], [c.new(out_name), scratch])[:1]
            if c.grad and state["ksum"] is not None:  # out of place: the ops saved ksum
                state["ksum"] = state["ksum"] + state["kappa"]
            kappa_test()

        rule = ((self.tol_div, self.min_div, self.max_it) if divergence
                else (self.tol_den, self.min_den, self.max_it))
        # (the divergence solve always accumulates on the fast path: one graph, key 0)
        e.solve(c, key, rule, kappa_test, iteration,
                graph_key=(0 if divergence else accumulate,))
        return state["v"], state["ksum"]
