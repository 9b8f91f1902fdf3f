"""The run's writer process (torchcoadapt/run/writer.py): what it is handed reaches the disk, in
order, whatever happens to the training; its failures reach the training as one message."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
from tensorboard.compat.proto.event_pb2 import Event, SessionLog

from torchcoadapt.records.durable import CheckpointError
from torchcoadapt.run.pictures import LEGEND_PX, SIZE
from torchcoadapt.run.writer import RunWriter

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc")

PATHS = torch.stack([torch.linspace(5, 60, 11)] * 2, -1)[:, None].repeat(1, 2, 1)  # (T + 1, K = 2, 2)
TARGETS = torch.tensor([[60.0, 60.0], [60.0, 5.0]])


def running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_ended(pid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and running(pid):
        time.sleep(0.05)
    assert not running(pid)


def events_in(log_dir: Path) -> list[Event]:
    (path,) = log_dir.glob("events.out.tfevents.*")
    return [Event.FromString(r) for r in RawEventFileLoader(str(path)).Load()]


def test_what_the_writer_is_handed_is_on_disk_in_order_when_it_closes(tmp_path: Path) -> None:
    """Events (a purge, scalars, a drawn picture) and two checkpoints: the checkpoints' bytes as
    handed over, each reported saved, the event file named after the training's process and read
    by TensorBoard's own loader, each record in protobuf's canonical bytes."""
    with RunWriter.start() as writer:
        events = writer.events(tmp_path, purge_step=3)
        events.scalars({"machine/theta_deg": -1.5, "task/success": 1.0}, 3)
        writer.checkpoint(tmp_path / "checkpoint.pt", b"first", 3)
        events.trajectories("task/trajectories", PATHS.tolist(), TARGETS.tolist(), 70.0, "update 4", 4)
        events.scalars({"machine/theta_deg": -2.5}, 4)
        writer.checkpoint(tmp_path / "checkpoint.pt", b"second", 5)
        assert writer.wait_saved() == 5
        events.close()
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"second"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporaries
    (path,) = tmp_path.glob("events.out.tfevents.*")
    assert path.name.endswith(f".{os.getpid()}.0")
    records = list(RawEventFileLoader(str(path)).Load())
    assert all(Event.FromString(r).SerializeToString() == r for r in records)
    read = [Event.FromString(r) for r in records]
    assert read[0].file_version == "brain.Event:2"
    assert read[1].step == 3 and read[1].session_log.status == SessionLog.START
    scalars = [(e.step, {v.tag: v.simple_value for v in e.summary.value}) for e in read if e.summary.value]
    assert scalars[0] == (3, {"machine/theta_deg": -1.5, "task/success": 1.0})
    assert scalars[1][0] == 4 and scalars[1][1].keys() == {"task/trajectories"}
    assert scalars[2] == (4, {"machine/theta_deg": -2.5})
    image = read[3].summary.value[0].image
    assert (image.width, image.height, image.colorspace) == (SIZE, SIZE + LEGEND_PX, 3)
    assert image.encoded_image_string.startswith(b"\x89PNG\r\n\x1a\n")


def test_a_killed_writer_stops_the_training_with_one_message(tmp_path: Path) -> None:
    writer = RunWriter.start()
    writer.events(tmp_path)
    writer.proc.kill()
    writer.proc.wait()
    with pytest.raises(CheckpointError, match=r"the run's writer process \(pid \d+\) ended unexpectedly"):
        for update in range(100):  # the pipe holds a few hand-overs before it reports the writer gone
            writer.checkpoint(tmp_path / "checkpoint.pt", b"x" * 100_000, update)
            writer.wait_saved()
    with pytest.raises(CheckpointError):
        writer.close()


def test_a_checkpoint_that_cannot_be_written_is_reported_and_the_writer_stops(tmp_path: Path) -> None:
    """The writer's message reaches the training where it waits, and again at each later hand-over
    and at the close: the run cannot go on without its checkpoints."""
    (tmp_path / "a-file").write_text("the user's")
    writer = RunWriter.start()
    writer.checkpoint(tmp_path / "a-file" / "checkpoint.pt", b"data", 1)
    message = r"cannot write .*a-file/checkpoint.pt \(.*\); no checkpoint was written, and the run stops here"
    with pytest.raises(CheckpointError, match=message):
        writer.wait_saved()
    with pytest.raises(CheckpointError, match=message):
        for update in range(100):
            writer.checkpoint(tmp_path / "checkpoint.pt", b"data", update)
            writer.wait_saved()
    with pytest.raises(CheckpointError, match=message):
        writer.close()
    assert (tmp_path / "a-file").read_text() == "the user's"
    assert not (tmp_path / "checkpoint.pt").exists()


def test_the_writer_ignores_the_signals_a_terminal_or_a_job_manager_sends(tmp_path: Path) -> None:
    """They are the training's to handle (it ends its update and hands over a checkpoint); SLURM
    sends them to every process of the job (``scancel --signal=USR2``)."""
    with RunWriter.start() as writer:
        writer.checkpoint(tmp_path / "checkpoint.pt", b"before", 1)
        assert writer.wait_saved() == 1  # started, its handlers set
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2):
            os.kill(writer.proc.pid, sig)
        time.sleep(0.2)
        assert writer.proc.poll() is None
        writer.checkpoint(tmp_path / "checkpoint.pt", b"after", 2)
        assert writer.wait_saved() == 2
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"after"
    assert writer.proc.returncode == 0


def test_a_killed_training_loses_nothing_it_handed_over(tmp_path: Path) -> None:
    """SIGKILL of the training right after its hand-overs: the writer still writes them all."""
    script = textwrap.dedent(
        f"""
        import os, signal
        from pathlib import Path
        from torchcoadapt.run.writer import RunWriter
        writer = RunWriter.start()
        events = writer.events(Path({str(tmp_path)!r}))
        for step in range(200):
            events.scalars({{"x": float(step)}}, step)
        writer.checkpoint(Path({str(tmp_path)!r}) / "checkpoint.pt", b"last", 200)
        print(writer.proc.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    wait_ended(int(proc.stdout.split()[0]))
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"last"
    steps = [e.step for e in events_in(tmp_path) if e.summary.value]
    assert steps == list(range(200))


def test_a_training_run_hands_its_files_to_the_writer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run's event file, pictures and checkpoints are written by the writer process: in the
    training's own process, neither an event file nor a checkpoint write is ever made."""
    from conftest import compose_config

    from torchcoadapt.records import durable
    from torchcoadapt.run import checkpoint, logs
    from torchcoadapt.train import train

    def refused(*args: object, **kwargs: object) -> None:
        raise AssertionError("written by the training's own process")

    for module, name in ((logs, "EventFile"), (durable, "write_encoded"), (checkpoint, "write_encoded")):
        monkeypatch.setattr(module, name, refused)
    overrides = ["human=ideal", "train.updates=3", "train.population=2", "train.trials_per_update=4"]
    cfg = compose_config([*overrides, "train.checkpoint_every=2", "log.figure_every=1"])
    summary = train(cfg, tmp_path / "run")
    assert summary["updates"] == 3
    read = events_in(tmp_path / "run")
    assert [e.step for e in read if any(v.tag == "task/trajectories" for v in e.summary.value)] == [0, 1, 2]
    assert [e.step for e in read if any(v.tag == "machine/theta_deg" for v in e.summary.value)] == [0, 1, 2]
    assert checkpoint.read_checkpoint(tmp_path / "run" / "checkpoint.pt")["update"] == 3


def test_a_run_takes_the_writer_its_program_started(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``python -m torchcoadapt.train`` starts its writer before Hydra composes the config; the
    run then uses that one and starts none of its own."""
    from conftest import compose_config

    from torchcoadapt.train import train

    RunWriter.prestart()
    (prestarted,) = RunWriter._prestarted
    started: list[RunWriter] = []
    real_start = RunWriter.start.__func__  # type: ignore[attr-defined]
    monkeypatch.setattr(
        RunWriter, "start", classmethod(lambda cls: started.append(real_start(cls)) or started[-1])
    )
    cfg = compose_config(
        ["human=ideal", "train.updates=2", "train.population=1", "train.trials_per_update=4"]
    )
    train(cfg, tmp_path / "run")
    assert started == [] and RunWriter._prestarted == []
    assert prestarted.proc.returncode == 0  # it wrote the run's files and ended with it
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def test_an_unused_prestarted_writer_ends_with_its_program(tmp_path: Path) -> None:
    """A refused config (or ``--help``) ends the program before any run: its writer, told
    nothing, ends too and leaves nothing behind."""
    script = (
        "from torchcoadapt.run.writer import RunWriter; RunWriter.prestart(); "
        "print(RunWriter._prestarted[0].proc.pid, flush=True)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    wait_ended(int(proc.stdout.split()[0]))
    assert list(tmp_path.iterdir()) == []


def test_the_writer_refuses_a_message_it_does_not_know(tmp_path: Path) -> None:
    """Only an EventFile method's call or the writer's own messages are carried out."""
    from torchcoadapt.run.writer import _frame, serve

    read, write = os.pipe()
    os.write(write, _frame(("open", str(tmp_path), None, 1)) + _frame(("close",)))
    os.close(write)
    replies_r, replies_w = os.pipe()
    with pytest.raises(ValueError, match="unknown message 'close'"):
        serve(read, replies_w)
    for fd in (read, replies_r, replies_w):
        os.close(fd)


def test_a_value_float32_cannot_hold_stops_the_run_naming_it(tmp_path: Path) -> None:
    """The writer died packing a scalar beyond float32's range ("writer ended unexpectedly"); now
    its message names the value and the run stops in one line."""
    writer = RunWriter.start()
    events = writer.events(tmp_path)
    events.scalars({"machine/theta_deg": 1e300}, 7)
    writer.checkpoint(tmp_path / "checkpoint.pt", b"data", 7)
    with pytest.raises(
        CheckpointError, match=r"scalars of step 7: machine/theta_deg=1e\+300 is beyond float32"
    ):
        writer.wait_saved()
    with pytest.raises(CheckpointError):
        writer.close()
