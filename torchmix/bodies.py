"""Kinematically moving rigid boundaries: bodies of boundary particles with a
prescribed motion (rotation at an angular velocity, translation along a path, each
with a schedule that starts and stops; or a piecewise-linear pose through keyframes,
e.g. the per-frame commands of a controller), and geometry builders (gears, boxes).

A body's particles are given in world coordinates at t = 0; at time t they are at
``x(t) = c + R(theta(t)) (x0 - c) + p(t) - p(0)`` with velocity ``omega x (x - c) + p'(t)``.
The motion is evaluated on the device from the state's time tensor (no host sync).
Boundary velocity enters the viscosity and the pressure solves (density rate).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from .scene import SceneError, akinci_volumes, lattice_rest_volume

__all__ = ["Rotation", "Translation", "Keyframes", "RigidBody", "gear_points", "box_points"]


def _pad3(v: Sequence[float]) -> tuple[float, float, float]:
    v = tuple(float(c) for c in v)
    return (v + (0.0, 0.0, 0.0))[:3]


# constant tensors of a motion on a device, made once: a torch.tensor(..., device=cuda)
# from host data is a blocking copy that would wait for the stream every step
_CONSTS: dict[tuple, tuple[torch.Tensor, ...]] = {}


def _frozen_values(v):
    return tuple(_frozen_values(u) for u in v) if isinstance(v, (list, tuple)) else float(v)


def _consts(device: torch.device, dtype: torch.dtype, *values) -> tuple:
    """``values`` (nested sequences of numbers) as tensors on ``device``, cached."""
    key = (str(device), dtype, _frozen_values(values))
    out = _CONSTS.get(key)
    if out is None:
        if len(_CONSTS) > 4096:
            _CONSTS.clear()
        out = _CONSTS[key] = tuple(torch.tensor(v, dtype=dtype, device=device) for v in values)
    return out


@dataclass(frozen=True)
class Rotation:
    """Rotation about ``center`` [m] at ``omega`` [rad/s] between ``start`` and ``stop`` [s];
    with ``ramp`` > 0 [s] the angular speed rises and falls linearly over ``ramp`` seconds
    at both ends (an instant stop of a stirring gear slams the fluid in its teeth).

    2D rotates in the xy-plane (counter-clockwise for omega > 0); 3D about ``axis``.
    """

    center: tuple[float, ...]
    omega: float
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    start: float = 0.0
    stop: float = math.inf
    ramp: float = 0.0

    def __post_init__(self) -> None:
        if not self.stop > self.start:
            raise SceneError(f"Rotation: need stop > start, got {self.start}, {self.stop}")
        if self.ramp < 0 or (math.isfinite(self.stop) and 2 * self.ramp > self.stop - self.start):
            raise SceneError("Rotation.ramp must be >= 0 and fit twice into [start, stop]")
        n = np.asarray(self.axis, np.float64)
        if n.shape != (3,) or np.linalg.norm(n) == 0:
            raise SceneError(f"Rotation.axis must be a non-zero 3-vector, got {self.axis}")

    def evaluate(self, x0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and velocities [n, 3] at time t of body points x0 [n, 3]."""
        dt = x0.dtype
        c, n = _consts(x0.device, dt, _pad3(self.center), self.axis)
        n = n / n.norm()
        tt = t.to(dt)
        dur = self.stop - self.start
        r = self.ramp
        if r > 0:
            # trapezoidal angular speed: up over [start, start + r], down over [stop - r, stop]
            def ramp_integral(u):
                return torch.clamp(u, 0.0, r) ** 2 / (2 * r) + torch.clamp(u - r, min=0.0)

            up, down = tt - self.start, tt - (self.stop - r)
            theta = self.omega * (ramp_integral(up) - ramp_integral(down))
            moving = torch.clamp(up / r, 0.0, 1.0) - torch.clamp(down / r, 0.0, 1.0)
        else:
            elapsed = torch.clamp(tt - self.start, min=0.0,
                                  max=dur if math.isfinite(dur) else None)
            theta = self.omega * elapsed
            moving = ((tt >= self.start) & (tt < self.stop)).to(dt)
        r = x0 - c
        cos, sin = torch.cos(theta), torch.sin(theta)
        # Rodrigues' rotation formula
        rot = r * cos + torch.cross(n.expand_as(r), r, dim=1) * sin \
            + n * (r @ n)[:, None] * (1 - cos)
        x = c + rot
        w = n * (self.omega * moving)
        v = torch.cross(w.expand_as(rot), rot, dim=1)
        return x, v


@dataclass(frozen=True)
class Translation:
    """Piecewise-linear path through ``positions`` [m] at ``times`` [s] (held outside)."""

    times: tuple[float, ...]
    positions: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        if len(self.times) < 2 or len(self.times) != len(self.positions):
            raise SceneError("Translation needs >= 2 times and as many positions")
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise SceneError(f"Translation.times must increase, got {self.times}")

    def evaluate(self, x0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dt = x0.dtype
        T, P = _consts(x0.device, torch.float64, self.times,
                       [_pad3(p) for p in self.positions])
        tt = t.to(torch.float64).reshape(1)
        i = torch.clamp(torch.searchsorted(T, tt, right=True) - 1, 0, len(self.times) - 2)
        t0, t1 = T[i], T[i + 1]
        f = torch.clamp((tt - t0) / (t1 - t0), 0.0, 1.0)
        p = P[i] + f[:, None] * (P[i + 1] - P[i])
        inside = ((tt >= T[0]) & (tt < T[-1])).to(torch.float64)
        vel = (P[i + 1] - P[i]) / (t1 - t0)[:, None] * inside[:, None]
        x = x0 + (p - P[0]).to(dt)
        return x, vel.to(dt).expand_as(x0)


@dataclass(frozen=True, eq=False)
class Keyframes:
    """Rigid pose through keyframes: piecewise-linear in time, held outside [t0, tn].

    At ``times[k]`` [s] the body's reference point is at ``positions[k]`` [m] and it is
    turned by ``angles[k]`` [rad] about ``axis`` through that point (2D: the xy-plane,
    counter-clockwise for increasing angle, axis (0, 0, 1)). The body's points ``x0``
    (world coordinates, see :class:`RigidBody`) are its pose at keyframe 0, so at time t
    ``x(t) = p(t) + R(theta(t) - theta_0) (x0 - p_0)``. Between keyframes k and k + 1 the
    velocity is the finite difference of the keyframes, ``(p_k+1 - p_k) / (t_k+1 - t_k)``
    and ``omega = (theta_k+1 - theta_k) / (t_k+1 - t_k)`` (exact for this motion; the
    interval that starts at t_k is used at t = t_k); zero outside ``[t0, tn)``.

    A controller that commands a velocity per frame gives ``positions[k+1] =
    positions[k] + v_k * frame_dt``: the body then moves at exactly the commanded
    velocity during frame k.
    """

    times: tuple[float, ...]
    positions: tuple[tuple[float, ...], ...]
    angles: tuple[float, ...] | None = None
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    _tensors: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        times = tuple(float(t) for t in np.asarray(self.times, np.float64).reshape(-1))
        pos = np.asarray(self.positions, np.float64)
        if len(times) < 2 or pos.ndim != 2 or len(pos) != len(times) or pos.shape[1] not in (2, 3):
            raise SceneError("Keyframes needs >= 2 times and as many positions [n, 2|3], got "
                             f"{len(times)} times and positions of shape {pos.shape}")
        if any(b <= a for a, b in zip(times, times[1:], strict=False)):
            raise SceneError("Keyframes.times must increase")
        if not (np.isfinite(pos).all() and np.isfinite(times).all()):
            raise SceneError("Keyframes: times and positions must be finite")
        set_(self, "times", times)
        set_(self, "positions", tuple(tuple(float(c) for c in p) for p in pos))
        if self.angles is not None:
            ang = np.asarray(self.angles, np.float64).reshape(-1)
            if len(ang) != len(times) or not np.isfinite(ang).all():
                raise SceneError(f"Keyframes.angles needs {len(times)} finite entries, got "
                                 f"{len(ang)}")
            set_(self, "angles", tuple(float(a) for a in ang))
        n = np.asarray(self.axis, np.float64)
        if n.shape != (3,) or np.linalg.norm(n) == 0:
            raise SceneError(f"Keyframes.axis must be a non-zero 3-vector, got {self.axis}")

    def _table(self, device: torch.device):
        key = str(device)
        tab = self._tensors.get(key)
        if tab is None:
            T = torch.tensor(self.times, dtype=torch.float64, device=device)
            P = torch.tensor([_pad3(p) for p in self.positions], dtype=torch.float64,
                             device=device)
            A = torch.tensor(self.angles if self.angles is not None else [0.0] * len(T),
                             dtype=torch.float64, device=device)
            n = torch.tensor(self.axis, dtype=torch.float64, device=device)
            tab = (T, P, A, n / n.norm())
            self._tensors[key] = tab
        return tab

    def pose(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                             torch.Tensor]:
        """Reference point [3], angle [], velocity [3] and angular velocity [] at ``t``
        (float64, on ``t``'s device)."""
        T, P, A, _ = self._table(t.device)
        tt = t.to(torch.float64).reshape(1)
        i = torch.clamp(torch.searchsorted(T, tt, right=True) - 1, 0, len(self.times) - 2)
        t0, t1 = T[i], T[i + 1]
        f = torch.clamp((tt - t0) / (t1 - t0), 0.0, 1.0)
        inside = ((tt >= T[0]) & (tt < T[-1])).to(torch.float64)
        p = P[i] + f[:, None] * (P[i + 1] - P[i])
        theta = A[i] + f * (A[i + 1] - A[i])
        vel = (P[i + 1] - P[i]) / (t1 - t0)[:, None] * inside[:, None]
        omega = (A[i + 1] - A[i]) / (t1 - t0) * inside
        return p[0], theta[0], vel[0], omega[0]

    def evaluate(self, x0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and velocities [n, 3] at time t of body points x0 [n, 3]."""
        dt = x0.dtype
        _, P, A, n = self._table(x0.device)
        p, theta, vel, omega = self.pose(t.to(x0.device))
        r = x0.to(torch.float64) - P[0]
        rot = r
        if self.angles is not None:
            th = theta - A[0]
            cos, sin = torch.cos(th), torch.sin(th)
            rot = r * cos + torch.cross(n.expand_as(r), r, dim=1) * sin \
                + n * (r @ n)[:, None] * (1 - cos)
        x = p + rot
        v = vel + torch.cross((n * omega).expand_as(rot), rot, dim=1)
        return x.to(dt), v.to(dt)


@dataclass(frozen=True, eq=False)
class RigidBody:
    """Boundary particles [n, D] (world coordinates at t = 0) moving by ``motion``.

    Volumes [n, m^D]: ``volume`` if given; else, for a solid sampled on a lattice of
    ``spacing`` (what :func:`gear_points` and :func:`box_points` produce), the fluid rest
    volume of that lattice for every particle (Akinci's formula would give the surface
    particles of a filled solid up to 1.7 times too much volume and push fluid away
    violently at t = 0); otherwise Akinci's ``1 / sum W`` over the body's own particles
    (right for thin, single-layer samplings).
    """

    x: np.ndarray
    motion: Rotation | Translation | Keyframes
    support: float
    volume: np.ndarray | None = None
    name: str = "body"
    spacing: float | None = None
    _frozen: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        x = np.ascontiguousarray(np.asarray(self.x, np.float64))
        if x.ndim != 2 or x.shape[1] not in (2, 3) or len(x) == 0:
            raise SceneError(f"RigidBody.x must be a non-empty [n, 2|3] array, got {x.shape}")
        object.__setattr__(self, "x", x)
        vol = self.volume
        if vol is None and self.spacing is not None:
            vol = lattice_rest_volume(float(self.spacing), self.support, x.shape[1])
        elif vol is None:
            vol = akinci_volumes(x, self.support)
        object.__setattr__(self, "volume", np.broadcast_to(np.asarray(vol, np.float64),
                                                           (len(x),)).copy())

    @property
    def count(self) -> int:
        return len(self.x)

    def evaluate(self, t: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and velocities [n, 3] at time ``t`` (0-dim tensor) on its device."""
        key = (str(t.device), dtype)
        x0 = self._frozen.get(key)
        if x0 is None:
            x0 = torch.zeros(self.count, 3, dtype=dtype, device=t.device)
            x0[:, : self.x.shape[1]] = torch.as_tensor(self.x, dtype=dtype, device=t.device)
            self._frozen[key] = x0
        return self.motion.evaluate(x0, t)


def _lattice_in_box(lo, hi, spacing):
    axes = [np.arange(a + 0.5 * spacing, b, spacing) for a, b in zip(lo, hi, strict=True)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([c.reshape(-1) for c in g], 1)


def gear_points(center: Sequence[float], radius: float, teeth: int, tooth_depth: float,
                spacing: float, thickness: float | None = None) -> np.ndarray:
    """Solid gear sampled on a lattice of ``spacing``: root radius ``radius - tooth_depth``,
    ``teeth`` rectangular-ish teeth up to ``radius`` [m]. 2D if ``len(center) == 2``,
    else extruded along z over ``thickness``."""
    c = np.asarray(center, np.float64)
    dim = len(c)
    lo, hi = c - radius, c + radius
    if dim == 3:
        if thickness is None:
            raise SceneError("gear_points: a 3D gear needs thickness")
        lo[2], hi[2] = c[2] - thickness / 2, c[2] + thickness / 2
    p = _lattice_in_box(lo, hi, spacing)
    d = p[:, :2] - c[:2]
    r = np.linalg.norm(d, axis=1)
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]) * teeth / (2 * np.pi), 1.0)
    tooth = (ang < 0.5) & (r <= radius)
    keep = (r <= radius - tooth_depth) | tooth
    return p[keep]


def box_points(lo: Sequence[float], hi: Sequence[float], spacing: float) -> np.ndarray:
    """A solid box [lo, hi] sampled on a lattice of ``spacing`` (paddles, plates)."""
    return _lattice_in_box(np.asarray(lo, np.float64), np.asarray(hi, np.float64), spacing)
