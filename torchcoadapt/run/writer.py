"""The run's writer: a second process that puts the training's files on disk while it trains.

What the training logs costs it only the hand-over: the events, the trajectory pictures and the
checkpoints go, as they are made, through a pipe to this process, which encodes the events,
draws and compresses the pictures, and writes and syncs the checkpoints, on another core. Measured
on the 2-core machine (docs/performance.md), a 20-update run of 16 trials spent about 3 ms a
picture, 0.07 ms an update on its scalars and 1 to 2 ms of the next update beside each
checkpoint's write in a thread (GIL hand-offs at its system calls) on some 30 ms of training; a
thread cannot take the pictures off the training either, since drawing holds the GIL.

The writer imports neither torch nor protobuf (:mod:`~torchcoadapt.run.events` encodes its
records by hand, :mod:`~torchcoadapt.run.pictures` draws with Pillow), so it starts in some 50 ms,
while the run builds its learners. It writes in the order things were handed over, so a
checkpoint on disk has every event before it on disk too; it flushes the event file whenever it
has nothing else to do (TensorBoard sees each update as it is logged).

Nothing is lost when the training stops: at its end, on an error or on a signal, it hands over
what it queued, the pipe closes, and the writer writes everything before it exits. **The bound in
time**: a checkpoint is handed over at once; an event is queued at most :data:`HAND_OVER_S`
(20 ms), whether or not more follows (a thread of the training hands the queue over when its
oldest event has waited that long), so that a SIGKILL of the training loses only the events of
its last :data:`HAND_OVER_S`, never a checkpoint: the writer still writes all that was handed over.

**The lock**: the training holds the run directory's lock (:mod:`torchcoadapt.records.rundir`)
and waits for its writer before the lock is released. A writer whose training was killed (its
parent changed) takes the lock of a directory itself before it writes there again, and writes
nothing more there when another process holds it (a resumption of the run); nor does it ever
replace a checkpoint with one of an earlier update, so that a writer left behind (stopped, or
stalled on a slow disk) can never roll a run back.

The writer runs in a session of its own and ignores the signals of :data:`IGNORED`, so that a
Ctrl-C, or the SIGTERM or SIGUSR2 that a job manager sends every process of a job, is the
training's alone to handle: it ends its update and hands over its checkpoint. If the
writer itself fails (a full disk) or is killed, the training's next hand-over or wait raises
:class:`~torchcoadapt.records.durable.CheckpointError` with its message, and the run stops.

Frames, both ways: ``length (uint32, little-endian) | pickle``; the replies are
``("saved", update)``, ``("error", message)``.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar

from torchcoadapt.records.durable import CheckpointError, write_encoded
from torchcoadapt.run.events import EventFile

_HEADER = struct.Struct("<I")
IGNORED = tuple(
    getattr(signal, name)
    for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGUSR1", "SIGUSR2")
    if hasattr(signal, name)  # (Windows has the first two only)
)
"""The signals the writer ignores: a terminal's, and what a job manager sends every process of a
job (SLURM's ``scancel --signal=USR2`` for submitit's requeue, SIGTERM at a time limit)."""
EVENT_KINDS = ("summary", "scalars", "image", "trajectories")
"""The messages that are :class:`~torchcoadapt.run.events.EventFile` methods' calls."""
HAND_OVER_S = 0.02
"""Events are handed over together when this much time has passed since the last hand-over."""
_PIPE_BYTES = 1 << 20
"""The pipes' capacity asked for (Linux), so that a checkpoint is handed over without waiting."""


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _read_exactly(fd: int, n: int) -> bytes | None:
    """``n`` bytes from ``fd``, or None at its end (before the first byte or within them)."""
    parts, left = [], n
    while left:
        chunk = os.read(fd, left)
        if not chunk:
            return None
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


def _frame(message: tuple[Any, ...]) -> bytes:
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


def _grow(fd: int) -> None:
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), _PIPE_BYTES)
    except (ImportError, OSError):  # not Linux, or over the system's limit: the default capacity
        pass


class RunWriter:
    """The training's side of the writer process (:meth:`start`)."""

    _prestarted: ClassVar[list[RunWriter]] = []

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdin is not None and proc.stdout is not None
        self.proc = proc
        self._out, self._in = proc.stdin.fileno(), proc.stdout.fileno()
        self._pending = 0  # checkpoints handed over and not yet answered
        self._closed = False
        self._error: str | None = None  # the writer's own message, once it replied one
        self._queued: list[bytes] = []  # frames not yet written into the pipe
        self._handed = time.monotonic()  # when they last were
        self._mutex = threading.Lock()  # the queue and the pipe, shared with the hand-over thread
        self._due = threading.Condition(self._mutex)
        self._timer: threading.Thread | None = None  # hands the queue over when it is due
        self._broken: str | None = None  # the hand-over thread found the writer gone
        self.saved: int | None = None
        """The update of the last checkpoint the writer reported on disk."""

    @classmethod
    def start(cls) -> RunWriter:
        """Start the writer process, with this process's ``torchcoadapt`` and interpreter."""
        package_root = str(Path(__file__).resolve().parents[2])
        code = f"import sys; sys.path.insert(0, {package_root!r}); from {__name__} import main; main()"
        proc = subprocess.Popen(
            [sys.executable, "-c", code],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,  # neither a terminal's Ctrl-C nor its hang-up reaches it
        )
        assert proc.stdin is not None
        _grow(proc.stdin.fileno())
        return cls(proc)

    @classmethod
    def prestart(cls) -> None:
        """Start the writer of the program's first run now: ``python -m torchcoadapt.train`` does,
        before Hydra composes the config, so that the writer's own start-up (some 60 ms) runs beside
        that composition (some 0.4 s) rather than beside the first updates. Unused, it ends with
        the program (its pipe closes), having written nothing."""
        cls._prestarted.append(cls.start())

    @classmethod
    def take(cls) -> RunWriter:
        """The writer :meth:`prestart` started, else a new one (:meth:`start`)."""
        return cls._prestarted.pop() if cls._prestarted else cls.start()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        if kind is None:
            self.close()
        else:  # the run's own error is the one reported; the writer still writes what it was given
            with contextlib.suppress(CheckpointError):
                self.close()

    def send(self, *message: Any, now: bool = False) -> None:
        """Hand ``message`` over: at once with ``now`` or when :data:`HAND_OVER_S` have passed
        since the last hand-over, else within :data:`HAND_OVER_S` from now, with a later message
        or by the hand-over thread (each write wakes the writer: some 50 us of an update of 1 ms).
        Raises :class:`CheckpointError` if the writer has ended."""
        frame = _frame(message)
        with self._mutex:
            self._queued.append(frame)
            if now or time.monotonic() - self._handed >= HAND_OVER_S:
                self._hand_over()
            elif len(self._queued) == 1:  # the first event queued: it is handed over by HAND_OVER_S
                self._arm()

    def hand_over(self) -> None:
        """Write what is queued into the pipe."""
        with self._mutex:
            self._hand_over()

    def _hand_over(self) -> None:
        if self._broken is not None:
            raise CheckpointError(self._broken)
        if not self._queued:
            return
        data, self._queued = b"".join(self._queued), []
        self._handed = time.monotonic()
        try:
            _write_all(self._out, data)
        except (BrokenPipeError, ValueError, OSError):
            self._broken = self._ended()
            raise CheckpointError(self._broken) from None

    def _arm(self) -> None:
        """Wake the hand-over thread (started at the first queued event)."""
        if self._timer is None:
            self._timer = threading.Thread(target=self._hand_over_when_due, name="hand-over", daemon=True)
            self._timer.start()
        self._due.notify()

    def _hand_over_when_due(self) -> None:
        """The hand-over thread: what is queued goes into the pipe :data:`HAND_OVER_S` after the
        last hand-over at the latest, whether or not the training sends more."""
        with self._mutex:
            while not self._closed:
                if not self._queued:
                    self._due.wait()
                    continue
                left = self._handed + HAND_OVER_S - time.monotonic()
                if left > 0:
                    self._due.wait(left)
                    continue
                try:
                    self._hand_over()
                except CheckpointError:  # reported to the training at its next hand-over or wait
                    return

    def events(self, log_dir: Path, purge_step: int | None = None) -> WriterEvents:
        """The run's TensorBoard event file in ``log_dir``, written by the writer."""
        self.send("open", str(log_dir), purge_step, os.getpid())
        return WriterEvents(self)

    def checkpoint(self, path: Path, data: bytes, update: int) -> None:
        """Hand over a checkpoint's bytes, to be written to ``path`` atomically after the events
        handed over before them; :meth:`wait_saved` says when it is on disk."""
        self.send("checkpoint", str(path), data, update, now=True)
        self._pending += 1

    def wait_saved(self) -> int | None:
        """Wait for the checkpoints handed over to be on disk; the update of the last one (None
        if none was written). Raises :class:`CheckpointError` with the writer's message if one
        could not be written."""
        while self._pending:
            reply = self._reply()
            self._pending -= 1
            if reply[0] == "error":
                self._error = reply[1]
                raise CheckpointError(reply[1])
            self.saved = reply[1]
        return self.saved

    def close(self) -> None:
        """Hand over what is queued and close the pipe: the writer writes everything handed over,
        then exits. Waits for it; raises :class:`CheckpointError` if something could not be written."""
        if self._closed:
            return
        assert self.proc.stdin is not None and self.proc.stdout is not None
        error: str | None = None
        try:
            with self._mutex:
                self._closed = True
                self._due.notify()
                self._hand_over()
            self.proc.stdin.close()
            self.wait_saved()
            reply = self._reply(at_end=True)
            if reply is not None and reply[0] == "error":
                error = reply[1]
        except CheckpointError as err:
            error = str(err)
        finally:
            if not self.proc.stdin.closed:
                self.proc.stdin.close()
            self.proc.wait()
        if error is None and self._error is not None:  # its message, already raised at a wait, stands
            error = self._error
        if error is None and self.proc.returncode != 0:  # killed: not all it was handed may be on disk
            error = self._ended()
        self.proc.stdout.close()
        if error is not None:
            raise CheckpointError(error)

    def _reply(self, at_end: bool = False) -> Any:
        head = _read_exactly(self._in, _HEADER.size)
        if head is None:
            if at_end:
                return None
            raise CheckpointError(self._ended())
        body = _read_exactly(self._in, _HEADER.unpack(head)[0])
        if body is None:
            raise CheckpointError(self._ended())
        return pickle.loads(body)

    def _ended(self) -> str:
        """Why the writer ended: its own error message where it left one."""
        if self._error is not None:
            return self._error
        try:
            while (head := _read_exactly(self._in, _HEADER.size)) is not None:
                body = _read_exactly(self._in, _HEADER.unpack(head)[0])
                reply = pickle.loads(body) if body is not None else ("",)
                if reply[0] == "error":
                    return str(reply[1])
        except (OSError, ValueError, pickle.UnpicklingError):
            pass
        try:  # its replies ended: it has closed its pipes, and is ending if not ended
            how = f"exit code {self.proc.wait(timeout=5)}"
        except subprocess.TimeoutExpired:
            how = "it is still running"
        return (
            f"the run's writer process (pid {self.proc.pid}) ended unexpectedly ({how}); "
            f"what it wrote before stays"
        )


class WriterEvents:
    """An :class:`~torchcoadapt.run.events.EventFile`'s methods, the file written by the writer."""

    def __init__(self, writer: RunWriter) -> None:
        self.writer = writer

    def summary(self, summary: Any, step: int) -> None:
        data = summary if isinstance(summary, bytes) else summary.SerializeToString()
        self.writer.send("summary", data, step, time.time())

    def scalars(self, values: dict[str, float], step: int) -> None:
        self.writer.send("scalars", values, step, time.time())

    def image(self, tag: str, png: bytes, height: int, width: int, step: int) -> None:
        self.writer.send("image", tag, png, height, width, step, time.time())

    def trajectories(self, tag: str, paths: Any, targets: Any, screen: float, title: str, step: int) -> None:
        self.writer.send("trajectories", tag, paths, targets, screen, title, step, time.time())

    def close(self) -> None:
        self.writer.send("close_events")


class _Orphan:
    """A writer's guard against writing for a training that is gone (see the module docstring)."""

    def __init__(self, parent: int) -> None:
        self.parent = parent
        self.held: dict[str, int | None] = {}  # directory -> the descriptor of its lock (None: refused)

    def may_write(self, directory: Path) -> bool:
        """Whether this writer may write in ``directory``: its training lives (and holds the
        lock), or the training is gone and this writer took the lock itself."""
        if os.getppid() == self.parent:
            return True
        key = os.path.abspath(directory)
        if key not in self.held:
            self.held[key] = _take_lock(key)
            if self.held[key] is None:
                print(
                    f"the run's writer: {key} is held by another process (its run goes on there); "
                    "what the killed training handed over last is not written",
                    file=sys.stderr,
                )
        return self.held[key] is not None


def _take_lock(directory: str) -> int | None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover (no flock: no lock to take)
        return -1
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _update_on_disk(path: Path) -> int | None:
    """The update in the header of the checkpoint at ``path`` (None: none, or not a checkpoint)."""
    try:
        with open(path, "rb") as f:
            first = f.readline(512)
    except OSError:
        return None
    for word in first.split()[2:3]:
        if word.startswith(b"update=") and word[7:].isdigit():
            return int(word[7:])
    return None


def _unencodable(kind: str, args: list[Any], err: Exception) -> str:
    """The message of an event that cannot be encoded, naming its values beyond float32."""
    if kind == "scalars" and isinstance(args[0], dict):
        bad = [f"{k}={v!r}" for k, v in args[0].items() if not abs(v) <= 3.4028234663852886e38]
        what = ", ".join(bad[:4]) or str(err)
        return f"cannot write the scalars of step {args[1]}: {what} is beyond float32's range; the run stops"
    return f"cannot write the {kind} event ({err}); the run stops here"


def serve(read_fd: int, write_fd: int, parent: int | None = None) -> None:
    """The writer's loop: handle each frame read from ``read_fd`` in turn until its end, replying
    to checkpoints on ``write_fd``; flush the event file whenever no frame is waiting. An OSError
    (a full disk) is replied as an error, and the writer stops. ``parent``: the training's pid;
    once it is gone, the writer writes only where it holds the lock (:class:`_Orphan`), and
    never a checkpoint older than the one on disk."""
    events: EventFile | None = None
    cleaned = False  # whether this writer removed what a killed earlier write left
    buf = bytearray()
    guard = _Orphan(os.getppid() if parent is None else parent)

    def reply(*message: Any) -> None:
        _write_all(write_fd, _frame(message))

    while chunk := os.read(read_fd, _PIPE_BYTES):
        buf += chunk
        while len(buf) >= _HEADER.size and len(buf) >= _HEADER.size + (n := _HEADER.unpack_from(buf)[0]):
            kind, *args = pickle.loads(buf[_HEADER.size : _HEADER.size + n])
            del buf[: _HEADER.size + n]
            try:
                if kind == "checkpoint":
                    path, data, update = args
                    if events is not None and guard.may_write(events.path.parent):
                        events.flush()  # the events handed over before the checkpoint reach the disk first
                    on_disk = _update_on_disk(Path(path))
                    if not guard.may_write(Path(path).parent) or (on_disk is not None and on_disk > update):
                        reply("saved", update)  # a later run has the directory: this one is not written
                        continue
                    try:
                        write_encoded(Path(path), data, clean=not cleaned)
                    except CheckpointError as err:
                        reply("error", str(err))
                        return
                    cleaned = True
                    reply("saved", update)
                elif kind == "open":
                    log_dir, purge_step, pid = args
                    events = EventFile(Path(log_dir), purge_step, pid=pid)
                elif kind == "close_events":
                    if events is not None:
                        events.close()
                    events = None
                elif kind in EVENT_KINDS:
                    if events is not None and guard.may_write(events.path.parent):
                        try:
                            getattr(events, kind)(*args)
                        except (OverflowError, struct.error) as err:  # a value float32 cannot hold
                            reply("error", _unencodable(kind, args, err))
                            return
                else:
                    raise ValueError(f"the writer was handed an unknown message {kind!r}")
            except OSError as err:
                where = getattr(err, "filename", None) or (events.path if events is not None else "")
                reply("error", f"cannot write {where} ({err.strerror or err}); the run stops here")
                return
        if events is not None and guard.may_write(events.path.parent):
            events.flush()
    if events is not None and guard.may_write(events.path.parent):
        events.close()


def main() -> None:
    """The writer process: frames on stdin, replies on what was stdout (stdout itself goes to
    stderr, so that nothing else can write into the replies)."""
    for sig in IGNORED:
        signal.signal(sig, signal.SIG_IGN)
    replies = os.dup(1)
    os.dup2(2, 1)
    serve(0, replies)  # an error in it is printed to stderr, and ends the writer
