"""What stops a run cleanly: SIGINT/SIGTERM, and non-finite values.

:class:`SignalStop` turns the first SIGINT, SIGTERM or SIGUSR2 into a request that the training
loop reads after each update: it finishes that update, writes a checkpoint, flushes TensorBoard,
writes ``summary.json`` with ``"interrupted": true`` and the entry point exits with
``128 + signal`` (130 for SIGINT, 143 for SIGTERM, 140 for SIGUSR2). A second signal stops at once
(the last checkpoint stays), except a SIGUSR2 after another signal (SLURM's preemption sends
SIGTERM, then SIGUSR2): it is remembered and handed on after the checkpoint.

SIGUSR2 is what SLURM sends before a job's time limit (``--signal=USR2@<s>``, set by submitit) and,
with ``PreemptParameters=send_user_signal``, at preemption. Under submitit the process already has
a Python handler for it that requeues the job: :meth:`SignalStop.forward` hands each caught signal
to the handler found at :meth:`SignalStop.install` once the checkpoint is written, so the job is
requeued and continues from that checkpoint (``resume=auto``).

:func:`check_update` stops a run at the first non-finite reward, gradient or parameter, with a
message naming the update, the quantity, the learners and the last good checkpoint, before the
value can reach TensorBoard, ``summary.json`` or a checkpoint. A finite value beyond float32's
range (:data:`FLOAT32_MAX`; ``optim.lr=1e100`` makes one) is stopped the same way, where it is
produced: TensorBoard records float32, and such a value could not be written.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

import torch
from torch import Tensor, nn

log = logging.getLogger("torchcoadapt.train")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)
FLOAT32_MAX = float(torch.finfo(torch.float32).max)
"""The largest magnitude a value logged to TensorBoard (float32) may have."""


class NonFiniteError(RuntimeError):
    """A NaN, an infinity or a value beyond float32's range in a reward, gradient or parameter;
    the message names where."""


class SignalStop:
    """Catch SIGINT, SIGTERM and SIGUSR2 while installed; :attr:`signum` is the first one caught.

    ``train()`` puts the previous handlers back when it returns or a guard stops it. After any
    other exception they stay installed in that process; a second signal then still stops at once.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        self._forward: dict[int, Callable[[int, FrameType | None], Any]] = {}
        """Caught signal -> the Python handler it displaced (a job manager's), in arrival order."""

    def install(self) -> SignalStop:
        """Install the handlers (only the main thread can; elsewhere this does nothing)."""
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        """Put back the handlers found at :meth:`install`."""
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()

    def forward(self) -> None:
        """Call, once the run is safe on disk, the Python handlers that the caught signals displaced.

        Under submitit that is its requeue handler for SIGUSR2 (which requeues the job and exits)
        and its logging one for SIGTERM; in a plain process there are none and this does nothing.
        """
        handlers, self._forward = self._forward, {}
        for signum, handler in handlers.items():
            handler(signum, None)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None and (signum == self.signum or signum != signal.SIGUSR2):
            self.restore()  # the second signal: give up on a clean stop
            signal.raise_signal(signum)
            return
        previous = self._previous.get(signum)
        if callable(previous) and previous is not signal.default_int_handler:
            self._forward[signum] = previous  # a job manager's handler, called by forward()
        if self.signum is not None:  # SIGUSR2 during a stop: only remembered
            return
        self.signum = signum
        log.warning(
            "%s received: finishing this update, then checkpoint, summary and exit (again to stop now)",
            signal.Signals(signum).name,
        )

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str | None:
        return None if self.signum is None else signal.Signals(self.signum).name


def exit_code(signal_name: str) -> int:
    """The shell's exit status for a run stopped by ``signal_name``: ``128 + signum``."""
    return 128 + int(signal.Signals[signal_name])


def _in_float32(x: Tensor) -> Tensor:
    """Where ``x`` is finite and within float32's range (NaN compares false)."""
    return x.detach().abs() <= FLOAT32_MAX


def _bad(x: Tensor) -> list[int]:
    """Indices along the leading dim (learners) that hold a non-finite or out-of-range value."""
    bad = ~_in_float32(x)
    return bad.reshape(x.shape[0], -1).any(1).nonzero().flatten().tolist() if x.dim() else [0]


def check_finite(quantity: str, x: Tensor, update: int, last_checkpoint: str) -> None:
    """Raise :class:`NonFiniteError` if ``x`` (leading dim ``P``) holds a NaN, an infinity or a
    finite value beyond float32's range (|x| > :data:`FLOAT32_MAX`)."""
    if bool(_in_float32(x).all()):
        return
    learners = _bad(x)
    shown = ", ".join(map(str, learners[:8])) + (", ..." if len(learners) > 8 else "")
    values = x.detach()[~_in_float32(x)]
    if bool(torch.isfinite(values).all()):
        what = (
            f"{quantity} beyond float32's range ({float(values.abs().max()):.3g}, |x| <= {FLOAT32_MAX:.3g})"
        )
    else:
        what = f"non-finite {quantity}"
    raise NonFiniteError(
        f"{what} at update {update} (learner(s) {shown}); the run stops here. "
        f"Last good checkpoint: {last_checkpoint}"
    )


def check_update(
    update: int,
    rewards: dict[str, Tensor],
    grad: Tensor,
    modules: dict[str, nn.Module],
    last_checkpoint: str | Callable[[], str],
    cleanup: Callable[[], None] = lambda: None,
) -> None:
    """The guards of one update, cause before effect: rewards, then the gradient, then the state.

    ``rewards``: name -> (P, N) tensor; ``grad``: (P, D); ``modules``: name -> module whose
    floating parameters and buffers must stay finite (indices named are along their leading dim).
    ``cleanup`` runs before the error is raised (e.g. flush TensorBoard, put back signal handlers,
    finish a checkpoint being written); ``last_checkpoint`` may be a function, asked after it.
    """
    tensors = [*rewards.values(), grad]
    tensors += [t for m in modules.values() for t in (*m.parameters(), *m.buffers()) if t.is_floating_point()]
    with torch.no_grad():  # one check of all (cat promotes to a common float type)
        finite = bool(_in_float32(torch.cat([t.reshape(-1) for t in tensors])).all())
    if finite:
        return  # one check of everything (one host sync an update); the named checks find what is not
    cleanup()  # something is not finite: the run stops here
    if callable(last_checkpoint):
        last_checkpoint = last_checkpoint()
    for name, r in rewards.items():
        check_finite(name, r, update, last_checkpoint)
    check_finite("gradient", grad, update, last_checkpoint)
    for owner, module in modules.items():
        for kind, named in (("parameter", module.named_parameters()), ("state", module.named_buffers())):
            for name, t in named:
                if t.is_floating_point():
                    check_finite(f"{owner} {kind} {name}", t, update, last_checkpoint)
