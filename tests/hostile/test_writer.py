"""torchcoadapt/run/writer.py: nothing handed to the writer waits more than HAND_OVER_S, whether
or not more follows; a writer left behind by a killed run never rolls it back; a full disk in the
writer stops the run in one line."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
from tensorboard.compat.proto.event_pb2 import Event

from torchcoadapt.run import checkpoint as ck
from torchcoadapt.run.writer import HAND_OVER_S

from .conftest import TINY

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc")
Cli = Callable[..., tuple[int, str]]


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_ended(pid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and _running(pid):
        time.sleep(0.02)
    assert not _running(pid)


def _steps(log_dir: Path) -> list[int]:
    (path,) = log_dir.glob("events.out.tfevents.*")
    return [e.step for e in map(Event.FromString, RawEventFileLoader(str(path)).Load()) if e.summary.value]


def test_a_single_event_reaches_the_disk_though_the_training_is_killed(tmp_path: Path) -> None:
    """An event queued just after a hand-over waited for the next send, an update or more later: a
    trajectories image logged 3 s before a SIGKILL was lost. Now the hand-over thread sends it
    within HAND_OVER_S, whether or not more follows."""
    script = textwrap.dedent(
        f"""
        import os, signal, time
        from pathlib import Path
        from torchcoadapt.run.writer import HAND_OVER_S, RunWriter
        writer = RunWriter.start()
        events = writer.events(Path({str(tmp_path)!r}))
        events.scalars({{"x": 0.0}}, 0)            # handed over at once (nothing before it)
        events.scalars({{"x": 1.0}}, 1)            # queued: within HAND_OVER_S of the first
        print(writer.proc.pid, flush=True)
        time.sleep(HAND_OVER_S * 5)               # nothing else is sent
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    _wait_ended(int(proc.stdout.split()[0]))
    assert _steps(tmp_path) == [0, 1]
    assert HAND_OVER_S == 0.02


def _orphan_script(run_dir: Path, update: int) -> str:
    """A training that holds the run's lock, hands a checkpoint of ``update`` to a writer it has
    stopped (SIGSTOP: a stalled disk), and is killed."""
    return textwrap.dedent(
        f"""
        import fcntl, os, signal
        from pathlib import Path
        from torchcoadapt.run.writer import RunWriter
        run = Path({str(run_dir)!r})
        fd = os.open(run, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX)
        writer = RunWriter.start()
        head = "torchcoadapt-checkpoint 1 update={{}} size=0 sha256=x\\n"
        writer.checkpoint(run / "checkpoint.pt", head.format(1).encode(), 1)
        writer.wait_saved()
        os.kill(writer.proc.pid, signal.SIGSTOP)
        writer.checkpoint(run / "checkpoint.pt", head.format({update}).encode(), {update})
        print(writer.proc.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )


@pytest.mark.parametrize("resumed", ["still running", "finished"])
def test_an_orphaned_writer_never_rolls_a_finished_run_back(tmp_path: Path, resumed: str) -> None:
    """Stop the writer, SIGKILL the training, resume to the end, then let the old writer go on:
    checkpoint.pt went back from update 300 to 92 while summary.json said 300."""
    import fcntl

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    proc = subprocess.Popen(  # the stopped writer keeps the training's stderr: not captured
        [sys.executable, "-c", _orphan_script(run_dir, 92)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
    )
    assert proc.stdout is not None
    writer = int(proc.stdout.readline())
    assert proc.wait(60) == -signal.SIGKILL
    resume = os.open(run_dir, os.O_RDONLY)  # the resumption takes the lock and runs to update 300
    fcntl.flock(resume, fcntl.LOCK_EX | fcntl.LOCK_NB)
    last = b"torchcoadapt-checkpoint 1 update=300 size=0 sha256=x\n"
    (run_dir / "checkpoint.pt").write_bytes(last)
    if resumed == "finished":
        os.close(resume)  # the resumption ended: the lock is free again
    try:
        os.kill(writer, signal.SIGCONT)  # the old writer goes on
        _wait_ended(writer)
    finally:
        if resumed != "finished":
            os.close(resume)
    assert (run_dir / "checkpoint.pt").read_bytes() == last
    assert not list(run_dir.glob(".checkpoint.pt.*.tmp"))


@pytest.mark.parametrize("errno_name", ["ENOSPC", "EROFS"])
def test_a_full_disk_or_read_only_directory_stops_in_one_line(
    tmp_path: Path, train_app: Any, cli: Cli, monkeypatch: pytest.MonkeyPatch, errno_name: str
) -> None:
    """The writer process cannot replace the checkpoint: the failure is made in that process, by a
    ``sitecustomize`` it imports as it starts."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        textwrap.dedent(
            f"""
            import errno, os
            real = os.replace
            def failing(src, dst, **kwargs):
                if str(dst).endswith({ck.FILENAME!r}):
                    code = errno.{errno_name}
                    raise OSError(code, os.strerror(code), str(dst))
                real(src, dst, **kwargs)
            os.replace = failing
            """
        )
    )
    monkeypatch.setenv("PYTHONPATH", str(hook))
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}")
    assert code == 2 and f"cannot write {run_dir / ck.FILENAME}" in text
    assert os.strerror(getattr(errno, errno_name)) in text
    assert not list(run_dir.glob(".checkpoint.pt.*.tmp"))
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()  # an accepted run keeps its records
