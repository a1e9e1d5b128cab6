"""Where trajectories run: this process, local worker processes (one or more per
device), or a Ray cluster (one task per shard).

Every executor only ever writes finished trajectory files (atomic rename), so any of
them can be killed and re-run; finished trajectories are skipped.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import torch

from .generator import (
    GenerationError,
    Task,
    done,
    generate_group,
    generate_shard,
    generate_trajectory,
    remove_task_temps,
)
from .recipe import Recipe, RecipeError, check_recipe

log = logging.getLogger("datagen")

Progress = Callable[[dict[str, Any]], None]
REPO_ROOT = Path(__file__).resolve().parents[1]


def resolve_devices(spec: str) -> list[str]:
    """``auto`` (every local GPU, else CPU), ``cpu``, ``cuda`` (every GPU) or a comma list
    such as ``cuda:0,cuda:1``."""
    spec = spec.strip()
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if spec == "auto":
        return [f"cuda:{i}" for i in range(n)] or ["cpu"]
    if spec == "cuda":
        if not n:
            raise RecipeError("--device cuda: no CUDA GPU is visible; use --device cpu")
        return [f"cuda:{i}" for i in range(n)]
    out = []
    for d in spec.split(","):
        d = d.strip()
        try:
            dev = torch.device(d)
        except RuntimeError as e:
            raise RecipeError(f"--device {d!r} is not a device (cpu, cuda, cuda:0, ...)") from e
        if dev.type == "cuda" and (dev.index or 0) >= n:
            raise RecipeError(f"--device {d}: only {n} CUDA device(s) visible")
        if dev.type not in ("cpu", "cuda"):
            raise RecipeError(f"--device {d}: use cpu or cuda[:i]")
        out.append(str(dev))
    return out


# ---------------------------------------------------------------------------------
# local: this process or a pool of worker processes
# ---------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


PARENT_POLL_S = 1.0
"""How often a worker checks that its parent lives (where the kernel cannot tell it)."""


def _die_with_parent(parent: int) -> None:
    """End this worker process when ``parent`` (the process that started it) dies, also
    by SIGKILL, which gives the parent no chance to stop its workers: otherwise they
    finish their trajectory, then wait forever to hand it over. Linux: the kernel sends
    SIGKILL on the parent's death (``prctl(PR_SET_PDEATHSIG)``); everywhere, a daemon
    thread exits when the parent pid changes (reparented), within PARENT_POLL_S. A
    killed worker leaves only a temp file, which the resumed run deletes."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # no libc prctl: the thread below suffices
            pass
    if os.getppid() != parent:  # died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _init_worker(devices: Any, recipe_dict: dict, source: str, parent: int) -> None:
    _die_with_parent(parent)
    # Ctrl-C reaches the whole process group: the main process alone handles it (and
    # stops the workers, _stop_pool), instead of every worker raising mid-step
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # each worker takes the next device from the queue: round robin over the devices
    _WORKER["device"] = devices.get()
    _WORKER["recipe"] = check_recipe(recipe_dict, source=source)
    torch.set_num_threads(1)
    dev = torch.device(_WORKER["device"])
    if dev.type == "cuda":
        torch.cuda.set_device(dev)


def _run_in_worker(out: str, split: str, index: int) -> dict[str, Any]:
    return generate_trajectory(_WORKER["recipe"], Path(out), Task(split, index),
                               _WORKER["device"])


def _run_group_in_worker(out: str, tasks: list[tuple[str, int]]
                         ) -> list[dict[str, Any] | GenerationError]:
    return generate_group(_WORKER["recipe"], Path(out), [Task(s, i) for s, i in tasks],
                          _WORKER["device"])


def groups(tasks: list[Task], batch: int, workers: int = 1) -> list[list[Task]]:
    """``tasks`` in order, cut into groups of at most ``batch``: as few as that allows
    but at least one per worker (while there are tasks), and of even sizes, so that
    24 trajectories on 4 workers x 32 become 4 groups of 6 rather than one of 24, and
    100 on 2 x 64 two of 50 rather than 64 + 36 (same files: batching changes no
    result)."""
    n = len(tasks)
    if not n:
        return []
    k = min(n, max(-(-n // batch), workers))
    cuts = [n * j // k for j in range(k + 1)]
    return [tasks[a:b] for a, b in zip(cuts, cuts[1:], strict=False)]


def _outcome(fn: Callable[..., dict[str, Any]], *args: Any) -> dict[str, Any] | GenerationError:
    """``fn(*args)``, or the GenerationError it raised (a trajectory that gave up)."""
    try:
        return fn(*args)
    except GenerationError as e:
        return e


def _collect(res: list, recs: list[dict], fails: list[str], progress: Progress | None) -> None:
    for r in res:
        if isinstance(r, GenerationError):
            log.error("%s", r)
            fails.append(str(r))
            continue
        recs.append(r)
        if progress:
            progress(r)


def run_local(recipe: Recipe, out: Path, tasks: list[Task], devices: list[str], workers: int,
              progress: Progress | None = None, batch: int = 1
              ) -> tuple[list[dict], list[str]]:
    """Generate ``tasks`` with ``workers`` processes spread round-robin over ``devices``
    (several workers per GPU keep a GPU busy with small scenes). ``workers == 1`` runs
    in this process. ``batch`` > 1: each worker takes its tasks in groups of ``batch``
    and advances them together (:func:`~datagen.generator.generate_group`; same files).
    Returns (records, failure messages)."""
    todo = [t for t in tasks if not done(out, t)]
    remove_task_temps(out, todo)
    recs: list[dict] = []
    fails: list[str] = []
    if not todo:
        return recs, fails
    if workers <= 1:
        dev = devices[0]
        if torch.device(dev).type == "cuda":
            torch.cuda.set_device(torch.device(dev))
        if batch > 1:
            for group in groups(todo, batch):
                _collect(generate_group(recipe, out, group, dev), recs, fails, progress)
            return recs, fails
        for task in todo:
            _collect([_outcome(generate_trajectory, recipe, out, task, dev)], recs, fails,
                     progress)
        return recs, fails
    ctx = mp.get_context("spawn")  # CUDA and Warp do not survive fork
    queue = ctx.Queue()
    for w in range(workers):
        queue.put(devices[w % len(devices)])
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(queue, recipe.to_dict(), recipe.source, os.getpid()))
    try:
        if batch > 1:
            pending = {pool.submit(_run_group_in_worker, str(out),
                                   [(t.split, t.index) for t in g])
                       for g in groups(todo, batch, workers)}
            while pending:
                fin, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in fin:
                    _collect(f.result(), recs, fails, progress)
        else:
            pending = {pool.submit(_run_in_worker, str(out), t.split, t.index) for t in todo}
            while pending:
                fin, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in fin:
                    _collect([_outcome(f.result)], recs, fails, progress)
    except BaseException:  # Ctrl-C, SIGTERM (cli), a crashed worker: stop now
        _stop_pool(pool)
        remove_task_temps(out, [t for t in todo if not done(out, t)])
        raise
    pool.shutdown(wait=True)
    return recs, fails


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued tasks and terminate the workers at once, instead of waiting for
    every submitted task (what leaving a ``with ProcessPoolExecutor`` block does). A
    worker holds only temp files (commits are atomic renames), so nothing finished is
    lost; the caller removes the temp files."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=30)


# ---------------------------------------------------------------------------------
# Ray: one task per shard, retried on failure (safe: finished files are skipped)
# ---------------------------------------------------------------------------------
def _ray_shard(recipe_dict: dict, source: str, out: str, shard: int, shards: int,
               batch: int = 1) -> list[dict]:
    import ray

    device = "cuda" if ray.get_gpu_ids() else "cpu"
    torch.set_num_threads(1)
    return generate_shard(recipe_dict, source, out, shard, shards, device, batch)


def run_ray(recipe: Recipe, out: Path, tasks: list[Task], shard: int, shards: int,
            address: str | None, ray_tasks: int, gpus_per_task: float,
            progress: Progress | None = None, batch: int = 1
            ) -> tuple[list[dict], list[str]]:
    """Run this process's shard as ``ray_tasks`` Ray tasks (sub-shards), each retried up
    to 3 times. ``address`` None starts a local Ray instance. Progress is followed on
    the file system (the output folder must be shared by the cluster's nodes).
    ``batch`` > 1: each task takes its trajectories in groups of ``batch`` (as
    :func:`run_local`)."""
    try:
        import ray
    except ImportError as e:
        raise RecipeError("--executor ray needs Ray: pip install 'torchmix[ray]'") from e
    kw: dict[str, Any] = {"ignore_reinit_error": True, "include_dashboard": False,
                          "log_to_driver": True}
    if address:
        kw["address"] = address
    else:  # local instance: make this checkout importable in the workers
        pp = os.pathsep.join([str(REPO_ROOT), *[p for p in sys.path if p]])
        kw["runtime_env"] = {"env_vars": {"PYTHONPATH": pp}}
    ray.init(**kw)
    remote = ray.remote(num_cpus=1, num_gpus=gpus_per_task, max_retries=3,
                        retry_exceptions=True)(_ray_shard)
    m = max(1, min(ray_tasks, len(tasks)))
    refs = [remote.remote(recipe.to_dict(), recipe.source, str(out), shard + shards * j,
                          shards * m, batch) for j in range(m)]
    recs: list[dict] = []
    fails: list[str] = []
    seen = {t for t in tasks if done(out, t)}
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
        for r in ready:
            try:
                recs += ray.get(r)
            except Exception as e:  # noqa: BLE001 - a task failed after its retries
                log.error("ray task failed: %s", e)
                fails.append(str(e))
        if progress:
            for t in tasks:
                if t not in seen and done(out, t):
                    seen.add(t)
                    progress({"split": t.split, "key": t.key})
        time.sleep(0.05)
    return recs, fails
