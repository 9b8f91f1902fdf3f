"""One step of the task for ``P x N`` trials, and the per-trial sums a rollout keeps: the step
that every loop stepping the task one step at a time shares (the generic engine, and a person's
session in ``play``, whose command comes from an input device instead of a human model).

One step (:func:`take_step`), given the intended command ``u_t`` (P, N, 2)::

    x_t = D u_t                              the twisted joystick              (P, N, 2)
    a_t ~ N(M(theta) x_t, Sigma)             the machine's action, eps_t of the trials' seeds
    score_t = grad_theta log pi(a_t | x_t)   autograd, one backward; 0 for ended trials (P, N, D)
    p_t, r_t = task.step(p_{t-1}, a_t)       r_t = 0 for ended trials          (P, N)

and what the trials keep of it (:class:`TrialSums`)::

    psi += score_t,   R += gamma^n_t r_t [x_t != 0],   sum r_t,   path length += |p_t - p_{t-1}|
    the first screen motion (t = 0), and with step_sums G(PO)MDP's per-step rows

**Returns count the steps with a command.** ``n_t`` is the number of steps before ``t`` in which
the trial's command ``x`` was not 0, and a step without a command adds nothing to the return. Such
a step (a person's reaction time, a hesitation, no key held) has no score (the mean action
``M(theta) x`` is 0 whatever theta) and, with the machine's isotropic noise, a reward of mean 0:
left in, it only adds variance, and its discount shrinks every later reward's weight. Left out,
the estimate stays unbiased and its scale does not depend on the reaction time. For a human who
commands from the first step (every human without a timing: the engines that write the ideal
human out assume it) ``n_t = t``: the paper's ``R = sum_t gamma^t r_t``, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from torchcoadapt.engines.result import Rollout, assemble
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.noise import gaussian_pairs
from torchcoadapt.model.scores import parameter_size, per_trial_scores
from torchcoadapt.model.task import ReachTask, TaskState


@dataclass
class Step:
    """What one step did."""

    x: Tensor  # (P, N, 2) what the machine saw: the twisted command
    a: Tensor  # (P, N, 2) the machine's action
    score: Tensor  # (P, N, D) grad_theta log pi(a | x), 0 for trials that had ended
    live: Tensor  # (P, N) bool: the trial had not ended before the step
    before: TaskState  # the state the step started from
    state: TaskState  # the state after it
    r: Tensor  # (P, N) its reward (0 for ended trials)
    shown: Tensor | None  # (P, N, 2) the screen motion of step 0 (straight on under a clamp); None later


def take_step(task: ReachTask, policy: nn.Module, state: TaskState, u: Tensor, seeds: Tensor, t: int) -> Step:
    """Step ``t`` of the trials in ``state`` under the intended command ``u`` (P, N, 2); ``seeds``
    (2, P, N) are the trials' noise seeds of the policy (``eps_t = f(seeds, t)``)."""
    live = ~state.done  # (P, N)
    x = task.joystick(u)  # (P, N, 2)
    a = policy.sample(x, gaussian_pairs(seeds, t, x.dtype))  # (P, N, 2)
    score = per_trial_scores(policy, x, a) * live[..., None]  # (P, N, D)
    shown = task.shown(state, a) if t == 0 else None  # the first screen motion
    after, r = task.step(state, a)  # r = 0 for ended trials
    return Step(x=x, a=a, score=score, live=live, before=state, state=after, r=r, shown=shown)


@dataclass
class TrialSums:
    """The sums over each trial's steps that a :class:`~torchcoadapt.engines.result.Rollout` holds.

    Nothing of size ``T`` is kept per trial; with ``step_sums`` the per-step sums over trials that
    G(PO)MDP needs are (``P x T``)."""

    gamma: float
    psi: Tensor  # (P, N, D) sum_t score_t
    ret: Tensor  # (P, N) sum_t gamma^t r_t
    reward_sum: Tensor  # (P, N)
    path_length: Tensor  # (P, N)
    first_action: Tensor  # (P, N, 2)
    step_sums: bool = False
    discount: Tensor | None = None  # (P, N) float64 gamma^n_t (None: 1 for every trial)
    rows: list[Tensor] = field(default_factory=list)  # per step: (P, 1 + 4 D)

    @staticmethod
    def zeros(policy: nn.Module, state: TaskState, gamma: float, step_sums: bool = False) -> TrialSums:
        P, N = state.done.shape
        D = parameter_size(policy)
        like = {"dtype": state.pos.dtype, "device": state.pos.device}
        return TrialSums(
            gamma=gamma,
            psi=torch.zeros(P, N, D, **like),  # type: ignore[arg-type]
            ret=torch.zeros(P, N, **like),  # type: ignore[arg-type]
            reward_sum=torch.zeros(P, N, **like),  # type: ignore[arg-type]
            path_length=torch.zeros(P, N, **like),  # type: ignore[arg-type]
            first_action=torch.zeros(P, N, 2, **like),  # type: ignore[arg-type]
            step_sums=step_sums,
        )

    def add(self, step: Step) -> None:
        """Take one step into the sums (steps in order, from t = 0)."""
        self.psi += step.score
        if step.shown is not None:
            self.first_action = step.shown
        if self.discount is None:
            self.discount = torch.ones(step.r.shape, dtype=torch.float64, device=step.r.device)  # (P, N)
        commanded = (step.x != 0).any(-1)  # (P, N): the step had a command
        rho = torch.where(commanded, step.r * self.discount.to(step.r.dtype), 0.0)  # (P, N) gamma^n_t r_t
        self.ret += rho
        self.reward_sum += step.r
        self.path_length += torch.linalg.vector_norm(step.state.pos - step.before.pos, dim=-1)
        if self.step_sums:  # psi is the cumulated score c_t; an ended trial keeps its last one
            c2 = self.psi.square()  # (P, N, D)
            rho1 = rho[..., None]  # (P, N, 1)
            self.rows.append(torch.cat([rho1, self.psi * rho1, c2 * rho1, c2, self.psi], -1).sum(1))
        self.discount = torch.where(commanded, self.discount * self.gamma, self.discount)

    def table(self, T: int) -> StepSums:
        """G(PO)MDP's per-step sums of the steps taken, for ``T`` steps in all."""
        P, N, D = self.psi.shape
        table = torch.zeros(P, T, 1 + 4 * D, dtype=self.psi.dtype, device=self.psi.device)  # (P, T, 1 + 4 D)
        if self.rows:
            table[:, : len(self.rows)] = torch.stack(self.rows, 1)
        # After the last step every trial has ended: rho = 0, and c keeps its last value.
        table[:, len(self.rows) :, 1 + 2 * D :] = torch.cat([self.psi.square(), self.psi], -1).sum(1)[:, None]
        return StepSums.from_table(table, N)

    def rollout(
        self,
        task: ReachTask,
        start: Tensor,
        state: TaskState,
        engine: str,
        paths: Tensor | None = None,
        path_targets: Tensor | None = None,
    ) -> Rollout:
        """The trials as a Rollout, from their start (P, N, 2) and their last ``state``."""
        return assemble(
            psi=self.psi,
            ret=self.ret,
            reward_sum=self.reward_sum,
            steps=state.steps.clone(),
            start=start,
            target=state.target,
            end_distance=torch.linalg.vector_norm(state.target - state.pos, dim=-1),
            first_action=self.first_action,
            path_length=self.path_length,
            target_radius=task.params.target_radius,
            engine=engine,
            step_sums=self.table(task.params.max_steps) if self.step_sums else None,
            paths=paths,
            path_targets=path_targets,
        )
