"""Throughput of the batched pouring environment (torchmix.envs.gym.PourVectorEnv):
control steps per second summed over N environments, for N = 1, 16, 64, 256 (or
--envs), without images (the simulation and the measures only), on --device.

    python scripts/bench_envs.py --device cuda --envs 1 16 64 256 --steps 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchmix.envs.gym import PourVectorEnv


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    import platform

    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--steps", type=int, default=10, help="timed control steps per N")
    ap.add_argument("--warmup", type=int, default=2)
    args = ap.parse_args(argv)
    print(f"device: {device_name(args.device)}")
    for n in args.envs:
        env = PourVectorEnv(n, render=False, device=args.device, max_steps=10**9)
        env.reset(seed=list(range(n)))
        act = np.tile([[0.1, 0.0, -0.5]], (n, 1))
        for _ in range(args.warmup):
            env.step(act)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            env.step(act)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        sub = env.envs[0].sim["write_every"]
        print(f"N = {n:4d}: {n * args.steps / dt:9.1f} env steps/s "
              f"({n * args.steps * sub / dt:9.1f} solver steps/s, {dt / args.steps * 1e3:8.1f} "
              "ms per batched control step)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
