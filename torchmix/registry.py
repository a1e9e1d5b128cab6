"""A name -> class registry for the engine's strategies (pressure solvers, mixture
models): ``Scene(solver=...)`` and ``Scene(mixture=...)`` choose by name."""

from __future__ import annotations


class Registry:
    """Classes registered by name; ``field`` is the Scene field that selects them (for
    the error message)."""

    def __init__(self, field: str) -> None:
        self.field = field
        self._classes: dict[str, type] = {}

    def register(self, name: str):
        """Class decorator: make the class selectable as ``Scene(<field>=name)``."""
        def deco(cls):
            cls.name = name
            self._classes[name] = cls
            return cls
        return deco

    def get(self, name: str) -> type:
        try:
            return self._classes[name]
        except KeyError:
            raise ValueError(f"{self.field}={name!r} is not known; choose one of "
                             f"{', '.join(sorted(self._classes))}") from None

    def names(self) -> tuple[str, ...]:
        return tuple(self._classes)
