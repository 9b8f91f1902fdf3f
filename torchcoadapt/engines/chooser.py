"""The engine chooser: :func:`rollout` runs one update's trials on the engine asked for, or says once
why it runs another.

``train.engine`` (:class:`~torchcoadapt.config.schema.Engine`):

- ``native``: the C kernel (:mod:`~torchcoadapt.engines.native`), on the CPU; ``compiled`` on other
  devices; ``eager`` without a C compiler;
- ``eager`` / ``compiled``: the fused blocks of steps (:mod:`~torchcoadapt.engines.fused`);
- ``generic``: the per-step autograd loop (:mod:`~torchcoadapt.engines.generic`), for any human
  and any policy; the fast engines write out the ideal human and the rotation or linear policy,
  so every other pair, per-step hooks and error-clamp trials run here.

Every engine simulates the same trials for a seed, and every one keeps G(PO)MDP's per-step sums
when asked (``step_sums``). The :class:`~torchcoadapt.engines.result.Rollout` says which ran, and
why when it is not the one asked for (``fallback``); the learning step logs that once per run.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from torchcoadapt.engines.fused import fusable, fused_rollout
from torchcoadapt.engines.generic import StepHook, generic_rollout
from torchcoadapt.engines.native import available as native_available
from torchcoadapt.engines.native import native_or_fallback, native_rollout
from torchcoadapt.engines.result import Rollout
from torchcoadapt.model.humans import Human
from torchcoadapt.model.task import ReachTask


def choose(
    engine: str, task: ReachTask, human: Human, policy: nn.Module, *, record: int = 0, hooks: bool = False
) -> tuple[str, str | None]:
    """The engine that runs a rollout asked of ``engine``, and the reason when it is another."""
    if engine == "generic":
        return "generic", None
    if hooks:  # per-step hooks see the generic loop's per-step tensors
        return "generic", f"train.engine={engine}: per-step hooks run on the generic engine"
    if task.params.clamp:
        return "generic", f"train.engine={engine}: error-clamp trials (env.clamp) run on the generic engine"
    if not fusable(human, policy):
        return "generic", (
            f"train.engine={engine} runs the ideal human with the rotation or linear policy only; "
            f"{type(human).__name__} with {type(policy).__name__} runs on the generic engine"
        )
    if engine == "native":
        return native_or_fallback(task.twist.device)
    return engine, None


def prepare(engine: str, device: torch.device) -> None:
    """Load (or build, once) what ``engine`` runs on before the first update, so that a run's
    training time does not include it: the native kernel on the CPU."""
    if engine == "native" and device.type == "cpu":
        native_available()


def rollout(
    task: ReachTask,
    human: Human,
    policy: nn.Module,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    step_hooks: Sequence[StepHook] = (),
    step_sums: bool = False,
    engine: str = "eager",
) -> Rollout:
    """Simulate ``N`` trials for each of the policy's ``P`` learners until all have ended.

    ``record=K`` keeps the paths of learner 0's first ``K`` trials; ``step_sums`` keeps the
    per-step sums G(PO)MDP needs; ``step_hooks`` (see :func:`~torchcoadapt.engines.generic.generic_rollout`)
    run the generic loop. ``engine``: see the module docstring.
    """
    ran, why = choose(engine, task, human, policy, record=record, hooks=bool(step_hooks))
    if ran == "native":
        batch = native_rollout(
            task,
            human,
            policy,
            N,
            gamma,
            generator,
            step_sums=step_sums,
            record=record,  # type: ignore[arg-type]
        )
    elif ran in ("eager", "compiled"):
        batch = fused_rollout(
            task, human, policy, N, gamma, generator, check_every=check_every, record=record,  # type: ignore[arg-type]
            compiled=ran == "compiled", step_sums=step_sums,
        )  # fmt: skip
    else:
        batch = generic_rollout(
            task, human, policy, N, gamma, generator, check_every=check_every, record=record,
            step_hooks=step_hooks, step_sums=step_sums,
        )  # fmt: skip
    batch.fallback = why
    return batch
