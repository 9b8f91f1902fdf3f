"""Error clamps on every engine and timeline, and the chooser's rule that no feature is skipped.

In a clamped trial the screen goes straight at the target: the first-motion error is 0, so an
error-driven human decays by retention only (x <- A x per model trial), and the machine does not
learn from the update. One parametrized test over every engine x timeline x human x policy.
"""

from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
from conftest import compose_config

from torchcoadapt.config.schema import Config, Engine, Timeline, to_config
from torchcoadapt.engines import chooser
from torchcoadapt.engines.chooser import HONOURS, TASK_FIELDS, EngineRefusedError, choose, features
from torchcoadapt.engines.timeline import choose_person, person_rollout
from torchcoadapt.learning import Learners, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.human_models import AdaptiveHuman
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams

ENGINES = ("eager", "compiled", "native", "generic")
TIMELINES = ("batch", "person")
HUMANS = {
    "ideal": [],
    "noisy": [],
    "adaptive": ["human.x0_deg=6.0"],
    "adaptive_single": ["human.x0_deg=6.0"],
    "pg": ["human.phi0_deg=4.0"],
}
POLICIES = ("rotation", "linear")
P, N = 3, 4


@functools.cache
def _config(human: str, policy: str, clamp: bool, seed: int) -> Config:
    cfg = compose_config(
        [
            f"human={human}",
            *HUMANS[human],
            f"policy={policy}",
            f"env.clamp={str(clamp).lower()}",
            "env.max_steps=24",  # short trials: the clamp shows in the first step
            f"train.population={P}",
            f"train.trials_per_update={N}",
            "optim.lr=0.5",
            f"seed={seed}",
        ]
    )
    return to_config(cfg)


def _learners(engine: str, timeline: str, human: str, policy: str, clamp: bool, seed: int = 3) -> Learners:
    cfg = _config(human, policy, clamp, seed)
    train = dataclasses.replace(cfg.train, engine=Engine(engine), timeline=Timeline(timeline))
    return make_learners(dataclasses.replace(cfg, train=train))


@functools.cache
def _reference(timeline: str, human: str, policy: str) -> dict[str, torch.Tensor]:
    """The human's state after one clamped update on the generic engine."""
    ref = _learners("generic", timeline, human, policy, clamp=True)
    learning_step(ref)
    return {k: v for k, v in _state(ref).items() if k.startswith("human.")}


def _state(learners: Learners) -> dict[str, torch.Tensor]:
    return {
        **{f"policy.{k}": v.detach().clone() for k, v in learners.policy.state_dict().items()},
        **{f"human.{k}": v.detach().clone() for k, v in learners.human.state_dict().items()},
    }


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("human", list(HUMANS))
@pytest.mark.parametrize("timeline", TIMELINES)
@pytest.mark.parametrize("engine", ENGINES)
def test_a_clamped_update_shows_no_error_and_the_machine_keeps_its_state(
    engine: str, timeline: str, human: str, policy: str
) -> None:
    learners = _learners(engine, timeline, human, policy, clamp=True)
    before = _state(learners)
    upd = learning_step(learners)  # adapt=True: the clamp alone keeps the machine where it was
    assert upd is not None
    batch = upd.batch
    moved = batch.steps > 0
    assert bool(moved.any())
    # the first screen motion went straight at the target: no error seen
    assert float(batch.first_error_rad[moved].abs().max()) < 1e-9
    assert batch.engine in {e for e, h in HONOURS.items() if "env.clamp" in h} | {"native"}
    if batch.engine == "native":  # only the person's kernel runs a clamped task natively
        assert timeline == "person"
    assert not upd.stepped and upd.met is not None and all(upd.met.clamped)
    after = _state(learners)
    for key, value in before.items():
        if key.startswith("policy."):
            assert torch.equal(after[key], value), key  # the machine does not learn
    h = learners.human
    if isinstance(h, AdaptiveHuman):  # retention only: x <- A^n x, n model trials
        n = moved.sum(1).double() if timeline == "person" or h.trial_mapping == "sequential" else 1.0
        for name, a in (("x_fast", h.a_fast), ("x_slow", h.a_slow)):
            want = a**n * before[f"human.{name}"]
            torch.testing.assert_close(getattr(h, name), want, rtol=1e-12, atol=1e-15)
        assert float(before["human.x_slow"].abs().min()) > 0  # something to decay
    # the human learned what the generic engine's human learns from the same trials
    for key, value in _reference(timeline, human, policy).items():
        torch.testing.assert_close(after[key].double(), value.double(), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("timeline", TIMELINES)
def test_an_unclamped_update_moves_the_machine(timeline: str) -> None:
    """The other side of the test above: the same update without the clamp shows errors and steps."""
    learners = _learners("native", timeline, "adaptive", "rotation", clamp=False)
    theta0 = learners.policy.theta.detach().clone()
    upd = learning_step(learners)
    assert upd is not None and upd.stepped
    assert not torch.equal(learners.policy.theta.detach(), theta0)
    assert float(upd.batch.first_error_rad.abs().max()) > 1e-3


def test_every_task_field_is_honoured_by_the_generic_engine() -> None:
    """A field added to TaskParams is honoured by no engine until HONOURS lists it (then this fails)."""
    fields = set(TaskParams.__dataclass_fields__)
    assert fields == {*TASK_FIELDS, "clamp"}
    assert {f"env.{f}" for f in fields} <= HONOURS["generic"]


def test_a_feature_no_engine_honours_is_refused_on_every_engine() -> None:
    task, human, policy = ReachTask(), IdealHuman(2), RotationPolicy(2)
    task.params.new_feature = 1  # type: ignore[attr-defined]  # a later field nobody listed
    assert "env.new_feature" in features(task, human)
    for engine in ENGINES:
        with pytest.raises(EngineRefusedError, match=r"env\.new_feature"):
            choose(engine, task, human, policy)
        with pytest.raises(EngineRefusedError, match=r"env\.new_feature"):
            ran, _ = choose_person(engine, task, human, policy)
            person_rollout(task, human, policy, 1, 0.5, torch.Generator().manual_seed(0), engine=ran)


def test_a_clamp_goes_to_an_engine_that_honours_it_and_says_so() -> None:
    task, human, policy = ReachTask(TaskParams(clamp=True)), IdealHuman(2), RotationPolicy(2)
    for engine in ("eager", "compiled", "native"):
        ran, why = choose(engine, task, human, policy)
        assert ran == "generic" and why is not None and "clamp" in why
    assert choose_person("native", task, AdaptiveHuman(2), policy)[0] in ("native", "eager")


class ReactingHuman(IdealHuman):
    """A stub: the ideal human with a reaction time of 3 steps (only its own command honours it)."""

    def __init__(self, population: int) -> None:
        super().__init__(population)
        self.reaction_steps = 3


@pytest.mark.parametrize("engine", ENGINES)
def test_a_human_with_a_reaction_time_runs_only_on_the_generic_engine(engine: str) -> None:
    task, human, policy = ReachTask(), ReactingHuman(2), RotationPolicy(2)
    ran, why = choose(engine, task, human, policy)
    assert ran == "generic"
    assert (why is None) == (engine == "generic")
    assert choose_person(engine, task, human, policy)[0] in ("generic", "eager", "compiled")
    if engine != "generic":
        assert "reaction" in (why or "")
        with pytest.raises(EngineRefusedError, match="reaction"):
            chooser.refuse_unless_honoured(engine, features(task, human))
    human.reaction_steps = 0
    assert "reaction" not in features(task, human)


def test_a_reaction_time_that_the_generic_engine_cannot_run_with_is_refused(monkeypatch) -> None:
    monkeypatch.setitem(HONOURS, "generic", HONOURS["generic"] - {"reaction"})
    with pytest.raises(EngineRefusedError, match="reaction"):
        choose("native", ReachTask(), ReactingHuman(2), RotationPolicy(2))
