"""Scenes with elastic solids coupled to the liquids (issue #17; docs/solids.md).

All lengths in m, densities in kg/m^3, E in Pa. The solids are rows of the state with
their own phase (:class:`torchmix.scene.ElasticBody`); their rest shape is their initial
lattice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..scene import ElasticBody, Scene, SceneError
from . import _check_dim, _check_fits, _check_spacing, _dt, box_boundary, lattice_block

__all__ = ["floating_body", "solid_tank", "solid_block"]


def solid_block(dim: int, center: Sequence[float], size: Sequence[float], bottom: float,
                spacing: float) -> np.ndarray:
    """Lattice points [n, D] of a box of ``size`` [m] centred at ``center`` along the
    first D - 1 axes, its lower face at height ``bottom`` [m] (on the fluid lattice of
    ``spacing`` where the coordinates are multiples of it)."""
    size = np.asarray(size, np.float64)
    c = np.asarray(center, np.float64)
    lo = np.concatenate([c - size[:-1] / 2, [bottom]])
    return lattice_block(lo, lo + size, spacing)


def _scene(dim, spacing, container, layers, body_x, densities, body_phase, E, nu, dt,
           speed, name, scene_kw) -> Scene:
    """The tank [0, container] with liquid ``layers`` [(x, phase)] and one elastic body
    ``body_x`` of phase ``body_phase`` on top of the rows."""
    K = len(densities)
    xs = [lx for lx, _ in layers] + [body_x]
    ks = [np.full(len(lx), k) for lx, k in layers] + [np.full(len(body_x), body_phase)]
    x = np.concatenate(xs)
    alpha = np.eye(K)[np.concatenate(ks)]
    n_fluid = len(x) - len(body_x)
    body = ElasticBody(rows=np.arange(n_fluid, len(x)), phase=body_phase,
                       youngs_modulus=E, poisson_ratio=nu,
                       hourglass=scene_kw.pop("hourglass", 0.1),
                       damping=scene_kw.pop("damping", 0.0),
                       tol=scene_kw.pop("solid_tol", None))
    container = np.asarray(container, np.float64)
    pad = 2.5 * spacing
    lo = np.zeros(dim)
    dt = _dt(dt, spacing, speed, scene_kw)
    scene_kw.setdefault("name", name)
    return Scene(dim=dim, densities=tuple(densities), spacing=spacing, dt=dt,
                 domain=(tuple(lo - pad), tuple(container + pad)), initial_x=x,
                 initial_alpha=alpha,
                 boundary=box_boundary(lo, container, spacing,
                                       scene_kw.get("support_factor", 2.0)),
                 speed_scale=speed, solids=(body,), **scene_kw)


def floating_body(
    dim: int = 2,
    spacing: float = 0.01,
    container: Sequence[float] | None = None,
    depth: float = 0.2,
    body: Sequence[float] | None = None,
    body_density: float = 500.0,
    water_density: float = 1000.0,
    drop: float = 0.02,
    youngs_modulus: float = 2e5,
    poisson_ratio: float = 0.3,
    dt: float | None = None,
    **scene_kw,
) -> Scene:
    """An elastic block of ``body_density`` (half the water's by default) dropped onto a
    pool of water: the duck's setting of the paper with a box for the duck.

    ``container``: the closed tank's inner size (default 0.6 x 0.4 m in 2D, 0.4 x 0.4 x
    0.4 m in 3D), ``depth``: the water's depth [m], ``body``: the block's size [m]
    (default 0.12 x 0.08 in 2D, 0.12 x 0.12 x 0.08 in 3D; the last axis is up), centred,
    its lower face ``drop`` [m] above the water's surface. Phases: 0 water, 1 the body
    (``densities`` = (water_density, body_density)). At equilibrium the block floats
    with the fraction ``body_density / water_density`` of its volume submerged
    (Archimedes). Extra
    keyword arguments go to :class:`Scene` (``hourglass``, ``damping`` and ``solid_tol``
    (its ``tol``) to the :class:`ElasticBody`).
    """
    _check_dim(dim)
    spacing = _check_spacing(spacing)
    if container is None:
        container = (0.6, 0.4) if dim == 2 else (0.4, 0.4, 0.4)
    if body is None:
        body = (0.12, 0.08) if dim == 2 else (0.12, 0.12, 0.08)
    container, body = np.asarray(container, np.float64), np.asarray(body, np.float64)
    if container.shape != (dim,) or body.shape != (dim,):
        raise SceneError(f"container and body need {dim} components for dim={dim}")
    if not 0 < depth < container[-1]:
        raise SceneError(f"depth must lie in (0, {container[-1]:g}) m, got {depth!r}")
    if drop < 0 or depth + drop + body[-1] > container[-1] - spacing:
        raise SceneError(f"the body ({body[-1]:g} m tall, {drop:g} m above the water) must "
                         f"fit below the lid at {container[-1]:g} m; lower drop or enlarge "
                         "container")
    if np.any(body[:-1] > container[:-1] - 4 * spacing):
        raise SceneError("body must be narrower than the container (by 4 spacings)")
    _check_fits(spacing, body, "body")
    water = lattice_block(np.zeros(dim), np.concatenate([container[:-1], [depth]]), spacing)
    # a level free surface: snap the bottom to the water lattice's layers
    bottom = spacing * round((depth + drop) / spacing)
    bx = solid_block(dim, container[:-1] / 2, body, bottom, spacing)
    speed = math.sqrt(2.0 * 9.81 * (drop + body[-1]))
    return _scene(dim, spacing, container, [(water, 0)], bx,
                  (water_density, body_density), 1, youngs_modulus, poisson_ratio, dt, speed,
                  f"floating_body_{dim}d", scene_kw)


def solid_tank(
    dim: int = 2,
    spacing: float = 0.01,
    container: Sequence[float] | None = None,
    layers: Sequence[float] = (0.1, 0.1),
    densities: Sequence[float] = (1500.0, 1000.0),
    body: Sequence[float] | None = None,
    body_density: float = 1250.0,
    youngs_modulus: float = 2e5,
    poisson_ratio: float = 0.3,
    dt: float | None = None,
    **scene_kw,
) -> Scene:
    """An elastic block in a two-phase tank: liquid layers of ``layers`` [m] thickness
    (bottom first) and ``densities`` (heavy below by default), the block (``body`` [m],
    default 0.1 x 0.06, 3D 0.1 x 0.1 x 0.06, centred) released on the top layer's
    surface. Its density between the two sinks it through the light liquid onto the heavy one, where
    it floats across the interface (with the defaults half in each: 1250 = (1500 +
    1000) / 2). Phases: the liquids 0..K-1 in ``densities`` order, the body K. The
    liquids run the scene's mixture model (``mixture``, default "dfmm": drift and phase
    exchange between them; none into or out of the body)."""
    _check_dim(dim)
    spacing = _check_spacing(spacing)
    if container is None:
        container = (0.5, 0.4) if dim == 2 else (0.4, 0.4, 0.4)
    if body is None:
        body = (0.1, 0.06) if dim == 2 else (0.1, 0.1, 0.06)
    container, body = np.asarray(container, np.float64), np.asarray(body, np.float64)
    if len(layers) != len(densities) or not layers:
        raise SceneError("layers and densities need one entry per liquid")
    if container.shape != (dim,) or body.shape != (dim,):
        raise SceneError(f"container and body need {dim} components for dim={dim}")
    top = float(sum(layers))
    if top + body[-1] > container[-1] - spacing:
        raise SceneError("the liquids and the body must fit below the lid; enlarge container")
    liquids, y0 = [], 0.0
    for k, th in enumerate(layers):
        lo = np.concatenate([np.zeros(dim - 1), [y0]])
        hi = np.concatenate([container[:-1], [y0 + th]])
        liquids.append((lattice_block(lo, hi, spacing), k))
        y0 += th
    bottom = spacing * round(top / spacing)
    bx = solid_block(dim, container[:-1] / 2, body, bottom, spacing)
    speed = math.sqrt(2.0 * 9.81 * (top / 2 + body[-1]))
    return _scene(dim, spacing, container, liquids, bx, (*densities, body_density),
                  len(densities), youngs_modulus, poisson_ratio, dt, speed,
                  f"solid_tank_{dim}d", scene_kw)
