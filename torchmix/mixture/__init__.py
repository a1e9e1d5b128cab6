"""Mixture models, one module each, registered by name (``Scene(mixture=...)``).

A model is a class taking the :class:`torchmix.engine.Engine` it serves, with:

* ``flags(scene) -> (use_gamma, use_mixture)``: whether the scene's rows use the
  multiphase pressure factor gamma (else 1) and the model's stress / phase step (else
  none: one phase, or a scene without a mixture model in the batch);
* ``stress(c, g) -> tau`` [N, 3, 3]: the stress the non-pressure forces take the
  divergence of (read only where ``use_mixture``);
* ``exchange(c, g, accel_new) -> alpha_new`` [N, K]: the phase step.

One engine runs one model for all its scenes (scenes with one phase, or with
``mixture="none"``, have their flags 0). A new model is one module with
``@register("name")`` imported below
(the base class and the registry: :mod:`.base`).
"""

from . import dfmm, none, ren2014  # noqa: F401  (registration)
from .base import MixtureModel, get, names, register  # noqa: F401
