"""The ``torchmix`` command: a thin dispatcher over sub-command plugins.

Sub-commands are registered as entry points in the group ``torchmix.commands``
(pyproject.toml), so that ``torchmix`` itself never imports ``datagen`` or ``models``.
Each entry point is a ``main(argv: list[str] | None) -> int | None``.

The project's own user-facing errors (``SceneError``, ``StateError``,
``SimulationError``, ``DatasetFormatError``, ``RecipeError``, ...: exception classes
defined in ``torchmix``, ``datagen`` or ``models`` whose name ends in ``Error``) are
printed as ``torchmix CMD: error: MESSAGE`` with exit status 2; set ``TORCHMIX_DEBUG=1``
(or pass ``--debug`` before the command) for the traceback. This module also holds the
argparse value checks the sub-commands share (:func:`positive_int`, ...).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from importlib.util import find_spec
from pathlib import Path

GROUP = "torchmix.commands"
DEBUG_ENV = "TORCHMIX_DEBUG"
#: Packages whose ``*Error`` exceptions are user-facing (their message says what to do).
PROJECT_PACKAGES = ("torchmix", "datagen", "models")

#: One line per built-in command for ``torchmix --help`` (plugins not listed here show the
#: first line of their entry point's docstring).
DESCRIPTIONS = {
    "generate": "generate a trajectory dataset (HDF5) from a recipe{recipes}",
    "validate": "check a dataset folder against the format and list every problem",
    "export": "export a dataset to another format (LeRobot)",
    "train": "train the GNS baseline on a dataset (--preset tiny on a CPU)",
    "evaluate": "roll a trained checkpoint out on the test split: errors, conservation",
    "bench": "benchmark the solver: particle-steps per second, density error, memory",
    "bench-learned": "learned vs physical solver: speed and accuracy on the test scenes",
    "demo": "a two-phase dam break: PNG frames and conservation figures in out/demo",
}


def _commands() -> dict:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def recipe_names() -> list[str]:
    """Names of the recipes in the checkout's ``datasets/`` folder (next to ``datagen``),
    found without importing ``datagen``; empty where there is none."""
    try:
        spec = find_spec("datagen")
    except (ImportError, ValueError):
        return []
    if spec is None or not spec.origin:
        return []
    folder = Path(spec.origin).resolve().parents[1] / "datasets"
    return sorted(p.stem for p in folder.glob("*.toml"))


def describe(name: str, ep) -> str:
    """The one-line description of command ``name`` for ``torchmix --help``."""
    if name in DESCRIPTIONS:
        names = recipe_names()
        return DESCRIPTIONS[name].format(recipes=f" ({', '.join(names)})" if names else "")
    try:
        doc = ep.load().__doc__ or ""
    except Exception:  # noqa: BLE001 - a broken plugin still gets listed
        doc = ""
    return doc.strip().splitlines()[0] if doc.strip() else ep.value


def _help(cmds: dict) -> str:
    lines = ["usage: torchmix [--debug] COMMAND [ARGS...]", "",
             "Multiphase SPH on PyTorch tensors: datasets, learned baselines, benchmarks.",
             "", "commands:"]
    lines += [f"  {name:<14} {describe(name, cmds[name])}" for name in sorted(cmds)]
    lines += ["", "`torchmix COMMAND --help` describes each command. --debug (or "
              f"{DEBUG_ENV}=1) shows the traceback of an error."]
    return "\n".join(lines)


def is_user_error(exc: BaseException) -> bool:
    """True for the project's own errors that carry a message meant for the user."""
    for cls in type(exc).__mro__:
        if cls.__name__.endswith("Error") and cls.__module__.split(".")[0] in PROJECT_PACKAGES:
            return True
    return False


def run_command(prog: str, fn: Callable[[list[str]], int | None], argv: list[str],
                debug: bool = False) -> int:
    """``fn(argv)`` as the command ``prog``: the project's errors (:func:`is_user_error`)
    become ``prog: error: message`` on stderr and exit status 2, unless ``debug`` or
    ``TORCHMIX_DEBUG=1``; Ctrl-C exits with 130."""
    debug = debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        return int(fn(argv) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if debug or not is_user_error(e):
            raise
        print(f"{prog}: error: {e}", file=sys.stderr)
        print(f"({type(e).__name__}; {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = False
    while argv and argv[0] == "--debug":
        debug, argv = True, argv[1:]
    cmds = _commands()
    if not argv or argv[0] in ("-h", "--help"):
        print(_help(cmds))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in cmds:
        print(
            f"torchmix: unknown command {name!r}; choose one of {', '.join(sorted(cmds))}",
            file=sys.stderr,
        )
        return 2
    return run_command(f"torchmix {name}", cmds[name].load(), rest, debug)


# --------------------------------------------------------------------------- validate


def validate_main(argv: list[str] | None = None) -> int:
    """``torchmix validate DIR [--full]`` (and ``torchmix validate pack DIR SPLIT OUT``).

    The older spelling ``torchmix validate validate DIR`` still works."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["pack"]:
        from .io.__main__ import main as io_main

        return io_main(argv)
    if argv[:1] == ["validate"]:
        argv = argv[1:]
    p = argparse.ArgumentParser(
        prog="torchmix validate",
        description="Check a dataset folder against the format schema and list every "
                    "problem; exit status 1 if there is any. (`torchmix validate pack DIR "
                    "SPLIT OUT` copies a linked split file into one self-contained file.)")
    p.add_argument("path", help="dataset folder (holds metadata.json, train.h5, ...)")
    p.add_argument("--full", action="store_true",
                   help="read every frame (default: first and last frame of each dataset)")
    args = p.parse_args(argv)
    from .io import validate

    rep = validate(args.path, full=args.full)
    print(rep)
    return 0 if rep.ok else 1


# --------------------------------------------------------------------------- argparse checks


def _number(kind: type, test: Callable[[float], bool], what: str, example: str):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if kind is int else 'a number'}; "
                f"give {what}, e.g. {example}") from None
        if value != value or not test(value):  # NaN fails every test
            raise argparse.ArgumentTypeError(f"got {text}; give {what}, e.g. {example}")
        return value

    parse.__name__ = f"{what} ({kind.__name__})"
    return parse


def positive_int(example: str = "10"):
    """argparse ``type=``: an integer >= 1 (the error names the value and an example)."""
    return _number(int, lambda v: v >= 1, "an integer of at least 1", example)


def nonnegative_int(example: str = "0"):
    """argparse ``type=``: an integer >= 0."""
    return _number(int, lambda v: v >= 0, "an integer of at least 0", example)


def positive_float(example: str = "1.0"):
    """argparse ``type=``: a finite number > 0."""
    return _number(float, lambda v: 0 < v < float("inf"), "a number above 0", example)


def nonnegative_float(example: str = "0"):
    """argparse ``type=``: a finite number >= 0."""
    return _number(float, lambda v: 0 <= v < float("inf"), "a number of at least 0", example)


if __name__ == "__main__":
    sys.exit(main())
