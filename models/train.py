"""Training the GNS on a torchmix dataset (``python -m models train --data DIR``).

Reproducibility: the batch of step s and its noise depend only on ``(seed, s)`` (a
per-epoch permutation drawn from ``seed + epoch``; noise from a generator seeded with
``seed * 1_000_003 + s``), and checkpoints hold the model, optimizer and scheduler, so
a resumed run (``--resume``) continues exactly as the uninterrupted run would (bitwise
on CPU with ``--workers`` any value; CUDA scatter-adds are not bitwise deterministic).

Multi-GPU: run the same command under ``torchrun --nproc-per-node G``; with
``WORLD_SIZE > 1`` each rank trains on its own part of every global batch
(``--batch-size`` per rank) with DistributedDataParallel, and rank 0 validates,
logs and writes checkpoints.

Files in ``--out``: ``last.pt`` (every ``--ckpt-every`` steps and at the end),
``best.pt`` (lowest validation rollout MSE; the model without the optimizer),
``log.csv``, ``config.json``, and TensorBoard events when the ``tensorboard`` package is installed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from torchmix import io as tio

from .case import FLUID, Case, dalpha_std_from_split
from .gns import GNS, PHASE_HEADS, GNSConfig
from .rollout import rollout, to_device

__all__ = ["build_parser", "train", "load_checkpoint", "loss_terms"]

LOG_FIELDS = ("step", "epoch", "lr", "loss", "loss_acc", "loss_alpha", "grad_norm",
              "val_one_step", "val_rollout_mse", "seconds")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m models train",
        description="Train a GNS (encode-process-decode graph network) on a torchmix "
                    "dataset. Works on one device, or under torchrun with DDP.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--data", required=True, help="dataset folder (metadata.json + splits)")
    p.add_argument("--out", default="runs/gns", help="run folder (checkpoints, logs)")
    p.add_argument("--steps", type=int, default=100_000, help="total training steps")
    p.add_argument("--minutes", type=float, default=0.0,
                   help="wall-clock budget: after this many minutes validate, checkpoint "
                        "and stop (0: off; --resume continues)")
    p.add_argument("--batch-size", type=int, default=2, help="windows per step (per rank)")
    p.add_argument("--lr", type=float, default=1e-4, help="initial learning rate")
    p.add_argument("--lr-final", type=float, default=1e-6, help="learning rate floor")
    p.add_argument("--lr-decay-steps", type=float, default=1e5,
                   help="steps over which (lr - lr_final) decays by 10x (exponential)")
    p.add_argument("--weight-decay", type=float, default=1e-8, help="AdamW weight decay")
    p.add_argument("--clip-grad", type=float, default=1.0, help="max gradient norm (0: off)")
    p.add_argument("--noise-std", type=float, default=3e-4,
                   help="random-walk noise std on the last input position [m]")
    p.add_argument("--history", type=int, default=5, help="past velocities per node")
    p.add_argument("--radius", type=float, default=None,
                   help="graph radius [m] (default: metadata default_connectivity_radius)")
    p.add_argument("--max-neighbors", type=int, default=64, help="graph degree cap")
    p.add_argument("--latent", type=int, default=128, help="latent size")
    p.add_argument("--mlp-layers", type=int, default=2, help="hidden layers per MLP")
    p.add_argument("--mp-steps", type=int, default=10, help="message-passing steps")
    p.add_argument("--phase-head", choices=PHASE_HEADS, default="node",
                   help="fraction head: 'node' (free dalpha) or 'flux' (conservative)")
    p.add_argument("--alpha-weight", type=float, default=1.0,
                   help="weight of the fraction loss against the acceleration loss")
    p.add_argument("--val-every", type=int, default=1000, help="validate every N steps")
    p.add_argument("--val-windows", type=int, default=32, help="windows for one-step loss")
    p.add_argument("--val-trajectories", type=int, default=4, help="rollout trajectories")
    p.add_argument("--val-rollout-steps", type=int, default=20, help="rollout length")
    p.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint every N steps")
    p.add_argument("--log-every", type=int, default=50, help="log every N steps")
    p.add_argument("--seed", type=int, default=0, help="seed (batches, noise, weights)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


# ---------------------------------------------------------------------------------
# distributed helpers
# ---------------------------------------------------------------------------------
def _dist_env() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def _device(spec: str, local_rank: int, world: int) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(spec)
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", local_rank)
    elif dev.type == "cuda" and dev.index is None:  # set_device needs an index
        dev = torch.device("cuda", torch.cuda.current_device())
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return dev


class StepSampler(Sampler[list[int]]):
    """Batches of window indices for steps ``start..stop-1`` of one rank.

    Step s of epoch ``e = s // steps_per_epoch`` takes, from the permutation drawn
    with seed ``seed + e``, the ``world * batch`` windows of that step; rank r keeps
    its ``batch`` of them (the last incomplete global batch of an epoch is dropped).
    """

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int,
                 world: int = 1, rank: int = 0) -> None:
        self.n, self.batch, self.seed = n, batch, seed
        self.start, self.stop, self.world, self.rank = start, stop, world, rank
        self.per_epoch = n // (batch * world)
        if self.per_epoch < 1:
            raise ValueError(f"{n} windows are fewer than one global batch of "
                             f"{batch * world}; lower --batch-size")
        self._perm: tuple[int, torch.Tensor] | None = None

    def epoch(self, step: int) -> int:
        return step // self.per_epoch

    def indices(self, step: int) -> list[int]:
        e = self.epoch(step)
        if self._perm is None or self._perm[0] != e:
            g = torch.Generator().manual_seed(self.seed + e)
            self._perm = (e, torch.randperm(self.n, generator=g))
        k = (step % self.per_epoch) * self.batch * self.world + self.rank * self.batch
        return self._perm[1][k: k + self.batch].tolist()

    def __iter__(self):
        for s in range(self.start, self.stop):
            yield self.indices(s)

    def __len__(self) -> int:
        return max(self.stop - self.start, 0)


# ---------------------------------------------------------------------------------
# loss
# ---------------------------------------------------------------------------------
def loss_terms(model: torch.nn.Module, case: Case, batch: dict[str, torch.Tensor],
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Acceleration and fraction MSE (normalised units, fluid particles) of one batch of
    windows; with a ``generator`` random-walk noise is added to the inputs (training)."""
    pos = batch["position"]
    target = batch["target_position"][:, 0]
    alpha = batch["volume_fraction"][:, -1]
    target_alpha = batch["target_volume_fraction"][:, 0]
    if generator is not None and case.noise_std > 0:
        noise = case.random_walk_noise(pos, batch["particle_type"], generator)
        pos = pos + noise
        target = target + noise[:, -1]  # GNS: the target velocity absorbs the noise
    feats = case.features(pos, alpha, batch)
    acc, dal = model(**feats, alpha=alpha, dalpha_scale=case.dalpha_std)  # flux limiter
    acc_t, dal_t = case.targets(pos, target, alpha, target_alpha)
    fluid = batch["particle_type"] == FLUID
    loss_acc = ((acc - acc_t) ** 2)[fluid].mean()
    mask = feats["phase_mask"][fluid]
    loss_alpha = (((dal - dal_t) ** 2)[fluid] * mask).sum() / mask.sum().clamp(min=1.0)
    return loss_acc, loss_alpha


@torch.no_grad()
def validate(model: torch.nn.Module, case: Case, data: str, device: torch.device,
             windows: int, trajectories: int, rollout_steps: int) -> dict[str, float]:
    """One-step loss on ``windows`` evenly spaced valid windows (no noise) and position
    MSE [m^2] of ``rollout_steps``-frame rollouts of the first valid trajectories."""
    was = model.training
    model.eval()
    split = "valid" if tio.load_metadata(data)["splits"].get("valid", 0) else "train"
    wds = tio.WindowDataset(data, split, input_length=case.input_length, target_length=1)
    idx = np.unique(np.linspace(0, len(wds) - 1, min(windows, len(wds))).astype(int))
    tot = 0.0
    for i in idx:
        b = to_device(tio.collate_particles([wds[int(i)]]), device)
        la, lal = loss_terms(model, case, b)
        tot += float(la + lal)
    tds = tio.TrajectoryDataset(data, split)
    mses = []
    for i in range(min(trajectories, len(tds))):
        b = to_device(tio.collate_particles([tds[i]]), device)
        out = rollout(model, case, b, rollout_steps)
        S = out["position"].shape[1]
        gt = b["position"][:, case.history + 1: case.history + 1 + S]
        fluid = b["particle_type"] == FLUID
        mses.append(float(((out["position"] - gt) ** 2)[fluid].mean()))
    model.train(was)
    return {"val_one_step": tot / max(len(idx), 1),
            "val_rollout_mse": float(np.mean(mses)) if mses else math.nan}


# ---------------------------------------------------------------------------------
# checkpoints and logs
# ---------------------------------------------------------------------------------
def _save(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu"
                    ) -> tuple[GNS, Case, dict[str, Any]]:
    """Model (eval mode, on ``device``), case and the raw checkpoint dict of ``path``."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = GNS(GNSConfig(**ck["config"]))
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), Case.from_dict(ck["case"]), ck


class _Log:
    """CSV log (plus TensorBoard if installed); on resume rows after the checkpoint's
    step are dropped so that the log matches the continued run."""

    def __init__(self, out: Path, resume_step: int | None) -> None:
        self.path = out / "log.csv"
        rows = []
        if resume_step is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, LOG_FIELDS)
            w.writeheader()
            w.writerows(rows)
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=resume_step)
        except Exception:  # noqa: BLE001 - tensorboard is optional
            self.tb = None

    def write(self, row: dict[str, Any]) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow({k: row.get(k, "") for k in LOG_FIELDS})
        if self.tb is not None:
            for k, v in row.items():
                if k not in ("step", "epoch") and isinstance(v, float) and math.isfinite(v):
                    self.tb.add_scalar(k, v, int(row["step"]))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _lr_lambda(lr: float, lr_final: float, decay_steps: float):
    def f(step: int) -> float:
        return (lr_final + (lr - lr_final) * 0.1 ** (step / decay_steps)) / lr
    return f


# ---------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------
def _out_of_time(t0: float, minutes: float, world: int, device: torch.device) -> bool:
    """True once ``minutes`` of wall time have passed since ``t0`` (all ranks agree)."""
    if minutes <= 0:
        return False
    late = time.perf_counter() - t0 > 60.0 * minutes
    if world > 1:
        import torch.distributed as dist

        flag = torch.tensor([float(late)], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        late = bool(flag.item() > 0)
    return late


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train as configured by :func:`build_parser`'s arguments; returns the last losses."""
    from tqdm import tqdm

    world, rank, local_rank = _dist_env()
    device = _device(args.device, local_rank, world)
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    out = Path(args.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    meta = tio.load_metadata(args.data)
    last = out / "last.pt"
    ck = None
    if args.resume and last.exists():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        case = Case.from_dict(ck["case"])
        config = GNSConfig(**ck["config"])
    else:
        if args.resume and rank == 0:
            print(f"--resume: {last} not found, starting a new run")
        case = Case.from_metadata(meta, dalpha_std_from_split(args.data, "train"),
                                  history=args.history, noise_std=args.noise_std,
                                  radius=args.radius, max_num_neighbors=args.max_neighbors)
        config = GNSConfig(node_in=case.node_in, edge_in=case.edge_in, dim=case.dim,
                           phases=case.phases, latent=args.latent, mlp_layers=args.mlp_layers,
                           message_passing_steps=args.mp_steps, phase_head=args.phase_head)
    torch.manual_seed(args.seed)
    model = GNS(config).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, _lr_lambda(args.lr, args.lr_final, args.lr_decay_steps))
    start, best = 0, math.inf
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start, best = int(ck["step"]), float(ck["best"])
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)
    ds = tio.WindowDataset(args.data, "train", input_length=case.input_length,
                           target_length=1)
    sampler = StepSampler(len(ds), args.batch_size, args.seed, start, args.steps, world, rank)
    loader = DataLoader(ds, batch_sampler=sampler, collate_fn=tio.collate_particles,
                        num_workers=args.workers)
    log = _Log(out, start if ck is not None else None) if rank == 0 else None
    if rank == 0:
        tio.atomic_write_text(out / "config.json", json.dumps(
            {"args": vars(args), "config": config.to_dict(), "case": case.to_dict(),
             "world_size": world, "device": str(device)}, indent=1, default=str) + "\n")

    def checkpoint(step: int, path: Path, resumable: bool = True) -> None:
        # best.pt holds the model only (a third of last.pt's size: AdamW keeps two
        # moments per weight); resuming reads last.pt
        _save(path, {"step": step, "model": model.state_dict(),
                     **({"optimizer": opt.state_dict(), "scheduler": sched.state_dict()}
                        if resumable else {}),
                     "config": config.to_dict(),
                     "case": case.to_dict(), "best": best, "args": vars(args),
                     "dataset": {"case": meta.get("case"), "dim": meta["dim"],
                                 "frame_dt": meta["frame_dt"],
                                 "write_every": meta["write_every"]}})

    bar = tqdm(total=args.steps, initial=start, disable=args.no_progress or rank != 0,
               desc="train", dynamic_ncols=True)
    t0 = time.perf_counter()
    step = start
    last_row: dict[str, Any] = {}
    net.train()
    for batch in loader:
        batch = to_device(batch, device)
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + step)
        loss_acc, loss_alpha = loss_terms(net, case, batch, gen)
        loss = loss_acc + args.alpha_weight * loss_alpha
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = (torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad)
                 if args.clip_grad > 0 else torch.zeros(()))
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        row = None
        final = step == args.steps or _out_of_time(t0, args.minutes, world, device)
        if step % args.log_every == 0 or final:
            row = {"step": step, "epoch": sampler.epoch(step - 1),
                   "lr": opt.param_groups[0]["lr"], "loss": float(loss.detach()),
                   "loss_acc": float(loss_acc.detach()),
                   "loss_alpha": float(loss_alpha.detach()),
                   "grad_norm": float(gnorm), "seconds": time.perf_counter() - t0}
            bar.set_postfix(loss=f"{float(loss.detach()):.4g}")
        if step % args.val_every == 0 or final:
            if rank == 0:
                val = validate(model, case, args.data, device, args.val_windows,
                               args.val_trajectories, args.val_rollout_steps)
                row = {**(row or {"step": step, "epoch": sampler.epoch(step - 1),
                                  "lr": opt.param_groups[0]["lr"],
                                  "seconds": time.perf_counter() - t0}), **val}
                if val["val_rollout_mse"] < best:
                    best = val["val_rollout_mse"]
                    checkpoint(step, out / "best.pt", resumable=False)
            if world > 1:
                torch.distributed.barrier()
        if row is not None and rank == 0:
            log.write(row)
            last_row = row
        if rank == 0 and (step % args.ckpt_every == 0 or final):
            checkpoint(step, last)
        if final:
            break
    bar.close()
    if log is not None:
        log.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return {"step": step, **last_row}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    train(args)
    return 0
