"""Pressure solvers, one module each, registered by name (``Scene(solver=...)``).

A solver is a class taking the :class:`torchmix.engine.Engine` it serves (it keeps its
own tables and scratch buffers there) with:

* ``needs_factor``: whether the engine computes the DFSPH factor 1 / D_i for it;
* ``divergence(c, g, v) -> v``: the solve at the start of the step (identity if none);
* ``density(c, g, v_star) -> (v, kappa)``: the pressure step on the predicted
  velocity; ``kappa`` [N] is the warm-start stiffness the state carries (or None);
* ``converged(scene, it_div, err_div, it_den, err_den) -> bool`` for ``State.info``.

``c`` is the step's launch context and ``g`` its geometry and fields (see the engine).
A new solver is one new module with ``@register("name")`` imported below
(the base class and the registry: :mod:`.base`).
"""

from . import dfsph, iisph, wcsph  # noqa: F401  (registration)
from .base import PressureSolver, get, names, register  # noqa: F401
