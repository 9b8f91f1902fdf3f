"""Session files for the fit's tests: simulated people written in play's session format."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from torchcoadapt.fit.simulate import TWO_RATE as TWO_RATE  # the tests' two-rate human
from torchcoadapt.fit.simulate import made_up, replay
from torchcoadapt.fit.simulate import write_session as write_session

ONE_RATE = {
    "a_fast": 0.0,
    "b_fast": 0.0,
    "a_slow": 0.97,
    "b_slow": 0.08,
    "execution_deg": 2.0,
    "state_deg": 0.0,
}


ABC = [(40, 0.0, False), (200, 30.0, False), (20, -30.0, False), (60, 0.0, True)]
"""An A-B-clamp protocol (Smith et al. 2006): baseline, A, B, error clamp."""


def simulated(
    path: Path, params: dict[str, float], blocks: list[tuple[int, float, bool]] = ABC, seed: int = 0
) -> Path:
    """A session of the project's adaptive human at ``params`` on ``blocks``, machine fixed at 0."""
    protocol = made_up(blocks, seed=seed)
    data = replay(
        protocol, {k: torch.tensor([v]) for k, v in params.items()}, torch.Generator().manual_seed(seed)
    )
    return write_session(path, protocol, data.y[0], data.e[0])


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
