"""A generator run killed (SIGKILL) or interrupted (Ctrl-C: SIGINT to its process group)
mid-way, then resumed, beside an uninterrupted run of the same command (shared by the
resume tests of test_datagen*.py and test_generator_faults.py).

Nothing here waits a fixed time or asserts a duration: the run is frozen (SIGSTOP to
its process group) the moment its first trajectories are committed, so it cannot
finish before the signal however fast the machine; then every wait is for a
condition (an exit, the last process of the run gone) under a generous deadline.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import h5py

from datagen import cli
from torchmix import io as tio

REPO = Path(__file__).resolve().parents[1]
DEADLINE = 180.0
"""Seconds any wait may take before it counts as a hang (generous: slow CI machines)."""


def live_in_group(pgid: int) -> list[str]:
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


def wait_until(cond: Callable[[], object], what: str, deadline: float = DEADLINE,
               poll: float = 0.01) -> object:
    """Poll ``cond()`` until it is true (returned) or ``deadline`` seconds pass
    (AssertionError naming ``what``)."""
    end = time.monotonic() + deadline
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"not within {deadline:.0f} s: {what}")
        time.sleep(poll)


def wait_group_gone(pgid: int, deadline: float = DEADLINE) -> None:
    """Wait until no process of group ``pgid`` runs; if some still do at the deadline,
    kill them (not to leak them into other tests) and fail, naming them."""
    try:
        wait_until(lambda: not live_in_group(pgid), f"the processes of run {pgid} to end",
                   deadline, poll=0.05)
    except AssertionError:
        left = live_in_group(pgid)
        if left:
            os.killpg(pgid, signal.SIGKILL)
        raise AssertionError(f"processes outlived the run: {left}") from None


def committed(folder: Path) -> list[Path]:
    """Finished trajectory files in ``folder`` (temp files excluded)."""
    return [p for p in folder.glob("*.h5") if tio.format.TMP_MARK not in p.name]


def freeze_when(proc: subprocess.Popen, folder: Path, count: int) -> int:
    """Wait until ``count`` trajectories of ``proc``'s run are committed, then stop its
    whole process group (SIGSTOP) and return how many files exist while it is frozen.
    Fails if the run ended before (it would then have nothing left to interrupt)."""
    wait_until(lambda: proc.poll() is not None or len(committed(folder)) >= count,
               f"{count} trajectories committed")
    os.killpg(proc.pid, signal.SIGSTOP)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    return len(committed(folder))


def _resume_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGCONT)
    except ProcessLookupError:  # none left (a run without worker processes)
        pass


def kill_then_resume(tmp_path: Path, train: int, *extra: str, sig: int = signal.SIGKILL,
                     frames: int = 31, uninterrupted: bool = True
                     ) -> tuple[Path, Path | None]:
    """quickstart with ``train`` trajectories of ``frames`` frames (and ``extra`` options),
    frozen once a trajectory is committed and then sent ``sig``: SIGKILL to the main
    process only (as the OOM killer or `kill -9`), SIGTERM to the main process (`kill`, a
    scheduler) or SIGINT to the process group (Ctrl-C in a terminal). Checks that every
    process of the run ends (the workers with their parent, also after SIGKILL); after
    SIGINT/SIGTERM exit code 130, no temp files and no trajectory started after the
    signal (at most one per worker, those in flight, finished); that nothing looks
    complete; resumes by the same command. Returns (resumed folder, uninterrupted
    folder, None unless ``uninterrupted``)."""
    sets = ["--set", f"splits.train={train}", "--set", "splits.valid=0", "--set",
            "splits.test=0", "--set", f"simulation.frames={frames}", "--set",
            "simulation.write_every=4", "--set", "output.previews=0"]
    cmd = [sys.executable, "-m", "datagen", "quickstart", "--device", "cpu", "-q", *sets,
           *extra]
    workers = int(extra[extra.index("--workers") + 1]) if "--workers" in extra else 1
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    folder = out / "trajectories" / "train"
    try:
        at_signal = freeze_when(proc, folder, 1)
        assert at_signal < train
        if sig == signal.SIGKILL:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=DEADLINE)
            _resume_group(proc.pid)  # the workers run on: they must notice
        else:
            if sig == signal.SIGINT:  # Ctrl-C: the terminal signals the whole group
                os.killpg(proc.pid, sig)
            else:  # `kill PID`: the main process only
                os.kill(proc.pid, sig)
            _resume_group(proc.pid)
            rc = proc.wait(timeout=DEADLINE)
            assert rc == 130, rc
        wait_group_gone(proc.pid)  # no worker outlives the run
    finally:
        if proc.poll() is None or live_in_group(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    finished = sorted(p.name for p in committed(folder))
    if sig != signal.SIGKILL:
        assert not list(folder.glob(f"*{tio.format.TMP_MARK}*")), "temp files left"
        # stopped at once: queued trajectories were cancelled, only in-flight ones (at
        # most one per worker and batch) may have been committed after the signal
        batch = int(extra[extra.index("--batch") + 1]) if "--batch" in extra else 1
        assert len(finished) <= at_signal + workers * batch, (at_signal, finished)
    assert not (out / "metadata.json").exists() and not (out / "train.h5").exists()
    assert 1 <= len(finished) < train, finished
    for p in committed(folder):  # every file that looks complete is complete
        with h5py.File(p) as f:
            assert f[p.stem]["position"].shape[0] == frames
    assert not tio.validate(out).ok
    assert subprocess.run([*cmd, "--out", str(out)], cwd=REPO, env=env,
                          timeout=600).returncode == 0
    assert not list(folder.glob(f"*{tio.format.TMP_MARK}*"))
    if not uninterrupted:
        return out, None
    full = tmp_path / "uninterrupted"
    assert cli.main(["quickstart", "--device", "cpu", "-q", *sets, *extra,
                     "--out", str(full)]) == 0
    return out, full
