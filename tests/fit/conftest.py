"""Session files for the fit's tests: simulated people written in play's session format."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from torchcoadapt.fit.simulate import Protocol, made_up, replay
from torchcoadapt.records.session import SessionWriter

TWO_RATE = {
    "a_fast": 0.92,
    "b_fast": 0.10,
    "a_slow": 0.99,
    "b_slow": 0.035,
    "execution_deg": 2.0,
    "state_deg": 0.0,
}
"""McDougle et al.'s two rates (the project's defaults) with 2 degrees of execution noise."""
ONE_RATE = {
    "a_fast": 0.0,
    "b_fast": 0.0,
    "a_slow": 0.97,
    "b_slow": 0.08,
    "execution_deg": 2.0,
    "state_deg": 0.0,
}


def _rot(v: torch.Tensor, deg: float) -> list[float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [c * float(v[0]) - s * float(v[1]), s * float(v[0]) + c * float(v[1])]


def write_session(
    path: Path,
    protocol: Protocol,
    y: torch.Tensor,
    e: torch.Tensor,
    *,
    lr: float = 0.0,
    bias_deg: float = 30.0,
) -> Path:
    """A session of one-step trials whose first command points ``y`` degrees from the target and
    whose first screen motion ``e`` degrees short of it (what the fit reads), in play's format."""
    config: dict[str, Any] = {
        "env": {
            "distortion": "rotation",
            "bias_deg": bias_deg,
            "gain": [1.0, 1.0],
            "mirror_deg": 90.0,
            "shear": 0.0,
            "matrix": [1.0, 0.0, 0.0, 1.0],
            "clamp": False,
            "max_steps": 200,
            "screen": 70.0,
            "object_radius": 0.5,
            "target_radius": 1.0,
            "v_max": 1.0,
            "dt": 1.0,
        },
        "human": {"name": "ideal"},
        "policy": {"name": "rotation", "theta0_deg": 0.0, "sigma": list(protocol.sigma)},
        "estimator": {"gamma": 0.5},
        "optim": {"name": "sgd", "lr": lr, "decay": 0.0},
        "train": {"trials_per_update": 10, "timeline": "person"},
    }
    writer = SessionWriter(path, config)
    for k in range(protocol.N):
        start, target = protocol.start[k], protocol.target[k]
        d = (target - start) / torch.linalg.vector_norm(target - start)
        u = _rot(d, float(y[k]))
        a = _rot(d, -float(e[k]))
        nxt = [float(start[0]) + a[0], float(start[1]) + a[1]]
        writer.step(trial=k, t=0, time=float(k), raw=u, u=u, x=u, a=a, pos=start, next_pos=nxt,
                    target=target, reward=0.0)  # fmt: skip
        distortion = {"distortion": "rotation", "bias_deg": float(protocol.bias_deg[k]), "gain": [1.0, 1.0],
                      "mirror_deg": 90.0, "shear": 0.0, "matrix": [1.0, 0.0, 0.0, 1.0],
                      "clamp": bool(protocol.clamp[k])}  # fmt: skip
        writer.end_trial(k, steps=1, reached=False, reach_s=0.1, theta_deg=float(protocol.theta_deg[k]),
                         start=start.tolist(), target=target.tolist(), block=int(protocol.block[k]),
                         distortion=distortion, **{"return": 0.0})  # fmt: skip
    writer.close("completed")
    return path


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
