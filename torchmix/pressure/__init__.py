"""Pressure solvers, one module each, registered by name (``Scene(solver=...)``).

A solver is a class taking the :class:`torchmix.engine.Engine` it serves (it keeps its
own tables and scratch buffers there) with:

* ``needs_factor``: whether the engine computes the DFSPH factor 1 / D_i for it;
* ``divergence(c, g, v) -> v``: the solve at the start of the step (identity if none);
* ``density(c, g, v_star) -> (v, kappa)``: the pressure step on the predicted
  velocity; ``kappa`` [N] is the warm-start stiffness the state carries (or None);
* ``converged(scene, it_div, err_div, it_den, err_den) -> bool`` for ``State.info``.

``c`` is the step's launch context and ``g`` its geometry and fields (see the engine).
A new solver is one new module with ``@register("name")`` imported below.
"""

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


from . import dfsph, iisph, wcsph  # noqa: E402,F401  (registration)
