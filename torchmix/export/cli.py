"""``torchmix export lerobot DATASET_OR_RECIPE --repo-id NAME --root DIR`` and
``torchmix export lagrangebench DATASET_OR_RECIPE --out DIR``.

Also ``python -m torchmix.export lerobot ...``. Run ``--help`` for the options.
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib.metadata import entry_points
from pathlib import Path

EPILOG = """\
examples:
  torchmix export lerobot data/stir2d --repo-id me/stir2d --root out/lerobot/stir2d
  torchmix export lerobot stir2d --repo-id me/stir2d --root out/lr --set splits.train=4
  torchmix export lerobot data/stir2d --repo-id me/stir2d --root out/lr --push
  torchmix export lerobot data/pour2d --repo-id me/pour2d --root out/lr --fluid-particles 64

DATASET_OR_RECIPE is a finished torchmix dataset folder (with metadata.json), or a
recipe (file or name in datasets/) that is first generated with `torchmix generate`
into --data. Trajectories without actions (no driven body) are skipped. Nothing is
uploaded unless --push is given; without it the export runs offline
(HF_HUB_OFFLINE=1). Needs the optional extra: pip install 'torchmix[lerobot]'
(lerobot[dataset] >=0.6.1,<0.7, Python >= 3.12). Read the result with
  from lerobot.datasets.lerobot_dataset import LeRobotDataset
  ds = LeRobotDataset("me/stir2d", root="out/lerobot/stir2d", video_backend="pyav")
"""


LB_EPILOG = """\
examples:
  torchmix export lagrangebench data/quickstart --out out/lb/quickstart
  torchmix export lagrangebench quickstart --out out/lb/qs --data data/qs --set splits.train=4

The result trains with LagrangeBench 0.2.0's own main.py and default configuration
(dataset.src=out/lb/quickstart); see docs/lagrangebench.md for what its models see.
scripts/check-lagrangebench.sh installs LagrangeBench and checks that end to end.
Needs only h5py and numpy (no JAX).
"""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: use WIDTHxHEIGHT, e.g. 160x120") from e
    return w, h


def _grid(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: use cells per axis, e.g. 4x4") from e


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number of particles >= 1")
    return n


def _recipe_args(p: argparse.ArgumentParser) -> None:
    """--data, --set, --device: how a recipe given instead of a dataset is generated."""
    p.add_argument("--data", type=Path, default=None,
                   help="for a recipe: where to generate it (default data/<recipe stem>)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="for a recipe: override a value, as in `torchmix generate --set`")
    p.add_argument("--device", default="cpu",
                   help="for a recipe: device for generation (default cpu)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="torchmix export",
        description="Export torchmix trajectory datasets to other formats.",
    )
    sub = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    lr = sub.add_parser(
        "lerobot", help="a LeRobot dataset (videos, body state, fluid summary, actions)",
        description="Export trajectories with a driven body (stirring / actuated families) "
                    "as a LeRobot dataset (format v3.0) through lerobot's own API: "
                    "observation.images.<camera> (rendered videos), observation.state "
                    "(body pose and velocity), observation.environment_state (per-phase "
                    "fill of a coarse grid), action (the commanded velocity), one task "
                    "text per episode; fps = 1 / frame dt.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    lr.add_argument("dataset", metavar="DATASET_OR_RECIPE",
                    help="torchmix dataset folder, or a recipe (.toml or a name in datasets/)")
    lr.add_argument("--repo-id", required=True, help="LeRobot / Hub dataset id, e.g. me/stir2d")
    lr.add_argument("--root", required=True, type=Path,
                    help="output folder of the LeRobot dataset (must not exist)")
    lr.add_argument("--split", dest="splits", action="append", default=None,
                    choices=("train", "valid", "test"),
                    help="split to export (repeatable; default: train)")
    lr.add_argument("--camera", dest="cameras", action="append", default=None,
                    help="camera to render: front (2D and 3D), side, top (3D); repeatable "
                         "(default: all for the dimension)")
    lr.add_argument("--resolution", type=_size, default=(160, 120), metavar="WxH",
                    help="video size in pixels, even (default 160x120)")
    lr.add_argument("--grid", type=_grid, default=None, metavar="NxM[xL]",
                    help="cells per axis of observation.environment_state (default 4 per "
                         "axis)")
    lr.add_argument("--max-episodes", type=int, default=None,
                    help="export at most this many episodes")
    lr.add_argument("--fluid-particles", type=_positive, default=None, metavar="N",
                    help="pouring episodes: add observation.fluid, the positions and "
                         "fractions of a fixed subset of N fluid particles (default off)")
    lr.add_argument("--crf", type=int, default=None,
                    help="video quality, lower is better (default: LeRobot's)")
    lr.add_argument("--overwrite", action="store_true",
                    help="replace a LeRobot dataset already in --root")
    lr.add_argument("--push", action="store_true",
                    help="upload to the Hugging Face Hub afterwards (needs a token; off by "
                         "default)")
    lr.add_argument("--private", action="store_true", help="with --push: a private repo")
    _recipe_args(lr)
    lr.add_argument("-q", "--quiet", action="store_true",
                    help="no per-episode progress, and the video encoder's and the datasets "
                         "library's own output cut to errors")
    lb = sub.add_parser(
        "lagrangebench", help="a LagrangeBench 0.2.0 dataset (constant N, typed phases)",
        description="Export a torchmix dataset as a LagrangeBench dataset: self-contained "
                    "train/valid/test.h5 (position, particle_type, volume_fraction), one "
                    "particle count (pad rows typed -1 that link to nothing), a frame "
                    "starting at 0 with bounds at the container walls, phases as "
                    "particle types, force.py for gravity, metadata.json with "
                    "LagrangeBench's statistics.",
        epilog=LB_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    lb.add_argument("dataset", metavar="DATASET_OR_RECIPE",
                    help="torchmix dataset folder, or a recipe (.toml or a name in datasets/)")
    lb.add_argument("--out", required=True, type=Path,
                    help="output folder (must be empty or absent)")
    lb.add_argument("--overwrite", action="store_true",
                    help="replace an earlier LagrangeBench export in --out")
    _recipe_args(lb)
    lb.add_argument("-q", "--quiet", action="store_true", help="no per-trajectory progress")
    return p


def _generate(recipe: str, out: Path, overrides: list[str], device: str, quiet: bool) -> int:
    """Run the ``generate`` plugin (datagen) through its entry point: torchmix itself never
    imports datagen."""
    eps = [ep for ep in entry_points(group="torchmix.commands") if ep.name == "generate"]
    if not eps:
        print("torchmix export: generating a recipe needs the `generate` command "
              "(datagen); give a dataset folder instead", file=sys.stderr)
        return 2
    argv = [recipe, "--out", str(out), "--device", device, "--no-previews"]
    for o in overrides:
        argv += ["--set", o]
    if quiet:
        argv.append("-q")
    return int(eps[0].load()(argv) or 0)


def _source(args) -> tuple[Path | None, int]:
    """The dataset folder to export (generating a recipe first), or (None, exit code)."""
    src = Path(args.dataset)
    if not (src.is_dir() and (src / "metadata.json").exists()):
        if src.is_dir():
            print(f"torchmix export: {src} has no metadata.json (not a finished torchmix "
                  "dataset; re-run `torchmix generate` to finish it)", file=sys.stderr)
            return None, 2
        out = args.data if args.data is not None else Path("data") / Path(args.dataset).stem
        rc = _generate(args.dataset, out, args.overrides, args.device, args.quiet)
        if rc:
            return None, rc
        src = out
    return src, 0


def _main_lagrangebench(args) -> int:
    from .lagrangebench import ExportError, export_lagrangebench

    src, rc = _source(args)
    if src is None:
        return rc

    def progress(split: str, key: str, i: int, n: int) -> None:
        if not args.quiet:
            print(f"trajectory {i}/{n}: {split}/{key}", flush=True)

    try:
        meta = export_lagrangebench(src, args.out, overwrite=args.overwrite,
                                    progress=progress)
    except ExportError as e:
        print(f"torchmix export: {e}", file=sys.stderr)
        return 2
    rows = [e for v in meta["torchmix_export"]["trajectories"].values() for e in v]
    padded = sum(1 for e in rows if e["pad_rows"])
    n = meta["num_particles_max"]
    how = (f"{padded} of {len(rows)} trajectories padded to N = {n} (pad rows typed -1)"
           if padded else f"every trajectory already has N = {n} rows (no padding)")
    print(f"wrote LagrangeBench dataset to {args.out}: {how}; bounds {meta['bounds']}; "
          f"types {meta['particle_types']}"
          + ("; force.py (gravity)" if meta["force_py"] else ""))
    return 0


def _quiet_encoders() -> None:
    """For -q: SVT-AV1's banner and FFmpeg's info lines (both native, on stderr) and the
    datasets library's progress bars down to errors (set before lerobot loads them)."""
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 log level: 1 = errors
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    try:
        import av.logging

        av.logging.set_libav_level(av.logging.ERROR)
    except (ImportError, AttributeError):  # PyAV absent (require_lerobot says so) or old
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``torchmix export``; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.format == "lagrangebench":
        return _main_lagrangebench(args)
    if not args.push:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.quiet:
        _quiet_encoders()
    from .lerobot import ExportError, export_lerobot, require_lerobot

    try:
        require_lerobot()  # before any generation: fail fast without the extra
    except ExportError as e:
        print(f"torchmix export: {e}", file=sys.stderr)
        return 2
    src, rc = _source(args)
    if src is None:
        return rc

    def progress(i: int, n: int, ep) -> None:
        if not args.quiet:
            print(f"episode {i + 1}/{n}: {ep.split}/{ep.key} ({ep.family}: {ep.task})",
                  flush=True)

    try:
        export_lerobot(src, args.repo_id, args.root, splits=args.splits or ("train",),
                       cameras=args.cameras, resolution=args.resolution, grid=args.grid,
                       max_episodes=args.max_episodes,
                       fluid_particles=args.fluid_particles, crf=args.crf,
                       overwrite=args.overwrite, push=args.push, private=args.private,
                       progress=progress)
    except ExportError as e:
        print(f"torchmix export: {e}", file=sys.stderr)
        return 2
    print(f"wrote LeRobot dataset {args.repo_id} to {args.root}"
          + (" and pushed it to the Hub" if args.push else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
