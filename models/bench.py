"""Learned vs physical solver on the same device and test scenes (``torchmix bench-learned``;
``python -m models bench``).

For each test trajectory (all from the same start frame ``history``, for ``--steps``
frames):

* ``gns``: the checkpoint's autoregressive rollout (graph building included);
* ``torchmix``: the trajectory's own scene, drawn again by the generator from the
  dataset's recipe and the trajectory's seed (:func:`models.physics.scene_from_recipe`;
  moving bodies and emitters included), else rebuilt from its stored
  attributes (:func:`models.physics.scene_from_trajectory`), simulated from frame 0 with
  ``write_every`` solver steps per frame; frames ``1..history`` are run untimed (they
  include the solver's allocation and Warp's kernel loading), the benchmark frames are
  timed. On the CPU the rebuilt run reproduces the stored ground truth (bitwise in our
  tests), so its error measures reproducibility, not physics; the point of the row is
  its cost;
* ``torchmix dt x F`` (``--coarse F``, default 2): the same scene with an F times larger
  dt and ``write_every / F`` steps per frame, when the CFL check allows it - a cheaper
  physical solver whose error against the ground truth is a real accuracy figure; where
  ``write_every`` is not a multiple of F (or the CFL check refuses the larger dt) the row
  is printed as not available, with the reason, in ``bench.md`` and ``bench.json``;
* ``constant_velocity``: the trivial baseline ``x_{t+1} = 2 x_t - x_{t-1}``.

Time per frame is wall time with the device synchronised, averaged over frames and
trajectories; time per simulated second = time per frame / frame_dt. Accuracy and
conservation use :func:`models.evaluate.step_metrics`. Writes ``bench.md``,
``bench.json`` and ``speed_accuracy.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

import torchmix as tm
from torchmix import io as tio
from torchmix.cli import nonnegative_int, positive_int

from . import physics
from .evaluate import TrajectoryContext, _device, markdown_table, step_metrics, summarise
from .rollout import constant_velocity_rollout, rollout

__all__ = ["build_parser", "bench"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device) -> tuple[Any, float]:
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t0


def _physical(ctx: TrajectoryContext, start: int, steps: int, device: torch.device,
              factor: int = 1, why: list[str] | None = None
              ) -> tuple[dict[str, torch.Tensor], float] | None:
    """torchmix rollout of frames start+1..start+steps (positions/fractions of all
    particles, walls from the ground truth) and its time; None if not possible (the
    reason is appended to ``why``)."""
    why = [] if why is None else why
    if ctx.scene is None:
        why.append("the scene cannot be rebuilt from the dataset")
        return None
    we = int(ctx.attrs["write_every"])
    if we % factor:
        why.append(f"write_every {we} is not a multiple of --coarse {factor} (a frame "
                   f"would not be a whole number of coarse steps)")
        return None
    scene = ctx.scene
    if factor != 1:
        try:
            scene = scene.replace(dt=scene.dt * factor)
        except tm.SceneError as e:
            why.append(f"dt x{factor} is refused: {e}")
            return None
    f = ctx.fluid
    v0 = ctx.sample["velocity"][f][:, 0].cpu().numpy() if "velocity" in ctx.sample else None
    state = physics.initial_state(scene, v0, device)
    n_steps = we // factor
    try:
        for _ in range(start):  # untimed warm-up frames (allocation, kernel loading)
            for _ in range(n_steps):
                state = tm.step(state)
        xs, als = [], []

        def run():
            nonlocal state
            for _ in range(steps):
                for _ in range(n_steps):
                    state = tm.step(state)
                xs.append(state.x)
                als.append(state.alpha)

        _, seconds = _timed(run, device)
    except tm.SimulationError as e:
        why.append(f"the simulation blew up: {e}")
        return None
    N, K = f.shape[0], ctx.sample["volume_fraction"].shape[-1]
    pos = ctx.sample["position"][:, start + 1: start + 1 + steps].clone()
    alpha = torch.zeros(N, steps, K, dtype=pos.dtype, device=device)
    n0 = int(f.sum())  # rows active at frame 0; emitted rows (after them) are not stored
    pos[f] = torch.stack(xs, 1)[:n0].to(pos)
    alpha[f, :, : ctx.K] = torch.stack(als, 1)[:n0].to(pos)
    return {"position": pos, "volume_fraction": alpha}, seconds


def build_parser(prog: str = "torchmix bench-learned") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Benchmark the learned simulator against torchmix (and the "
                    "constant-velocity baseline) on the same device and test scenes: "
                    "time per frame and per simulated second, accuracy against the "
                    "ground truth, phase volume conservation, density error.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--ckpt", required=True, help="GNS checkpoint")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--split", default="test", choices=tio.SPLITS)
    p.add_argument("--trajectories", type=nonnegative_int("4"), default=4,
                   help="test scenes (0: all)")
    p.add_argument("--steps", type=nonnegative_int("20"), default=0,
                   help="frames per rollout (0: to the end)")
    p.add_argument("--coarse", type=positive_int("2"), default=2,
                   help="also run torchmix with dt x this factor (1: off); needs the "
                        "dataset's write_every to be a multiple of it")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    return p


def bench(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark of the module docstring; returns what ``bench.json`` holds."""
    from .train import load_checkpoint

    device = _device(args.device)
    model, case, ck = load_checkpoint(args.ckpt, device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = tio.TrajectoryDataset(args.data, args.split,
                               fields=("position", "velocity", "volume_fraction"))
    n = len(ds) if args.trajectories <= 0 else min(args.trajectories, len(ds))
    start = case.history
    methods = ["gns", "torchmix"]
    if args.coarse > 1:
        methods.append(f"torchmix dt x{args.coarse}")
    methods.append("constant_velocity")
    curves: dict[str, list] = {m: [] for m in methods}
    seconds: dict[str, float] = {m: 0.0 for m in methods}
    frames: dict[str, int] = {m: 0 for m in methods}
    frame_dt = float(tio.load_metadata(args.data)["frame_dt"])
    particles = []
    missing: dict[str, list[str]] = {m: [] for m in methods}  # why rows lack scenes
    for i in range(n):
        ctx = TrajectoryContext(ds, i, device)
        steps = ctx.T - 1 - start if args.steps <= 0 else min(args.steps, ctx.T - 1 - start)
        particles.append(int(ctx.fluid.sum()))
        sample = ctx.sample
        rollout(model, case, sample, 1, start)  # warm-up (allocations, grid)
        runs: dict[str, tuple[dict, float] | None] = {
            "gns": _timed(lambda s=sample, n=steps: rollout(model, case, s, n, start), device),
            "torchmix": _physical(ctx, start, steps, device, why=missing["torchmix"]),
            "constant_velocity": _timed(
                lambda s=sample, n=steps: constant_velocity_rollout(s, n, start), device),
        }
        if args.coarse > 1:
            m = f"torchmix dt x{args.coarse}"
            runs[m] = _physical(ctx, start, steps, device, args.coarse, missing[m])
        for m, r in runs.items():
            if r is None:
                continue
            pred, sec = r
            curves[m].append(step_metrics(ctx, pred["position"], pred["volume_fraction"],
                                          start))
            seconds[m] += sec
            frames[m] += steps
    rows: dict[str, dict[str, Any]] = {}
    results = {}
    ref = seconds["torchmix"] / frames["torchmix"] if frames["torchmix"] else math.nan
    notes = []
    for m in methods:
        reasons = sorted(set(missing[m]))
        if reasons:
            notes.append(f"`{m}`: {len(missing[m])} of {n} scenes not run: "
                         + "; ".join(reasons))
            print(f"note: {notes[-1]}")
        if not curves[m]:
            results[m] = {"available": False, "reason": "; ".join(reasons)}
            rows[m] = {"trajectories": 0}  # printed as n/a
            continue
        res = summarise(curves[m])
        per_frame = seconds[m] / frames[m]
        res["timing"] = {"ms_per_frame": 1e3 * per_frame,
                         "s_per_simulated_s": per_frame / frame_dt,
                         "speedup_vs_torchmix": ref / per_frame if per_frame > 0 else math.inf,
                         "frames": frames[m], "trajectories": len(curves[m])}
        results[m] = res
        rows[m] = {**res["timing"], **res["aggregate"]}
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    doc = {"device": str(device), "device_name": dev_name, "checkpoint": str(args.ckpt),
           "phase_head": ck["config"]["phase_head"], "data": str(args.data),
           "split": args.split, "frame_dt": frame_dt, "start_frame": start,
           "fluid_particles": particles, "torch_threads": torch.get_num_threads(),
           "methods": results, "notes": notes}
    tio.atomic_write_text(out / "bench.json", json.dumps(doc, indent=1) + "\n")
    cols = ["trajectories", "ms_per_frame", "s_per_simulated_s", "speedup_vs_torchmix",
            "mse_1", "mse_20", "mse_full", "volume_drift_max", "density_error_mean",
            "ke_error_mean"]
    md = (f"# Learned vs physical\n\nDevice: {dev_name} (`{device}`). {n} `{args.split}` "
          f"scenes of `{args.data}` ({min(particles)}-{max(particles)} fluid particles), "
          f"rollouts from frame {start}, frame dt {frame_dt:g} s. Checkpoint `{args.ckpt}` "
          f"(phase head `{doc['phase_head']}`).\nMSE in m^2; drift relative; density error = "
          "mean max(rho/rho0 - 1, 0). The `torchmix` row re-runs the generator's solver on "
          "the generator's own scene, drawn again from the recipe (its error measures "
          "reproducibility; `trajectories` says how many scenes each row covers; in emitter "
          "scenes the poured particles are simulated but, as in the dataset's windows, not "
          "scored).\n\n"
          + markdown_table(rows, cols))
    if notes:
        md += "\nNot run (n/a): " + " ".join(notes) + "\n"
    tio.atomic_write_text(out / "bench.md", md)
    _plot({m: r for m, r in results.items() if r.get("available", True)},
          out / "speed_accuracy.png", dev_name)
    return doc


def _plot(results: dict[str, dict], path: Path, device: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    for m, r in results.items():
        x = r["timing"]["ms_per_frame"]
        y = max(r["aggregate"]["mse_full"], 1e-16)
        ax.scatter([x], [y], s=40)
        ax.annotate(m, (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time per frame [ms]")
    ax.set_ylabel("rollout position MSE [m$^2$]")
    ax.set_title(f"speed vs accuracy ({device})", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None, prog: str = "torchmix bench-learned") -> int:
    args = build_parser(prog).parse_args(argv)
    bench(args)
    print((Path(args.out) / "bench.md").read_text())
    return 0

