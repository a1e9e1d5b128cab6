"""Scene families: randomised parameter spaces that build :class:`torchmix.Scene` objects.

Each family is a parameter schema (:class:`Param` per key, overridable per recipe in
``[families.<name>]``) and a ``build(rng, sim, params)`` that draws one scene from a
``numpy.random.Generator``. All fluid particles lie on the cell-centred lattice of
the container (cell ``i`` at ``(i + 1/2) * spacing``), so blocks never overlap and
touch the box walls at the rest spacing. Gravity is -9.81 m/s^2 along the last axis.

Ranges are ``[lo, hi]`` (uniform), or a single number (fixed). ``log`` ranges are
sampled log-uniformly (``[0, 0]`` means zero). Vector ranges give one range per axis
(x, y[, z]; the last axis is vertical).

Families with static walls only: ``dam_break``, ``drop_pool``, ``rayleigh_taylor``,
``unmixing``. Families with a moving rigid body (:mod:`torchmix.bodies`), over a
layered multiphase pool (heavier phases at the bottom):

* stirring (open-loop schedule): ``paddle_stir`` (a rotating paddle), ``gear_stir``
  (one or two counter-rotating gears from :func:`torchmix.bodies.gear_points`), each
  with a random speed and a start/stop schedule on frame times;
* actuated (for robot learning, LeRobot export): ``actuated_paddle`` (a dipped paddle
  translated horizontally and turned), ``pressing_plate`` (a horizontal plate moved up
  and down), ``wave_wall`` (a translating container wall, a wave maker). The body
  follows a randomised controller: smooth random velocity commands (an
  Ornstein-Uhlenbeck process per degree of freedom with time constant
  ``command_time``, clipped to ``max_speed`` / ``max_omega``, rate-limited by
  ``max_accel``, stopped at the workspace limits), one command per frame, applied as a
  :class:`torchmix.bodies.Keyframes` motion.

With an emitter (:mod:`datagen.pouring`): ``pouring``, a phase poured from a disc
emitter into a layered pool; the particle set grows during the trajectory (stored
with ``active_count`` per frame, see :mod:`torchmix.io.format`).

Bodied families store, per frame, ``action [T, A]`` (the command applied during frame
t -> t+1) and ``body_state [T, S]`` (the driven body's pose and velocity at frame t),
with A = D + 1 and S = 2 D + 2 in one layout for all of them::

    action     = [v_x, (v_y,) v_z, omega]                      (commanded)
    body_state = [x, (y,) z, angle, v_x, (v_y,) v_z, omega]    (reference point)

(2D names the vertical axis y). Degrees of freedom a family does not drive stay 0.
The state's velocity is the one over the frame just ended (the previous command; 0
at frame 0), so the state never contains the action it is paired with. Angles turn
about the out-of-plane axis in 2D and about the vertical axis in 3D. Fluid particles
closer than one spacing to a body at t = 0 are removed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import torchmix as tm

GRAVITY = 9.81


@dataclass(frozen=True)
class Param:
    """A family parameter: ``kind`` is ``range``, ``logrange``, ``intrange``, ``vector``
    (one range per axis; ``default`` gives 3 entries x, y, z and 2D drops y) or
    ``number``."""

    kind: str
    default: Any
    doc: str
    unit: str = ""
    low: float | None = None  # smallest allowed value
    high: float | None = None  # largest allowed value


@dataclass
class Sample:
    """One drawn scene: the scene, what to store of its walls, and how it was drawn.

    Attributes:
        scene: the :class:`torchmix.Scene` (``name`` = family name).
        wall_x: wall positions [Nw, D] in m stored with the trajectory (inner layers).
        params: the sampled parameters (JSON-able), stored as the ``params`` attribute.
        initial_velocity: fluid velocity at t = 0 [N, D] in m/s, or None (at rest).
        body_store: indices into the scene's moving-body particles (bodies concatenated
            in order) stored every frame at their current positions (type 2), or None.
        actuation: per-frame action / body state of a driven body, or None.
    """

    scene: tm.Scene
    wall_x: np.ndarray
    params: dict
    initial_velocity: np.ndarray | None = None
    body_store: np.ndarray | None = None
    actuation: Actuation | None = None


@dataclass
class Actuation:
    """What drives a body, per stored frame (see the module docstring for the layout).

    Attributes:
        action: [T, A] float, the command applied during frame t -> t+1.
        body_state: [T, S] float, the body's pose and velocity at frame t.
        action_names / state_names: one name per column (with units).
        task: a task description (LeRobot's per-episode text).
    """

    action: np.ndarray
    body_state: np.ndarray
    action_names: list[str]
    state_names: list[str]
    task: str


def _as_range(v: Any) -> list[float] | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)):
        return [float(v), float(v)]
    if isinstance(v, list) and len(v) == 2 and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
    ):
        return [float(v[0]), float(v[1])]
    return None


def _check_range(name: str, p: Param, v: Any, errs: list[str], integer: bool = False) -> Any:
    r = _as_range(v)
    hint = f"{name} = [lo, hi] or a single number ({p.doc}{', ' + p.unit if p.unit else ''})"
    if r is None:
        errs.append(f"{name} must be a range: {hint}; got {v!r}")
        return None
    if integer and any(x != int(x) for x in r):
        errs.append(f"{name} must hold integers: {hint}; got {v!r}")
        return None
    if r[0] > r[1]:
        errs.append(f"{name}: lo > hi in {v!r}; write {name} = [{r[1]:g}, {r[0]:g}]")
        return None
    if p.low is not None and r[0] < p.low:
        errs.append(f"{name} must be >= {p.low:g} ({p.doc}); got {v!r}")
        return None
    if p.high is not None and r[1] > p.high:
        errs.append(f"{name} must be <= {p.high:g} ({p.doc}); got {v!r}")
        return None
    if p.kind == "logrange" and r[0] <= 0 < r[1]:
        errs.append(f"{name} is sampled log-uniformly: use lo > 0 (or [0, 0] for zero); "
                    f"got {v!r}")
        return None
    return [int(x) for x in r] if integer else r


class Family:
    """Base class: a parameter schema plus :meth:`build`. Subclasses set ``name``,
    ``doc`` and ``params`` and implement :meth:`build`."""

    name: str = ""
    doc: str = ""
    params: dict[str, Param] = {}

    def check_params(self, given: Mapping[str, Any], dim: int) -> tuple[dict, list[str]]:
        """Resolve the recipe's ``[families.<name>]`` table: (params, list of problems)."""
        errs: list[str] = []
        out: dict[str, Any] = {}
        w = given.get("weight", 1.0)
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not w > 0:
            errs.append(f"weight must be a positive number (relative frequency), got {w!r}")
        out["weight"] = float(w) if isinstance(w, (int, float)) else 1.0
        for key in given:
            if key != "weight" and key not in self.params:
                errs.append(f"unknown key {key!r}; known keys: weight, {', '.join(self.params)}")
        for key, p in self.params.items():
            v = given.get(key, p.default)
            if p.kind == "vector":
                if key not in given and len(p.default) == 3 and dim == 2:
                    v = [p.default[0], p.default[2]]
                if not isinstance(v, list) or len(v) != dim:
                    errs.append(f"{key} needs {dim} entries (x{', y' if dim == 3 else ''}, "
                                f"{'z' if dim == 3 else 'y'}; each [lo, hi] or a number, "
                                f"{p.doc}, {p.unit}); got {v!r}")
                    continue
                sub = Param("range", None, p.doc, p.unit, p.low, p.high)
                rs = [_check_range(f"{key}[{i}]", sub, x, errs) for i, x in enumerate(v)]
                out[key] = rs
            elif p.kind == "number":
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    errs.append(f"{key} must be a number ({p.doc}), got {v!r}")
                    continue
                out[key] = float(v)
            else:
                out[key] = _check_range(key, p, v, errs, integer=p.kind == "intrange")
        return out, errs

    def build(self, rng: np.random.Generator, sim: Mapping[str, Any],
              params: Mapping[str, Any]) -> Sample:
        raise NotImplementedError


# ---------------------------------------------------------------------------------
# shared pieces
# ---------------------------------------------------------------------------------
COMMON: dict[str, Param] = {
    "container": Param("vector", [[0.8, 1.2], [0.4, 0.6], [0.5, 0.7]],
                       "inner box size per axis", "m", low=0.0),
    "densities": Param("range", [800.0, 1600.0], "rest density of each phase",
                       "kg/m^3", low=1.0),
    "Cm": Param("logrange", [1e-4, 1e-2], "separation coefficient (paper Eq. 7)", "s", low=0.0),
    "Dm": Param("logrange", [1e-5, 1e-3], "diffusion coefficient (paper Eq. 7)",
                "m^2/s", low=0.0),
    "viscosity": Param("range", [0.005, 0.05], "artificial viscosity alpha (Eq. 13)", low=0.0),
}


def _u(rng: np.random.Generator, r: list[float]) -> float:
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


def _logu(rng: np.random.Generator, r: list[float]) -> float:
    if r[0] == r[1]:
        return float(r[0])
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


def _int(rng: np.random.Generator, r: list[int]) -> int:
    return int(rng.integers(r[0], r[1] + 1))


def _cells(rng: np.random.Generator, p: Mapping[str, Any], spacing: float) -> np.ndarray:
    """Container size in lattice cells per axis, at least 4."""
    return np.array([max(4, round(_u(rng, r) / spacing)) for r in p["container"]], int)


def _lattice(n: np.ndarray) -> np.ndarray:
    """All cell indices [prod(n), D] of a box of n cells."""
    g = np.meshgrid(*[np.arange(k) for k in n], indexing="ij")
    return np.stack([a.reshape(-1) for a in g], 1)


def _phys(rng: np.random.Generator, p: Mapping[str, Any]) -> dict[str, float]:
    return {"Cm": _logu(rng, p["Cm"]), "Dm": _logu(rng, p["Dm"]),
            "viscosity": _u(rng, p["viscosity"])}


def _make(
    family: str, sim: Mapping[str, Any], n: np.ndarray, cells: np.ndarray, alpha: np.ndarray,
    densities: list[float], phys: dict[str, float], params: dict, height: float,
    extra_speed: float = 0.0, velocity: np.ndarray | None = None,
) -> Sample:
    """Scene in the closed box of ``n`` cells with fluid at lattice ``cells`` [M, D]."""
    s = float(sim["spacing"])
    D = len(n)
    sf = float(sim["support_factor"])
    size = n * s
    lo = np.zeros(D)
    x = (cells + 0.5) * s
    boundary = tm.scenes.box_boundary(lo, size, s, sf)
    solver_layers = 2
    wl = int(sim.get("wall_layers", 1))
    if wl <= 0:
        wall_x = np.zeros((0, D))
    elif wl >= solver_layers:
        wall_x = boundary.x
    else:
        wall_x = tm.scenes.box_boundary(lo, size, s, sf, layers=wl).x
    speed = math.sqrt(extra_speed**2 + 2.0 * GRAVITY * max(height, s))
    pad = 2.5 * s
    params = dict(params, container=size.tolist(), densities=list(densities), **phys)
    scene = tm.Scene(
        dim=D, densities=tuple(densities), spacing=s, dt=float(sim["dt"]),
        domain=(tuple(lo - pad), tuple(size + pad)), initial_x=x, initial_alpha=alpha,
        boundary=boundary, solver=sim["solver"], mixture=sim["mixture"],
        Cm=phys["Cm"], Dm=phys["Dm"], viscosity=phys["viscosity"], speed_scale=speed,
        support_factor=sf, name=family,
    )
    return Sample(scene=scene, wall_x=np.asarray(wall_x), params=params,
                  initial_velocity=velocity)


def _split(rng: np.random.Generator, total: int, parts: int, minimum: int = 1) -> np.ndarray:
    """Random positive integer split of ``total`` into ``parts`` (each >= minimum)."""
    free = total - parts * minimum
    if free < 0:
        raise tm.SceneError(f"cannot split {total} cells into {parts} parts")
    w = rng.dirichlet(np.ones(parts))
    sizes = np.floor(w * free).astype(int)
    sizes[: free - sizes.sum()] += 1
    return sizes + minimum


# ---------------------------------------------------------------------------------
# families
# ---------------------------------------------------------------------------------
class DamBreak(Family):
    name = "dam_break"
    doc = ("K fluid pillars of random densities, widths, heights and positions on the floor "
           "of a closed box, released at t = 0 (multiphase dam break).")
    params = {
        **COMMON,
        "phases": Param("intrange", [2, 4], "number of phases (one pillar each)", low=1,
                        high=8),
        "column_width": Param("range", [0.25, 0.6], "all pillars' width / box width",
                              low=0.0, high=1.0),
        "column_height": Param("range", [0.4, 0.9], "pillar height / box height",
                               low=0.0, high=1.0),
        "column_depth": Param("range", [0.5, 1.0], "pillar depth / box depth (3D)",
                              low=0.0, high=1.0),
        "gaps": Param("range", [0.0, 0.3], "free width between pillars / box width",
                      low=0.0, high=1.0),
    }

    def build(self, rng, sim, p):
        s = float(sim["spacing"])
        n = _cells(rng, p, s)
        D = len(n)
        K = _int(rng, p["phases"])
        dens = [_u(rng, p["densities"]) for _ in range(K)]
        W = int(np.clip(round(_u(rng, p["column_width"]) * n[0]), K, n[0]))
        widths = _split(rng, W, K)
        slack = n[0] - W
        gap_total = min(slack, round(_u(rng, p["gaps"]) * n[0]))
        gaps = _split(rng, gap_total + K, K) - 1 if gap_total > 0 else np.zeros(K, int)
        start = int(rng.integers(0, slack - gap_total + 1))
        heights = [max(1, round(_u(rng, p["column_height"]) * n[-1])) for _ in range(K)]
        if D == 3:
            depth = max(1, round(_u(rng, p["column_depth"]) * n[1]))
            y0 = int(rng.integers(0, n[1] - depth + 1))
        cells, phase = [], []
        x0 = start
        for k in range(K):
            x0 += int(gaps[k])
            lo = [x0] + ([y0] if D == 3 else []) + [0]
            ext = [int(widths[k])] + ([depth] if D == 3 else []) + [heights[k]]
            c = _lattice(np.array(ext)) + np.array(lo)
            cells.append(c)
            phase.append(np.full(len(c), k))
            x0 += int(widths[k])
        cells = np.concatenate(cells)
        alpha = np.eye(K)[np.concatenate(phase)]
        params = {"phases": K, "pillar_widths": (widths * s).tolist(),
                  "pillar_heights": [h * s for h in heights], "start": start * s}
        return _make(self.name, sim, n, cells, alpha, dens, _phys(rng, p), params,
                     height=max(heights) * s)


class DropPool(Family):
    name = "drop_pool"
    doc = ("A drop (disc / ball) of one phase falling into a pool of one or more layered "
           "phases (heavier at the bottom).")
    params = {
        **COMMON,
        "phases": Param("intrange", [2, 3], "phases: K - 1 pool layers + the drop", low=2,
                        high=8),
        "pool_depth": Param("range", [0.2, 0.45], "pool depth / box height", low=0.0,
                            high=1.0),
        "drop_radius": Param("range", [0.06, 0.12], "drop radius", "m", low=0.0),
        "drop_gap": Param("range", [0.02, 0.15], "drop bottom above the pool surface", "m",
                          low=0.0),
        "drop_speed": Param("range", [0.0, 1.0], "initial downward drop speed", "m/s",
                            low=0.0),
    }

    def build(self, rng, sim, p):
        s = float(sim["spacing"])
        n = _cells(rng, p, s)
        D = len(n)
        K = _int(rng, p["phases"])
        dens = [_u(rng, p["densities"]) for _ in range(K)]
        pool_dens = sorted(dens[: K - 1], reverse=True)  # heavier layers at the bottom
        dens = pool_dens + [dens[K - 1]]
        depth = int(np.clip(round(_u(rng, p["pool_depth"]) * n[-1]), K - 1, n[-1] - 2))
        layers = _split(rng, depth, K - 1)
        all_cells = _lattice(n)
        z = all_cells[:, -1]
        phase = np.full(len(all_cells), -1)
        top = 0
        for k, h in enumerate(layers):
            phase[(z >= top) & (z < top + h)] = k
            top += int(h)
        size = n * s
        r = min(_u(rng, p["drop_radius"]), 0.45 * float(size[:-1].min()))
        surface = depth * s
        zc = surface + _u(rng, p["drop_gap"]) + r
        zc = min(zc, size[-1] - r - s)
        centre = [_u(rng, [r, size[i] - r]) for i in range(D - 1)] + [zc]
        xc = (all_cells + 0.5) * s
        in_drop = (np.linalg.norm(xc - np.array(centre), axis=1) <= r) & (z >= depth)
        phase[in_drop] = K - 1
        keep = phase >= 0
        cells, phase = all_cells[keep], phase[keep]
        alpha = np.eye(K)[phase]
        v0 = _u(rng, p["drop_speed"])
        vel = np.zeros((len(cells), D))
        vel[phase == K - 1, -1] = -v0
        params = {"phases": K, "pool_depth": surface, "pool_layers": (layers * s).tolist(),
                  "drop_radius": r, "drop_centre": centre, "drop_speed": v0}
        return _make(self.name, sim, n, cells, alpha, dens, _phys(rng, p), params,
                     height=zc + r, extra_speed=v0, velocity=vel)


class RayleighTaylor(Family):
    name = "rayleigh_taylor"
    doc = ("Heavy fluid over light fluid with a perturbed interface (Rayleigh-Taylor-like "
           "overturning), filling the bottom of a closed box.")
    params = {
        **COMMON,
        "densities": Param("range", [800.0, 1200.0], "density of the light phase",
                           "kg/m^3", low=1.0),
        "density_ratio": Param("range", [1.2, 3.0], "heavy / light density", low=1.0),
        "fill": Param("range", [0.6, 0.9], "fluid height / box height", low=0.0, high=1.0),
        "interface": Param("range", [0.35, 0.65], "interface height / fluid height",
                           low=0.0, high=1.0),
        "amplitude": Param("range", [0.01, 0.05], "interface perturbation amplitude", "m",
                           low=0.0),
        "modes": Param("intrange", [1, 3], "perturbation wavenumber (half waves per width)",
                       low=0),
    }

    def build(self, rng, sim, p):
        s = float(sim["spacing"])
        n = _cells(rng, p, s)
        D = len(n)
        light = _u(rng, p["densities"])
        heavy = light * _u(rng, p["density_ratio"])
        H = max(2, round(_u(rng, p["fill"]) * n[-1]))
        fluid = n.copy()
        fluid[-1] = H
        cells = _lattice(fluid)
        xc = (cells + 0.5) * s
        size = n * s
        z0 = _u(rng, p["interface"]) * H * s
        A = _u(rng, p["amplitude"])
        m = _int(rng, p["modes"])
        phi = [float(rng.uniform(0, 2 * math.pi)) for _ in range(D - 1)]
        wave = np.ones(len(cells))
        for i in range(D - 1):
            wave *= np.cos(math.pi * m * xc[:, i] / size[i] + phi[i])
        heavy_cell = xc[:, -1] > z0 + A * wave
        alpha = np.eye(2)[heavy_cell.astype(int)]
        params = {"phases": 2, "fill_height": H * s, "interface_height": z0,
                  "amplitude": A, "modes": m, "phase_shift": phi}
        return _make(self.name, sim, n, cells, alpha, [light, heavy], _phys(rng, p), params,
                     height=H * s)


class Unmixing(Family):
    name = "unmixing"
    doc = ("A column of an initially uniform mixture of K phases that unmixes under "
           "gravity (heavier phases settle); random Cm and Dm.")
    params = {
        **COMMON,
        "Cm": Param("logrange", [1e-4, 3e-2], "separation coefficient (paper Eq. 7)", "s",
                    low=0.0),
        "Dm": Param("logrange", [1e-6, 1e-3], "diffusion coefficient (paper Eq. 7)", "m^2/s",
                    low=0.0),
        "phases": Param("intrange", [2, 3], "number of phases", low=2, high=8),
        "fill": Param("range", [0.5, 0.9], "column height / box height", low=0.0, high=1.0),
        "column_width": Param("range", [1.0, 1.0], "column width / box width", low=0.0,
                              high=1.0),
        "fraction_noise": Param("range", [0.0, 0.05], "per-particle noise of the fractions",
                                low=0.0, high=0.5),
    }

    def build(self, rng, sim, p):
        s = float(sim["spacing"])
        n = _cells(rng, p, s)
        K = _int(rng, p["phases"])
        dens = [_u(rng, p["densities"]) for _ in range(K)]
        fluid = n.copy()
        fluid[-1] = max(2, round(_u(rng, p["fill"]) * n[-1]))
        fluid[0] = max(2, round(_u(rng, p["column_width"]) * n[0]))
        cells = _lattice(fluid)
        mean = rng.dirichlet(np.full(K, 4.0))
        noise = _u(rng, p["fraction_noise"])
        alpha = mean + noise * rng.uniform(-1.0, 1.0, (len(cells), K))
        alpha = np.clip(alpha, 0.0, None)
        alpha /= alpha.sum(1, keepdims=True)
        params = {"phases": K, "mean_fractions": mean.tolist(), "fraction_noise": noise,
                  "column_height": int(fluid[-1]) * s, "column_width": int(fluid[0]) * s}
        return _make(self.name, sim, n, cells, alpha, dens, _phys(rng, p), params,
                     height=fluid[-1] * s)


from .bodied import BODY_FAMILIES  # noqa: E402 - they build on the helpers above
from .pour import POUR_FAMILIES  # noqa: E402
from .pouring import POURING_FAMILIES  # noqa: E402

FAMILIES: dict[str, Family] = {f.name: f for f in (DamBreak(), DropPool(), RayleighTaylor(),
                                                    Unmixing(), *BODY_FAMILIES,
                                                    *POURING_FAMILIES, *POUR_FAMILIES)}
"""The registered families by name."""


@dataclass
class FamilyMix:
    """The recipe's families with their relative weights."""

    names: list[str] = field(default_factory=list)
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @staticmethod
    def from_recipe(families: Mapping[str, Mapping[str, Any]]) -> FamilyMix:
        names = list(families)
        w = np.array([families[k]["weight"] for k in names], np.float64)
        return FamilyMix(names, w / w.sum())


def draw(seed: int, sim: Mapping[str, Any], families: Mapping[str, Mapping[str, Any]],
         wall_layers: int = 1) -> Sample:
    """Draw one scene from the recipe's families with ``numpy.random.default_rng(seed)``.

    The family is chosen by weight, then its parameters; the same seed and recipe
    always give the same scene.
    """
    rng = np.random.default_rng(seed)
    mix = FamilyMix.from_recipe(families)
    name = mix.names[int(rng.choice(len(mix.names), p=mix.weights))]
    sim = dict(sim, wall_layers=wall_layers)
    return FAMILIES[name].build(rng, sim, families[name])
