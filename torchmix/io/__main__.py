"""``python -m torchmix.io validate DIR`` / ``python -m torchmix.io pack DIR SPLIT OUT``."""

from __future__ import annotations

import argparse
import sys

from .checks import validate
from .format import DatasetFormatError, pack_split


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchmix.io",
                                description="Tools for torchmix trajectory datasets.")
    sub = p.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("validate", help="check a dataset folder and list every problem",
                       description="Check a dataset folder against the format schema and "
                                   "list every problem; exit status 1 if there is any.")
    v.add_argument("path", help="dataset folder (holds metadata.json, train.h5, ...)")
    v.add_argument("--full", action="store_true",
                   help="check the values of every frame (default: every frame is read "
                        "and its checksums verified; values are checked in the first and "
                        "last frame)")
    k = sub.add_parser("pack", help="copy a linked split file into one self-contained file",
                       description="Copy <DIR>/<SPLIT>.h5 with all its linked trajectory "
                                   "files into one self-contained HDF5 file.")
    k.add_argument("path", help="dataset folder")
    k.add_argument("split", choices=("train", "valid", "test"))
    k.add_argument("out", help="output .h5 file")
    args = p.parse_args(argv)
    if args.cmd == "validate":
        rep = validate(args.path, full=args.full)
        print(rep)
        return 0 if rep.ok else 1
    try:
        print(pack_split(args.path, args.split, args.out))
    except DatasetFormatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
