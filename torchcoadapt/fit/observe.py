"""What the fit reads from recorded trials: the observable, the seen error and the protocol.

A source is a ``session.jsonl`` (:mod:`torchcoadapt.records.session`: ``play``'s, or one
participant of an online study's export, ``python -m torchcoadapt.serve export``, or one learner
of a train run recorded in that format), or a folder: every ``session.jsonl`` below it is one
participant (an online study's export folder ``<out>/<participant>/session.jsonl``).

Per trial ``n``:

- **the observable** ``y[n]``: the initial hand direction relative to the target, degrees: the
  signed angle from the direction to the target (``target - pos_t``) to the person's intended
  command ``u_t`` (the session's ``u``, the hand before the twist), averaged over the first
  ``aim_steps`` steps whose command is not zero (default 1: the first moving step; a person's
  first steps may hold no command, the reaction time). For the project's adaptive human the first
  step's is ``c + eta + eps_0``, its compensation plus its planning and execution noise
  (tests/fit/test_observe.py checks it on ``play`` sessions). A trial with no command at all has
  no observation (the filter skips it; its error still drives the states);
- **the seen error** ``e[n]``: the target direction minus the direction of the first screen motion,
  degrees (what :func:`~torchcoadapt.model.human_models.screen_error` gives the project's humans):
  the angle from the machine's first action ``a_0`` to ``target - start``, and 0 on an error-clamp
  trial (the screen goes straight at the target, Scheidt et al. 2000);
- **the protocol**: the trial's block, twist (``bias_deg``), clamp, and the machine's ``theta_deg``
  during the trial, and its start and target (for the bootstrap's replay).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.fit.fitting import Data
from torchcoadapt.fit.simulate import Protocol
from torchcoadapt.model.task import TaskParams, signed_angle
from torchcoadapt.records.session import FORMAT, Session, SessionError, SessionWarning, Trial, read_session


class FitInputError(ValueError):
    """Trials the fit refuses; the message says which file and why (one line)."""


MIN_TRIALS = 30
"""Fewest trials a participant needs (and at least 5 per free parameter of the largest model)."""
MIN_PERTURBATION_DEG = 1.0
"""An unclamped trial is perturbed when the rotation it shows, ``bias_deg + theta_deg``, is at least this."""


@dataclass
class Participant:
    """One participant's trials as the fit reads them."""

    path: Path
    y: Tensor  # (N,) hand direction relative to the target, degrees (nan: no command)
    e: Tensor  # (N,) seen error, degrees
    protocol: Protocol
    config: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def N(self) -> int:  # noqa: N802
        return int(self.y.shape[0])

    @property
    def perturbation_deg(self) -> Tensor:
        """The rotation each trial showed (N,): ``bias_deg + theta_deg``, 0 under a clamp."""
        p = self.protocol
        return torch.where(p.clamp, 0.0, p.bias_deg + p.theta_deg)


def sessions_of(source: Path) -> list[Path]:
    """The session files of ``source``: itself, or every ``session.jsonl`` below a folder."""
    if source.is_dir():
        found = sorted(source.rglob("session.jsonl"))
        if not found:
            raise FitInputError(f"{source}: a folder without any session.jsonl below it")
        return found
    if not source.exists():
        raise FitInputError(f"{source}: no such file")
    return [source]


def aim_deg(trial: Trial, steps: int = 1) -> float:
    """The mean angle (degrees) from the direction to the target to the command ``u`` over the
    first ``steps`` steps with a command; nan when the trial has none."""
    moving = torch.linalg.vector_norm(trial.u, dim=-1) > 0  # (T,)
    idx = torch.nonzero(moving)[:steps, 0]
    if idx.numel() == 0:
        return math.nan
    to_go = trial.target[None] - trial.pos[idx]  # (k, 2)
    return math.degrees(float(signed_angle(trial.u[idx], to_go).mean()))


def seen_error_deg(trial: Trial) -> float:
    """Target direction minus the first screen motion (degrees); 0 under an error clamp."""
    if _clamped(trial):
        return 0.0
    return math.degrees(float(signed_angle(trial.target - trial.start, trial.a[0])))


def _clamped(trial: Trial) -> bool:
    return bool((trial.distortion or {}).get("clamp", False))


def _bias(trial: Trial, env: dict[str, Any]) -> float:
    d = trial.distortion or env
    return float(d.get("bias_deg", env.get("bias_deg", 0.0)))


def read_participant(path: Path, aim_steps: int = 1) -> Participant:
    """One session file's trials (raises :class:`FitInputError`)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SessionWarning)
        try:
            session: Session = read_session(path)
        except SessionError as err:
            msg = str(err)
            if "not a torchcoadapt session" in msg:
                msg += f" (fit reads {FORMAT} files: play's session.jsonl, an online study's export)"
            raise FitInputError(msg) from None
    notes = [str(w.message) for w in caught]
    trials = session.trials
    if not trials:
        raise FitInputError(f"{path}: the session holds no completed trial")
    env = session.env
    for tr in trials:
        kind = (tr.distortion or env).get("distortion", "rotation")
        if kind != "rotation":
            raise FitInputError(
                f"{path}: trial {tr.index} has distortion={kind}; the fit models rotations (and clamps) only"
            )
    y = torch.tensor([aim_deg(tr, aim_steps) for tr in trials], dtype=torch.float64)
    e = torch.tensor([seen_error_deg(tr) for tr in trials], dtype=torch.float64)
    if not bool(torch.isfinite(e).all()):
        raise FitInputError(f"{path}: a trial's seen error is not finite")
    keep = {f: env[f] for f in ("screen", "object_radius", "target_radius", "v_max", "dt", "max_steps")}
    policy = session.config.get("policy", {})
    sigma = policy.get("sigma", [0.1, 0.1])
    protocol = Protocol(
        task=TaskParams(**keep),
        bias_deg=torch.tensor([_bias(tr, env) for tr in trials], dtype=torch.float64),
        clamp=torch.tensor([_clamped(tr) for tr in trials]),
        theta_deg=torch.tensor([tr.theta_deg for tr in trials], dtype=torch.float64),
        start=torch.stack([tr.start for tr in trials]),
        target=torch.stack([tr.target for tr in trials]),
        sigma=(float(sigma[0]), float(sigma[1])),
        block=torch.tensor([tr.block for tr in trials]),
    )
    return Participant(path=path, y=y, e=e, protocol=protocol, config=session.config, warnings=notes)


def check(p: Participant, min_trials: int) -> None:
    """Refuse trials a fit cannot learn from (raises :class:`FitInputError`)."""
    observed = int(torch.isfinite(p.y).sum())
    if observed < min_trials:
        raise FitInputError(
            f"{p.path}: too few trials: {observed} with a hand direction; the fit needs at least "
            f"{min_trials} (min_trials=)"
        )
    if bool(p.protocol.clamp.all()):
        raise FitInputError(f"{p.path}: every trial is an error clamp: no error was seen, nothing was learnt")
    if float(p.perturbation_deg.abs().max()) < MIN_PERTURBATION_DEG:
        raise FitInputError(
            f"{p.path}: no perturbation: every unclamped trial shows a rotation (bias_deg + theta_deg) "
            f"below {MIN_PERTURBATION_DEG:g} deg, so the learning rates cannot be seen"
        )
    if not bool(torch.isfinite(p.y[torch.isfinite(p.y)]).all()) or float(p.y.nan_to_num().abs().max()) > 180:
        raise FitInputError(f"{p.path}: a hand direction is out of range")


def read(source: Path, aim_steps: int = 1, min_trials: int = MIN_TRIALS) -> list[Participant]:
    """Every participant of ``source``, checked."""
    people = [read_participant(path, aim_steps) for path in sessions_of(source)]
    for p in people:
        check(p, min_trials)
    return people


def data_of(people: list[Participant]) -> Data:
    """The participants' trials as one batch (P, N_max), padded (mask False) at the end."""
    N = max(p.N for p in people)
    P = len(people)
    y = torch.zeros(P, N, dtype=torch.float64)
    e = torch.zeros(P, N, dtype=torch.float64)
    mask = torch.zeros(P, N, dtype=torch.bool)
    for i, p in enumerate(people):
        ok = torch.isfinite(p.y)
        y[i, : p.N] = torch.where(ok, p.y, 0.0)
        e[i, : p.N] = p.e
        mask[i, : p.N] = ok
    return Data(y=y, e=e, mask=mask)
