"""CPU/GPU timing of the batched solver: ms per step and per scene-step for B tiny
scenes with the pressure solves as captured graphs and eagerly (one host check per
Jacobi iteration), against stepping the same scenes one by one; host kernel launches
per step of the eager batched step.

    python scripts/bench_batch.py [--device cpu] [--steps 50] [--sizes 1 4 16] [--spacing 0.05]
    python scripts/bench_batch.py --recipe mix2d --sizes 16 64 --steps 30 --device cuda

``--recipe``: the first B train draws of a datagen recipe instead (its families, moving
bodies, emitters and pressure iterations: what the generator's batched step costs).
"""

import argparse
import time

import torch

import torchmix as tm
import torchmix.ops as ops
from torchmix import batch as tb
from torchmix import engine, scenes


def tiny_scenes(n: int, spacing: float = 0.05):
    """n different small 2D dam breaks (K = 2 or 3, different Cm/Dm/viscosity); 64-90
    particles each at spacing 0.05 m, ~1.6k at 0.01 m (mix2d's spacing)."""
    base = scenes.dam_break(2, spacing=spacing, container=(1.0, 0.6), column=(0.4, 0.4))
    out = []
    for i in range(n):
        dens = (1000.0, 1300.0) if i % 2 == 0 else (800.0, 1000.0, 1500.0)
        out.append(scenes.dam_break(2, densities=dens, spacing=spacing,
                                    container=(1.0 - 0.05 * (i % 3), 0.6),
                                    column=(0.4, 0.4), dt=base.dt,
                                    Cm=0.001 * (1 + i % 4), Dm=1e-4 * (1 + i % 3),
                                    viscosity=0.02 + 0.01 * (i % 2)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--spacing", type=float, default=0.05, help="particle spacing [m]")
    ap.add_argument("--recipe", default=None,
                    help="draw the scenes from this datagen recipe (e.g. mix2d) instead")
    args = ap.parse_args()
    dev = torch.device(args.device)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU (Warp, 1 thread)"
    what = f"recipe {args.recipe}" if args.recipe else f"dam breaks, spacing {args.spacing} m"
    print(f"batched vs one by one on {name}, {what}, {args.steps} steps")

    def draw(B: int):
        """B scenes and their initial states on ``dev``."""
        if args.recipe is None:
            scs = tiny_scenes(B, args.spacing)
            return scs, [sc.initial_state(device=dev) for sc in scs]
        from datagen import generator
        from datagen.recipe import load_recipe

        recipe = load_recipe(args.recipe)
        samples = [generator.sample_scene(recipe, "train", i) for i in range(B)]
        return ([s.scene for s in samples],
                [generator._initial_state(s, str(dev)) for s in samples])

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    launches = [0]
    real = ops.launch

    def counting(*a, **k):
        launches[0] += 1
        return real(*a, **k)

    def batched(scs, states, graphs: bool) -> tuple[float, float, list]:
        engine.USE_GRAPHS = graphs
        batch = tb.BatchedScene.from_scenes(scs)
        bs = tb.rollout(batch.stack(states), 5)  # warm up / compile / capture
        sync()
        ops.launch = counting
        launches[0] = 0
        t0 = time.perf_counter()
        bs = tb.rollout(bs, args.steps)
        sync()
        dt = (time.perf_counter() - t0) / args.steps
        ops.launch = real
        solver = tb._solver_for(batch, bs.x.device, bs.x.dtype)
        if graphs and not solver._graphs:
            print("  (graph capture unavailable here: the graphs row ran eagerly)")
        return dt, launches[0] / args.steps, bs.info

    for B in args.sizes:
        scs, states = draw(B)
        dt_e, per_step_launches, info = batched(scs, states, False)
        dt_g, _, _ = batched(scs, states, True)
        alone = [tm.rollout(st, 5)[0] for st in states]
        sync()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            alone = [tm.step(s) for s in alone]
        sync()
        dt_a = (time.perf_counter() - t0) / args.steps
        n = sum(st.active_count for st in states)
        its = max(i["density_iterations"] + i["divergence_iterations"] for i in info)
        print(f"B={B:3d} N={n:6d} | batched, graphs {1e3 * dt_g:8.2f} ms/step "
              f"{1e3 * dt_g / B:7.3f} ms/scene-step | batched, eager {1e3 * dt_e:8.2f} ms/step "
              f"({per_step_launches:.0f} host launches, {its} iterations of the slowest "
              f"scene) | one by one {1e3 * dt_a:8.2f} ms/step {1e3 * dt_a / B:7.3f} "
              f"ms/scene-step")


if __name__ == "__main__":
    main()
