"""Graph Network-based Simulator (Sanchez-Gonzalez et al. 2020) with multiphase heads.

Encode-process-decode in pure PyTorch:

* encoder: node MLP on the node features (+ a learned particle-type embedding), edge
  MLP on the edge features, both followed by LayerNorm;
* processor: ``message_passing_steps`` **unshared** interaction blocks; block m updates
  ``e_ji <- e_ji + LN(MLP_e[e_ji, h_i, h_j])`` then ``h_i <- h_i + LN(MLP_v[h_i,
  sum_j e_ji])`` (sum aggregation, residuals);
* decoder: node MLP -> normalised acceleration [N, D], and a phase head:

  - ``"node"``: node MLP -> normalised change of volume fractions [N, K] (free;
    the rollout clamps to [0, 1] and renormalises, which is *not* conservative);
  - ``"flux"`` (conservative): an edge MLP on ``[h_i, h_j, e_ji]`` gives a flux
    ``f_ji`` [K]; ``F_ji = (f(h_i, h_j, e) - f(h_j, h_i, e)) / 2`` is antisymmetric
    in (i, j), is projected to sum zero over the active phases, and is added to the
    target i and subtracted from the source j of every edge, so
    ``sum_i dalpha_ik = 0`` for every phase k exactly (for any edge set) and
    ``sum_k dalpha_ik = 0`` for every particle i.

    Positivity limiter (:func:`limit_fluxes`): when ``forward`` is given the current
    fractions ``alpha`` (and ``dalpha_scale``, the un-normalisation factor
    ``Case.dalpha_std``), the edge fluxes are limited so that no particle gives away
    more of a phase than it has ("outflow scaling", the positivity half of Zalesak's
    flux-corrected transport). Each phase-balanced edge flux is split into pairwise
    exchanges "phase k for phase l"; an exchange is scaled by
    ``min(r_(src, k), r_(dst, l))`` (the two particles that lose something in it),
    ``r_nk = min(1, alpha_nk / Q_nk)`` with ``Q_nk`` the total outflow of phase k
    from n. Every exchange stays phase-balanced, so ``sum_k alpha_ik`` stays 1; with
    every fraction >= 0 that also bounds each fraction by 1. The limited flux is
    still added to i and subtracted from j, so per-phase volume stays conserved
    exactly. (One factor per edge would be simpler, but with three or more phases a
    stray flux of a phase absent at both ends would freeze the whole edge: in pure
    regions nearly every edge.) The limiter is the identity (bitwise) wherever each
    particle's outflow of each phase fits within its fraction. It is part of the
    forward pass and differentiable (``clamp``/``minimum``/``where``), so training
    and rollouts can see the same limited prediction: :func:`models.rollout.rollout`
    passes ``alpha``; a training loss enables it by passing ``alpha=alpha,
    dalpha_scale=case.dalpha_std`` to the model (without ``alpha`` the raw fluxes are
    returned, as before). The conserved "volume" is ``sum_i alpha_ik`` (equal
    particle volumes, as everywhere in this head).

Edges follow :func:`torchmix.neighbors.radius_graph`: ``edge_index[0]`` = source j,
``edge_index[1]`` = target i, messages flow j -> i.

Published defaults: 10 message-passing steps, latent 128, MLPs with 2 hidden layers,
ReLU, particle-type embedding of size 16.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

__all__ = ["GNS", "GNSConfig", "MLP", "PHASE_HEADS", "limit_fluxes"]

PHASE_HEADS = ("node", "flux")


@dataclass
class GNSConfig:
    """Hyper-parameters of :class:`GNS` (stored in checkpoints).

    Attributes:
        node_in: node feature size (without the type embedding).
        edge_in: edge feature size.
        dim: D, spatial dimension (size of the acceleration output).
        phases: K, number of (padded) phases.
        latent: latent size of nodes and edges.
        mlp_layers: hidden layers per MLP.
        message_passing_steps: processor blocks (unshared weights).
        particle_types: number of particle types embedded.
        type_embedding: size of the particle-type embedding.
        phase_head: ``"node"`` or ``"flux"`` (conservative), see module docstring.
    """

    node_in: int
    edge_in: int
    dim: int
    phases: int
    latent: int = 128
    mlp_layers: int = 2
    message_passing_steps: int = 10
    particle_types: int = 3
    type_embedding: int = 16
    phase_head: str = "node"

    def to_dict(self) -> dict:
        return asdict(self)


def limit_fluxes(flux: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
                 alpha: torch.Tensor, scale: float | torch.Tensor = 1.0,
                 eps: float = 1e-12) -> torch.Tensor:
    """Limited edge fluxes [E, K] that keep every fraction non-negative.

    Edge e carries ``scale * flux[e]`` [K] of fraction (``scale > 0``), added to
    ``dst[e]`` and taken from ``src[e]``: a positive component leaves the source, a
    negative one leaves the target. ``Q_nk`` is the total outflow of phase k from
    particle n and ``r_nk = min(1, max(alpha_nk, 0) / Q_nk)``. A phase-balanced flux
    (``sum_k flux_ek = 0``) is the sum of the exchanges ``w_kl = P_k N_l / S``
    (``P``, ``N`` its positive and negative parts, ``S = sum_k P_k``): the target
    gains k and loses l. Exchange (k, l) is scaled by ``min(r_(src, k), r_(dst, l))``.
    Afterwards the outflow of phase k from n is at most ``r_nk Q_nk <= alpha_nk`` and
    inflows stay inflows, so ``alpha + dalpha >= 0`` (a particle already below 0
    loses nothing more; a component is scaled down, never reversed, and is exactly 0
    where the losing end has nothing); each exchange is phase-balanced, so the sum
    over phases of a balanced flux stays 0 (to rounding), and the limited flux is
    still added to the target and taken from the source, so per-phase volume is
    conserved. Edges where no exchange is cut keep ``flux`` bitwise, so the limiter
    is the identity where every particle's outflow of each phase fits within its
    fraction.

    Args:
        flux: [E, K] phase-balanced edge fluxes (``scale * flux`` in fraction units).
        src, dst: [E] int64 source j and target i of each edge.
        alpha: [N, K] current volume fractions.
        scale: positive un-normalisation factor of ``flux`` (``Case.dalpha_std``).
        eps: floor of ``Q`` in the division (keeps gradients finite; it does not
            loosen the bound, ``alpha / max(Q, eps) * Q <= alpha``).

    Differentiable, works for several graphs concatenated (edges never cross graphs)
    and on any device; memory ``E * K * K``.
    """
    P, N = flux.clamp(min=0), (-flux).clamp(min=0)
    Q = torch.zeros_like(alpha, dtype=flux.dtype)
    Q.index_add_(0, src, P * scale).index_add_(0, dst, N * scale)  # outflow per phase
    r = (alpha.to(flux.dtype).clamp(min=0) / Q.clamp(min=eps)).clamp(max=1.0)
    S = P.sum(-1, keepdim=True)
    w = P[:, :, None] * (N / torch.where(S > 0, S, torch.ones_like(S)))[:, None, :]
    keep = torch.minimum(r[src][:, :, None], r[dst][:, None, :])  # [E, K (gain), K (loss)]
    wk = w * keep
    lim = wk.sum(2) - wk.sum(1)  # one of the two is exactly 0 per phase: signs kept
    free = ((keep == 1) | (w == 0)).flatten(1).all(-1, keepdim=True)
    return torch.where(free, flux, lim)  # bitwise identity where nothing is cut


class MLP(nn.Sequential):
    """``hidden_layers`` Linear+ReLU layers of width ``latent``, a linear output layer,
    and an optional LayerNorm on the output."""

    def __init__(self, n_in: int, latent: int, n_out: int, hidden_layers: int,
                 layer_norm: bool = True) -> None:
        layers: list[nn.Module] = []
        width = n_in
        for _ in range(hidden_layers):
            layers += [nn.Linear(width, latent), nn.ReLU()]
            width = latent
        layers.append(nn.Linear(width, n_out))
        if layer_norm:
            layers.append(nn.LayerNorm(n_out))
        super().__init__(*layers)


class _Block(nn.Module):
    """One interaction block (edge update, sum aggregation at targets, node update)."""

    def __init__(self, latent: int, layers: int) -> None:
        super().__init__()
        self.edge = MLP(3 * latent, latent, latent, layers)
        self.node = MLP(2 * latent, latent, latent, layers)

    def forward(self, h: torch.Tensor, e: torch.Tensor, src: torch.Tensor, dst: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        e = e + self.edge(torch.cat([e, h[dst], h[src]], -1))
        agg = torch.zeros_like(h).index_add_(0, dst, e)
        h = h + self.node(torch.cat([h, agg], -1))
        return h, e


class GNS(nn.Module):
    """The learned simulator's network: features -> (normalised acceleration, dalpha).

    ``forward(node_x, particle_type, edge_index, edge_x, phase_mask)``:

    Args:
        node_x: node features [N, node_in].
        particle_type: [N] int64 (0 fluid, 1 wall, 2 moving wall).
        edge_index: [2, E] int64, row 0 source j, row 1 target i.
        edge_x: edge features [E, edge_in] (of edge j -> i).
        phase_mask: [N, K] 1 for the phases present in the particle's scene, else 0.
        alpha: optional [N, K] current volume fractions; with the ``"flux"`` head the
            positivity limiter (:func:`limit_fluxes`) is applied to the edge fluxes
            (ignored by the ``"node"`` head, which the rollout clamps instead).
        dalpha_scale: the factor turning the normalised ``dalpha`` into a fraction
            change (``Case.dalpha_std``), used by the limiter.

    Returns:
        ``acc`` [N, D] normalised acceleration; ``dalpha`` [N, K] normalised change of
        volume fractions (zero on masked phases; the ``"flux"`` head also conserves
        ``sum_i dalpha_ik = 0`` and ``sum_k dalpha_ik = 0``, and with ``alpha`` keeps
        ``alpha + dalpha * dalpha_scale`` in [0, 1]).
    """

    def __init__(self, config: GNSConfig) -> None:
        super().__init__()
        if config.phase_head not in PHASE_HEADS:
            raise ValueError(
                f"phase_head={config.phase_head!r}; choose one of {', '.join(PHASE_HEADS)}"
            )
        self.config = c = config
        L, n = c.latent, c.mlp_layers
        self.type_embedding = nn.Embedding(c.particle_types, c.type_embedding)
        self.node_encoder = MLP(c.node_in + c.type_embedding, L, L, n)
        self.edge_encoder = MLP(c.edge_in, L, L, n)
        self.blocks = nn.ModuleList(_Block(L, n) for _ in range(c.message_passing_steps))
        self.acc_decoder = MLP(L, L, c.dim, n, layer_norm=False)
        if c.phase_head == "node":
            self.alpha_decoder = MLP(L, L, c.phases, n, layer_norm=False)
        else:
            self.flux_decoder = MLP(3 * L, L, c.phases, n, layer_norm=False)

    def forward(self, node_x: torch.Tensor, particle_type: torch.Tensor,
                edge_index: torch.Tensor, edge_x: torch.Tensor, phase_mask: torch.Tensor,
                alpha: torch.Tensor | None = None, dalpha_scale: float | torch.Tensor = 1.0
                ) -> tuple[torch.Tensor, torch.Tensor]:
        src, dst = edge_index[0], edge_index[1]
        h = self.node_encoder(torch.cat([node_x, self.type_embedding(particle_type)], -1))
        e = self.edge_encoder(edge_x)
        for block in self.blocks:
            h, e = block(h, e, src, dst)
        acc = self.acc_decoder(h)
        if self.config.phase_head == "node":
            return acc, self.alpha_decoder(h) * phase_mask
        return acc, self._fluxes(h, e, src, dst, phase_mask, alpha, dalpha_scale)

    def _fluxes(self, h: torch.Tensor, e: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
                phase_mask: torch.Tensor, alpha: torch.Tensor | None = None,
                scale: float | torch.Tensor = 1.0) -> torch.Tensor:
        """Conservative dalpha [N, K] from antisymmetric, phase-balanced edge fluxes
        (limited to keep ``alpha`` in [0, 1] when ``alpha`` is given)."""
        hi, hj = h[dst], h[src]
        f = 0.5 * (self.flux_decoder(torch.cat([hi, hj, e], -1))
                   - self.flux_decoder(torch.cat([hj, hi, e], -1)))  # [E, K], odd in (i, j)
        m = phase_mask[dst] * phase_mask[src]  # phases present at both ends
        f = f * m
        f = f - m * (f.sum(-1, keepdim=True) / m.sum(-1, keepdim=True).clamp(min=1.0))
        if alpha is not None:
            f = limit_fluxes(f, src, dst, alpha, scale)
        out = torch.zeros(h.shape[0], f.shape[1], dtype=f.dtype, device=f.device)
        out.index_add_(0, dst, f)
        out.index_add_(0, src, -f)
        return out
