"""A kinematic rigid body driven by a pose you set: the motion of a body whose velocity
is commanded step by step (a robot's closed loop), instead of a fixed function of time.

:class:`CommandedMotion` is a motion for :class:`torchmix.bodies.RigidBody` (it has the
``evaluate(x0, t)`` of :class:`~torchmix.bodies.Keyframes`). Between two commands the
body moves at the last commanded velocity and angular velocity; :meth:`command` at time
``t_k`` takes the pose reached at ``t_k`` and starts a new segment::

    p(t)     = p_k + v_k (t - t_k)                    reference point [m]
    theta(t) = theta_k + omega_k (t - t_k)            angle [rad] about ``axis``
    x(t)     = p(t) + R(theta(t) - theta_0) (x0 - p_0)
    v_x(t)   = v_k + omega_k axis x (x(t) - p(t))

(``x0`` are the body's points in world coordinates at pose ``(p_0, theta_0)``.) The
motion is evaluated from device tensors that :meth:`command` updates in place, so the
solver's per-step body placement (and a CUDA graph captured of it, see
:mod:`torchmix.batch`) sees each new command without a rebuild. The pose is integrated
on the host in float64 (:meth:`pose_at`): commands and the evaluated motion agree.

A scene holding such a body is stateful: :meth:`reset` before reusing it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from .scene import SceneError

__all__ = ["CommandedMotion"]


def _pad3(v) -> np.ndarray:
    out = np.zeros(3)
    v = np.asarray(v, np.float64).reshape(-1)
    out[: len(v)] = v
    return out


class CommandedMotion:
    """Rigid motion from step-by-step velocity commands (see the module docstring).

    Args:
        position: the reference point [m] (D entries) at the body's initial pose.
        angle: the initial angle [rad] (default 0).
        axis: rotation axis (3-vector; 2D bodies turn in the xy-plane about (0, 0, 1),
            counter-clockwise for positive omega).
    """

    def __init__(self, position: Sequence[float], angle: float = 0.0,
                 axis: Sequence[float] = (0.0, 0.0, 1.0)) -> None:
        n = np.asarray(axis, np.float64)
        if n.shape != (3,) or not np.linalg.norm(n) > 0:
            raise SceneError(f"CommandedMotion.axis must be a non-zero 3-vector, got {axis}")
        p = np.asarray(position, np.float64).reshape(-1)
        if len(p) not in (2, 3) or not np.isfinite(p).all() or not math.isfinite(angle):
            raise SceneError("CommandedMotion.position needs 2 or 3 finite entries and a "
                             f"finite angle, got {position}, {angle}")
        self.dim = len(p)
        self.axis = n / np.linalg.norm(n)
        self.p0 = _pad3(p)
        self.theta0 = float(angle)
        self._dev: dict[str, torch.Tensor] = {}  # the segment, per device
        self._const: dict[str, torch.Tensor] = {}  # p_0, axis, theta_0 per device
        self.reset()

    # -- host side --------------------------------------------------------------
    def reset(self) -> None:
        """Back to the initial pose at rest, with the segment starting at t = 0."""
        self._seg = np.zeros(9)  # t_k, p_k (3), theta_k, v_k (3), omega_k
        self._seg[1:4] = self.p0
        self._seg[4] = self.theta0
        self._push()

    def pose_at(self, t: float) -> tuple[np.ndarray, float, np.ndarray, float]:
        """Reference point [D], angle, velocity [D] and angular velocity at time ``t``
        [s] (t >= the last command's time)."""
        s = self._seg
        dt = float(t) - s[0]
        p = s[1:4] + s[5:8] * dt
        return p[: self.dim].copy(), float(s[4] + s[8] * dt), s[5:8][: self.dim].copy(), \
            float(s[8])

    def command(self, t: float, velocity: Sequence[float], omega: float) -> None:
        """From time ``t`` [s] on, move the reference point at ``velocity`` [m/s] (D
        entries) and turn at ``omega`` [rad/s]; the pose is the one reached at ``t``."""
        v = _pad3(velocity)
        if not (np.isfinite(v).all() and math.isfinite(float(omega))):
            raise SceneError(f"CommandedMotion.command: non-finite command {velocity}, "
                             f"{omega}")
        p, theta, _, _ = self.pose_at(t)
        self._seg = np.concatenate([[float(t)], _pad3(p), [theta], v, [float(omega)]])
        self._push()

    def _push(self) -> None:
        host = torch.from_numpy(self._seg.copy())
        for tensor in self._dev.values():
            tensor.copy_(host)

    # -- device side ------------------------------------------------------------
    def _tensor(self, device: torch.device) -> torch.Tensor:
        key = str(device)
        tensor = self._dev.get(key)
        if tensor is None:
            tensor = self._dev[key] = torch.tensor(self._seg, dtype=torch.float64,
                                                   device=device)
            self._const[key] = torch.tensor(
                np.concatenate([self.p0, self.axis, [self.theta0]]), dtype=torch.float64,
                device=device)
        return tensor

    def evaluate(self, x0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and velocities [n, 3] at time ``t`` of body points ``x0`` [n, 3]."""
        dt = x0.dtype
        s = self._tensor(x0.device)
        c = self._const[str(x0.device)]
        p0, n, th0 = c[0:3], c[3:6], c[6]
        tau = t.to(device=x0.device, dtype=torch.float64).reshape(()) - s[0]
        p = s[1:4] + s[5:8] * tau
        th = s[4] + s[8] * tau - th0
        r = x0.to(torch.float64) - p0
        cos, sin = torch.cos(th), torch.sin(th)
        rot = r * cos + torch.cross(n.expand_as(r), r, dim=1) * sin \
            + n * (r @ n)[:, None] * (1 - cos)
        x = p + rot
        v = s[5:8] + torch.cross((n * s[8]).expand_as(rot), rot, dim=1)
        return x.to(dt), v.to(dt)
