"""A generator run killed (SIGKILL) or interrupted (Ctrl-C: SIGINT to its process group)
mid-way, then resumed, beside an uninterrupted run of the same command (shared by the
resume tests of test_datagen*.py)."""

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


def _live_in_group(pgid: int) -> list[str]:
    """The processes of process group ``pgid`` that are still running (zombies, dead
    but not yet reaped by an init that does not reap, are not counted); Linux /proc."""
    left = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "
        if int(fields[2]) == pgid and fields[0] != "Z":
            left.append(text[:text.rindex(")") + 1])
    return left


def kill_then_resume(tmp_path: Path, train: int, *extra: str, sig: int = signal.SIGKILL,
                     frames: int = 31, within: float = 15.0, uninterrupted: bool = True
                     ) -> tuple[Path, Path | None]:
    """quickstart with ``train`` trajectories of ``frames`` frames (and ``extra`` options):
    sent ``sig`` once two trajectory files exist (SIGKILL or SIGTERM to the process,
    SIGINT to its process group as Ctrl-C in a terminal; the last two must end the run
    and all its workers within ``within`` seconds, exit code 130, no temp files), checked
    for leaving
    nothing that looks complete, resumed by the same command; returns (resumed folder,
    uninterrupted folder, None unless ``uninterrupted``)."""
    sets = ["--set", f"splits.train={train}", "--set", "splits.valid=0", "--set",
            "splits.test=0", "--set", f"simulation.frames={frames}", "--set",
            "simulation.write_every=4", "--set", "output.previews=0"]
    cmd = [sys.executable, "-m", "datagen", "quickstart", "--device", "cpu", "-q", *sets,
           *extra]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    folder = out / "trajectories" / "train"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if folder.exists() and len(list(folder.glob("*.h5"))) >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    if sig == signal.SIGKILL:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    else:
        t0 = time.time()
        if sig == signal.SIGINT:  # Ctrl-C: the terminal signals the whole group
            os.killpg(proc.pid, sig)
        else:  # `kill PID`: the main process only
            os.kill(proc.pid, sig)
        try:
            rc = proc.wait(timeout=within)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"still running {within} s after signal {sig}") from None
        assert rc == 130, rc
        time.sleep(0.5)
        left = _live_in_group(proc.pid)  # no worker outlives the run
        if left:
            os.killpg(proc.pid, signal.SIGKILL)
        assert not left, f"processes outlived the interrupted run: {left}"
        assert not list(folder.glob(f"*{tio.format.TMP_MARK}*")), "temp files left"
        print(f"interrupted run ended {time.time() - t0:.1f} s after the signal")
    assert not (out / "metadata.json").exists() and not (out / "train.h5").exists()
    finished = sorted(p.name for p in folder.glob("*.h5"))
    assert 2 <= len(finished) < train, finished
    for p in folder.glob("*.h5"):  # every file that looks complete is complete
        with h5py.File(p) as f:
            assert f[p.stem]["position"].shape[0] == frames
    assert not tio.validate(out).ok
    assert subprocess.run([*cmd, "--out", str(out)], cwd=REPO, env=env,
                          timeout=300).returncode == 0
    assert not list(folder.glob(f"*{tio.format.TMP_MARK}*"))
    if not uninterrupted:
        return out, None
    full = tmp_path / "uninterrupted"
    assert cli.main(["quickstart", "--device", "cpu", "-q", *sets, *extra,
                     "--out", str(full)]) == 0
    return out, full
