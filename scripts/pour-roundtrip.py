"""The pouring round trip with lerobot's own code (issue #21), offline, on the CPU:

1. generate a small ``pour2d`` subset and export it with ``torchmix export lerobot``;
2. load it with lerobot's ``LeRobotDataset`` (and check that its features are what the
   Gymnasium environment observes);
3. train a small ACT policy for a few steps with lerobot's own training entry point
   (``python -m lerobot.scripts.lerobot_train``, the ``lerobot-train`` console script),
   no pretrained backbone weights (nothing is downloaded);
4. load the trained checkpoint (lerobot's ``make_policy`` / ``make_pre_post_processors``,
   as ``lerobot-eval`` does) and roll it out for one episode in
   ``gymnasium.make("torchmix/Pour2D-v0")`` through lerobot's own eval loop
   (``lerobot.scripts.lerobot_eval.eval_policy``: ``preprocess_observation``, the policy's
   processors, ``select_action``), starting from the first exported episode's task.

    python scripts/pour-roundtrip.py --work /tmp/pour-roundtrip [--steps 4] [--frames 20]

Needs ``pip install 'torchmix[lerobot,envs]'`` and lerobot's training dependency
``accelerate`` (``lerobot[accelerate-dep]``). The policy need not succeed: the check is
that the loop runs end to end. The last line printed is a JSON summary; exit code 0 when
every stage ran.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # this checkout's torchmix and datagen, not an installed copy
    sys.path.insert(0, str(REPO))
REPO_ID = "local/pour2d-roundtrip"
RESOLUTION = (64, 48)


def stage(text: str) -> None:
    print(f"\n=== {text} ===", flush=True)


def offline_env(work: Path) -> dict[str, str]:
    """The environment of every stage: Hugging Face offline, caches under ``work``."""
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", TRANSFORMERS_OFFLINE="1",
               HF_HOME=str(work / "hf"), HF_LEROBOT_HOME=str(work / "hf" / "lerobot"),
               WANDB_MODE="disabled", TQDM_DISABLE="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return env


def run(cmd: list[str], env: dict[str, str]) -> None:
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    sys.stdout.write(proc.stdout)
    print(f"[exit {proc.returncode}, {time.perf_counter() - t0:.1f} s]", flush=True)
    if proc.returncode:
        raise SystemExit(f"pour-roundtrip: FAIL: {cmd[2]} exited {proc.returncode}")


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for pkg in ("torchmix", "lerobot", "torch", "gymnasium", "accelerate", "warp-lang"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def train_args(args, work: Path) -> list[str]:
    """lerobot-train's draccus arguments: a small ACT, CPU, offline, no eval env."""
    return [
        f"--dataset.repo_id={REPO_ID}", f"--dataset.root={work / 'lerobot'}",
        "--dataset.video_backend=pyav",
        "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",  # no ImageNet download
        f"--policy.chunk_size={args.chunk}", f"--policy.n_action_steps={args.chunk}",
        "--policy.dim_model=64", "--policy.dim_feedforward=128", "--policy.n_heads=2",
        "--policy.n_encoder_layers=1", "--policy.n_vae_encoder_layers=1",
        f"--steps={args.steps}", "--batch_size=4", "--num_workers=0",
        "--log_freq=1", f"--save_freq={args.steps}", f"--output_dir={work / 'train'}",
        "--wandb.enable=false", "--seed=0",
    ]


def check_dataset(work: Path, env_obs_space) -> dict:
    """Load the export with LeRobotDataset; its features must be the env's observations."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=work / "lerobot", video_backend="pyav")
    feats = {k: tuple(v["shape"]) for k, v in ds.meta.features.items()}
    print(f"LeRobotDataset {REPO_ID}: {ds.num_episodes} episodes, {ds.num_frames} frames, "
          f"fps {ds.fps}")
    for k, v in feats.items():
        print(f"  {k}: {ds.meta.features[k]['dtype']} {v}")
    item = ds[0]
    print(f"  item 0: task {item['task']!r}; image "
          f"{tuple(item['observation.images.front'].shape)} "
          f"in [{float(item['observation.images.front'].min()):.2f}, "
          f"{float(item['observation.images.front'].max()):.2f}]")
    h, w = RESOLUTION[1], RESOLUTION[0]
    want = {"observation.images.front": (h, w, 3),
            "observation.state": env_obs_space["agent_pos"].shape,
            "observation.environment_state": env_obs_space["environment_state"].shape}
    for k, shape in want.items():
        if feats.get(k) != tuple(shape):
            raise SystemExit(f"pour-roundtrip: FAIL: dataset feature {k} has shape "
                             f"{feats.get(k)}, the environment observes {tuple(shape)}")
    print("  features match the environment's observation space (pixels.front, agent_pos, "
          "environment_state)")
    return {"episodes": ds.num_episodes, "frames": ds.num_frames}


def rollout(work: Path, frames: int, task_seed: int, bounds) -> dict:
    """The trained checkpoint, rolled out for one episode by lerobot's eval loop."""
    import gymnasium as gym
    import numpy as np
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.scripts.lerobot_eval import eval_policy

    import torchmix.envs  # noqa: F401 - registers torchmix/Pour2D-v0
    from datagen.recipe import load_recipe

    ckpt = work / "train" / "checkpoints" / "last" / "pretrained_model"
    if not (ckpt / "model.safetensors").exists():
        raise SystemExit(f"pour-roundtrip: FAIL: no checkpoint at {ckpt}")
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path = ckpt
    cfg.device = "cpu"
    meta = LeRobotDatasetMetadata(REPO_ID, root=work / "lerobot")
    policy = make_policy(cfg, ds_meta=meta)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(ckpt),
        preprocessor_overrides={"device_processor": {"device": "cpu"}})
    print(f"policy {cfg.type} from {ckpt}: "
          f"{sum(p.numel() for p in policy.parameters()):,} parameters; inputs "
          f"{sorted(cfg.input_features)}")
    r = load_recipe("pour2d")
    steps = frames - 1
    env = gym.vector.SyncVectorEnv([lambda: gym.make(
        "torchmix/Pour2D-v0", sim=dict(r.simulation, frames=frames),
        params=r.families["pour"], resolution=RESOLUTION, bounds=np.asarray(bounds),
        max_episode_steps=steps)])
    identity = PolicyProcessorPipeline(steps=[])  # what a plain gym EnvConfig returns
    t0 = time.perf_counter()
    with torch.no_grad():
        info = eval_policy(env, policy, identity, identity, pre, post, n_episodes=1,
                           start_seed=task_seed)
    wall = time.perf_counter() - t0
    pour_env = env.envs[0].unwrapped
    ep = info["per_episode"][0]
    fill = pour_env.m
    print(f"rollout: {pour_env.steps} env steps in {wall:.1f} s; task "
          f"{pour_env.task_description!r}")
    print(f"  sum reward {ep['sum_reward']:.3f}, max reward {ep['max_reward']:.3f}, success "
          f"{ep['success']}; last fill [m^2]: in target {fill[:3].sum():.2e}, spilled "
          f"{fill[3:6].sum():.2e}, in cup {fill[6:].sum():.2e}")
    print(f"  lerobot aggregated: {json.dumps(info['aggregated'])}")
    env.close()
    if pour_env.steps != steps:
        raise SystemExit(f"pour-roundtrip: FAIL: the episode ran {pour_env.steps} of {steps} "
                         "steps")
    return {"env_steps": int(pour_env.steps), "sum_reward": float(ep["sum_reward"]),
            "success": bool(ep["success"]), "seed": int(task_seed)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/pour-roundtrip"),
                    help="working folder (its src/, lerobot/, train/, hf/ are replaced)")
    ap.add_argument("--episodes", type=int, default=2, help="pour2d train episodes")
    ap.add_argument("--frames", type=int, default=20, help="frames per episode")
    ap.add_argument("--steps", type=int, default=4, help="lerobot-train steps")
    ap.add_argument("--chunk", type=int, default=10, help="ACT chunk size / action steps")
    args = ap.parse_args(argv)
    if args.frames <= args.chunk:
        ap.error(f"--frames {args.frames} must exceed --chunk {args.chunk}")
    work = args.work.resolve()
    for sub in ("src", "lerobot", "train", "hf"):
        shutil.rmtree(work / sub, ignore_errors=True)
    work.mkdir(parents=True, exist_ok=True)
    env = offline_env(work)
    os.environ.update({k: env[k] for k in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE",
                                           "HF_HOME", "HF_LEROBOT_HOME", "WANDB_MODE",
                                           "TQDM_DISABLE")})
    t_start = time.perf_counter()
    stage("versions")
    vers = versions()
    for k, v in vers.items():
        print(f"{k} {v}")
    py = sys.executable

    stage("1. generate a pour2d subset and export it: torchmix export lerobot")
    run([py, "-m", "torchmix.export", "lerobot", "pour2d", "--data", str(work / "src"),
         "--set", f"splits.train={args.episodes}", "--set", "splits.valid=0",
         "--set", "splits.test=0", "--set", f"simulation.frames={args.frames}",
         "--repo-id", REPO_ID, "--root", str(work / "lerobot"),
         "--resolution", f"{RESOLUTION[0]}x{RESOLUTION[1]}", "-q"], env)

    stage("2. load it with lerobot's LeRobotDataset")
    from torchmix import io as tio
    from torchmix.envs.gym import PourEnv

    src_meta = tio.load_metadata(work / "src")
    first = tio.read_trajectory(work / "src", "train", "00000")["attrs"]
    probe = PourEnv({"frames": args.frames}, resolution=RESOLUTION,
                    bounds=src_meta["bounds"], render_mode=None)
    summary = {"versions": vers, "dataset": check_dataset(work, probe.observation_space)}

    stage("3. train ACT with lerobot's own entry point (lerobot-train), CPU")
    run([py, "-m", "lerobot.scripts.lerobot_train", *train_args(args, work)], env)
    summary["train_steps"] = args.steps

    stage("4. roll the checkpoint out in torchmix/Pour2D-v0 with lerobot's eval loop")
    summary["rollout"] = rollout(work, args.frames, int(first["params"]["task_seed"]),
                                 src_meta["bounds"])
    summary["wall_s"] = round(time.perf_counter() - t_start, 1)
    stage("round trip complete")
    print(json.dumps(summary, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
