"""Training the GNS on a torchmix dataset (``torchmix train --data DIR``).

On a CPU start with ``--preset tiny`` (a small network and a short validation; see
:data:`PRESETS`); ``--minutes M`` ends the run, final validation included, within about
M minutes.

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
import pickle
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from torchmix import io as tio
from torchmix.cli import nonnegative_float, nonnegative_int, positive_float, positive_int

from .case import FLUID, Case, dalpha_std_from_split
from .gns import GNS, PHASE_HEADS, GNSConfig
from .rollout import rollout, to_device

__all__ = ["build_parser", "train", "load_checkpoint", "loss_terms", "PRESETS", "TrainError",
           "CheckpointError"]

LOG_FIELDS = ("step", "epoch", "lr", "loss", "loss_acc", "loss_alpha", "grad_norm",
              "val_one_step", "val_rollout_mse", "seconds")


#: Named sets of defaults (``--preset NAME``); options given explicitly still win.
#: ``tiny``: a network and a validation small enough for a CPU (a few steps per second on
#: the quickstart data with 2 cores), for trying the pipeline out, not for results.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"latent": 32, "mlp_layers": 1, "mp_steps": 3, "max_neighbors": 32,
             "batch_size": 1, "steps": 2000, "val_every": 500, "ckpt_every": 500,
             "log_every": 20, "val_windows": 4, "val_trajectories": 1,
             "val_rollout_steps": 10, "lr": 1e-3, "lr_decay_steps": 2000.0},
}


class TrainError(ValueError):
    """A training run that cannot go as configured; the message says what to change."""


class CheckpointError(TrainError):
    """A checkpoint file that cannot be read (missing, truncated, not a GNS checkpoint)."""


def _preset_help() -> str:
    return "; ".join(f"{name}: " + ", ".join(f"--{k.replace('_', '-')} {v:g}"
                                               if isinstance(v, float) else
                                               f"--{k.replace('_', '-')} {v}"
                                               for k, v in d.items())
                     for name, d in PRESETS.items())


class _PresetParser(argparse.ArgumentParser):
    """An ArgumentParser whose ``--preset NAME`` replaces the defaults of the options it
    names before the command line is parsed (so explicit options override it)."""

    def parse_known_args(self, args=None, namespace=None):
        pre = argparse.ArgumentParser(add_help=False)
        pre.add_argument("--preset", choices=tuple(PRESETS), default=None)
        known, _ = pre.parse_known_args(args)
        if known.preset is not None:
            self.set_defaults(**PRESETS[known.preset])
        return super().parse_known_args(args, namespace)


def build_parser(prog: str = "torchmix train") -> argparse.ArgumentParser:
    p = _PresetParser(
        prog=prog,
        description="Train a GNS (encode-process-decode graph network) on a torchmix "
                    "dataset. Works on one device, or under torchrun with DDP. On a CPU "
                    f"start with `{prog} --data DIR --preset tiny --minutes 5`.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    pos, nonneg = positive_int, nonnegative_int
    p.add_argument("--data", required=True, help="dataset folder (metadata.json + splits)")
    p.add_argument("--out", default="runs/gns", help="run folder (checkpoints, logs)")
    p.add_argument("--preset", choices=tuple(PRESETS), default=None,
                   help="defaults for a purpose, overridden by explicit options; "
                        + _preset_help())
    p.add_argument("--steps", type=pos("1000"), default=100_000, help="total training steps")
    p.add_argument("--minutes", type=nonnegative_float("5"), default=0.0,
                   help="wall-clock budget: the run, its final validation included, ends "
                        "within about this many minutes with a checkpoint (0: off; "
                        "--resume continues)")
    p.add_argument("--batch-size", type=pos("2"), default=2, help="windows per step (per rank)")
    p.add_argument("--lr", type=positive_float("1e-4"), default=1e-4,
                   help="initial learning rate")
    p.add_argument("--lr-final", type=nonnegative_float("1e-6"), default=1e-6,
                   help="learning rate floor")
    p.add_argument("--lr-decay-steps", type=positive_float("1e5"), default=1e5,
                   help="steps over which (lr - lr_final) decays by 10x (exponential)")
    p.add_argument("--weight-decay", type=nonnegative_float("1e-8"), default=1e-8,
                   help="AdamW weight decay")
    p.add_argument("--clip-grad", type=nonnegative_float("1.0"), default=1.0,
                   help="max gradient norm (0: off)")
    p.add_argument("--noise-std", type=nonnegative_float("3e-4"), default=3e-4,
                   help="random-walk noise std on the last input position [m]")
    p.add_argument("--history", type=pos("5"), default=5, help="past velocities per node")
    p.add_argument("--radius", type=positive_float("0.02"), default=None,
                   help="graph radius [m] (default: metadata default_connectivity_radius)")
    p.add_argument("--max-neighbors", type=pos("64"), default=64, help="graph degree cap")
    p.add_argument("--latent", type=pos("128"), default=128, help="latent size")
    p.add_argument("--mlp-layers", type=pos("2"), default=2, help="hidden layers per MLP")
    p.add_argument("--mp-steps", type=pos("10"), default=10, help="message-passing steps")
    p.add_argument("--phase-head", choices=PHASE_HEADS, default="node",
                   help="fraction head: 'node' (free dalpha) or 'flux' (conservative)")
    p.add_argument("--alpha-weight", type=nonnegative_float("1.0"), default=1.0,
                   help="weight of the fraction loss against the acceleration loss")
    p.add_argument("--val-every", type=pos("1000"), default=1000,
                   help="validate every N steps")
    p.add_argument("--val-windows", type=pos("32"), default=32,
                   help="windows for one-step loss")
    p.add_argument("--val-trajectories", type=nonneg("4"), default=4,
                   help="rollout trajectories")
    p.add_argument("--val-rollout-steps", type=pos("20"), default=20, help="rollout length")
    p.add_argument("--ckpt-every", type=pos("1000"), default=1000,
                   help="checkpoint every N steps")
    p.add_argument("--log-every", type=pos("50"), default=50, help="log every N steps")
    p.add_argument("--seed", type=int, default=0, help="seed (batches, noise, weights)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--workers", type=nonneg("0"), default=0, help="DataLoader workers")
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
            raise TrainError(f"{n} training windows are fewer than one global batch of "
                             f"{batch * world}; lower --batch-size (to at most "
                             f"{max(n // world, 1)}) or generate more train trajectories")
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
             windows: int, trajectories: int, rollout_steps: int,
             deadline: float | None = None, min_rollouts: int = 1) -> dict[str, float]:
    """One-step loss on ``windows`` evenly spaced valid windows (no noise) and position
    MSE [m^2] of ``rollout_steps``-frame rollouts of the first valid trajectories.

    With a ``deadline`` (a ``time.perf_counter()`` value) it starts no further window or
    rollout once the deadline has passed, after at least one window and
    ``min_rollouts`` rollouts (a rollout is measured whole or not at all: a shorter one
    would not be comparable); ``val_windows`` / ``val_trajectories`` in the result say
    how many were measured and ``val_cut`` whether the deadline left some out (with no
    rollout ``val_rollout_mse`` is NaN)."""
    was = model.training
    model.eval()

    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    split = "valid" if tio.load_metadata(data)["splits"].get("valid", 0) else "train"
    wds = tio.WindowDataset(data, split, input_length=case.input_length, target_length=1)
    idx = np.unique(np.linspace(0, len(wds) - 1, min(windows, len(wds))).astype(int))
    tot, done, cut = 0.0, 0, False
    for i in idx:
        if done and late():
            cut = True
            break
        b = to_device(tio.collate_particles([wds[int(i)]]), device)
        la, lal = loss_terms(model, case, b)
        tot += float(la + lal)
        done += 1
    tds = tio.TrajectoryDataset(data, split)
    mses = []
    for i in range(min(trajectories, len(tds))):
        if len(mses) >= min_rollouts and late():
            cut = True
            break
        b = to_device(tio.collate_particles([tds[i]]), device)
        out = rollout(model, case, b, rollout_steps)
        S = out["position"].shape[1]
        gt = b["position"][:, case.history + 1: case.history + 1 + S]
        fluid = b["particle_type"] == FLUID
        mses.append(float(((out["position"] - gt) ** 2)[fluid].mean()))
    model.train(was)
    return {"val_one_step": tot / max(done, 1),
            "val_rollout_mse": float(np.mean(mses)) if mses else math.nan,
            "val_windows": done, "val_trajectories": len(mses), "val_cut": cut}


# ---------------------------------------------------------------------------------
# checkpoints and logs
# ---------------------------------------------------------------------------------
def _save(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


CHECKPOINT_KEYS = ("step", "model", "config", "case")


def read_checkpoint(path: str | os.PathLike, resumable: bool = False) -> dict[str, Any]:
    """The checkpoint dict of ``path`` (on the CPU); :class:`CheckpointError` naming the
    file and what to do if it is missing, truncated or not a GNS checkpoint (with
    ``resumable``: also if it lacks the optimizer state, as ``best.pt`` does)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found; give the best.pt or last.pt "
                              "of a `torchmix train` run (its --out folder)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile,
            ValueError) as e:
        raise CheckpointError(
            f"cannot read checkpoint {path} ({path.stat().st_size} bytes): it is truncated "
            f"or not a torch file ({type(e).__name__}: {e}). Use another checkpoint of the "
            "run (best.pt or last.pt), or delete it and train again (without --resume to "
            "start over)") from e
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(ck, dict) or k not in ck]
    if resumable and isinstance(ck, dict) and "optimizer" not in ck:
        missing.append("optimizer")
    if missing:
        raise CheckpointError(
            f"{path} is not a{' resumable' if resumable else ''} GNS checkpoint (no "
            f"{', '.join(missing)}); " + ("resume from the run's last.pt (best.pt holds the "
                                          "model only), or start over without --resume"
                                          if resumable else
                                          "give the best.pt or last.pt of a `torchmix "
                                          "train` run"))
    return ck


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu"
                    ) -> tuple[GNS, Case, dict[str, Any]]:
    """Model (eval mode, on ``device``), case and the raw checkpoint dict of ``path``."""
    ck = read_checkpoint(path)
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
def _out_of_time(t0: float, minutes: float, world: int, device: torch.device,
                 reserve: float = 0.0) -> bool:
    """True once ``minutes`` of wall time less ``reserve`` seconds (kept for the final
    validation) have passed since ``t0`` (all ranks agree)."""
    if minutes <= 0:
        return False
    late = time.perf_counter() - t0 + reserve > 60.0 * minutes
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
        ck = read_checkpoint(last, resumable=True)
        if int(ck["step"]) >= args.steps:
            raise TrainError(f"--resume: {last} is at step {int(ck['step'])}, not below "
                             f"--steps {args.steps}: nothing to train; raise --steps to "
                             "continue the run")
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
    budget = 60.0 * args.minutes
    deadline = t0 + budget if args.minutes > 0 else None
    val_seconds: float | None = None  # the last full validation's duration
    step = start
    last_row: dict[str, Any] = {}
    net.train()

    def reserve() -> float:
        """Seconds of the budget kept for the final validation: the last full one's
        duration, else an estimate from the training step's time (per window of the
        batch, a validation window costs about half of it and a rollout frame, which
        builds the graph of the whole scene, about twice), at most half the budget."""
        if args.minutes <= 0:
            return 0.0
        if val_seconds is not None:
            est = val_seconds
        else:
            per_window = (time.perf_counter() - t0) / max(step - start, 1) / args.batch_size
            est = per_window * (0.5 * args.val_windows
                                + 2.0 * args.val_trajectories * args.val_rollout_steps)
        return min(est, 0.5 * budget)

    def expected_total(kept: float) -> int:
        """Steps the run is expected to end at (the budget ends it early): the bar's
        total, so that its ETA is that of this run, not of --steps."""
        if args.minutes <= 0 or step == start:
            return args.steps
        rate = (step - start) / (time.perf_counter() - t0)
        left = max(budget - kept - (time.perf_counter() - t0), 0.0)
        return min(args.steps, step + int(rate * left))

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
        kept = reserve()
        if args.minutes > 0 and rank == 0:
            bar.total = max(expected_total(kept), step)
        bar.update(1)
        row = None
        final = step == args.steps or _out_of_time(t0, args.minutes, world, device, kept)
        if step % args.log_every == 0 or final:
            row = {"step": step, "epoch": sampler.epoch(step - 1),
                   "lr": opt.param_groups[0]["lr"], "loss": float(loss.detach()),
                   "loss_acc": float(loss_acc.detach()),
                   "loss_alpha": float(loss_alpha.detach()),
                   "grad_norm": float(gnorm), "seconds": time.perf_counter() - t0}
            bar.set_postfix(loss=f"{float(loss.detach()):.4g}")
        if step % args.val_every == 0 or final:
            if rank == 0:
                tv = time.perf_counter()
                # one rollout even past the deadline while there is no best.pt yet
                val = validate(model, case, args.data, device, args.val_windows,
                               args.val_trajectories, args.val_rollout_steps, deadline,
                               min_rollouts=int(math.isinf(best)))
                if not val["val_cut"]:
                    val_seconds = time.perf_counter() - tv
                else:
                    bar.write(f"validation at step {step} cut short by --minutes "
                              f"{args.minutes:g}: {val['val_windows']} windows and "
                              f"{val['val_trajectories']} rollouts measured")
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


def main(argv: list[str] | None = None, prog: str = "torchmix train") -> int:
    args = build_parser(prog).parse_args(argv)
    train(args)
    return 0
