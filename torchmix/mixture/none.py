"""No mixture model: fractions are carried along unchanged, no stress, gamma = 1
(plain single-phase SPH for K = 1)."""

from __future__ import annotations

from .base import MixtureModel, register


@register("none")
class NoMixture(MixtureModel):
    def flags(self, scene) -> tuple[int, int]:
        return 0, 0

    def stress(self, c, g):
        return self.e._t["tau"]  # never read (use_mixture is 0)

    def exchange(self, c, g, accel_new):
        return g["alpha"].clone() if c.grad else g["alpha"]
