"""One learning step and what it trains: :mod:`~torchcoadapt.learning.step` (trials -> estimate ->
machine step -> the human learns) and :mod:`~torchcoadapt.learning.factory` (a config's learners)."""

from torchcoadapt.learning.step import (
    Ascent,
    Learners,
    Update,
    estimate,
    learn_human,
    learn_trial,
    learning_step,
    needs_step_sums,
    step_machine,
)

__all__ = [
    "Ascent",
    "Learners",
    "Update",
    "estimate",
    "learn_human",
    "learn_trial",
    "learning_step",
    "needs_step_sums",
    "step_machine",
]
