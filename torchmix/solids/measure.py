"""Measures of a coupled scene's solids (torchmix.scene.ElasticBody rows of a State):
shape error against the rest shape, submerged fraction of a floating box, liquid
particles inside a body. All numpy float64 on the host; lengths in m."""

from __future__ import annotations

import numpy as np

__all__ = ["kabsch", "shape_error", "free_surface", "submerged_fraction", "inside_count",
           "level_submerged_fraction"]


def kabsch(X: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rigid motion (R [D, D], c_X [D], c_x [D]) that best maps the rest shape X [n, D]
    onto x [n, D] in least squares: x ~ R (X - c_X) + c_x."""
    cX, cx = X.mean(0), x.mean(0)
    H = (X - cX).T @ (x - cx)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    S = np.eye(X.shape[1])
    S[-1, -1] = d
    return Vt.T @ S @ U.T, cX, cx


def shape_error(X: np.ndarray, x: np.ndarray) -> float:
    """RMS distance of x [n, D] to the best rigid placement of X [n, D], divided by the
    rest shape's size (the largest extent of X) [1]."""
    R, cX, cx = kabsch(X, x)
    res = x - ((X - cX) @ R.T + cx)
    return float(np.sqrt((res ** 2).sum(1).mean()) / (X.max(0) - X.min(0)).max())


def inside_count(X: np.ndarray, x: np.ndarray, y: np.ndarray, margin: float) -> int:
    """Points y [m, D] inside the body: mapped into the rest frame by the body's best
    rigid motion (X [n, D] rest, x [n, D] now), inside the box of the rest particle
    centres shrunk by ``margin`` [m] (the body must be a box at rest)."""
    R, cX, cx = kabsch(X, x)
    yr = (y - cx) @ R + cX
    lo, hi = X.min(0) + margin, X.max(0) - margin
    return int(((yr > lo) & (yr < hi)).all(1).sum())


def free_surface(x_liquid: np.ndarray, x_body: np.ndarray, spacing: float,
                 clear: float) -> float:
    """The liquid's free-surface height [m]: the mean over the lattice columns farther
    than ``clear`` [m] from the body (x_body [n, D]) of each column's highest liquid
    particle (x_liquid [m, D]), plus spacing / 2 (the last axis is up)."""
    up = x_liquid.shape[1] - 1
    side = x_liquid[:, :up]
    lo, hi = x_body[:, :up].min(0) - clear, x_body[:, :up].max(0) + clear
    far = ~((side > lo) & (side < hi)).all(1)
    cols = np.round(side[far] / spacing).astype(np.int64)
    keys = np.unique(cols, axis=0, return_inverse=True)[1].reshape(-1)
    top = np.full(keys.max() + 1, -np.inf)
    np.maximum.at(top, keys, x_liquid[far, up])
    return float(top.mean()) + spacing / 2


def submerged_fraction(x_liquid: np.ndarray, X: np.ndarray, x_body: np.ndarray,
                       spacing: float, clear: float, samples: int = 200) -> float:
    """The fraction of a box-shaped body's volume below the liquid's free surface [1]
    (Archimedes: rho_body / rho_liquid at equilibrium). The body is its rest box (the
    rest particles X [n, D] plus spacing / 2 on every side) placed by the best rigid
    motion onto x_body [n, D] (so a tilt counts right), sampled on ``samples`` points
    per axis; the surface is :func:`free_surface`."""
    surface = free_surface(x_liquid, x_body, spacing, clear)
    R, cX, cx = kabsch(X, x_body)
    lo, hi = X.min(0) - spacing / 2, X.max(0) + spacing / 2
    D = X.shape[1]
    axes = [lo[d] + (np.arange(samples) + 0.5) * (hi[d] - lo[d]) / samples for d in range(D)]
    pts = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], 1)
    up = (pts - cX) @ R.T + cx
    return float((up[:, -1] < surface).mean())


def _placed_box(X: np.ndarray, x_body: np.ndarray, spacing: float, samples: int):
    """Sample points [samples^D, D] of the body's rest box (rest particles X plus
    spacing / 2 on every side) placed by the best rigid motion onto x_body."""
    R, cX, cx = kabsch(X, x_body)
    lo, hi = X.min(0) - spacing / 2, X.max(0) + spacing / 2
    D = X.shape[1]
    axes = [lo[d] + (np.arange(samples) + 0.5) * (hi[d] - lo[d]) / samples for d in range(D)]
    pts = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], 1)
    return (pts - cX) @ R.T + cx, float(np.prod(hi - lo))


def level_submerged_fraction(X: np.ndarray, x_body: np.ndarray, spacing: float,
                             liquid_volume: float, footprint: float, floor: float = 0.0,
                             samples: int = 200) -> tuple[float, float]:
    """(submerged fraction [1], level [m]) of a box-shaped body from the liquid's volume:
    the level L at which the tank's ``footprint`` [m^(D-1)] (its inner width in 2D)
    above ``floor`` [m] holds ``liquid_volume`` [m^D] (the liquid particles' rest
    volumes: N V0) plus the body's volume below L, ``footprint (L - floor) =
    liquid_volume + V_sub(L)``, solved by bisection. Unlike :func:`free_surface` it
    does not read the free-surface particles, whose layer SPH packs closer than the
    spacing (density deficiency), so it is the liquid's level at rest density
    (the solve keeps the density within its tolerance, 0.1 %)."""
    pts, vol = _placed_box(X, x_body, spacing, samples)
    ys = np.sort(pts[:, -1])

    def excess(L):
        return footprint * (L - floor) - liquid_volume - vol * np.searchsorted(ys, L) / ys.size

    a, b = floor, floor + (liquid_volume + vol) / footprint + 1.0
    for _ in range(80):
        c = 0.5 * (a + b)
        if excess(c) > 0:
            b = c
        else:
            a = c
    L = 0.5 * (a + b)
    return float(np.searchsorted(ys, L) / ys.size), L
