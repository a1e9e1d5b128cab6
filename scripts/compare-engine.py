"""Compare tests/make_engine_reference.py's cases, run now on DEVICE, with a reference
file the code before the engine made on the same device (the GPU host has no Warp CPU
backend, so the CPU reference in tests/data cannot be compared there):

    python scripts/compare-engine.py OLD.pt [DEVICE]

Prints, per case, whether the iteration counts and every tensor are bitwise equal (and
the largest difference where not); exits 1 if any case differs.
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from make_engine_reference import cases, run  # noqa: E402


def main() -> int:
    old = torch.load(sys.argv[1])
    device = sys.argv[2] if len(sys.argv) > 2 else "cuda"
    name_of = torch.cuda.get_device_name(0) if device.startswith("cuda") else "cpu"
    print(f"device: {device} ({name_of}); reference: {sys.argv[1]}")
    bad = 0
    for name, scene, dtype in cases():
        ref, out = old[name], run(scene, dtype, device)
        diffs = []
        for key in ("x", "v", "alpha", "accel", "kappa"):
            if ref[key] is None or out[key] is None:
                if (ref[key] is None) != (out[key] is None):
                    diffs.append(f"{key}: one is None")
                continue
            if not torch.equal(ref[key], out[key]):
                diffs.append(f"{key} max diff {(ref[key] - out[key]).abs().max().item():.3g}")
        if out["iterations"] != ref["iterations"]:
            diffs.append("iteration counts differ")
        bad += bool(diffs)
        print(f"{name:28s} {'bitwise equal' if not diffs else '; '.join(diffs)}")
    print(f"{len(cases()) - bad} of {len(cases())} cases bitwise equal")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
