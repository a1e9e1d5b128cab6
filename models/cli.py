"""Command-line entry points: ``train``, ``evaluate`` and ``bench``.

Each ``*_main(argv)`` is a ``torchmix.commands``-style entry point (returns an exit
code; ``torchmix train`` / ``evaluate`` / ``bench-learned``); ``python -m models COMMAND
...`` dispatches to them, with the same error handling as ``torchmix``.
"""

from __future__ import annotations

import sys

from torchmix.cli import run_command

COMMANDS = {
    "train": "train the GNS on a dataset (--preset tiny on a CPU)",
    "evaluate": "roll out a checkpoint on the test split: errors, conservation, plots",
    "bench": "learned vs physical solver: speed and accuracy on the test scenes",
}


def train_main(argv: list[str] | None = None, prog: str = "torchmix train") -> int:
    """Train the GNS on a dataset."""
    from .train import main

    return main(argv, prog)


def evaluate_main(argv: list[str] | None = None, prog: str = "torchmix evaluate") -> int:
    """Roll a checkpoint out on the test split: errors, conservation, plots."""
    from .evaluate import main

    return main(argv, prog)


def bench_main(argv: list[str] | None = None, prog: str = "torchmix bench-learned") -> int:
    """Learned vs physical solver: speed and accuracy on the test scenes."""
    from .bench import main

    return main(argv, prog)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m models COMMAND [ARGS...]\n\ncommands:")
        for name, doc in COMMANDS.items():
            print(f"  {name:<9} {doc}")
        print("\n`python -m models COMMAND --help` describes each command (the same as "
              "`torchmix train`, `torchmix evaluate`, `torchmix bench-learned`).")
        return 0
    fn = {"train": train_main, "evaluate": evaluate_main, "bench": bench_main}.get(argv[0])
    if fn is None:
        print(f"models: unknown command {argv[0]!r}; choose one of {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    prog = f"python -m models {argv[0]}"
    return run_command(prog, lambda rest: fn(rest, prog), argv[1:])
