"""The engine chooser: :func:`rollout` runs one update's trials on the engine asked for, or says once
why it runs another.

``train.engine`` (:class:`~torchcoadapt.config.schema.Engine`):

- ``native``: the C kernel (:mod:`~torchcoadapt.engines.native`), on the CPU; ``compiled`` on other
  devices; ``eager`` without a C compiler;
- ``eager`` / ``compiled``: the fused blocks of steps (:mod:`~torchcoadapt.engines.fused`);
- ``generic``: the per-step autograd loop (:mod:`~torchcoadapt.engines.generic`), for any human
  and any policy; the fast engines write out the ideal human and the rotation or linear policy,
  so every other pair, per-step hooks, error-clamp trials and a human's reaction time run here.

Every engine simulates the same trials for a seed, and every one keeps G(PO)MDP's per-step sums
when asked (``step_sums``). The :class:`~torchcoadapt.engines.result.Rollout` says which ran, and
why when it is not the one asked for (``fallback``); the learning step logs that once per run.

No feature is ever skipped: :data:`HONOURS` lists what each engine honours, and :func:`features`
what a rollout needs (each field of the task that differs from its default, per-step hooks, a
human's reaction time). A rollout goes to an engine that honours all of them, the one asked for
or the generic engine (saying why), and is refused (:class:`EngineRefusedError`) where none does: a
field added to :class:`~torchcoadapt.model.task.TaskParams` is honoured by no engine until it is
listed here.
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
from torchcoadapt.model.task import ReachTask, TaskParams

TASK_FIELDS = (
    "distortion", "bias_deg", "gain", "mirror_deg", "shear", "matrix", "max_steps", "screen",
    "object_radius", "target_radius", "v_max", "dt",
)  # fmt: skip
"""The task's fields every engine honours: the distortion enters as the task's matrix, the rest as
the step's constants."""

HONOURS: dict[str, frozenset[str]] = {
    "generic": frozenset({*(f"env.{f}" for f in TASK_FIELDS), "env.clamp", "hooks", "reaction"}),
    "eager": frozenset(f"env.{f}" for f in TASK_FIELDS),
    "compiled": frozenset(f"env.{f}" for f in TASK_FIELDS),
    "native": frozenset(f"env.{f}" for f in TASK_FIELDS),
    "person": frozenset({*(f"env.{f}" for f in TASK_FIELDS), "env.clamp"}),
}
"""What each engine honours (``person``: the person's-clock kernel, native_src/person.h): the task's
fields (``env.<field>``, error clamps included), per-step hooks (``hooks``) and a human's reaction
time (``reaction``: the generic engine only, through the human's own command at every step). The
fast engines' humans and policies are their own rule (:func:`~torchcoadapt.engines.fused.fusable`,
:data:`~torchcoadapt.engines.timeline.KERNEL_HUMANS`)."""

_DEFAULT_TASK = TaskParams()


class EngineRefusedError(ValueError):
    """No engine honours every feature a rollout needs; the message names the feature."""


def reaction_steps(human: Human) -> bool:
    """Whether ``human`` has a person's timing: a nonzero ``reaction_steps`` (a number or (P,)),
    or ``timed`` (a reaction, a ramp or hesitations), which only its own command at every step
    honours."""
    value = getattr(human, "reaction_steps", 0)
    if isinstance(value, torch.Tensor):
        value = bool((value != 0).any())
    return bool(value) or bool(getattr(human, "timed", False))


def features(task: ReachTask, human: Human, *, hooks: bool = False) -> frozenset[str]:
    """What a rollout of ``task`` with ``human`` needs an engine to honour: every field of the
    task's params that differs from its default (``env.<field>``), ``hooks`` and ``reaction``."""
    need = {
        f"env.{name}"
        for name in vars(task.params)
        if getattr(task.params, name) != getattr(_DEFAULT_TASK, name, None)
    }
    if hooks:
        need.add("hooks")
    if reaction_steps(human):
        need.add("reaction")
    return frozenset(need)


def lacking(engine: str, need: frozenset[str]) -> list[str]:
    """The features of ``need`` that ``engine`` does not honour, sorted."""
    return sorted(need - HONOURS.get(engine, frozenset()))


def refuse_unless_honoured(engine: str, need: frozenset[str]) -> None:
    """Raise :class:`EngineRefusedError` unless ``engine`` honours every feature of ``need``."""
    missing = lacking(engine, need)
    if missing:
        raise EngineRefusedError(
            f"no rollout runs on the {engine} engine with {', '.join(missing)}: it does not honour "
            f"{'it' if len(missing) == 1 else 'them'} (torchcoadapt/engines/chooser.py HONOURS)"
        )


def choose(
    engine: str, task: ReachTask, human: Human, policy: nn.Module, *, record: int = 0, hooks: bool = False
) -> tuple[str, str | None]:
    """The engine that runs a rollout asked of ``engine``, and the reason when it is another; an
    :class:`EngineRefusedError` where no engine honours what the rollout needs (:func:`features`)."""
    need = features(task, human, hooks=hooks)
    ran, why = _choose(engine, task, human, policy, need)
    refuse_unless_honoured(ran, need)  # never a feature skipped, whatever the rule above says
    return ran, why


def _choose(
    engine: str, task: ReachTask, human: Human, policy: nn.Module, need: frozenset[str]
) -> tuple[str, str | None]:
    if engine == "generic":
        return "generic", None
    missing = lacking(engine, need)
    if missing:  # per-step hooks, error clamps, a reaction time: the generic engine, where it honours them
        said = {
            "hooks": "per-step hooks",
            "env.clamp": "error-clamp trials (env.clamp)",
            "reaction": "a human's reaction time (reaction_steps)",
        }
        named = ", ".join(said.get(m, m) for m in missing)
        return "generic", f"train.engine={engine}: {named} run on the generic engine"
    if not fusable(human, policy):
        return "generic", (
            f"train.engine={engine} runs the ideal human with the rotation or linear policy only; "
            f"{type(human).__name__} with {type(policy).__name__} runs on the generic engine"
        )
    if engine == "native":
        ran, why = native_or_fallback(task.twist.device)
        if lacking(ran, need):  # pragma: no cover - the fallbacks honour what the kernel does
            return "generic", why
        return ran, why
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
