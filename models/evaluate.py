"""Rollout evaluation on the test split (``torchmix evaluate``).

For every test trajectory the network is rolled out from the ground-truth history
(frames ``0..history``) to the last frame, and so is the constant-velocity baseline.
Per rollout step (frame ``history + s``) and method it measures, on fluid particles:

* ``mse``: position MSE [m^2] against the ground truth (reported at 1, 5, 20 steps
  and averaged over the full rollout);
* ``volume_drift``: per-phase volume drift ``max_k |sum_i alpha_ik(t) - sum_i
  alpha_ik(t0)| / sum_i alpha_ik(t0)`` over the phases present (t0 = the last given
  frame; the particle rest volume V0 cancels);
* ``density_error``: DFSPH's compression measure ``mean_i max(rho_i/rho0_i - 1, 0)``
  of the predicted positions with torchmix's SPH density
  (:func:`models.physics.density_ratio`; boundary: the rebuilt scene's full walls, or,
  for scenes that cannot be rebuilt, the stored wall layer with volume V0 - which
  underestimates the density next to walls);
* ``ke_error``: ``|KE_pred - KE_gt| / mean_t KE_gt`` with finite-difference velocities.

Writes ``metrics.json`` (aggregates and per-step curves), ``metrics.md``,
``error_vs_step.png`` and ``frames_<key>.png`` (ground truth | prediction rendered with
:func:`torchmix.render.render` at the start, middle and end of the rollout; each image
titled with its column and rollout step, the sheet with a legend of the phases).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchmix import io as tio
from torchmix.cli import nonnegative_int

from . import physics
from .case import FLUID
from .rollout import constant_velocity_rollout, rollout, to_device

__all__ = ["build_parser", "evaluate", "TrajectoryContext", "step_metrics", "summarise"]

REPORT_STEPS = (1, 5, 20)


class TrajectoryContext:
    """What the metrics need of one stored trajectory: fluid mask, masses, walls.

    Attributes:
        sample: the collated trajectory (on ``device``).
        attrs: its attributes.
        K: its phase count; ``V0`` rest volume [m^D]; ``h`` support radius [m].
        scene: the trajectory's :class:`torchmix.Scene` or None: drawn again from the
            dataset's recipe when it can be (exact, moving bodies and emitters
            included), else rebuilt from the attributes (closed-box families).
        boundary_x / boundary_volume: walls used for the density [Nb, D] / [Nb].
    """

    def __init__(self, ds: tio.TrajectoryDataset, i: int, device: torch.device) -> None:
        self.key = ds.store.index[i]["key"]
        self.attrs = ds.attrs(i)
        raw = ds[i]
        self.sample = to_device(tio.collate_particles([raw]), device)
        a = self.attrs
        self.K = int(a["phase_count"])
        self.V0 = float(a.get("rest_volume", float(a["spacing"]) ** len(a["gravity"])))
        self.h = float(a.get("support_radius", 2.0 * float(a["spacing"])))
        self.fluid = self.sample["particle_type"] == FLUID
        self.densities = self.sample["densities"][0, : self.K]
        pos = self.sample["position"][self.fluid]
        alpha = self.sample["volume_fraction"][self.fluid][..., : self.K]
        self.scene = None
        exact = physics.scene_from_recipe(ds.store.root, a)
        if exact is not None and exact.particle_count == len(pos):
            # the generator's own scene (bodies and emitters included; a sample holds the
            # rows active at frame 0, which are the scene's first particle_count rows)
            self.scene = exact
        else:
            try:
                self.scene = physics.scene_from_trajectory(
                    a, pos[:, 0].cpu().numpy(), alpha[:, 0].cpu().numpy())
            except (ValueError, KeyError, TypeError):
                self.scene = None
        if self.scene is not None:
            self.boundary_x = torch.as_tensor(self.scene.boundary.x, dtype=pos.dtype,
                                              device=device)
            self.boundary_volume = torch.as_tensor(self.scene.boundary.volume,
                                                   dtype=pos.dtype, device=device)
        else:
            self.boundary_x = self.sample["position"][~self.fluid][:, 0]
            self.boundary_volume = torch.full((self.boundary_x.shape[0],), self.V0,
                                              dtype=pos.dtype, device=device)
        self.frame_dt = float(a["dt"]) * int(a["write_every"])

    @property
    def T(self) -> int:
        return int(self.sample["position"].shape[1])


def step_metrics(ctx: TrajectoryContext, pred_pos: torch.Tensor, pred_alpha: torch.Tensor,
                 start: int, density: bool = True) -> dict[str, np.ndarray]:
    """Per-step metrics [S] of a rollout of frames ``start+1..start+S``.

    ``pred_pos`` [N, S, D] and ``pred_alpha`` [N, S, K'] cover all particles of the
    trajectory (fluid rows are measured)."""
    f = ctx.fluid
    S = pred_pos.shape[1]
    gt = ctx.sample["position"][f][:, start + 1: start + 1 + S]
    gt_alpha = ctx.sample["volume_fraction"][f][:, start: start + 1 + S, : ctx.K]
    pp = pred_pos[f]
    pa = pred_alpha[f][..., : ctx.K]
    mse = ((pp - gt) ** 2).mean(dim=(0, 2))
    vol0 = gt_alpha[:, 0].double().sum(0)  # [K]
    vol = pa.double().sum(0)  # [S, K]
    used = vol0 > 0
    drift = ((vol[:, used] - vol0[used]).abs() / vol0[used]).amax(-1)
    prev = ctx.sample["position"][f][:, start: start + 1]
    ke_gt = physics.kinetic_energy(torch.cat([prev, gt], 1), gt_alpha, ctx.densities,
                                   ctx.V0, ctx.frame_dt)
    ke_pr = physics.kinetic_energy(torch.cat([prev, pp], 1),
                                   torch.cat([gt_alpha[:, :1], pa], 1), ctx.densities,
                                   ctx.V0, ctx.frame_dt)
    ke_err = (ke_pr - ke_gt).abs() / ke_gt.mean().clamp(min=1e-30)
    out = {"mse": mse, "volume_drift": drift, "ke_error": ke_err}
    if density:
        errs = [physics.compression_error(physics.density_ratio(
            pp[:, s], ctx.h, ctx.V0, ctx.boundary_x, ctx.boundary_volume)) for s in range(S)]
        out["density_error"] = torch.tensor(errs)
    return {k: v.detach().double().cpu().numpy() for k, v in out.items()}


def summarise(curves: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Mean over trajectories of the per-step curves, and the reported aggregates."""
    S = min(len(c["mse"]) for c in curves)
    mean = {k: np.mean([c[k][:S] for c in curves], 0) for k in curves[0]}
    agg: dict[str, Any] = {}
    for n in REPORT_STEPS:
        agg[f"mse_{n}"] = float(mean["mse"][n - 1]) if S >= n else None
    agg["mse_full"] = float(np.mean([c["mse"].mean() for c in curves]))
    agg["volume_drift_final"] = float(np.mean([c["volume_drift"][-1] for c in curves]))
    agg["volume_drift_max"] = float(np.max([c["volume_drift"].max() for c in curves]))
    if "density_error" in curves[0]:
        agg["density_error_mean"] = float(np.mean([c["density_error"].mean() for c in curves]))
    agg["ke_error_mean"] = float(np.mean([c["ke_error"].mean() for c in curves]))
    agg["steps"] = int(S)
    return {"aggregate": agg, "curves": {k: v.tolist() for k, v in mean.items()}}


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}" if math.isfinite(v) else str(v)
    return str(v)


def markdown_table(rows: dict[str, dict[str, Any]], cols: list[str]) -> str:
    """A Markdown table: one row per method, one column per key."""
    lines = ["| method | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(results: dict[str, dict[str, Any]], path: Path, reference: dict | None = None
                ) -> Path:
    """Error-vs-rollout-step PNG: one panel per metric, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("mse", "volume_drift", "density_error", "ke_error")
            if all(k in r["curves"] for r in results.values())]
    titles = {"mse": "position MSE [m$^2$]", "volume_drift": "phase volume drift (rel.)",
              "density_error": "density error (compression)", "ke_error": "KE error (rel.)"}
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for ax, k in zip(axes[0], keys, strict=True):
        for name, r in results.items():
            y = np.asarray(r["curves"][k])
            ax.plot(np.arange(1, len(y) + 1), np.maximum(y, 1e-16), label=name)
        if reference is not None and k in reference:
            y = np.asarray(reference[k])
            ax.plot(np.arange(1, len(y) + 1), np.maximum(y, 1e-16), "k--", label="ground truth")
        ax.set_yscale("log")
        ax.set_xlabel("rollout step")
        ax.set_title(titles[k], fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_side_by_side(ctx: TrajectoryContext, pred_pos: torch.Tensor, pred_alpha: torch.Tensor,
                        start: int, path: Path, resolution: tuple[int, int] = (320, 200)
                        ) -> Path:
    """PNG of ground truth (left) and prediction (right) at 3 rollout steps (rows), each
    image titled ("ground truth" / "prediction", rollout step and time), with a legend of
    the phases (colour, rest density) below."""
    from torchmix import render as R

    f = ctx.fluid
    S = pred_pos.shape[1]
    walls = ctx.sample["position"][~f][:, 0].float().cpu()
    allx = ctx.sample["position"].float().cpu().reshape(-1, pred_pos.shape[-1])
    lo, hi = allx.min(0).values.tolist(), allx.max(0).values.tolist()
    pad = [0.05 * (b - a) + 1e-6 for a, b in zip(lo, hi, strict=True)]
    bounds = ([a - p for a, p in zip(lo, pad, strict=True)],
              [b + p for b, p in zip(hi, pad, strict=True)])
    radius = 0.5 * float(ctx.attrs["spacing"])  # the same discs left and right (a scattered
    images = []                                   # prediction would otherwise get larger ones)
    for s in sorted({0, S // 2, S - 1}):
        gx = ctx.sample["position"][f][:, start + 1 + s].float().cpu()
        ga = ctx.sample["volume_fraction"][f][:, start + 1 + s, : ctx.K].float().cpu()
        px = pred_pos[f][:, s].float().cpu()
        pa = pred_alpha[f][:, s, : ctx.K].float().cpu().clamp(0.0, 1.0)
        t = (start + 1 + s) * ctx.frame_dt
        for x, a, name in ((gx, ga, "ground truth"), (px, pa, "prediction")):
            img = R.render(x, a, bounds=bounds, resolution=resolution, radius=radius,
                           boundary_x=walls if walls.numel() else None)
            images.append(R.annotate(img, title=f"{name}, step {s + 1} (t = {t:.3g} s)"))
    sheet = R.contact_sheet(images, cols=2)
    legend = R.phase_legend(ctx.densities.tolist())
    return R.save_png(R.annotate(sheet, title=f"{ctx.key}:", legend=legend), path)


Method = Callable[[TrajectoryContext, int, int], dict[str, torch.Tensor]]


def build_parser(prog: str = "torchmix evaluate") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Roll a GNS checkpoint out on the test split of a dataset and measure "
                    "position error, phase volume drift, SPH density error and kinetic "
                    "energy error against the ground truth and a constant-velocity "
                    "baseline; writes JSON, Markdown and PNG plots/frames.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--ckpt", required=True, help="checkpoint (best.pt or last.pt)")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--split", default="test", choices=tio.SPLITS)
    p.add_argument("--trajectories", type=nonnegative_int("4"), default=0,
                   help="limit (0: all)")
    p.add_argument("--steps", type=nonnegative_int("20"), default=0,
                   help="rollout length (0: to the end)")
    p.add_argument("--render", type=nonnegative_int("2"), default=2,
                   help="trajectories to render")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    return p


def _device(spec: str) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(spec)


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """Run the evaluation described in the module docstring; returns ``metrics.json``."""
    from .train import load_checkpoint

    device = _device(args.device)
    model, case, ck = load_checkpoint(args.ckpt, device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = tio.TrajectoryDataset(args.data, args.split, fields=("position", "volume_fraction"))
    n = len(ds) if args.trajectories <= 0 else min(args.trajectories, len(ds))
    start = case.history
    curves: dict[str, list] = {"gns": [], "constant_velocity": []}
    gt_density: list[np.ndarray] = []
    per_traj = []
    for i in range(n):
        ctx = TrajectoryContext(ds, i, device)
        steps = ctx.T - 1 - start if args.steps <= 0 else min(args.steps, ctx.T - 1 - start)
        pred = rollout(model, case, ctx.sample, steps, start)
        cv = constant_velocity_rollout(ctx.sample, steps, start)
        m_g = step_metrics(ctx, pred["position"], pred["volume_fraction"], start)
        m_c = step_metrics(ctx, cv["position"], cv["volume_fraction"], start)
        curves["gns"].append(m_g)
        curves["constant_velocity"].append(m_c)
        gtp = ctx.sample["position"][ctx.fluid][:, start + 1: start + 1 + steps]
        gt_density.append(np.array([physics.compression_error(physics.density_ratio(
            gtp[:, s], ctx.h, ctx.V0, ctx.boundary_x, ctx.boundary_volume))
            for s in range(steps)]))
        per_traj.append({"key": ctx.key, "family": ctx.attrs.get("family"), "steps": steps,
                         "gns_mse_full": float(m_g["mse"].mean()),
                         "cv_mse_full": float(m_c["mse"].mean()),
                         "scene_rebuilt": ctx.scene is not None})
        if i < args.render:
            render_side_by_side(ctx, pred["position"], pred["volume_fraction"], start,
                                out / f"frames_{ctx.key}.png")
    results = {k: summarise(v) for k, v in curves.items()}
    S = min(len(g) for g in gt_density)
    ref = {"density_error": np.mean([g[:S] for g in gt_density], 0).tolist()}
    doc = {"checkpoint": str(args.ckpt), "step": int(ck.get("step", 0)),
           "phase_head": ck["config"]["phase_head"], "data": str(args.data),
           "split": args.split, "device": str(device), "trajectories": per_traj,
           "methods": results, "ground_truth": {
               "density_error_mean": float(np.mean([g.mean() for g in gt_density])),
               "curves": ref}}
    tio.atomic_write_text(out / "metrics.json", json.dumps(doc, indent=1) + "\n")
    cols = ["mse_1", "mse_5", "mse_20", "mse_full", "volume_drift_final", "volume_drift_max",
            "density_error_mean", "ke_error_mean"]
    rows = {k: v["aggregate"] for k, v in results.items()}
    rows["ground truth"] = {"mse_1": 0.0, "mse_5": 0.0, "mse_20": 0.0, "mse_full": 0.0,
                            "density_error_mean": doc["ground_truth"]["density_error_mean"]}
    md = (f"# Rollout evaluation\n\ncheckpoint `{args.ckpt}` (step {doc['step']}, phase head "
          f"`{doc['phase_head']}`), {n} `{args.split}` trajectories of `{args.data}`, "
          f"device {device}.\nMSE in m^2 over fluid particles; drift relative; density "
          "error = mean max(rho/rho0 - 1, 0).\n\n" + markdown_table(rows, cols))
    tio.atomic_write_text(out / "metrics.md", md)
    plot_curves(results, out / "error_vs_step.png", reference=ref)
    return doc


def main(argv: list[str] | None = None, prog: str = "torchmix evaluate") -> int:
    args = build_parser(prog).parse_args(argv)
    doc = evaluate(args)
    print((Path(args.out) / "metrics.md").read_text())
    return 0 if doc else 1
