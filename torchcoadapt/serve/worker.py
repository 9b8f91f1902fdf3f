"""The learner process: where an update's learning step runs with ``serve.learn_on=process``.

The event loop keeps each participant's :class:`~torchcoadapt.serve.learner.ParticipantLearner`
(it issues their trials and replays them); when a trial completes an update, the loop hands the
update's :class:`~torchcoadapt.serve.learner.UpdateJob` to one process of its own, whose copy of
that participant's learner runs the step (:meth:`ParticipantLearner.run`: ``learning_step``, the
package's one update) and gives back the record and the learner's state, which the loop's learner
adopts before it issues the next trial. The step then runs on the other core, with an interpreter
of its own: it neither stalls the event loop nor waits on its lock (a worker thread's tensor
operations do, one by one: docs/serve.md, "Load").

The process is started from a fork server that has imported the learner's modules (a start costs
milliseconds, not torch's import), ignores SIGINT (Ctrl-C reaches the server, which then closes
it) and ends when its pipe closes: at :meth:`LearnerProcess.close`, or when the server dies (a
SIGKILL leaves no process behind). Jobs run one at a time, in the order given. A job that fails
in the process is a :class:`RuntimeError` with its one line; a process that died (killed) is
:class:`LearnerGoneError`, and the next job starts a new one.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import multiprocessing.connection
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from torchcoadapt.serve.config import StudyConfig
from torchcoadapt.serve.learner import ParticipantLearner, UpdateJob

_CONTEXT: Any = None
_CONTEXT_LOCK = threading.Lock()


class LearnerGoneError(RuntimeError):
    """The learner process died with a job in hand (its next job starts a new one)."""


def _context() -> Any:
    """The fork server's context, its preload the learner's modules (torch imported once)."""
    global _CONTEXT
    with _CONTEXT_LOCK:
        if _CONTEXT is None:
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["torchcoadapt.serve.learner"])
            _CONTEXT = ctx
        return _CONTEXT


def _serve(conn: multiprocessing.connection.Connection, cfg: StudyConfig, trials: int, noise: bool) -> None:
    """The process: run each job received on ``conn`` and send back ``("ok", (record, state))`` or
    ``("error", line)``; end on ``None`` or a closed pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    import torch

    torch.set_num_threads(1)
    copies: dict[int, ParticipantLearner] = {}  # a learner per participant, restored for each job
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the server closed the pipe, or died
            return
        if job is None:
            return
        try:
            copy = copies.get(job.number)
            if copy is None or job.base is None:
                copy = copies[job.number] = ParticipantLearner(cfg, job.number, trials, noise)
            reply: tuple[str, Any] = ("ok", copy.run(job))
        except Exception as err:  # the job's failure, said in one line; the process goes on
            copies.pop(job.number, None)
            reply = ("error", f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}")
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


class LearnerProcess:
    """The study's learner process (module docstring), started at the first job or :meth:`start`."""

    def __init__(self, cfg: StudyConfig, trials: int, human_noise: bool) -> None:
        self._args = (cfg, trials, human_noise)
        self._process: Any = None
        self._conn: multiprocessing.connection.Connection | None = None
        # One thread carries the jobs to the process and waits for the replies: the pipe's
        # pickling and waiting happen off the event loop, one job at a time.
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="learner-io")
        self._closed = False

    @property
    def pid(self) -> int | None:
        """The running process's ID (None: none started, or it ended)."""
        p = self._process
        return p.pid if p is not None and p.is_alive() else None

    def start(self) -> None:
        """Start the process in the background (else at the first job): a server starts it as it
        starts, so that its first update does not wait for the fork server's imports."""
        self._io.submit(self._ensure)

    async def update(self, job: UpdateJob) -> tuple[dict[str, Any], bytes]:
        """Run ``job`` in the process: its update's record and the learner's state after it."""
        if self._closed:
            raise LearnerGoneError("the learner process is closed")
        return await asyncio.wrap_future(self._io.submit(self._roundtrip, job))  # type: ignore[no-any-return]

    def close(self) -> None:
        """End the process (after the jobs given so far) and its thread."""
        if self._closed:
            return
        self._closed = True
        self._io.submit(self._stop)
        self._io.shutdown(wait=True)

    # -- on the I/O thread

    def _ensure(self) -> None:
        if self._process is not None and self._process.is_alive():
            return
        self._stop()
        ctx = _context()
        ours, theirs = ctx.Pipe(duplex=True)
        process = ctx.Process(target=_serve, args=(theirs, *self._args), name="learner", daemon=True)
        process.start()
        theirs.close()  # the process holds its end: a closed pipe is the server gone
        self._process, self._conn = process, ours

    def _roundtrip(self, job: UpdateJob) -> tuple[dict[str, Any], bytes]:
        self._ensure()
        assert self._conn is not None
        try:
            self._conn.send(job)
            status, value = self._conn.recv()
        except (EOFError, OSError):
            self._stop()
            raise LearnerGoneError("the learner process ended during an update") from None
        if status != "ok":
            raise RuntimeError(f"the update failed in the learner process: {value}")
        return value  # type: ignore[no-any-return]

    def _stop(self) -> None:
        conn, process = self._conn, self._process
        self._conn = self._process = None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.send(None)
            conn.close()
        if process is not None:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join(timeout=5)
