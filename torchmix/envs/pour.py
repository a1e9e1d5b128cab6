"""The pouring task: a rigid cup of boundary particles, moved and tilted step by step by
the commanded action, pours one to three layered liquids into a target container.

This module is the one source of the task for the dataset family
(``datagen.pour``), the Gymnasium environments (:mod:`torchmix.envs.gym`) and the
LeRobot export: drawing a task (:func:`draw_spec`), the scene (:class:`PourTask`), the
action bounds, the per-frame fill measures, reward and success, and the scripted
demonstrator (:class:`Demonstrator`).

Layout (2D; x horizontal, y up; 3D adds a depth axis y and z is up, the cup turning
about the horizontal axis along the depth): a closed box with a target container (an
open box of static wall particles) standing on its floor to the right, and a cup (an
open box of moving wall particles, :class:`torchmix.kinematic.CommandedMotion`) left of
and above it, holding K layered liquids (heaviest at the bottom; which phase is which
layer is random). The cup's reference point is its *lip*: the inner top edge of its
right wall, the point it pours over and turns about.

Action ``[v_x, (v_y,) v_z, omega]`` (the layout of the ``datagen`` bodied families):
the lip's velocity [m/s] and the angular velocity about the lip [rad/s] (2D:
counter-clockwise positive, so pouring to the right is omega < 0; 3D: about +y, right
handed, so pouring to the right is omega > 0; :attr:`PourTask.tilt_sign`), held for one
control frame.
Commands are clipped to ``max_speed`` / ``max_omega`` and to the workspace (the lip
stays in a box that keeps the whole cup inside the container and above the target's rim;
the tilt stays within ``[-max_tilt, 0.2]`` rad towards the target).

Fill measures [3 KMAX] per frame (m^D, phases padded to :data:`KMAX`)::

    [in_target_0..2, spilled_0..2, in_cup_0..2]      volume sum_i V0 alpha_ik per class

Every fluid particle is in exactly one class: in the cup (inside the cup's inner box,
up to its rim, in the cup's own frame), else in the target (inside the target's inner
box up to its rim), else spilled (on the floor, or still falling). So in_cup + in_target
+ spilled = total volume for each phase. The goal is ``goal`` m^D of phase
``target_phase`` (the top layer's liquid) in the target; ``success`` when that amount
is within ``tolerance * goal`` and the total spilled volume is at most ``max_spill``
times the liquid's total volume; ``reward = -(|in_target_k - goal| + spilled) / goal`` (<= 0, 0 at
the exact goal without spill).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..bodies import RigidBody
from ..kinematic import CommandedMotion
from ..scene import Boundary, Scene, SceneError, lattice_rest_volume

KMAX = 3
"""Phases in the fixed measure layout (a task has 1 to KMAX)."""
WALL = 2
"""Wall thickness of the cup, the target and the box, in spacings."""
CLEARANCE = 2.0
"""Spacings kept between the cup and the box walls, the ceiling and the target's rim."""
GRAVITY = 9.81
COLOR_NAMES = ("red", "blue", "green")

DEFAULTS: dict[str, Any] = {
    "box": [[0.9, 1.1], [0.5, 0.6], [0.7, 0.8]],
    "phases": [1, 3],
    "densities": [800.0, 1400.0],
    "cup_width": [0.1, 0.14],
    "cup_depth": [0.09, 0.12],
    "cup_height": [0.12, 0.15],
    "fill": [0.55, 0.75],
    "target_width": [0.16, 0.22],
    "target_depth": [0.16, 0.22],
    "target_height": [0.06, 0.09],
    "target_position": [0.62, 0.78],
    "cup_position": [0.35, 0.5],
    "cup_lift": [0.0, 0.06],
    "goal": [0.3, 0.6],
    "tolerance": 0.25,
    "max_spill": 0.05,
    "max_speed": 0.5,
    "max_omega": 2.5,
    "max_tilt": 2.3,
    "viscosity": [0.01, 0.03],
    "Cm": [1e-4, 1e-3],
    "Dm": [1e-5, 1e-4],
}
"""Default parameter ranges ([lo, hi] uniform, log-uniform for Cm and Dm; a number is
fixed; ``box`` per axis x, y, z, 2D drops y). Units: m, kg/m^3, m/s, rad/s, rad; fill
and goal are fractions (of the cup height / of the target phase's volume), the box
positions fractions of the box width."""

SIM_DEFAULTS: dict[str, Any] = {"dim": 2, "spacing": 0.015, "dt": 0.002, "write_every": 10,
                                "frames": 151, "support_factor": 2.0}
"""Simulation settings of the ``pour2d`` recipe (frame dt 0.02 s, 3 s)."""
SIM_DEFAULTS_3D: dict[str, Any] = dict(SIM_DEFAULTS, dim=3, spacing=0.02)
"""Simulation settings of the ``pour3d`` recipe (20 mm: the coarsest spacing at which the
default cup fits its workspace in 3D)."""


def _u(rng: np.random.Generator, r) -> float:
    if isinstance(r, (int, float)):
        return float(r)
    return float(r[0]) if r[0] == r[1] else float(rng.uniform(r[0], r[1]))


def _logu(rng: np.random.Generator, r) -> float:
    if isinstance(r, (int, float)) or r[0] == r[1] or r[0] <= 0:
        return _u(rng, r)
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


def _cells(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Integer lattice cells [n, D] of the box of cells [lo, hi)."""
    g = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij")
    return np.stack([c.reshape(-1) for c in g], 1)


def _open_box(lo: np.ndarray, hi: np.ndarray, wall: int) -> np.ndarray:
    """Cells of the walls and floor (``wall`` thick) around the inner cells [lo, hi),
    open at the top (the last axis)."""
    out = _cells(lo - wall, np.concatenate([hi[:-1] + wall, [hi[-1]]]))
    return out[~((out >= lo) & (out < hi)).all(1)]


@dataclass
class PourSpec:
    """One drawn pouring task (every number needed to build it; JSON-able).

    Cells are lattice indices of the container (cell i spans [i s, (i + 1) s]).
    """

    dim: int
    spacing: float
    box_cells: list[int]
    cup_lo: list[int]          # inner cells of the cup at t = 0: [cup_lo, cup_hi)
    cup_hi: list[int]
    fill_rows: int
    layers: list[int]          # rows per layer, bottom first
    layer_phase: list[int]     # phase index of each layer, bottom first
    densities: list[float]     # per phase
    target_lo: list[int]       # inner cells of the target: [target_lo, target_hi)
    target_hi: list[int]
    pour_x: float              # m, where the demonstrator brings the lip
    goal_fraction: float
    tolerance: float
    max_spill: float
    max_speed: float
    max_omega: float
    max_tilt: float
    viscosity: float
    Cm: float
    Dm: float

    @property
    def phases(self) -> int:
        return len(self.densities)

    @property
    def target_phase(self) -> int:
        return int(self.layer_phase[-1])

    def to_dict(self) -> dict:
        return asdict(self)


def draw_spec(rng: np.random.Generator, sim: Mapping[str, Any],
              params: Mapping[str, Any] | None = None) -> PourSpec:
    """Draw one task from the parameter ranges (``params`` over :data:`DEFAULTS`) with
    ``rng``; ``sim`` gives ``dim`` and ``spacing``. The same rng state gives the same
    task."""
    p = dict(DEFAULTS, **(params or {}))
    D = int(sim["dim"])
    s = float(sim["spacing"])
    box = p["box"]
    if D == 2 and len(box) == 3:
        box = [box[0], box[2]]
    if len(box) != D:
        raise SceneError(f"box needs {D} ranges (x{', y' if D == 3 else ''}, vertical)")
    n = np.array([max(8, round(_u(rng, r) / s)) for r in box], int)
    pr = p["phases"]
    k_lo, k_hi = (int(pr), int(pr)) if isinstance(pr, (int, float)) else map(int, pr)
    K = int(rng.integers(k_lo, k_hi + 1))
    if not 1 <= K <= KMAX:
        raise SceneError(f"phases must lie in 1..{KMAX}, got {K}")
    dens = sorted((_u(rng, p["densities"]) for _ in range(K)), reverse=True)
    order = rng.permutation(K)  # layer j (bottom first) holds phase order[j]
    densities = [0.0] * K
    for j, k in enumerate(order):
        densities[int(k)] = dens[j]
    # cup: inner width / (depth) / height in cells
    cw = max(4, round(_u(rng, p["cup_width"]) / s))
    ch = max(5, round(_u(rng, p["cup_height"]) / s))
    inner = [cw] + ([max(4, round(_u(rng, p["cup_depth"]) / s))] if D == 3 else []) + [ch]
    fill_rows = int(np.clip(round(_u(rng, p["fill"]) * ch), K, ch - 1))
    cuts = np.sort(rng.choice(np.arange(1, fill_rows), K - 1, replace=False)) \
        if K > 1 else np.zeros(0, int)
    layers = np.diff(np.concatenate([[0], cuts, [fill_rows]])).astype(int).tolist()
    # target: inner size, centred at target_position of the box width, on the floor
    tw = max(4, round(_u(rng, p["target_width"]) / s))
    th = max(3, round(_u(rng, p["target_height"]) / s))
    tc = _u(rng, p["target_position"]) * n[0]
    t0 = int(np.clip(round(tc - tw / 2), WALL + 2, n[0] - WALL - 2 - tw))
    t_lo = [t0] + ([int((n[1] - min(n[1] - 2 * WALL - 4, max(4, round(
        _u(rng, p["target_depth"]) / s)))) // 2)] if D == 3 else []) + [0]
    t_hi = [t0 + tw] + ([n[1] - t_lo[1]] if D == 3 else []) + [th]
    # cup placement: its lip (inner top of the right wall) at cup_position of the width,
    # cup bottom (outer) cup_lift above the lowest allowed height
    lift = _u(rng, p["cup_lift"])
    lip_x = _u(rng, p["cup_position"]) * n[0] * s
    reach = s * (math.hypot(cw + WALL, ch + WALL) + 0.5 + CLEARANCE)  # lip to the far corner
    lip_x = max(lip_x, reach + s)
    c_lo = np.zeros(D, int)
    c_lo[0] = round(lip_x / s) - cw
    if D == 3:
        c_lo[1] = (n[1] - inner[1]) // 2
    bottom_min = th + WALL + CLEARANCE + 1  # cells: the outer bottom above the target rim
    c_lo[-1] = int(math.ceil(bottom_min + WALL + lift / s))
    c_hi = c_lo + np.array(inner)
    spec = PourSpec(
        dim=D, spacing=s, box_cells=n.tolist(), cup_lo=c_lo.tolist(), cup_hi=c_hi.tolist(),
        fill_rows=fill_rows, layers=layers, layer_phase=[int(k) for k in order],
        densities=densities, target_lo=[int(v) for v in t_lo],
        target_hi=[int(v) for v in t_hi],
        pour_x=float((t0 + rng.uniform(0.15, 0.35) * tw) * s),
        goal_fraction=_u(rng, p["goal"]), tolerance=_u(rng, p["tolerance"]),
        max_spill=_u(rng, p["max_spill"]), max_speed=_u(rng, p["max_speed"]),
        max_omega=_u(rng, p["max_omega"]), max_tilt=_u(rng, p["max_tilt"]),
        viscosity=_u(rng, p["viscosity"]), Cm=_logu(rng, p["Cm"]), Dm=_logu(rng, p["Dm"]))
    PourTask(spec, sim)  # check that it fits (raises SceneError)
    return spec


class PourTask:
    """The scene and the task's bookkeeping for one :class:`PourSpec`.

    Attributes:
        scene: the :class:`torchmix.Scene` (static box + target walls, the cup body).
        motion: the cup's :class:`~torchmix.kinematic.CommandedMotion`.
        wall_x: the static walls' surface layer [Nw, D] (what a dataset stores).
        body_store: indices of the cup's surface layer into its particles.
        goal: target volume [m^D] of ``spec.target_phase``.
        lo / hi: the lip's workspace [D] (m); the tilt stays in ``[-max_tilt, 0.2]``.
        frame_dt: control period [s] (``dt * write_every``).
    """

    TILT_BACK = 0.2  # rad: the largest tilt away from the target

    def __init__(self, spec: PourSpec, sim: Mapping[str, Any]) -> None:
        self.spec = spec
        D = self.dim = spec.dim
        s = self.s = spec.spacing
        sf = float(sim.get("support_factor", 2.0))
        self.frame_dt = float(sim["dt"]) * int(sim.get("write_every", 1))
        n = np.array(spec.box_cells)
        self.size = n * s
        V0 = lattice_rest_volume(s, sf * s, D)
        # static walls: the closed box, then the target's walls
        box = _open_box(np.zeros(D, int), n, WALL)
        top = _cells(np.concatenate([np.full(D - 1, -WALL), [n[-1]]]),
                     np.concatenate([n[:-1] + WALL, [n[-1] + WALL]]))
        t_lo, t_hi = np.array(spec.target_lo), np.array(spec.target_hi)
        target = _open_box(t_lo, t_hi, WALL)
        static = np.concatenate([box, top, target])
        static = np.unique(static, axis=0)
        self.static_cells = static
        # surface layer stored: wall cells next to a cell that is neither wall nor outside
        wall_x = (static + 0.5) * s
        # cup
        c_lo, c_hi = np.array(spec.cup_lo), np.array(spec.cup_hi)
        cup = _open_box(c_lo, c_hi, WALL)
        cup_x = (cup + 0.5) * s
        self.lip0 = np.concatenate([[c_hi[0]], (c_lo[1:-1] + c_hi[1:-1]) / 2 if D == 3 else [],
                                    [c_hi[-1]]]) * s
        self.cup_inner = (c_lo * s, c_hi * s)  # in the cup's initial frame
        self.target_inner = (t_lo * s, t_hi * s)
        axis = (0.0, 0.0, 1.0) if D == 2 else (0.0, 1.0, 0.0)  # +y turns z towards +x
        self.axis = np.array(axis)
        self.motion = CommandedMotion(self.lip0, 0.0, axis)
        body = RigidBody(cup_x, self.motion, support=sf * s, name="cup", spacing=s)
        self.body_store = _surface(cup, None)
        self.wall_x = wall_x[_surface(static, n)]
        # fluid: the cup's lower fill_rows rows, K layers
        fl_hi = c_hi.copy()
        fl_hi[-1] = c_lo[-1] + spec.fill_rows
        cells = _cells(c_lo, fl_hi)
        row = cells[:, -1] - c_lo[-1]
        layer = np.searchsorted(np.cumsum(spec.layers), row, side="right")
        phase = np.asarray(spec.layer_phase)[layer]
        K = spec.phases
        x = (cells + 0.5) * s
        alpha = np.eye(K)[phase]
        self.total = V0 * alpha.sum(0)
        self.goal = float(spec.goal_fraction * self.total[spec.target_phase])
        # workspace of the lip
        # the cup's reach about the lip in the plane it turns in (3D: x, z; the depth axis
        # y is the axis of rotation)
        arm = (cup_x - self.lip0)[:, [0, D - 1]]
        R = float(np.linalg.norm(arm, axis=1).max()) + 0.5 * s
        out_h = (c_hi[-1] - c_lo[-1] + WALL) * s  # lip above the cup's outer bottom
        c = CLEARANCE * s
        rim = t_hi[-1] * s + WALL * s
        self.lo = np.concatenate([[R + c], [R + c] if D == 3 else [],
                                  [rim + out_h + c]])
        self.hi = np.concatenate([[self.size[0] - c - (WALL + 1) * s - out_h *
                                   math.sin(self.TILT_BACK)],
                                  [self.size[1] - R - c] if D == 3 else [],
                                  [self.size[-1] - R - c]])
        if D == 3:  # the lip stays at its depth
            self.lo[1] = self.hi[1] = self.lip0[1]
        if (self.lo > self.hi + 1e-9).any() or (self.lip0 < self.lo - 1e-9).any() or \
                (self.lip0 > self.hi + 1e-9).any():
            raise SceneError(
                f"pour: the cup does not fit its workspace (lip at {self.lip0.round(3)}, "
                f"workspace {self.lo.round(3)}..{self.hi.round(3)}); raise the box height "
                "or lower cup_height / target_height / cup_lift")
        if not self.lo[0] <= spec.pour_x <= self.hi[0]:
            raise SceneError(f"pour: the pour point x = {spec.pour_x:.3f} m is outside the "
                             f"lip's workspace {self.lo[0]:.3f}..{self.hi[0]:.3f} m; move "
                             "target_position or widen the box")
        fall = self.lip0[-1]
        speed = math.sqrt(2 * GRAVITY * fall) + spec.max_speed + spec.max_omega * R
        pad = 2.5 * s
        lo = -(WALL + 1) * s * np.ones(D)
        hi = self.size + (WALL + 1) * s
        self.scene = Scene(
            dim=D, densities=tuple(spec.densities), spacing=s, dt=float(sim["dt"]),
            domain=(tuple(lo - pad), tuple(hi + pad)), initial_x=x, initial_alpha=alpha,
            boundary=Boundary.from_points(wall_x, sf * s, volume=V0), bodies=(body,),
            solver="dfsph", mixture="dfmm", Cm=spec.Cm, Dm=spec.Dm,
            viscosity=spec.viscosity, speed_scale=speed, support_factor=sf, name="pour")
        self.V0 = V0

    # -- bookkeeping ----------------------------------------------------------------
    @property
    def tilt_sign(self) -> float:
        """Sign of omega that tilts the cup towards the target (2D: -1, clockwise)."""
        return -1.0 if self.dim == 2 else 1.0

    def reset(self) -> None:
        self.motion.reset()

    def clip(self, action, t: float) -> np.ndarray:
        """The action [D + 1] clipped to the speed bounds and the workspace over the next
        control frame from the pose at time ``t``."""
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (self.dim + 1,) or not np.isfinite(a).all():
            raise SceneError(f"pour: action must be {self.dim + 1} finite numbers "
                             f"[v_x, {'v_y, ' if self.dim == 3 else ''}v_z, omega]; got "
                             f"{np.asarray(action).tolist()}")
        sp = self.spec
        p, th, _, _ = self.motion.pose_at(t)
        v = np.clip(a[:-1], -sp.max_speed, sp.max_speed)
        v = np.clip(v, (self.lo - p) / self.frame_dt, (self.hi - p) / self.frame_dt)
        tilt = th * self.tilt_sign  # >= 0 towards the target
        w = float(np.clip(a[-1], -sp.max_omega, sp.max_omega)) * self.tilt_sign
        w = float(np.clip(w, (-self.TILT_BACK - tilt) / self.frame_dt,
                          (sp.max_tilt - tilt) / self.frame_dt))
        return np.concatenate([v, [w * self.tilt_sign]])

    def apply(self, action, t: float) -> np.ndarray:
        """Clip ``action`` and command the cup with it from time ``t`` [s]; returns the
        applied action [D + 1]."""
        a = self.clip(action, t)
        self.motion.command(t, a[:-1], float(a[-1]))
        return a

    def pose(self, t: float) -> np.ndarray:
        """The lip's position [D] and the cup's angle at time ``t``: [D + 1]."""
        p, th, _, _ = self.motion.pose_at(t)
        return np.concatenate([p, [th]])

    def in_cup(self, x: np.ndarray, t: float) -> np.ndarray:
        """Mask [N] of positions ``x`` [N, D] inside the cup (its inner box up to the
        rim, in its own frame) at time ``t``."""
        p, th, _, _ = self.motion.pose_at(t)
        r = _pad(x) - _pad(p[None])
        local = _rotate(r, self.axis, -th) + _pad(self.lip0[None])
        lo, hi = self.cup_inner
        local = local[:, : self.dim]
        return ((local >= lo) & (local <= hi)).all(1)

    def in_target(self, x: np.ndarray) -> np.ndarray:
        lo, hi = self.target_inner
        return ((x >= lo) & (x <= hi)).all(1)

    def measures(self, x: np.ndarray, alpha: np.ndarray, t: float) -> np.ndarray:
        """Fill measures [3 KMAX] (see the module docstring) of fluid positions ``x``
        [N, D] and fractions ``alpha`` [N, K] at time ``t``, float64."""
        x = np.asarray(x, np.float64)
        a = np.asarray(alpha, np.float64)
        cup = self.in_cup(x, t)
        tgt = self.in_target(x) & ~cup
        rest = ~(cup | tgt)
        out = np.zeros((3, KMAX))
        K = a.shape[1]
        for row, mask in enumerate((tgt, rest, cup)):
            out[row, :K] = self.V0 * a[mask].sum(0)
        return out.reshape(-1)

    def reward(self, m: np.ndarray) -> float:
        k = self.spec.target_phase
        return float(-(abs(m[k] - self.goal) + m[KMAX:2 * KMAX].sum()) / self.goal)

    def success(self, m: np.ndarray) -> bool:
        k = self.spec.target_phase
        return bool(abs(m[k] - self.goal) <= self.spec.tolerance * self.goal
                    and m[KMAX:2 * KMAX].sum() <= self.spec.max_spill * self.total.sum())

    def goal_vector(self) -> np.ndarray:
        """[1 + KMAX]: the goal volume [m^D] and the target phase one-hot."""
        g = np.zeros(1 + KMAX)
        g[0] = self.goal
        g[1 + self.spec.target_phase] = 1.0
        return g

    def task_text(self) -> str:
        k = self.spec.target_phase
        unit = "cm^2" if self.dim == 2 else "cm^3"
        scale = 1e4 if self.dim == 2 else 1e6
        what = "liquid" if self.spec.phases == 1 else f"{COLOR_NAMES[k]} liquid (phase {k})"
        return (f"pour {self.goal * scale:.0f} {unit} of the {what} into the container "
                "without spilling")


def _pad(x: np.ndarray) -> np.ndarray:
    out = np.zeros((len(x), 3))
    out[:, : x.shape[1]] = x
    return out


def _rotate(r: np.ndarray, n: np.ndarray, th: float) -> np.ndarray:
    """Rodrigues: vectors r [N, 3] turned by th about the unit axis n."""
    c, s = math.cos(th), math.sin(th)
    return r * c + np.cross(n, r) * s + n * (r @ n)[:, None] * (1 - c)


def _surface(cells: np.ndarray, box: np.ndarray | None) -> np.ndarray:
    """Indices of the cells lacking one of their 2 D lattice neighbours (cells outside
    the container ``box`` of cells, if given, count as present)."""
    D = cells.shape[1]
    have = {tuple(c) for c in cells.tolist()}
    keep = []
    for i, c in enumerate(cells.tolist()):
        for d in range(D):
            hit = False
            for step in (-1, 1):
                nb = list(c)
                nb[d] += step
                outside = box is not None and (any(v < 0 for v in nb) or
                                               any(v >= m for v, m in zip(nb, box,
                                                                          strict=True)))
                if not outside and tuple(nb) not in have:
                    keep.append(i)
                    hit = True
                    break
            if hit:
                break
    return np.asarray(keep, np.int64)


class Demonstrator:
    """A scripted closed-loop pouring policy with randomised timing and noise.

    Phases: wait (a random pause), move (the lip to the task's pour point, a
    proportional controller with a random gain and acceleration limit), tilt (fast to
    a random angle near where the liquid reaches the lip, then slowly on while
    pouring), return upright (when what has left the cup reaches the goal less a
    random lead) and hold. Gaussian noise is added to every command. It sees what a
    robot with a scale would: the pose and the fill measures.
    """

    def __init__(self, task: PourTask, rng: np.random.Generator) -> None:
        self.task = task
        sp = task.spec
        self.rng = rng
        self.wait = int(rng.integers(0, 8))
        self.gain = float(rng.uniform(3.0, 5.0))
        self.fast = float(rng.uniform(0.6, 0.9)) * sp.max_omega
        self.slow = float(rng.uniform(0.5, 0.8))
        self.lead = float(rng.uniform(0.2, 0.3))
        self.accel = float(rng.uniform(1.5, 3.0))
        self.back = float(rng.uniform(0.85, 1.0)) * sp.max_omega
        self.noise = float(rng.uniform(0.005, 0.02))
        # the angle at which the liquid surface reaches the lip (2D estimate)
        lo, hi = task.cup_inner
        w = float(hi[0] - lo[0])
        h = float(hi[-1] - lo[-1])
        free = h * (1.0 - sp.fill_rows * task.s / h)
        self.start_tilt = float(np.clip(math.atan2(2 * free, w) * rng.uniform(0.95, 1.1),
                                        0.1, sp.max_tilt))
        self.phase = "wait"
        self.frame = 0
        self.v = np.zeros(task.dim)
        self.height = float(task.lo[-1] + rng.uniform(0.0, 0.3) * max(
            0.0, min(task.hi[-1], task.lip0[-1]) - task.lo[-1]))

    def __call__(self, pose: np.ndarray, m: np.ndarray) -> np.ndarray:
        """The command [D + 1] for the frame at ``pose`` [D + 1] with measures ``m``."""
        task, sp = self.task, self.task.spec
        D = task.dim
        k = sp.target_phase
        out = float(task.total[k] - m[2 * KMAX + k])  # what has left the cup
        tilt = float(pose[-1]) * task.tilt_sign
        v = np.zeros(D)
        w = 0.0
        if self.phase == "wait":
            if self.frame >= self.wait:
                self.phase = "move"
        if self.phase == "move":
            goal = task.lip0.copy()
            goal[0] = sp.pour_x
            goal[-1] = self.height
            err = goal - pose[:D]
            v = np.clip(self.gain * err, -sp.max_speed, sp.max_speed)
            dv = self.accel * task.frame_dt
            v = np.clip(v, self.v - dv, self.v + dv)
            w = -self.gain * tilt  # stay upright
            if np.abs(err).max() < 0.5 * task.s:
                self.phase = "tilt"
        if self.phase == "tilt":
            w = self.fast if tilt < self.start_tilt else self.slow
            if out >= (1.0 - self.lead) * task.goal or tilt >= sp.max_tilt - 1e-3:
                self.phase = "return"
        if self.phase == "return":
            w = -self.back
            if tilt <= 1e-3:
                self.phase = "hold"
        if self.phase == "hold":
            w = -tilt / task.frame_dt if tilt > 0 else 0.0
        self.frame += 1
        self.v = v
        cmd = np.concatenate([v, [w * task.tilt_sign]])
        noise = self.noise * self.rng.standard_normal(D + 1)
        cmd += noise * np.concatenate([np.full(D, sp.max_speed), [sp.max_omega]])
        return cmd
