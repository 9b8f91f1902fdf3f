"""Helpers of the session tests: small session files written without pygame, the shrunk play config."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from torchcoadapt import conf_dir
from torchcoadapt.records.session import SessionWriter

ENV = {
    "bias_deg": 10.0,
    "max_steps": 200,
    "screen": 70.0,
    "object_radius": 0.5,
    "target_radius": 1.0,
    "v_max": 1.0,
    "dt": 1.0,
}


def write_session(
    path: Path,
    aims_deg: Sequence[Sequence[float]],
    *,
    speed: float = 1.0,
    start: tuple[float, float] = (10.0, 10.0),
    target: tuple[float, float] = (20.0, 10.0),
    v_max: float = 1.0,
    end: bool = True,
) -> Path:
    """One trial per entry of ``aims_deg``: the person aims ``aims_deg[k][t]`` off the target direction
    at ``speed`` (a fraction of v_max) and the object moves as the command says (no twist, no noise)."""
    w = SessionWriter(path, config={"env": {**ENV, "v_max": v_max}, "play": {"adapt": True}})
    for k, aims in enumerate(aims_deg):
        pos = start
        for t, aim in enumerate(aims):
            phi = math.atan2(target[1] - pos[1], target[0] - pos[0]) + math.radians(aim)
            u = (v_max * speed * math.cos(phi), v_max * speed * math.sin(phi))
            nxt = (pos[0] + u[0], pos[1] + u[1])
            w.step(k, t, 0.05 * t, (u[0] / v_max, u[1] / v_max), u, u, u, pos, nxt, target, 0.5)
            pos = nxt
        w.end_trial(
            k,
            steps=len(aims),
            reached=False,
            reach_s=0.05 * len(aims),
            theta_deg=-0.5 * k,
            start=list(start),
            target=list(target),
            **{"return": 1.0},
        )
        if k % 2 == 1:
            w.update(
                update=k // 2, after_trial=k, applied=True, grad=[0.1], baseline=[1.0], theta_deg=-0.5 * k
            )
    if end:
        w.close("completed")
    return path


SMALL = [
    "env.screen=20",
    "play.window_px=140",
    "play.step_hz=0",
    "play.instructions=false",
    "play.summary_s=0",
    "log.tensorboard=false",
    "play.trials=4",
    "train.trials_per_update=2",
]


def play_cfg(*overrides: str) -> DictConfig:
    """The config ``python -m torchcoadapt.play <overrides>`` would see, shrunk by SMALL."""
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="play", overrides=[*SMALL, *overrides])
