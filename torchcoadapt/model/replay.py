"""A recorded person as a human: ``human=replay human.path=<session.jsonl>``.

The human replays, trial by trial and step by step, the **intended commands** ``u`` of the
completed trials of a session recorded by ``python -m torchcoadapt.play``. It is **open-loop**:
the person is not reacting to the new machine. Their commands were made against the machine they
played with, and they do not change with what the new machine does.

The new trials have new starts and targets, so a recorded command is carried over in one of two
ways (``human.mode``):

``relative`` (default)
    the recorded aim error and speed fraction, applied to the new target direction. At step ``t``
    of recorded trial ``k`` the person aimed ``e_kt = angle(u_kt) - angle(d_kt)`` off the direction
    ``d_kt`` to the target they saw, at speed ``s_kt = |u_kt| / v_max,rec``; the replay commands
    ``u_t = v_max s_kt [cos(phi_t + e_kt), sin(phi_t + e_kt)]``, ``phi_t`` the new target direction.
``absolute``
    the recorded vector ``u_kt v_max / v_max,rec`` as it was, whatever the new target.

Learner ``p``'s ``n``-th trial of an update replays recorded trial ``(c + n) mod K`` (``c`` counts the
trials replayed so far; every learner gets the same sequence); a recorded trial that started inside
its target (no step) is left out. When a new trial outlasts its recording, the last recorded step is
held.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.model.humans import Human, HumanParams, Observation
from torchcoadapt.model.task import signed_angle, unit


class ReplayMode(str, Enum):
    """How a recorded command is replayed against a new trial's target."""

    relative = "relative"
    absolute = "absolute"


@dataclass
class ReplayHumanParams(HumanParams):
    """A recorded person's session and how it is replayed (the recording holds the person's own
    timing: the timing of :class:`HumanParams` comes on top of it)."""

    path: str = ""
    """The session.jsonl written by ``python -m torchcoadapt.play``."""
    mode: ReplayMode = ReplayMode.relative
    """relative: the recorded aim error and speed, applied to the new target direction;
    absolute: the recorded command vector as it was."""


class ReplayHuman(Human):
    """Replays the completed trials of a recorded session, open-loop (see the module docstring)."""

    kind = "replay"
    params_type = ReplayHumanParams
    speed: Tensor
    aim: Tensor
    command: Tensor
    length: Tensor

    def __init__(
        self,
        session: Any,
        population: int = 1,
        v_max: float = 1.0,
        mode: ReplayMode | str = ReplayHumanParams.mode,
        *,
        timing: HumanParams | None = None,
    ) -> None:
        """``session``: a recorded session as :func:`torchcoadapt.records.session.read_session` reads it
        (its ``trials`` with ``steps``, ``u``, ``pos``, ``target``; its ``env`` with ``v_max``)."""
        super().__init__(population, v_max, timing)
        mode = str(getattr(mode, "value", mode))
        if mode not in ("relative", "absolute"):
            raise ValueError(f"mode must be relative or absolute, got {mode!r}")
        self.mode = mode
        trials = [tr for tr in session.trials if tr.steps > 0]
        if not trials:
            raise ValueError("the session holds no completed trial with a step")
        v_rec = float(session.env["v_max"])
        K, T = len(trials), max(tr.steps for tr in trials)
        command = torch.zeros(K, T, 2, dtype=torch.float64)  # (K, T, 2) u / v_max,rec
        aim = torch.zeros(K, T, dtype=torch.float64)  # (K, T) e_kt, radians
        speed = torch.zeros(K, T, dtype=torch.float64)  # (K, T) s_kt
        for k, tr in enumerate(trials):
            n = tr.steps
            u = tr.u / v_rec  # (n, 2)
            d = tr.target[None] - tr.pos[:n]  # (n, 2) direction to the target before each step
            # Hold the last step past the recording's end.
            command[k, :n], command[k, n:] = u, u[-1]
            aim[k, :n], aim[k, n:] = signed_angle(u, d), signed_angle(u[-1], d[-1])
            speed[k, :n], speed[k, n:] = torch.linalg.vector_norm(u, dim=-1), torch.linalg.vector_norm(u[-1])
        self.register_buffer("command", command, persistent=False)
        self.register_buffer("aim", aim, persistent=False)
        self.register_buffer("speed", speed, persistent=False)
        self.register_buffer("length", torch.tensor([tr.steps for tr in trials]), persistent=False)
        self.recorded_trials = K
        self.replayed = 0  # c: trials replayed so far
        self._index = torch.zeros(population, 0, dtype=torch.int64)  # (P, N) recorded trial per trial
        self._t = 0

    # Where the replay stands in the recording is state: a checkpoint keeps it, so a resumed run
    # goes on with the trial it would have replayed next. The (P, N) index of the trials now
    # replayed follows from (replayed, N).
    _POSITION = ("replayed", "batch", "step")

    def _save_to_state_dict(self, destination: dict[str, Any], prefix: str, keep_vars: bool) -> None:
        super()._save_to_state_dict(destination, prefix, keep_vars)
        values = (self.replayed, self._index.shape[1], self._t)
        for key, value in zip(self._POSITION, values, strict=True):
            destination[prefix + key] = torch.tensor(value, dtype=torch.int64)

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        keys = [prefix + k for k in self._POSITION]
        unexpected_keys[:] = [k for k in unexpected_keys if k not in keys]  # they are ours
        if not all(k in state_dict for k in keys):
            missing_keys.extend(k for k in keys if k not in state_dict)
            return
        replayed, N, t = (int(state_dict[k]) for k in keys)
        if not (0 <= N <= replayed and t >= 0):
            error_msgs.append(f"a replay position replayed={replayed}, batch={N}, step={t} is impossible")
            return
        self._set_position(replayed - N, N)
        self.replayed, self._t = replayed, t

    def _set_position(self, first: int, N: int) -> None:
        idx = (first + torch.arange(N, device=self.aim.device)) % self.recorded_trials  # (N,)
        self._index = idx.expand(self.population, N)  # (P, N)

    def begin(self, N: int, generator: torch.Generator) -> None:
        self._set_position(self.replayed, N)
        self.replayed += N
        self._t = 0
        super().begin(N, generator)

    def intend(self, obs: Observation, generator: torch.Generator) -> Tensor:
        t = min(self._t, self.aim.shape[1] - 1)
        self._t += 1
        idx = self._index.to(obs.pos.device)
        if self.mode == "absolute":
            return self.v_max * self.command[idx, t].to(obs.pos.dtype)  # (P, N, 2)
        e = self.aim[idx, t].to(obs.pos.dtype)  # (P, N)
        d = unit(obs.target - obs.pos)  # (P, N, 2)
        c, s = torch.cos(e), torch.sin(e)
        turned = torch.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], -1)  # (P, N, 2)
        return self.v_max * self.speed[idx, t].to(obs.pos.dtype)[..., None] * turned

    @property
    def compensation_deg(self) -> Tensor:
        """The recorded first-step aim error of the trials now replayed, mean per learner, (P,).

        A person who aims ``e`` off the target re-aims by ``e`` against the twist, in the
        machine's sign convention (human + machine = bias when the twist is undone).
        """
        if self._index.shape[1] == 0:
            return torch.zeros(self.population)
        return torch.rad2deg(self.aim[self._index, 0].mean(1)).cpu()
