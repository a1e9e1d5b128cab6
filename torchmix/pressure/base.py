"""The solver registry and the base class every pressure module builds on (apart from
the package, so that the modules import it without importing the package)."""


from __future__ import annotations

from ..registry import Registry

_REGISTRY = Registry("solver")
register, get, names = _REGISTRY.register, _REGISTRY.get, _REGISTRY.names


class PressureSolver:
    """The shared parts: the stopping rule's tables and the default hooks."""

    name = ""
    needs_factor = True

    def __init__(self, engine) -> None:
        import torch

        self.e = engine
        scenes = engine.scenes
        self.tol_div = engine.table("tol_div", [sc.tol_divergence for sc in scenes],
                                    torch.float64)
        self.tol_den = engine.table("tol_den", [sc.tol_density for sc in scenes],
                                    torch.float64)
        self.min_div = engine.table("min_div", [1] * len(scenes), torch.int32)
        self.min_den = engine.table("min_den", [sc.min_iterations for sc in scenes],
                                    torch.int32)
        self.max_it = engine.table("max_it", [sc.max_iterations for sc in scenes],
                                   torch.int32)

    def divergence(self, c, g, v):
        return v

    def converged(self, scene, it_div, err_div, it_den, err_den) -> bool:
        """A solve that stopped at its iteration limit above its tolerance did not."""
        ok_den = it_den < scene.max_iterations or err_den <= scene.tol_density
        ok_div = it_div < scene.max_iterations or err_div <= scene.tol_divergence
        return bool(ok_den and ok_div)
