"""Simulated participants: the project's human models play a study through its HTTP API.

A :class:`SimParticipant` does what the page does: it steps the issued trial with
:class:`~torchcoadapt.serve.trial.Stepper` (the page's loop), asks its human model for the command
at every step, and sends the deflections back. Its model learns after every trial from what it
saw, as a person's clock in training has it (``learn_trial``), and draws its own noise from the
seeds the server issued (the draws a model makes from the run's generator in training), so that a
study of simulated participants reaches the θ of ``train.timeline=person`` with the same humans
and seeds (tests/serve/test_equivalence.py).

Used by the tests (with Starlette's TestClient) and benchmarks/serve_load.py (with httpx).
"""

from __future__ import annotations

import math
import secrets
from typing import Any

import torch

from torchcoadapt.learning.factory import make_human
from torchcoadapt.model.humans import Human, Observation, Outcome
from torchcoadapt.model.task import signed_angle
from torchcoadapt.serve.config import StudyConfig
from torchcoadapt.serve.trial import Issued, Stepper


def issued_from(public: dict[str, Any], page: dict[str, Any]) -> Issued:
    """The :class:`Issued` trial of the page's view of it (``/api/state``'s ``page``)."""
    env = dict(page["env"])
    env["distortion"] = {}
    hs = public.get("human_seeds")
    return Issued(
        index=public["index"],
        start=tuple(public["start"]),  # type: ignore[arg-type]
        target=tuple(public["target"]),  # type: ignore[arg-type]
        seeds=tuple(public["seeds"]),  # type: ignore[arg-type]
        M=tuple(public["M"]),  # type: ignore[arg-type]
        D=tuple(public["D"]),  # type: ignore[arg-type]
        sigma=tuple(public["sigma"]),  # type: ignore[arg-type]
        clamp=public["clamp"],
        block=public["block"],
        theta_deg=public["theta_deg"],
        human_seeds=None if hs is None else (hs[0], hs[1]),
        human_pause_at=public.get("human_pause_at"),
        env=env,
        control=page["control"],
    )


class SimParticipant:
    """One simulated participant: a human model (``cfg.human``) at the page's controls."""

    def __init__(self, cfg: StudyConfig, gamma: float | None = None) -> None:
        self.cfg = cfg
        self.v_max = cfg.env.v_max
        self.gamma = cfg.estimator.gamma if gamma is None else gamma
        self.human: Human = make_human(cfg.human, 1, self.v_max).to(cfg.torch_device, cfg.torch_dtype)
        self.dtype = cfg.torch_dtype
        self.tab = secrets.token_hex(8)
        self.t0 = 1.7e12

    def begin(self, issued: Issued) -> None:
        """The model's per-trial draws (:meth:`Human.begin`: its noise seeds, then its hesitation),
        taken from what the server issued, which made them from the run's generator."""
        h: Any = self.human
        if issued.human_seeds is None and issued.human_pause_at is None:
            h.begin(1, torch.Generator())  # it draws nothing
            return
        if issued.human_seeds is not None:  # NoisyHuman.begin with the server's draw
            seeds = torch.tensor(issued.human_seeds, dtype=torch.int64).reshape(2, 1, 1)
            h._seeds, h._t = seeds, 0
            h._plan = h.plan(1, seeds)
        h._step = 0  # Human.begin: the person's clock starts with the trial
        at = issued.human_pause_at
        h._pause_at = None if at is None else torch.tensor([[at]], dtype=torch.int64)

    def play(self, issued: Issued) -> dict[str, Any]:
        """The body of ``POST /api/trial`` for ``issued``, played by the model."""
        self.begin(issued)
        stepper = Stepper(issued, self.gamma)
        sim = stepper.sim
        target = torch.tensor(issued.target, dtype=self.dtype).reshape(1, 1, 2)
        live = torch.ones(1, 1, dtype=torch.bool)
        while not sim.done:
            pos = torch.tensor(stepper.pos, dtype=self.dtype).reshape(1, 1, 2)
            u = (
                self.human(Observation(pos=pos, target=target, live=live), torch.Generator())[0, 0]
                / self.v_max
            )
            stepper.step((float(u[0]), float(u[1])))
        T = sim.steps
        to_go = (issued.target[0] - issued.start[0], issued.target[1] - issued.start[1])
        first = signed_angle(
            torch.tensor(sim.first_shown, dtype=self.dtype), torch.tensor(to_go, dtype=self.dtype)
        )
        outcome = Outcome(
            ret=torch.tensor([[sim.ret]], dtype=self.dtype),
            steps=torch.tensor([[T]], dtype=torch.int64),
            first_error_rad=(first if T > 0 else torch.zeros((), dtype=self.dtype)).reshape(1, 1),
        )
        self.human.learn_trial(outcome)
        dt_ms = 1000.0 / issued.control["step_hz"]
        body = {
            "trial": issued.index,
            "raw": [list(r) for r in sim.raw],
            "t_ms": [t * dt_ms for t in range(T)],
            "t0": self.t0,
            "frames": [t * dt_ms / 3 for t in range(3 * T)],
            "samples": 4 * T,
            "reach_ms": T * dt_ms,
        }
        self.t0 += T * dt_ms + 500.0
        return body

    @property
    def compensation_deg(self) -> float:
        return float(self.human.compensation_deg[0])


def finite_json(values: Any) -> bool:
    """Every number of a nested list or dict is finite."""
    if isinstance(values, dict):
        return all(finite_json(v) for v in values.values())
    if isinstance(values, list | tuple):
        return all(finite_json(v) for v in values)
    return not isinstance(values, float) or math.isfinite(values)
