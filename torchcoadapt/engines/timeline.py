"""A person's clock (``train.timeline=person``): each pair's ``N`` trials one after another, the
human learning after every trial, as a person in ``play`` does::

    for k = 0 .. N-1, all P pairs at once:
        trial k                  one trial per pair, with the human's state after trial k-1
        human.learn_trial(k)     its per-trial rule on that trial's (P, 1) outcome
    -> the N trials, as one Rollout (P, N): what the machine's update then learns from

The machine's update (:func:`~torchcoadapt.learning.learning_step`) comes after the ``N`` trials,
so within them the machine is fixed and the human moves: the machine's step is delayed by up to
``N`` of the human's.

Two ways to run it, giving the same trials (tests/test_timeline.py):

- ``native`` (``train.engine=native`` on the CPU, the ideal, noisy, adaptive and pg humans with
  the rotation policy): one call of the C kernel (native_src/person.h) per update, each pair's
  trials simulated in turn and its human's per-trial rule written out in C;
- otherwise one rollout of one trial per pair on the configured engine (:func:`~torchcoadapt.
  engines.chooser.rollout`), then the human's :meth:`~torchcoadapt.model.humans.Human.learn_trial`,
  ``N`` times: any human and any policy.

Both draw from the generator in the same order, trial by trial: the trials' starts and targets,
the human's noise seeds, the policy's noise seeds. Both honour error clamps (the kernel writes
out :meth:`~torchcoadapt.model.task.ReachTask.shown`); what neither honours is refused
(:data:`~torchcoadapt.engines.chooser.HONOURS`): a human's reaction time runs one trial per call
on the generic engine.

``tasks`` gives each of the ``N`` trials its own task (a schedule counted in trials whose block
boundary, or drift step, falls inside the update): the trials run in runs of equal tasks, in
order, the task configured for each run; the human carries its state from one to the next. The
Rollout keeps each trial's task (``tasks``) and the human's compensation as each trial met it
(``compensation_deg``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchcoadapt.engines.chooser import features, lacking, refuse_unless_honoured, rollout
from torchcoadapt.engines.native import (
    HUMAN_FIELDS,
    kernel_batch,
    kernel_params,
    native_or_fallback,
    run_person_kernel,
)
from torchcoadapt.engines.result import Rollout, concat
from torchcoadapt.model.human_models import AdaptiveHuman, NoisyHuman, PGHuman
from torchcoadapt.model.humans import Human, IdealHuman
from torchcoadapt.model.noise import trial_seeds
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.scores import mean_and_coefficients
from torchcoadapt.model.task import ReachTask, TaskParams

KERNEL_HUMANS = (IdealHuman, NoisyHuman, AdaptiveHuman, PGHuman)
"""The humans whose per-trial rule the kernel writes out (these exact classes)."""

STATE = {AdaptiveHuman: ("x_fast", "x_slow"), PGHuman: ("phi", "ret_baseline", "baseline_seen")}
"""What the kernel updates of each learning human: the buffers copied back after a call."""


def choose_person(engine: str, task: ReachTask, human: Human, policy: nn.Module) -> tuple[str, str | None]:
    """``native`` when the kernel runs this pair on a person's clock, else the engine each trial
    runs on, and why it is not the kernel (None when ``native`` was not asked for)."""
    if engine != "native":
        return engine, None
    missing = lacking("person", features(task, human))
    if missing:
        return "generic", (
            f"train.timeline=person on train.engine=native: the kernel does not honour "
            f"{', '.join(missing)}; one trial per call on the generic engine"
        )
    if type(policy) is not RotationPolicy or type(human) not in KERNEL_HUMANS:
        names = ", ".join(h.__name__ for h in KERNEL_HUMANS)
        return "generic", (
            f"train.timeline=person on train.engine=native runs the {names} "
            f"with the rotation policy; {type(human).__name__} with {type(policy).__name__} runs one "
            "trial per call on the generic engine"
        )
    ran, why = native_or_fallback(task.twist.device)
    if ran == "native":
        refuse_unless_honoured("person", features(task, human))
    return ran, None if why is None else f"train.timeline=person: {why}, one trial per call"


def person_rollout(
    task: ReachTask,
    human: Human,
    policy: nn.Module,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    step_sums: bool = False,
    engine: str = "native",
    tasks: Sequence[TaskParams] | None = None,
) -> Rollout:
    """Each pair's ``N`` trials in turn, its human learning after every one (module docstring).

    ``record=K`` keeps the paths of learner 0's first ``K`` trials (with ``tasks`` of more than one
    run: of the first run's trials only); ``step_sums`` G(PO)MDP's sums; ``tasks`` (N,) the task
    of each trial (None: the task as it is; afterwards the task is the last trial's).
    The human's state afterwards is its state after the ``N``-th trial.
    """
    if tasks is not None:
        if len(tasks) != N:
            raise ValueError(f"tasks gives {len(tasks)} trials' tasks for {N} trials")
        runs = _runs(tasks)
        if len(runs) > 1:
            parts = []
            for params, n in runs:
                task.configure(params)
                part = person_rollout(
                    task, human, policy, n, gamma, generator, check_every=check_every,
                    record=record if not parts else 0, step_sums=step_sums, engine=engine,
                )  # fmt: skip
                parts.append(part)
            batch = concat(parts)
            batch.paths, batch.path_targets = parts[0].paths, parts[0].path_targets
            batch.tasks = tuple(tasks)
            batch.fallback = next((t.fallback for t in parts if t.fallback), None)
            return batch
        task.configure(tasks[0])
    batch = _person_rollout(task, human, policy, N, gamma, generator, check_every, record, step_sums, engine)
    if tasks is not None:
        batch.tasks = tuple(tasks)
    return batch


def _runs(tasks: Sequence[TaskParams]) -> list[tuple[TaskParams, int]]:
    """``tasks`` as runs of equal tasks, in order: (task, trials)."""
    runs: list[tuple[TaskParams, int]] = []
    for params in tasks:
        if runs and runs[-1][0] == params:
            runs[-1] = (params, runs[-1][1] + 1)
        else:
            runs.append((params, 1))
    return runs


def _person_rollout(
    task: ReachTask,
    human: Human,
    policy: nn.Module,
    N: int,
    gamma: float,
    generator: torch.Generator,
    check_every: int,
    record: int,
    step_sums: bool,
    engine: str,
) -> Rollout:
    ran, why = choose_person(engine, task, human, policy)
    if ran == "native":
        batch = _native(task, human, policy, N, gamma, generator, step_sums=step_sums, record=record)  # type: ignore[arg-type]
        batch.fallback = why
        return batch
    trials: list[Rollout] = []
    for k in range(N):
        met = human.compensation_deg.detach().to(torch.float64).cpu()[:, None]  # (P, 1) as trial k meets it
        trial = rollout(
            task, human, policy, 1, gamma, generator, check_every=check_every,
            record=1 if k < record else 0, step_sums=step_sums, engine=ran,
        )  # fmt: skip
        human.learn_trial(trial.outcome())
        trial.compensation_deg = met
        trials.append(trial)
    batch = concat(trials)
    if record:
        batch.paths, batch.path_targets = _paths(trials[: min(record, N)])
    batch.fallback = why or next((t.fallback for t in trials if t.fallback), None)
    return batch


def _paths(trials: list[Rollout]) -> tuple[Tensor, Tensor]:
    """The recorded paths of one-trial rollouts side by side (T + 1, K, 2), each held at its end."""
    # each (T_k + 1, 1, 2): up to its last step (the loop may have held it a few steps more)
    paths = [t.paths[: int(t.steps[0, 0]) + 1] for t in trials if t.paths is not None]
    T1 = max(p.shape[0] for p in paths)
    held = [torch.cat([p, p[-1:].expand(T1 - p.shape[0], -1, -1)]) for p in paths]
    return torch.cat(held, 1), torch.cat([t.path_targets for t in trials if t.path_targets is not None])


def human_table(human: Human, dtype: torch.dtype) -> tuple[Tensor, int, int]:
    """The kernel's table of the pairs' humans (P, len(HUMAN_FIELDS)), its kind and noise bits."""
    P = human.population
    table = torch.zeros(P, len(HUMAN_FIELDS), dtype=dtype)
    kind, noise = 0, 0
    if isinstance(human, NoisyHuman):
        noise = 1 * human._noisy_plan + 2 * human._noisy_exec + 4 * human._noisy_speed
        if isinstance(human, PGHuman):
            kind, noise = 2, noise | 8
        elif isinstance(human, AdaptiveHuman):
            kind = 1
        for j, name in enumerate(HUMAN_FIELDS):
            if name in human._buffers:
                table[:, j] = human.get_buffer(name).detach().to("cpu", dtype)
    return table, kind, noise


def _native(
    task: ReachTask,
    human: Human,
    policy: RotationPolicy,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    step_sums: bool,
    record: int,
) -> Rollout:
    P, device = policy.population, task.twist.device
    uniforms, seeds, hseeds = [], [], []
    for _ in range(N):  # the generator's draws of the one-trial loop, in its order
        uniforms.append(task.draw(P, 1, generator))  # (2, P, 1, 2): task.reset's draw
        h = human.noise_seeds(1, generator) if isinstance(human, NoisyHuman) else None
        if h is not None:
            hseeds.append(h)
        seeds.append(trial_seeds(generator, (P, 1), device))
    state = task.place(torch.cat(uniforms, 2))  # all N trials' starts and targets at once
    pos0, target = state.pos, state.target  # (P, N, 2)
    dtype, B = pos0.dtype, P * N
    # M0 (P, 1, 2, 2) the actions' mean matrix; K (P, D, 4) the scores' coefficients (the step sums' too)
    M0, K = mean_and_coefficients(policy)
    params = kernel_params(task, human, policy, gamma, dtype)
    coef = K.to(dtype) if step_sums else None
    table, kind, noise = human_table(human, dtype)
    record = min(record, N)
    comp = torch.empty(B, dtype=dtype)  # each trial's compensation as it met it, radians
    out, steps, sums, paths = run_person_kernel(
        pos0.reshape(B, 2),
        target.reshape(B, 2),
        torch.cat(seeds, -1).reshape(2, B),  # (2, P, N) -> (2, B), i = p N + k
        torch.cat(hseeds, -1).reshape(2, B) if hseeds else None,
        M0.reshape(P, 4),
        params,
        table,
        kind,
        noise,
        N,
        task.params.max_steps,
        coef,
        record,
        comp,
    )
    with torch.no_grad():
        for name in STATE.get(type(human), ()):  # type: ignore[call-overload]
            buffer = human.get_buffer(name)
            setattr(human, name, table[:, HUMAN_FIELDS.index(name)].to(buffer.device, buffer.dtype))
    batch = kernel_batch(task, pos0, target, M0, K, out, steps, sums, paths, record)
    batch.compensation_deg = torch.rad2deg(comp.to(torch.float64)).reshape(P, N)
    return batch
