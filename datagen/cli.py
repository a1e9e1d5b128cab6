"""``torchmix generate RECIPE --out DIR``: build a dataset from a recipe.

Also ``python -m datagen RECIPE --out DIR``. Run ``--help`` for the options.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import signal
import sys
import time
from pathlib import Path

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from torchmix import io as tio
from torchmix.cli import recipe_names

from . import executors, generator
from .recipe import RecipeError, load_recipe

log = logging.getLogger("datagen")

# Defaults on GPUs, from the sweep on one H100 (mix2d, 128 trajectories, docs/benchmarks.md):
# 4 workers x 32 scenes 7,375 traj/h; 8 x 16 6,837; 2 x 64 5,505; 1 x 128 3,776.
GPU_WORKERS = 4
GPU_BATCH = 32

EPILOG = """\
examples:
  torchmix generate datasets/quickstart.toml --out data/quickstart
  torchmix generate quickstart --set splits.train=4 --set simulation.frames=10
  torchmix generate mix2d                                    # all GPUs, 4 workers x 32 scenes each
  torchmix generate mix2d --device cuda:0 --workers 8 --batch 16
  torchmix generate mix2d --shard 3/16                       # one of 16 scheduler jobs
  torchmix generate mix2d --executor ray --ray-address auto  # on a Ray cluster

Re-running the same command resumes: finished trajectories are kept, unfinished ones
are redone. The dataset is complete when DIR/metadata.json exists; check it with
`python -m torchmix.io validate DIR`.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="torchmix generate",
        description="Generate a multiphase SPH trajectory dataset (LagrangeBench-compatible "
                    "HDF5) from a TOML recipe.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recipe", help="recipe file (.toml) or the name of one in datasets/ "
                                  f"({', '.join(recipe_names())})")
    p.add_argument("--out", type=Path, default=None,
                   help="dataset folder (default: data/<recipe name>)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="override a recipe value (TOML syntax), e.g. --set splits.train=4 "
                        "--set families.dam_break.phases=[2,2]; repeatable")
    p.add_argument("--shard", default="0/1", metavar="I/N",
                   help="generate only shard I of N (every N-th trajectory), e.g. from a "
                        "job array; the last shard to finish finalises the dataset")
    p.add_argument("--device", default="auto",
                   help="auto (all local GPUs, else CPU), cpu, cuda, or a list like "
                        "cuda:0,cuda:1 (default: auto)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes, spread round-robin over the devices; more than "
                        "one per GPU runs batches concurrently, time-sliced unless CUDA "
                        f"MPS runs (default: {GPU_WORKERS} per GPU, else 1)")
    p.add_argument("--batch", type=int, default=None, metavar="N",
                   help="each worker advances N scenes together with the batched solver "
                        "(torchmix.batch: one set of kernel launches per step for all N, "
                        "its pressure solves replayed as captured graphs); for many small "
                        "scenes on a GPU, where a step is launch bound. The dataset is "
                        "identical to --batch 1. Scenes the batch cannot take (another dt "
                        "or solver) run alone; a blown-up scene is re-drawn alone "
                        f"(default: {GPU_BATCH} on a GPU, 1 on a CPU; of the configurations "
                        f"measured on one H100 the mix2d recipe runs fastest as --workers "
                        f"{GPU_WORKERS} --batch {GPU_BATCH}, docs/benchmarks.md)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local processes (default) or Ray tasks (one per shard; needs the "
                        "ray extra)")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--ray-tasks", type=int, default=None,
                   help="Ray tasks (sub-shards) for this shard (default: 4 x workers)")
    p.add_argument("--gpus-per-task", type=float, default=None,
                   help="GPUs per Ray task (default: 1/4 if the cluster has GPUs, else 0)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete DIR's dataset if it was made from a different recipe")
    p.add_argument("--no-previews", action="store_true", help="do not render preview PNGs")
    p.add_argument("--dry-run", action="store_true",
                   help="check the recipe and print the plan and a few drawn scenes; "
                        "simulate nothing")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, warnings only")
    return p


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


class _LogFileHandler(logging.FileHandler):
    """The run's log file; if it cannot be written (a full disk) it says so once and
    stops, instead of printing a traceback per record."""

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 - logging API
        err = sys.exc_info()[1]
        log.removeHandler(self)
        print(f"torchmix generate: cannot write {self.baseFilename} ({err}); "
              "logging to the terminal only", file=sys.stderr)


def _close_logging() -> None:
    for h in list(log.handlers):
        log.removeHandler(h)
        h.close()


def _setup_logging(out: Path | None, quiet: bool) -> None:
    log.setLevel(logging.INFO)
    log.propagate = False
    _close_logging()
    err = _StderrHandler()
    err.setLevel(logging.WARNING if quiet else logging.INFO)
    err.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    log.addHandler(err)
    if out is not None:
        (out / generator.LOG_DIR).mkdir(parents=True, exist_ok=True)
        fh = _LogFileHandler(out / generator.LOG_DIR / "generate.log")
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(fh)


def _dry_run(recipe, tasks) -> int:
    print(f"recipe {recipe.name} ({recipe.source}), fingerprint {recipe.fingerprint[:16]}")
    print(f"splits {recipe.splits}; this shard: {len(tasks)} trajectories")
    sim = recipe.simulation
    print(f"{sim['frames']} frames every {sim['write_every']} steps of {sim['dt']} s "
          f"({(sim['frames'] - 1) * sim['write_every']} steps per trajectory)")
    for t in tasks[:8]:
        s = generator.sample_scene(recipe, t.split, t.index)
        print(f"  {t.split}/{t.key}: {s.scene.name:16s} fluid {s.scene.particle_count:6d}  "
              f"walls {len(s.wall_x):5d}  phases {s.scene.phase_count}")
    return 0


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def parallelism(devices: list[str], workers: int | None, batch: int | None
                ) -> tuple[int, int]:
    """(workers, batch) for ``--workers`` / ``--batch`` (None: the default for the
    devices: GPU_WORKERS per GPU and GPU_BATCH scenes each on GPUs, one unbatched
    worker per device on CPUs)."""
    gpus = sum(d.startswith("cuda") for d in devices)
    if workers is None:
        workers = GPU_WORKERS * gpus + (len(devices) - gpus)
    if batch is None:
        batch = GPU_BATCH if gpus else 1
    if workers < 1:
        raise RecipeError(f"--workers {workers}: must be >= 1")
    if batch < 1:
        raise RecipeError(f"--batch {batch}: must be >= 1 (1: one scene per step)")
    return workers, batch


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``torchmix generate`` / ``python -m datagen``; returns the exit code."""
    try:
        return _main(argv)
    finally:
        _close_logging()


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    lock = None
    try:  # every check before anything is created
        recipe = load_recipe(args.recipe, args.overrides)
        shard, shards = generator.parse_shard(args.shard)
        out = args.out if args.out is not None else Path("data") / recipe.name
        tasks = generator.shard_tasks(generator.plan(recipe), shard, shards)
        if args.dry_run:
            return _dry_run(recipe, tasks)
        devices = executors.resolve_devices(args.device)
        workers, args.batch = parallelism(devices, args.workers, args.batch)
        generator.check_output_folder(out)
        if generator.complete(out, recipe):
            print(f"{out} is already complete ({recipe.total()} trajectories); "
                  "nothing to do")
            return 0
        generator.preflight(recipe, tasks)
        lock = generator.OutputLock(out, shard, shards, whole=args.overwrite)
        generator.prepare_output(out, recipe, overwrite=args.overwrite)
        _setup_logging(out, args.quiet)
    except RecipeError as e:
        if lock is not None:
            lock.release()
        print(f"torchmix generate: {e}", file=sys.stderr)
        return 2
    try:
        return _generate(args, recipe, out, tasks, shard, shards, devices, workers)
    except OSError as e:
        if not (isinstance(e, tio.StorageError) or e.errno in WRITE_FAILURES):
            raise
        print(f"torchmix generate: {_io_failure(e, recipe, out)}", file=sys.stderr)
        return 1
    finally:
        lock.release()


WRITE_FAILURES = tio.format.NO_SPACE | {errno.EIO, errno.EROFS}
"""``errno`` values of a failed write that end a run with a message, not a traceback."""


def _io_failure(e: OSError, recipe, out: Path) -> str:
    """What a failed write means for the run, and what to do."""
    where = e.filename or out
    kept = sum(generator.done(out, t) for t in generator.plan(recipe))
    if e.errno in tio.format.NO_SPACE:
        what = (f"no space left writing {where} ({os.strerror(e.errno)}); stopped. "
                f"The {kept} trajectories finished so far are intact (the unfinished ones "
                "were discarded). Free space (or move --out elsewhere with its contents) "
                "and re-run the same command to resume")
    else:
        what = (f"writing {where} failed ({e.strerror or e}, errno "
                f"{errno.errorcode.get(e.errno, e.errno)}); stopped. The {kept} trajectories "
                "finished so far are intact; fix the cause and re-run the same command to "
                "resume")
    return what


def _generate(args, recipe, out: Path, tasks: list, shard: int, shards: int,
              devices: list[str], workers: int) -> int:
    already = sum(generator.done(out, t) for t in tasks)
    log.info("%s: %d trajectories in shard %d/%d, %d already done; %s, batch %d, on %s",
             out, len(tasks), shard, shards, already,
             f"{workers} worker(s)" if args.executor == "local" else "ray", args.batch,
             ",".join(devices))
    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), initial=already, unit="traj", disable=args.quiet,
               dynamic_ncols=True, desc=recipe.name, smoothing=0.1)

    def progress(rec: dict) -> None:
        bar.update(1)

    def _terminated(signum, frame):  # a scheduler's SIGTERM: stop as on Ctrl-C
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, _terminated)
    with logging_redirect_tqdm(loggers=[log]):
        try:
            if args.executor == "ray":
                gpt = args.gpus_per_task
                if gpt is None:
                    gpt = 0.25 if devices[0].startswith("cuda") else 0.0
                recs, fails = executors.run_ray(
                    recipe, out, tasks, shard, shards, args.ray_address,
                    args.ray_tasks or 4 * workers, gpt, progress, batch=args.batch)
            else:
                recs, fails = executors.run_local(recipe, out, tasks, devices, workers,
                                                  progress, batch=args.batch)
        except KeyboardInterrupt:
            bar.close()
            print("interrupted: re-run the same command to resume", file=sys.stderr)
            return 130
        finally:
            signal.signal(signal.SIGTERM, old_term)
    bar.close()
    elapsed = time.perf_counter() - t0
    todo = generator.missing(recipe, out)
    finalized = False
    if not todo and not fails:
        generator.finalize(recipe, out, previews=not args.no_previews)
        finalized = True
    _summary(recipe, out, recs, fails, elapsed, todo, finalized, shard, shards)
    return 1 if fails else 0


def _summary(recipe, out: Path, recs: list[dict], fails: list[str], elapsed: float,
             todo: list, finalized: bool, shard: int, shards: int) -> None:
    n = len(recs)
    steps = sum(r.get("steps", 0) for r in recs)
    psteps = sum(r.get("steps", 0) * r.get("fluid_count", 0) for r in recs)
    rej = sum(r.get("rejections", 0) for r in recs)
    size = generator.folder_bytes(out)
    lines = [f"--- {recipe.name}: generated {n} trajectories in {elapsed:.1f} s"]
    if n and elapsed > 0:
        lines.append(f"    throughput: {n / elapsed:.2f} traj/s ({3600 * n / elapsed:.0f} traj/h), "
                     f"{steps / elapsed:.0f} steps/s, {psteps / elapsed:.3g} particle-steps/s; "
                     f"the whole recipe ({recipe.total()} trajectories) at this rate: "
                     f"{recipe.total() * elapsed / n / 60:.1f} min")
    fams: dict[str, int] = {}
    for r in recs:
        fams[r.get("family", "?")] = fams.get(r.get("family", "?"), 0) + 1
    if fams:
        lines.append(f"    families: {fams}")
    lines.append(f"    re-drawn after blow-up: {rej} (see {out}/logs/rejections.jsonl)")
    if fails:
        lines.append(f"    FAILED: {len(fails)} trajectories (see {out}/logs/generate.log)")
    frames = sum(r.get("frames", 0) for r in recs)  # the trajectories of this run
    per_frame = (f", {sum(r.get('bytes', 0) for r in recs) / frames:,.0f} bytes/frame "
                 f"(this run's {n} trajectory files)" if frames else "")
    lines.append(f"    on disk: {_human(size)} in {out}{per_frame}")
    if finalized:
        lines.append(f"    complete: {recipe.splits}; check with "
                     f"`python -m torchmix.io validate {out}`")
    else:
        lines.append(f"    not complete: {len(todo)} trajectories missing"
                     + (f" (other shards than {shard}/{shards}?)" if shards > 1 else "")
                     + "; re-run to resume")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
