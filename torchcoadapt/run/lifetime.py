"""A training run's lifetime as one object: its directory, checkpoints, writer, logger and signals.

:class:`RunLife` opens them together (the resume or the refusal of a checkpoint that is not the
run's comes first, before anything in the directory changes) and closes them together, whatever
ends the run: its end, a guard, a signal. Inside it the training loop reads as the update it is::

    with RunLife(run_dir, cfg, learners, writer, ready=ready) as life:
        for update in range(life.state.update, U):
            ...                           # one learning step, its scalars
            life.logger.scalars(values, update)
            if life.ckpt.due(update + 1) or life.stop.requested:
                life.save()
        life.save_last()
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

from torchcoadapt.config.schema import Config
from torchcoadapt.learning import Learners
from torchcoadapt.records.rundir import resume_dir
from torchcoadapt.run.checkpoint import Checkpointer, RunState
from torchcoadapt.run.guards import SignalStop
from torchcoadapt.run.logs import RunLogger
from torchcoadapt.run.summary import recorded_summary
from torchcoadapt.run.writer import RunWriter

log = logging.getLogger("torchcoadapt.train")


class RunLife:
    """The run directory's checkpointer, the writer process, the TensorBoard logger and the signal
    handler of one run, opened in :meth:`__init__` and closed by :meth:`close` (once, idempotent).

    ``cfg`` is the run's config as its checkpoint records it (``train.updates``: the run's length).
    With ``cfg.resume`` the learners are restored from the directory's checkpoint (refused, if it
    is, before anything in the directory changes); otherwise a checkpoint already there is
    refused. ``ready`` is called once that is settled, before the logger opens its files.

    A run resumed at its end whose ``summary.json`` records that end (:attr:`recorded`) has
    nothing to add: no event file is opened (a new one would hide, from TensorBoard, the HParams
    metrics logged at the last step), and the caller keeps the summary as it is.
    """

    def __init__(
        self,
        run_dir: Path,
        cfg: Config,
        learners: Learners,
        writer: RunWriter,
        *,
        ready: Callable[[], None] | None = None,
    ) -> None:
        self.run_dir, self.learners, self.writer = Path(run_dir), learners, writer
        resume = resume_dir(cfg.resume, self.run_dir)
        if resume is None:  # a resumed run's directory must exist already
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt, self.state = Checkpointer(self.run_dir, cfg), RunState()
        if resume is not None:
            self.state = self.ckpt.restore(resume, *self._parts())
            log.info("resuming %s after update %d of %d", self.run_dir, self.state.update, cfg.train.updates)
        else:
            self.ckpt.refuse_existing()
        self.start = self.state.update
        """The update this process started at (0, or the resumed checkpoint's)."""
        at_end = resume is not None and self.state.update == cfg.train.updates
        self.recorded = recorded_summary(self.run_dir, self.state.update) if at_end else None
        """The run's ``summary.json``, where the run is resumed at the end that summary records
        (its HParams entry was written before it); None otherwise."""
        if ready is not None:
            ready()
        # A new run's file starts a session at 0, a resumed run's at its checkpoint: TensorBoard takes
        # every start after its first for a restart and hides the earlier events at steps >= it.
        purge = self.state.update
        logging_on = cfg.log.tensorboard and self.recorded is None
        self.logger = RunLogger(self.run_dir, enabled=logging_on, purge_step=purge, writer=writer)
        self.stop = SignalStop().install()
        self._closed = False

    def _parts(self) -> tuple:
        lr = self.learners
        return lr.policy, lr.human, lr.optimizer, lr.generator

    def __enter__(self) -> RunLife:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        if kind is None:
            self.close()
        else:  # the run failed: what was handed over is still written; the error is the failure's
            try:
                self.close()
            except Exception as close_err:
                log.debug("closing the run after a failure: %s", close_err)

    def wait_saved(self) -> None:
        """Wait for the checkpoints handed over to be on disk; an error writing one is raised here."""
        saved = self.writer.wait_saved()
        if saved is not None:
            self.ckpt.last_update = saved

    def save(self) -> None:
        """A checkpoint of the run as it is now: serialised here, written and synced by the writer
        process (atomically, after the events logged before it; the previous one stays until it is
        replaced) while the run goes on."""
        self.wait_saved()
        data = self.ckpt.encode(self.state, *self._parts())
        self.writer.checkpoint(self.ckpt.path, data, self.state.update)
        self.ckpt.last_update = self.state.update  # handed over: not due again (wait_saved says if it failed)

    def save_last(self) -> None:
        """The run's last checkpoint (unless the last one handed over is of this update), on disk."""
        self.wait_saved()
        if self.ckpt.last_update != self.state.update:
            self.save()
        self.wait_saved()

    def close(self) -> None:
        """Close the logger and the writer (everything handed over is then on disk) and put the
        signal handlers back."""
        if self._closed:
            return
        self._closed = True
        try:
            self.wait_saved()
            self.logger.close()
            self.writer.close()
        finally:
            self.stop.restore()
