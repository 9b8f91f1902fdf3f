"""The learner process: where an update's learning step runs with ``serve.learn_on=process``.

The event loop keeps each participant's :class:`~torchcoadapt.serve.learner.ParticipantLearner`
(it issues their trials and replays them); when a trial completes an update, the loop hands the
update's :class:`~torchcoadapt.serve.learner.UpdateJob` to the learner process, whose copy of
that participant's learner runs the step (:meth:`ParticipantLearner.run`: ``learning_step``, the
package's one update) and gives back the record and the learner's state, which the loop's learner
takes (``restore``) before it issues the next trial. The step then runs on another core, with an interpreter
of its own: it neither stalls the event loop nor waits on its lock (a worker thread's tensor
operations do, one by one: docs/serve.md, "Load").

``serve.learner_processes`` of them (a participant's updates always in the same one) serve every
study of the Python process that started them (``python -m
torchcoadapt.serve.worker <fd>``, a fresh interpreter: nothing of the caller's ``__main__`` is run
again), a copy of a learner per (study, participant). It runs in a session of its own (a Ctrl-C
in the terminal is the server's, which then closes it), and ends when its pipe closes: at
:func:`shutdown`, or when the server dies (a SIGKILL leaves no process behind). Jobs run one at a
time, in the order given; one thread sends them (pickled there, off the event loop), another
reads the replies. A job that fails in the process is a :class:`RuntimeError` with its one line.
A job whose process died is given to a new one, once; if that one dies too it is
:class:`LearnerGoneError` (the server answers 503, and the page sends the trial again). A process
that cannot start at all (its imports fail) makes :attr:`LearnerProcess.usable` false, with one
warning: the study's updates then run on the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import os
import pickle
import signal
import socket
import stat
import subprocess
import sys
import threading
from collections import deque
from concurrent.futures import Future, InvalidStateError, ThreadPoolExecutor
from multiprocessing.connection import Connection
from typing import Any

from torchcoadapt.serve.config import StudyConfig
from torchcoadapt.serve.learner import ParticipantLearner, UpdateJob

log = logging.getLogger(__name__)

_SAID: list[str] = []  # the warning that a process could not start, once said

START_S = 120.0
"""The longest a new process may take to say it is ready (torch's import on a slow machine)."""


def _send(conn: Connection, message: Any) -> None:
    # plain pickles: a Connection's own pickler would share torch tensors' memory between processes
    conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(conn: Connection) -> Any:
    return pickle.loads(conn.recv_bytes())


def _settle(done: Future[Any], value: Any = None, error: BaseException | None = None) -> None:
    """Give ``done`` its answer, unless its waiter gave up on it (a request cancelled)."""
    with contextlib.suppress(InvalidStateError):
        if error is not None:
            done.set_exception(error)
        else:
            done.set_result(value)


class LearnerGoneError(RuntimeError):
    """The learner process died with a job in hand (its next job starts a new one)."""


class _Channel:
    """The learner process of this Python process: one thread starts it and sends it the jobs
    (pickled there, off the event loop), another reads its replies, so that a job's pickling and
    sending overlap the process's work on the one before."""

    def __init__(self) -> None:
        self.io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="learner-io")
        self.proc: subprocess.Popen[bytes] | None = None
        self.conn: Connection | None = None
        self.reader: threading.Thread | None = None
        self.pending: deque[Future[Any]] = deque()  # sent to the running process, in order
        self.reading = False  # whether the running process's reader still reads (under the lock)
        self.lock = threading.Lock()
        self.known: set[int] = set()  # the studies the running process has been told of
        self.broken: str | None = None  # why a process could not start (then none is tried again)

    def submit(self, key: int, args: tuple[Any, ...], job: UpdateJob) -> Future[Any]:
        done: Future[Any] = Future()
        self.io.submit(self._send_job, key, args, job, done)
        return done

    # -- on the I/O thread

    def ensure(self) -> None:
        with self.lock:
            reading = self.reading
        if self.proc is not None and self.proc.poll() is None and reading:
            return
        self.stop()
        if self.broken is not None:
            raise LearnerGoneError(self.broken)
        ours, theirs = socket.socketpair()
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "torchcoadapt.serve.worker", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), start_new_session=True,
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        finally:
            theirs.close()  # the process holds its end: a closed pipe is the server gone
        conn = Connection(ours.detach())
        why = None
        if not conn.poll(START_S):
            why = f"it did not say it was ready in {START_S:.0f} s"
        else:
            try:
                kind, value = _recv(conn)
                why = None if kind == "ready" else str(value)
            except (EOFError, OSError):
                why = "it ended as it started"
        if why is not None:
            conn.close()
            proc.kill()
            proc.wait()
            self.broken = f"the learner process could not start ({why})"
            if not _SAID:  # once, however many processes could not start
                _SAID.append(self.broken)
                log.warning("%s: updates run on the event loop", self.broken)
            raise LearnerGoneError(self.broken)
        with self.lock:
            self.proc, self.conn, self.pending, self.reading = proc, conn, deque(), True
        self.reader = threading.Thread(
            target=self._read, args=(conn, self.pending), name="learner-replies", daemon=True
        )
        self.reader.start()

    def _send_job(self, key: int, args: tuple[Any, ...], job: UpdateJob, done: Future[Any]) -> None:
        for _ in range(3):  # a process that ends as soon as it is ready, three times, is gone
            try:
                self.ensure()
            except LearnerGoneError as err:
                _settle(done, error=err)
                return
            with self.lock:  # a process whose reader has stopped takes no job: its answer would never come
                if self.reading:
                    self.pending.append(done)
                    break
        else:
            _settle(done, error=LearnerGoneError("the learner process ended during an update"))
            return
        assert self.conn is not None
        try:
            if key not in self.known:
                _send(self.conn, ("study", key, args))
                self.known.add(key)
            _send(self.conn, ("job", key, job))
        except OSError:  # the process is gone: its reader fails what it had
            pass

    def _read(self, conn: Connection, pending: deque[Future[Any]]) -> None:
        """The replies of one process, each to the job it answers (the oldest one waiting)."""
        while True:
            try:
                status, value = _recv(conn)
            except (EOFError, OSError):
                break
            with self.lock:
                done = pending.popleft()
            if status == "ok":
                _settle(done, value)
            else:
                _settle(done, error=RuntimeError(f"the update failed in the learner process: {value}"))
        with self.lock:
            lost = list(pending)
            pending.clear()
            if pending is self.pending:
                self.reading = False
        for done in lost:
            _settle(done, error=LearnerGoneError("the learner process ended during an update"))

    def forget(self, key: int) -> None:
        if key in self.known and self.conn is not None:
            self.known.discard(key)
            with contextlib.suppress(OSError):
                _send(self.conn, ("forget", key, None))

    def stop(self) -> None:
        """End the process after the jobs sent to it (they are answered first)."""
        conn, proc, reader = self.conn, self.proc, self.reader
        self.conn, self.proc, self.reader = None, None, None
        self.known.clear()
        if conn is not None:
            with contextlib.suppress(OSError):
                _send(conn, ("stop", None, None))
        if proc is not None:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if reader is not None:
            reader.join(timeout=30)  # it reads the replies, then the closed pipe
        if conn is not None:
            conn.close()


_CHANNELS: list[_Channel] = []
_CHANNELS_LOCK = threading.Lock()
_KEYS = itertools.count()


def _channel(i: int) -> _Channel:
    """Learner process ``i`` of this Python process (made on first use)."""
    with _CHANNELS_LOCK:
        while len(_CHANNELS) <= i:
            _CHANNELS.append(_Channel())
        return _CHANNELS[i]


def shutdown() -> None:
    """End the learner processes of this Python process (after the jobs given so far)."""
    with _CHANNELS_LOCK:
        channels = list(_CHANNELS)
    for done in [c.io.submit(c.stop) for c in channels]:
        done.result()


class LearnerProcess:
    """A study's hand to its learner processes (module docstring): ``processes`` of them, a
    participant's updates always in the same one (participant number modulo ``processes``)."""

    def __init__(self, cfg: StudyConfig, trials: int, human_noise: bool, processes: int = 1) -> None:
        self._args = (cfg, trials, human_noise)
        self._key = next(_KEYS)
        self._closed = False
        self.processes = processes
        self.started = False
        self.jobs = 0  # the updates handed to the processes

    def _of(self, number: int) -> _Channel:
        return _channel(number % self.processes)

    @property
    def usable(self) -> bool:
        """Whether updates go to the processes (false once one could not start: they run on the loop)."""
        return all(_channel(i).broken is None for i in range(self.processes))

    def delegates(self, learner: ParticipantLearner) -> bool:
        """Whether ``learner``'s due update goes to a process."""
        return learner.delegable and self.usable

    @property
    def pids(self) -> list[int | None]:
        """Each process's ID (None: not started, or it ended)."""
        procs = [_channel(i).proc for i in range(self.processes)]
        return [p.pid if p is not None and p.poll() is None else None for p in procs]

    def pid_of(self, number: int) -> int | None:
        """The ID of the process that runs participant ``number``'s updates (None: none now)."""
        return self.pids[number % self.processes]

    def start(self) -> None:
        """Start the processes in the background (else at their first job): a study starts them at
        its first trial, so that its first update does not wait for torch's import (and a server
        that nobody joins starts none)."""
        self.started = True
        for i in range(self.processes):
            channel = _channel(i)
            channel.io.submit(_try, channel.ensure)

    async def update(self, job: UpdateJob) -> tuple[dict[str, Any], bytes, dict[str, Any]]:
        """Run ``job`` in its process: its update's record, the learner's state after it and that
        state as tensors (:meth:`ParticipantLearner.run`)."""
        if self._closed:
            raise LearnerGoneError("the study is closed")
        self.jobs += 1
        channel = self._of(job.number)
        try:
            return await asyncio.wrap_future(channel.submit(self._key, self._args, job))  # type: ignore[no-any-return]
        except LearnerGoneError:
            if not self.usable:
                raise
        # The process died (killed, or before it read the job): a job has no effect but its
        # answer, so a new process runs it once more.
        return await asyncio.wrap_future(channel.submit(self._key, self._args, job))  # type: ignore[no-any-return]

    def close(self) -> None:
        """Drop the study's copies in the processes (the jobs given so far run first)."""
        if not self._closed:
            self._closed = True
            for i in range(self.processes):
                channel = _channel(i)
                channel.io.submit(channel.forget, self._key).result()


def _try(fn: Any) -> None:
    with contextlib.suppress(LearnerGoneError):
        fn()


# -- the process


def _serve(conn: Connection) -> int:
    """Run each job received and send back ``("ok", (record, state, snapshot))`` or ``("error", line)``;
    end on ``stop`` or a closed pipe."""
    studies: dict[int, tuple[Any, ...]] = {}
    copies: dict[tuple[int, int], ParticipantLearner] = {}  # (study, participant) -> its copy
    while True:
        try:
            kind, key, value = _recv(conn)
        except (EOFError, OSError):  # the server closed the pipe, or died
            return 0
        if kind == "stop":
            return 0
        if kind == "study":
            studies[key] = value
            continue
        if kind == "forget":
            studies.pop(key, None)
            for k in [k for k in copies if k[0] == key]:
                del copies[k]
            continue
        job: UpdateJob = value
        try:
            copy = copies.get((key, job.number))
            if copy is None or job.base is None:
                copy = copies[key, job.number] = ParticipantLearner(*_learner_args(studies[key], job))
            reply: tuple[str, Any] = ("ok", copy.run(job))
        except Exception as err:  # the job's failure, said in one line; the process goes on
            copies.pop((key, job.number), None)
            line = str(err).splitlines()[0] if str(err) else ""
            reply = ("error", f"{type(err).__name__}: {line}")
        try:
            _send(conn, reply)
        except OSError:
            return 0


def _learner_args(study: tuple[Any, ...], job: UpdateJob) -> tuple[Any, ...]:
    cfg, trials, human_noise = study
    return cfg, job.number, trials, human_noise


def main(argv: list[str]) -> int:
    """``python -m torchcoadapt.serve.worker <fd>``: the process, on the socket ``fd``."""
    if len(argv) != 2 or not argv[1].isdigit():
        print(
            "error: python -m torchcoadapt.serve.worker is started by the study server "
            "(serve.learn_on=process) with its socket's descriptor; run python -m torchcoadapt.serve",
            file=sys.stderr,
        )
        return 2
    try:
        is_socket = stat.S_ISSOCK(os.fstat(int(argv[1])).st_mode)
    except OSError:
        is_socket = False
    if not is_socket:
        print(f"error: descriptor {argv[1]} is not a socket of the study server", file=sys.stderr)
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    conn = Connection(int(argv[1]))
    try:
        import torch

        torch.set_num_threads(1)  # each learner's tensors are tiny: one thread, no pool to wake
        ready: tuple[str, Any] = ("ready", os.getpid())
    except Exception as err:
        ready = ("failed", f"{type(err).__name__}: {err}")
    try:
        _send(conn, ready)
    except OSError:  # the server is gone already
        return 1
    return _serve(conn) if ready[0] == "ready" else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
