"""Recover Cm, Dm and the heavy phase's density from a target trajectory by gradient descent.

A small 2D two-phase dam break (float64, CPU) is run once with the true parameters to
make the target; then a ``torchmix.Simulator`` starting from wrong values is fitted by
Adam (one learning rate per parameter, scaled to its magnitude), backpropagating
through the whole rollout (with gradient checkpointing over steps). Prints the
recovered values against the truth.

    python examples/calibrate.py            # about a minute on one CPU core
    python examples/calibrate.py --device cuda
    python examples/calibrate.py --iterations 3 --frames 2 --every 2 --tolerance 1  # a check

Exit status 0 when every recovered value is within ``--tolerance`` (relative) of the
truth.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import torchmix as tm
from torchmix.cli import positive_float, positive_int

TRUE = {"Cm": 0.02, "Dm": 0.004, "rho_heavy": 1300.0}
GUESS = {"Cm": 0.012, "Dm": 0.007, "rho_heavy": 1150.0}


def make_scene() -> tm.Scene:
    return tm.scenes.dam_break(dim=2, spacing=0.04, densities=(1000.0, TRUE["rho_heavy"]),
                               Cm=TRUE["Cm"], Dm=TRUE["Dm"])


def initial_state(scene: tm.Scene, device: str) -> tm.State:
    """The column with a smoothly varying mixture, so both separation (Cm) and
    diffusion (Dm) change the fractions from the first step on."""
    s = scene.initial_state(device=device, dtype=torch.float64)
    x = s.x[: s.active_count]
    lo, hi = x.min(0).values, x.max(0).values
    u = (x - lo) / (hi - lo)
    a = 0.5 + 0.35 * torch.sin(2 * math.pi * u[:, 0]) * torch.cos(math.pi * u[:, 1])
    alpha = s.alpha.clone()
    alpha[: s.active_count] = torch.stack([a, 1 - a], 1)
    return s.replace(alpha=alpha)


def values(sim: tm.Simulator) -> list[float]:
    return [float(sim.Cm.detach()), float(sim.Dm.detach()), float(sim.densities[1].detach())]


def trajectory(sim: tm.Simulator, s: tm.State, frames: int, every: int, checkpoint: bool):
    out = []
    for _ in range(frames):
        s = sim(s, steps=every, checkpoint=checkpoint)
        out.append(s)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--iterations", type=positive_int("60"), default=60,
                    help="gradient descent iterations")
    ap.add_argument("--frames", type=positive_int("6"), default=6, help="target frames")
    ap.add_argument("--every", type=positive_int("5"), default=5,
                    help="steps between target frames")
    ap.add_argument("--lr", type=positive_float("0.08"), default=0.08,
                    help="Adam step, relative to each parameter's magnitude")
    ap.add_argument("--tolerance", type=positive_float("0.05"), default=0.05,
                    help="relative error of every recovered value for exit status 0")
    a = ap.parse_args(argv)

    scene = make_scene()
    s0 = initial_state(scene, a.device)
    with torch.no_grad():
        target = trajectory(tm.Simulator(scene), s0, a.frames, a.every, False)
    n = s0.active_count
    print(f"scene: 2D dam break, {n} particles, 2 phases, dt {scene.dt * 1e3:.2f} ms, "
          f"{a.frames} x {a.every} steps, device {a.device}")

    sim = tm.Simulator(scene)
    with torch.no_grad():  # start from the wrong values
        sim.Cm.fill_(GUESS["Cm"])
        sim.Dm.fill_(GUESS["Dm"])
        sim.densities[1] = GUESS["rho_heavy"]
    for p in (sim.viscosity, sim.gravity):
        p.requires_grad_(False)
    # Adam moves each parameter by ~lr per iteration: scale lr to each magnitude
    opt = torch.optim.Adam([
        {"params": [sim.Cm], "lr": a.lr * GUESS["Cm"]},
        {"params": [sim.Dm], "lr": a.lr * GUESS["Dm"]},
        {"params": [sim.densities], "lr": a.lr * GUESS["rho_heavy"]},
    ])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.iterations)
    sx = scene.spacing
    t0 = time.perf_counter()
    for it in range(a.iterations):
        pred = trajectory(sim, s0, a.frames, a.every, True)
        loss = sum(
            ((p.alpha[:n] - q.alpha[:n]) ** 2).mean() / 1e-4
            + ((p.x[:n] - q.x[:n]) ** 2).mean() / (0.01 * sx) ** 2
            for p, q in zip(pred, target, strict=True)
        ) / a.frames
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if it % 10 == 0 or it == a.iterations - 1:
            v = values(sim)
            print(f"iter {it:3d}  loss {loss.item():.3e}  Cm {v[0]:.5f}  Dm {v[1]:.5f}  "
                  f"rho_heavy {v[2]:.1f}")
    v = values(sim)
    print(f"\n{a.iterations} iterations in {time.perf_counter() - t0:.1f} s")
    print(f"{'parameter':<10} {'truth':>10} {'start':>10} {'recovered':>10} {'error':>8}")
    worst = 0.0
    for name, got in zip(("Cm", "Dm", "rho_heavy"), v, strict=True):
        err = abs(got - TRUE[name]) / TRUE[name]
        worst = max(worst, err)
        print(f"{name:<10} {TRUE[name]:>10.5g} {GUESS[name]:>10.5g} {got:>10.5g} "
              f"{100 * err:>7.2f}%")
    return 0 if worst < a.tolerance else 1


if __name__ == "__main__":
    raise SystemExit(main())
