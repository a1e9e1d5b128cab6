"""Emitters: inflow of a phase (or a mixture) through a rectangle or a disc.

An emitter adds a layer of particles on a lattice of the scene's spacing in its plane
every ``spacing / speed`` seconds, moving at ``speed`` along its ``normal``, into the
preallocated capacity of the state (``Scene.capacity``). The state's tensors keep that
capacity; the first ``state.active_count`` rows are the active particles:

    n = state.active_count
    x_active = state.x[:n]          # the others are unused rows

Running out of capacity raises :class:`torchmix.SimulationError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene import SceneError

__all__ = ["Emitter"]


def _tangents(n: np.ndarray) -> list[np.ndarray]:
    if len(n) == 2:
        return [np.array([-n[1], n[0]])]
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return [t1, np.cross(n, t1)]


@dataclass(frozen=True)
class Emitter:
    """Inflow through a disc (radius ``size``) or a rectangle (half-widths ``size``).

    Args:
        center: centre of the emitting face [m], D components.
        normal: direction of the inflow (normalised here), D components.
        size: disc radius [m] (``shape="disc"``), or rectangle half-width(s) [m]
            (``shape="rect"``: one number in 2D, two in 3D).
        speed: inflow speed [m/s].
        alpha: volume fractions of the emitted fluid [K] (rows sum to one).
        start, stop: emission window [s].
        shape: ``"disc"`` or ``"rect"``.
    """

    center: tuple[float, ...]
    normal: tuple[float, ...]
    size: float | tuple[float, ...]
    speed: float
    alpha: tuple[float, ...]
    start: float = 0.0
    stop: float = math.inf
    shape: str = "disc"

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, np.float64)
        if len(self.center) != len(n) or len(n) not in (2, 3) or np.linalg.norm(n) == 0:
            raise SceneError("Emitter: center and normal need the same 2 or 3 components, "
                             "normal non-zero")
        object.__setattr__(self, "normal", tuple(n / np.linalg.norm(n)))
        if not self.speed > 0:
            raise SceneError(f"Emitter.speed must be positive m/s, got {self.speed}")
        if self.shape not in ("disc", "rect"):
            raise SceneError(f"Emitter.shape={self.shape!r}; choose 'disc' or 'rect'")
        a = np.asarray(self.alpha, np.float64)
        if a.ndim != 1 or np.any(a < 0) or abs(a.sum() - 1) > 1e-9:
            raise SceneError(f"Emitter.alpha must be fractions summing to 1, got {self.alpha}")
        if not self.stop > self.start:
            raise SceneError("Emitter: need stop > start")

    @property
    def dim(self) -> int:
        return len(self.center)

    def layer(self, spacing: float) -> np.ndarray:
        """Offsets [m, D] of one layer's particles from ``center`` (in the emitting face)."""
        tang = _tangents(np.asarray(self.normal))
        sizes = np.atleast_1d(np.asarray(self.size, np.float64))
        if self.shape == "rect" and len(sizes) == 1:
            sizes = np.repeat(sizes, len(tang))
        extent = sizes.max()
        m = int(np.floor(extent / spacing))
        ax = (np.arange(-m, m + 1)) * spacing
        if len(tang) == 1:
            coords = ax[:, None]
        else:
            g = np.meshgrid(ax, ax, indexing="ij")
            coords = np.stack([c.reshape(-1) for c in g], 1)
        if self.shape == "disc":
            keep = np.linalg.norm(coords, axis=1) <= sizes[0] + 1e-9
        else:
            keep = np.all(np.abs(coords) <= sizes[: coords.shape[1]] + 1e-9, axis=1)
        coords = coords[keep]
        return coords @ np.stack(tang)

    def interval(self, spacing: float) -> float:
        """Time between two layers [s]."""
        return spacing / self.speed

    def layers_by(self, t: float, spacing: float) -> int:
        """Number of layers emitted before time ``t`` [s] (layer j leaves at
        ``start + j * interval``, for those times in [start, stop))."""
        if t <= self.start:
            return 0
        end = min(t, self.stop)
        return int(math.ceil((end - self.start) / self.interval(spacing) - 1e-9))

    def total(self, spacing: float) -> int:
        """Particles emitted over the whole window (needs a finite ``stop``)."""
        if not math.isfinite(self.stop):
            raise SceneError("Emitter with stop=inf: give Scene(capacity=...) explicitly")
        return self.layers_by(self.stop, spacing) * len(self.layer(spacing))

    def emit(self, t0: float, t1: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Particles leaving in [t0, t1): positions [m, D] advected to t1, velocities."""
        first, last = self.layers_by(t0, spacing), self.layers_by(t1, spacing)
        if last <= first:
            d = self.dim
            return np.zeros((0, d)), np.zeros((0, d))
        base = self.layer(spacing)
        n = np.asarray(self.normal)
        c = np.asarray(self.center, np.float64)
        xs = []
        for j in range(first, last):
            tj = self.start + j * self.interval(spacing)
            xs.append(c + base + n * (self.speed * (t1 - tj)))
        x = np.concatenate(xs)
        return x, np.broadcast_to(n * self.speed, x.shape).copy()
