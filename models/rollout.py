"""Autoregressive rollouts of the learned simulator and of the constant-velocity baseline."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from .case import FLUID, Case
from .gns import GNS

__all__ = ["rollout", "constant_velocity_rollout", "to_device"]


def to_device(batch: Mapping[str, torch.Tensor], device: torch.device | str
              ) -> dict[str, torch.Tensor]:
    """Every tensor of a collated batch on ``device``."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _unwrap(model: torch.nn.Module) -> GNS:
    return model.module if hasattr(model, "module") else model  # DDP


@torch.no_grad()
def rollout(model: torch.nn.Module, case: Case, batch: Mapping[str, torch.Tensor], steps: int,
            start: int | None = None) -> dict[str, torch.Tensor]:
    """Roll the network out for ``steps`` frames from the ground truth of a trajectory.

    Args:
        model: a :class:`~models.gns.GNS` (or DDP-wrapped).
        case: the case setup it was trained with.
        batch: collated trajectories (:class:`torchmix.io.TrajectoryDataset` samples
            through :func:`torchmix.io.collate_particles`): ``position`` [N, T, D],
            ``volume_fraction`` [N, T, K], ``particle_type`` [N], ``batch`` [N], ...
        steps: frames to predict (at most ``T - 1 - start``).
        start: index of the current frame of the initial history (default
            ``case.history``: frames ``0..history`` are given).

    Returns:
        ``position`` [N, steps, D] m and ``volume_fraction`` [N, steps, K] of frames
        ``start + 1 .. start + steps``; non-fluid particles follow the ground truth.
        With the ``"flux"`` head the network's positivity limiter is on (fractions
        stay in [0, 1] and per-phase volume is conserved).
    """
    net = _unwrap(model)
    conservative = net.config.phase_head == "flux"
    s0 = case.history if start is None else int(start)
    pos_all = batch["position"]
    T = pos_all.shape[1]
    steps = min(int(steps), T - 1 - s0)
    if s0 < case.history or steps < 1:
        raise ValueError(f"need history frames before start={s0} and at least one step "
                         f"(T={T}, history={case.history})")
    fluid = (batch["particle_type"] == FLUID)[:, None]
    hist = pos_all[:, s0 - case.history: s0 + 1].clone()
    alpha = batch["volume_fraction"][:, s0].clone()
    xs, als = [], []
    for k in range(steps):
        feats = case.features(hist, alpha, batch)
        # the flux head limits its fluxes given the current fractions (stay in [0, 1])
        acc, dal = net(**feats, alpha=alpha, dalpha_scale=case.dalpha_std)
        nxt = case.integrate(hist, acc)
        nxt = torch.where(fluid, nxt, pos_all[:, s0 + k + 1])
        alpha = case.update_alpha(alpha, dal, feats["phase_mask"], conservative)
        hist = torch.cat([hist[:, 1:], nxt[:, None]], 1)
        xs.append(nxt)
        als.append(alpha)
    return {"position": torch.stack(xs, 1), "volume_fraction": torch.stack(als, 1)}


@torch.no_grad()
def constant_velocity_rollout(batch: Mapping[str, torch.Tensor], steps: int, start: int
                              ) -> dict[str, torch.Tensor]:
    """Baseline: ``x_{t+1} = 2 x_t - x_{t-1}`` for fluid particles, fractions frozen."""
    pos_all = batch["position"]
    steps = min(int(steps), pos_all.shape[1] - 1 - start)
    fluid = (batch["particle_type"] == FLUID)[:, None]
    prev, cur = pos_all[:, start - 1], pos_all[:, start]
    alpha = batch["volume_fraction"][:, start]
    xs = []
    for k in range(steps):
        nxt = torch.where(fluid, 2 * cur - prev, pos_all[:, start + k + 1])
        prev, cur = cur, nxt
        xs.append(nxt)
    return {"position": torch.stack(xs, 1),
            "volume_fraction": alpha[:, None].expand(-1, steps, -1).clone()}
