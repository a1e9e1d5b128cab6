"""Where a step's wall time goes on the host: ``torchmix.step`` on one scene, timed three
ways, then the host's Python profile.

    python scripts/host-profile.py --device cuda [--dim 2 --n 10000 | --paper dfsph]

Prints, per step: the wall time (synchronised over ``--steps`` steps), the GPU's span
(CUDA events at the start and the end of each step: kernels and the gaps between them),
the host's own time up to the step's one read (the launches, without waiting), and the
wait in that read; then cProfile's top functions by own time over ``--steps`` steps. A
GPU span near the wall time means the GPU is the limit (kernels or their gaps); a host
time near it means the launches are.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

import torch

import torchmix
from torchmix import bench, scenes
from torchmix import engine as eng


def scene_of(a):
    if a.paper:
        return scenes.dam_break(dim=3, spacing=0.01, container=(1.6, 0.67, 0.6),
                                column=(0.56, 0.6, 0.6), Cm=0.005, Dm=0.001, dt=1e-3,
                                solver=a.paper)
    return bench.dam_break_for(a.dim, a.n)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--dim", type=int, default=2)
    p.add_argument("--n", type=int, default=10_000, help="fluid particles (about)")
    p.add_argument("--paper", choices=["dfsph", "iisph"], help="the paper's 203k dam break")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--top", type=int, default=30, help="functions of the profile (0: none)")
    p.add_argument("--sweep", type=int, nargs="*", default=[],
                   help="also time steps whose density solve runs exactly K iterations, "
                   "for each K given: the fitted slope is one iteration's cost")
    a = p.parse_args()
    dev = torch.device(a.device)
    cuda = dev.type == "cuda"

    sc = scene_of(a)
    s = sc.initial_state(device=dev)
    for _ in range(a.warmup):
        s = torchmix.step(s)
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(a.steps):
        s = torchmix.step(s)
    _sync(dev)
    wall = (time.perf_counter() - t0) / a.steps * 1e3

    # host time before the read, and the read's wait (Engine._check wrapped)
    check = eng.Engine._check
    spans = {"host": 0.0, "wait": 0.0}
    mark = [0.0]

    def timed_check(self):
        t1 = time.perf_counter()
        spans["host"] += t1 - mark[0]
        out = check(self)
        spans["wait"] += time.perf_counter() - t1
        return out

    eng.Engine._check = timed_check
    gpu = 0.0
    for _ in range(a.steps):
        if cuda:
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
        mark[0] = time.perf_counter()
        s = torchmix.step(s)
        if cuda:
            e1.record()
            e1.synchronize()
            gpu += e0.elapsed_time(e1)
    eng.Engine._check = check
    name = torch.cuda.get_device_name(dev) if cuda else "CPU"
    knobs = " ".join(f"{k}={os.environ[k]}" for k in
                     ("TORCHMIX_GRAPHS", "TORCHMIX_BLOCK_DIM", "TORCHMIX_ERR_THREADS")
                     if k in os.environ)
    print(f"{sc.name}: {s.x.shape[0]:,} particles, {dev} ({name}) {knobs}")
    print(f"wall {wall:.3f} ms/step | GPU span {gpu / a.steps:.3f} ms/step | host before the "
          f"read {spans['host'] / a.steps * 1e3:.3f} ms/step | wait in the read "
          f"{spans['wait'] / a.steps * 1e3:.3f} ms/step")
    if a.sweep:
        sweep(sc, dev, a)
    if a.top <= 0:
        return
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(a.steps):
        s = torchmix.step(s)
    _sync(dev)
    prof.disable()
    st = pstats.Stats(prof)
    st.sort_stats("tottime").print_stats(a.top)


def _sync(dev) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def sweep(sc, dev, a) -> None:
    """ms per step against the density iterations (tolerance never met, max K)."""
    import dataclasses

    import numpy as np

    ks, ms = [], []
    for k in a.sweep:
        sk = dataclasses.replace(sc, tol_density=1e-12, tol_divergence=1e3,
                                 min_iterations=1, max_iterations=k)
        s = sk.initial_state(device=dev)
        for _ in range(a.warmup):
            s = torchmix.step(s)
        _sync(dev)
        t0 = time.perf_counter()
        for _ in range(a.steps):
            s = torchmix.step(s)
        _sync(dev)
        ms.append((time.perf_counter() - t0) / a.steps * 1e3)
        ks.append(s.info[0]["density_iterations"] if isinstance(s.info, list)
                  else s.info["density_iterations"])
        print(f"density iterations {ks[-1]:3d}: {ms[-1]:.3f} ms/step")
    if len(ks) > 1:
        slope, icpt = np.polyfit(np.asarray(ks, float), np.asarray(ms), 1)
        print(f"fit: {slope * 1e3:.1f} us per density iteration + {icpt:.3f} ms the rest "
              "of the step")


if __name__ == "__main__":
    main()
