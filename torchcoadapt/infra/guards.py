"""What stops a run cleanly: SIGINT/SIGTERM, and non-finite values.

:class:`SignalStop` turns the first SIGINT or SIGTERM into a request that the training loop reads
after each update: it finishes that update, writes a checkpoint, flushes TensorBoard, writes
``summary.json`` with ``"interrupted": true`` and the entry point exits with ``128 + signal``
(130 for SIGINT, 143 for SIGTERM). A second signal stops at once (the last checkpoint stays).

:func:`check_update` stops a run at the first non-finite reward, gradient or parameter, with a
message naming the update, the quantity, the learners and the last good checkpoint, before the
value can reach TensorBoard, ``summary.json`` or a checkpoint.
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

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class NonFiniteError(RuntimeError):
    """A NaN or infinity in a reward, gradient or parameter; the message names where."""


class SignalStop:
    """Catch SIGINT and SIGTERM while installed; :attr:`signum` is the first one caught.

    ``train()`` puts the previous handlers back when it returns or a guard stops it. After any
    other exception they stay installed in that process; a second signal then still stops at once.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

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

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is not None:  # the second signal: give up on a clean stop
            self.restore()
            signal.raise_signal(signum)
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


def _bad(x: Tensor) -> list[int]:
    """Indices along the leading dim (learners) that hold a non-finite value."""
    bad = ~torch.isfinite(x.detach())
    return bad.reshape(x.shape[0], -1).any(1).nonzero().flatten().tolist() if x.dim() else [0]


def check_finite(quantity: str, x: Tensor, update: int, last_checkpoint: str) -> None:
    """Raise :class:`NonFiniteError` if ``x`` (leading dim ``P``) holds a NaN or an infinity."""
    if bool(torch.isfinite(x.detach()).all()):
        return
    learners = _bad(x)
    shown = ", ".join(map(str, learners[:8])) + (", ..." if len(learners) > 8 else "")
    raise NonFiniteError(
        f"non-finite {quantity} at update {update} (learner(s) {shown}); the run stops here. "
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
    if bool(torch.cat([t.detach().reshape(-1).to(torch.float64) for t in tensors]).isfinite().all()):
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
