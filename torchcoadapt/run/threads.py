"""How many threads a run uses, chosen rather than left to the defaults.

Measured on a 2-core machine with another process busy on one core (docs/performance.md): torch's
intra-op threads wait for each other at every operation, so small-tensor work ran 5-20x slower
with 2 threads than with one (an update of 1024 x 64 trials: 1160 ms against 185 ms). Every
operation of an update is small (per-trial vectors of at most some 10^5 elements), so torch runs
on **one** thread; the native kernel, where the work is, runs its own threads over chunks of trials
taken dynamically (a thread on a busy core takes fewer), one per usable core
(:func:`torchcoadapt.engines.native.kernel_threads`, ``$TORCHCOADAPT_THREADS`` to override).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the block with one torch intra-op thread (see the module docstring), then restore."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
