"""The mixture registry and the base class every mixture module builds on (apart from
the package, so that the modules import it without importing the package)."""


from __future__ import annotations

from ..registry import Registry

_REGISTRY = Registry("mixture")
register, get, names = _REGISTRY.register, _REGISTRY.get, _REGISTRY.names


class MixtureModel:
    name = ""

    def __init__(self, engine) -> None:
        self.e = engine

    def flags(self, scene) -> tuple[int, int]:
        on = int(scene.phase_count > 1 and scene.mixture == self.name)
        return on, on
