"""Config schemas: defaults are the paper's, ranges are refused with the key named."""

from __future__ import annotations

import pytest

from tests.conftest import compose_config
from torchcoadapt.config.schema import ConfigError, to_config


def test_defaults_are_the_papers_values() -> None:
    cfg = to_config(compose_config())
    assert cfg.env.bias_deg == 10.0 and cfg.env.screen == 70.0 and cfg.env.max_steps == 200
    assert cfg.env.object_radius == 0.5 and cfg.env.target_radius == 1.0 and cfg.env.v_max == 1.0
    assert list(cfg.policy.sigma) == [0.1, 0.1] and cfg.policy.theta0_deg == 0.0
    assert cfg.estimator.gamma == 0.5 and cfg.estimator.baseline == "optimal"
    assert cfg.optim.lr == 0.1
    assert cfg.human.name == "ideal"


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("policy.sigma=[-1,0.1]", "policy.sigma"),
        ("policy.sigma=[0.1]", "policy.sigma"),
        ("estimator.gamma=2", "estimator.gamma"),
        ("estimator.gamma=-0.1", "estimator.gamma"),
        ("optim.lr=-1", "optim.lr"),
        ("train.updates=0", "train.updates"),
        ("train.population=0", "train.population"),
        ("train.trials_per_update=1", "train.trials_per_update"),
        ("env.max_steps=0", "env.max_steps"),
        ("env.v_max=0", "env.v_max"),
        ("device=cuda:7", "device"),
        ("device=tpu", "device"),
        ("+env.colour=1", "env.colour"),
    ],
)
def test_out_of_range_values_name_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        to_config(compose_config([override]))


def test_one_trial_is_allowed_without_the_optimal_baseline() -> None:
    cfg = to_config(compose_config(["train.trials_per_update=1", "estimator.baseline=mean"]))
    assert cfg.train.trials_per_update == 1
