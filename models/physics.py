"""Physical measures of (learned or simulated) states, and rebuilding a test scene.

* :func:`density_ratio` - torchmix's SPH density ``rho_i / rho0_i = V0 sum_j W_ij +
  sum_b V_b W_ib`` (paper Eq. 11 with Akinci boundary volumes), a small torch
  re-implementation of ``torchmix.kernels.density`` on top of
  :func:`torchmix.neighbors.radius_graph` (same cubic spline, same support radius h,
  same boundary particles when the scene can be rebuilt). It is checked against the
  solver's own density on a rebuilt scene in the tests.
* :func:`compression_error` - DFSPH's density error measure: mean over fluid of
  ``max(rho_i / rho0_i - 1, 0)`` (free-surface particles have a density deficit,
  which is not an error of an incompressible solver).
* :func:`kinetic_energy` - ``0.5 sum_i m_i |v_i|^2`` [J per m^(3-D)] with
  ``m_i = V0 sum_k alpha_ik rho_k`` and finite-difference velocities.
* :func:`scene_from_trajectory` - the :class:`torchmix.Scene` of a stored trajectory,
  rebuilt from its attributes and its first frame (closed-box families only).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

import torchmix as tm
from torchmix.neighbors import radius_graph
from torchmix.scene import cubic_spline_sigma

__all__ = ["cubic_spline", "density_ratio", "compression_error", "kinetic_energy",
           "scene_from_trajectory", "scene_from_recipe", "initial_state", "BOX_FAMILIES"]

BOX_FAMILIES = ("dam_break", "drop_pool", "rayleigh_taylor", "unmixing")
"""Families whose scene is a closed box ``[0, container]`` with 2 wall layers."""
GRAVITY = 9.81


def cubic_spline(r: torch.Tensor, h: float, dim: int) -> torch.Tensor:
    """Cubic spline W(r) [1/m^D] with support radius h (torchmix.scene.cubic_spline_np)."""
    q = r / h
    s = cubic_spline_sigma(dim, h)
    inner = 6.0 * (q**3 - q**2) + 1.0
    outer = 2.0 * (1.0 - q).clamp(min=0.0) ** 3
    return s * torch.where(q <= 0.5, inner, torch.where(q < 1.0, outer, torch.zeros_like(q)))


def density_ratio(x: torch.Tensor, h: float, V0: float, boundary_x: torch.Tensor | None = None,
                  boundary_volume: torch.Tensor | None = None) -> torch.Tensor:
    """SPH density ratio ``rho_i / rho0_i`` [N] of fluid positions ``x`` [N, D] [m].

    Args:
        x: fluid positions [N, D].
        h: kernel support radius [m].
        V0: fluid rest volume [m^D].
        boundary_x: boundary particle positions [Nb, D] or None.
        boundary_volume: their volumes [Nb] [m^D] (Akinci) or None.
    """
    n, dim = x.shape
    xb = x.new_zeros(0, dim) if boundary_x is None else boundary_x.to(x)
    vb = x.new_zeros(0) if boundary_volume is None else boundary_volume.to(x)
    pts = torch.cat([x, xb], 0)
    vol = torch.cat([x.new_full((n,), V0), vb])
    cap = 256 if dim == 3 else 96
    ei = radius_graph(pts, h, loop=True, max_num_neighbors=cap)
    keep = ei[1] < n
    src, dst = ei[0][keep], ei[1][keep]
    r = (pts[dst] - pts[src]).norm(dim=-1)
    w = cubic_spline(r, h, dim) * vol[src]
    return torch.zeros(n, dtype=x.dtype, device=x.device).index_add_(0, dst, w)


def compression_error(rho_ratio: torch.Tensor) -> float:
    """Mean ``max(rho/rho0 - 1, 0)`` (the DFSPH tolerance measure, 1e-3 = 0.1 %)."""
    return float((rho_ratio - 1.0).clamp(min=0.0).mean()) if rho_ratio.numel() else 0.0


def kinetic_energy(pos: torch.Tensor, alpha: torch.Tensor, densities: torch.Tensor, V0: float,
                   frame_dt: float) -> torch.Tensor:
    """Kinetic energy per frame [S - 1] of fluid positions ``pos`` [N, S, D] [m].

    Velocities are finite differences ``(x_{t} - x_{t-1}) / frame_dt`` [m/s]; masses use
    the fractions ``alpha`` [N, S, K] of frame t and phase densities [K] kg/m^3.
    """
    v = (pos[:, 1:] - pos[:, :-1]) / frame_dt
    m = V0 * (alpha[:, 1:] * densities.to(alpha)).sum(-1)  # [N, S-1]
    return 0.5 * (m * (v**2).sum(-1)).sum(0)


def _attr_json(attrs: dict, key: str) -> Any:
    v = attrs.get(key)
    return json.loads(v) if isinstance(v, str) else v


def scene_from_trajectory(attrs: dict, x0: np.ndarray, alpha0: np.ndarray) -> tm.Scene:
    """Rebuild the :class:`torchmix.Scene` of a stored trajectory.

    Uses the trajectory attributes (densities, Cm, Dm, viscosity, spacing, dt, gravity,
    support radius, domain, solver, mixture, family parameters ``container``) and its
    first frame: fluid positions ``x0`` [N, D] and fractions ``alpha0`` [N, K] (only
    the scene's K phases); start it with :func:`initial_state` and the frame-0 velocity.
    The walls are the full solver
    boundary of the box family (2 layers of ``torchmix.scenes.box_boundary``), not the
    single stored layer. ``speed_scale`` (which sets the viscosity's sound speed) is
    ``sqrt(v_drop^2 + 2 g H)`` with H the family's fill height, as the generator sets
    it; for unknown parameters it falls back to the top of the fluid in frame 0.

    Raises ``ValueError`` when the trajectory's family is not a closed-box family.
    """
    family = attrs.get("family")
    params = _attr_json(attrs, "params") or {}
    if family not in BOX_FAMILIES or "container" not in params:
        raise ValueError(f"cannot rebuild family {family!r}: only closed-box families "
                         f"{BOX_FAMILIES} with a 'container' parameter")
    s = float(attrs["spacing"])
    h = float(attrs.get("support_radius", 2.0 * s))
    sf = h / s
    size = np.asarray(params["container"], np.float64)
    D = len(size)
    dom = _attr_json(attrs, "domain")
    boundary = tm.scenes.box_boundary(np.zeros(D), size, s, sf)
    extra = 0.0
    if family == "dam_break" and "pillar_heights" in params:
        height = max(params["pillar_heights"])
    elif family == "drop_pool" and "drop_centre" in params:
        height = float(params["drop_centre"][-1]) + float(params["drop_radius"])
        extra = float(params.get("drop_speed", 0.0))
    elif family == "rayleigh_taylor" and "fill_height" in params:
        height = float(params["fill_height"])
    elif family == "unmixing" and "column_height" in params:
        height = float(params["column_height"])
    else:
        height = float(np.max(x0[:, -1])) + 0.5 * s
    speed = math.sqrt(extra**2 + 2.0 * GRAVITY * max(height, s))
    scene = tm.Scene(
        dim=D, densities=tuple(float(r) for r in attrs["densities"]), spacing=s,
        dt=float(attrs["dt"]), domain=(tuple(dom[0]), tuple(dom[1])),
        initial_x=np.asarray(x0, np.float64), initial_alpha=np.asarray(alpha0, np.float64),
        boundary=boundary, solver=str(attrs["solver"]), mixture=str(attrs["mixture"]),
        Cm=float(attrs["Cm"]), Dm=float(attrs["Dm"]), viscosity=float(attrs["viscosity"]),
        gravity=tuple(float(g) for g in attrs["gravity"]), speed_scale=speed,
        support_factor=sf, name=str(family),
    )
    return scene


def scene_from_recipe(data_dir: str | Path, attrs: dict) -> tm.Scene | None:
    """The exact :class:`torchmix.Scene` of a stored trajectory, drawn again by the
    generator from the dataset's ``recipe.json`` and the trajectory's ``seed`` attribute
    (moving bodies, schedules and emitters included). None when the dataset has no
    recipe (not made by ``datagen``), predates the stored family order, or ``datagen``
    is not importable. ``datagen`` is imported here only, lazily."""
    rp = Path(data_dir) / "recipe.json"
    if "seed" not in attrs or not rp.is_file():
        return None
    doc = json.loads(rp.read_text())
    order = doc.get("family_order")
    if not order:
        return None
    try:
        from datagen.families import draw
        from datagen.recipe import check_recipe
    except ImportError:
        return None
    raw = dict(doc["recipe"])
    raw["families"] = {name: raw["families"][name] for name in order}
    recipe = check_recipe(raw)
    if recipe.fingerprint != doc.get("fingerprint"):
        return None  # another torchmix/datagen version: the draw may differ
    sample = draw(int(attrs["seed"]), recipe.simulation, recipe.families,
                  recipe.output["wall_layers"])
    return sample.scene


def initial_state(scene: tm.Scene, v0: np.ndarray | None, device: Any = "cpu") -> tm.State:
    """The rebuilt scene's initial state with the stored frame-0 velocity ``v0`` [N, D]."""
    st = scene.initial_state(device=device)
    if v0 is not None and np.any(v0):
        st = st.replace(v=torch.as_tensor(np.asarray(v0), dtype=st.dtype, device=st.device))
    return st
