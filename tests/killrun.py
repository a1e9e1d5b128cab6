"""A generator run killed with SIGKILL mid-way, then resumed, beside an uninterrupted
run of the same command (shared by the resume tests of test_datagen*.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py

from datagen import cli
from torchmix import io as tio

REPO = Path(__file__).resolve().parents[1]


def kill_then_resume(tmp_path: Path, train: int, *extra: str) -> tuple[Path, Path]:
    """quickstart with ``train`` short trajectories (and ``extra`` options): killed after
    two trajectory files exist, checked for leaving nothing that looks complete, resumed
    by the same command; returns (resumed folder, uninterrupted folder)."""
    sets = ["--set", f"splits.train={train}", "--set", "splits.valid=0", "--set",
            "splits.test=0", "--set", "simulation.frames=31", "--set",
            "simulation.write_every=4", "--set", "output.previews=0"]
    cmd = [sys.executable, "-m", "datagen", "quickstart", "--device", "cpu", "-q", *sets,
           *extra]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    folder = out / "trajectories" / "train"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if folder.exists() and len(list(folder.glob("*.h5"))) >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "metadata.json").exists() and not (out / "train.h5").exists()
    finished = sorted(p.name for p in folder.glob("*.h5"))
    assert 2 <= len(finished) < train
    for p in folder.glob("*.h5"):  # every file that looks complete is complete
        with h5py.File(p) as f:
            assert f[p.stem]["position"].shape[0] == 31
    assert not tio.validate(out).ok
    assert subprocess.run([*cmd, "--out", str(out)], cwd=REPO, env=env,
                          timeout=300).returncode == 0
    assert not list(folder.glob(f"*{tio.format.TMP_MARK}*"))
    full = tmp_path / "uninterrupted"
    assert cli.main(["quickstart", "--device", "cpu", "-q", *sets, *extra,
                     "--out", str(full)]) == 0
    return out, full
