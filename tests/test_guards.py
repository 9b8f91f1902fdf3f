"""Guards: non-finite values stop a run with a clear message; every config value is range-checked."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from cli_runs import scalars
from conftest import compose_config
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ValidationError

import torchcoadapt.learning.step as update_module
from torchcoadapt.config.schema import ConfigError, to_config
from torchcoadapt.model.estimators import Estimate
from torchcoadapt.run.checkpoint import read_checkpoint
from torchcoadapt.run.guards import NonFiniteError, check_finite
from torchcoadapt.train import train

FAST = ("train.updates=6", "train.checkpoint_every=2", "env.max_steps=15", "log.figure_every=0")
BAD_UPDATE = 3  # the first update (0-based) that goes wrong; a checkpoint was written after 2


def poison_rollout(monkeypatch, field: str) -> None:
    real = update_module.rollout

    def rollout(*args, **kwargs):
        batch = real(*args, **kwargs)
        rollout.calls += 1
        if rollout.calls > BAD_UPDATE:
            getattr(batch, field)[0, 1] = math.nan
        return batch

    rollout.calls = 0
    monkeypatch.setattr(update_module, "rollout", rollout)


def poison_estimator(monkeypatch, value: float) -> None:
    real = update_module.estimate
    calls = [0]

    def estimate(cfg, batch):
        est = real(cfg, batch)
        calls[0] += 1
        if calls[0] > BAD_UPDATE:
            est = Estimate(grad=torch.full_like(est.grad, value), baseline=est.baseline)
        return est

    monkeypatch.setattr(update_module, "estimate", estimate)


@pytest.mark.parametrize(
    ("poison", "quantity"),
    [
        (lambda mp: poison_rollout(mp, "ret"), r"non-finite return at update 3 \(learner\(s\) 0\)"),
        (lambda mp: poison_rollout(mp, "reward"), r"non-finite reward at update 3 \(learner\(s\) 0\)"),
        (lambda mp: poison_estimator(mp, math.inf), r"non-finite gradient at update 3 \(learner\(s\) 0, 1\)"),
        (lambda mp: poison_estimator(mp, 1e308), r"gradient beyond float32's range \(1e\+308, .*at update 3"),
        (lambda mp: poison_estimator(mp, 1e38), r"parameter theta beyond float32.s range .*at update 3"),
    ],
    ids=["return", "reward", "gradient", "huge-gradient", "parameter"],
)
def test_a_non_finite_value_stops_the_run_naming_it(
    make_cfg, tmp_path: Path, monkeypatch, poison, quantity: str
) -> None:
    poison(monkeypatch)
    cfg = make_cfg(*FAST, "optim.lr=10")  # lr 10 x grad 1e38 takes theta beyond float32's range
    with pytest.raises(NonFiniteError, match=quantity) as err:
        train(cfg, tmp_path)
    assert f"Last good checkpoint: {tmp_path / 'checkpoint.pt'} (after 2 updates)" in str(err.value)
    assert read_checkpoint(tmp_path / "checkpoint.pt")["update"] == 2  # the good one, not overwritten
    assert not (tmp_path / "summary.json").exists()
    # TensorBoard was flushed and holds the good updates only, nothing non-finite.
    values = scalars(tmp_path, "machine/theta_deg")
    assert [s for s, _ in values] == list(range(BAD_UPDATE))
    assert all(math.isfinite(v) for _, v in values)


def test_the_message_says_when_no_checkpoint_exists_yet() -> None:
    with pytest.raises(
        NonFiniteError, match=r"non-finite gradient at update 0 .* Last good checkpoint: none"
    ):
        check_finite("gradient", torch.tensor([[1.0], [math.nan]]), 0, "none yet")
    check_finite("gradient", torch.tensor([[1.0], [2.0]]), 0, "none yet")  # finite: silent


def test_summary_json_never_holds_nan(make_cfg, tmp_path: Path) -> None:
    train(make_cfg(*FAST, "train.updates=2"), tmp_path)
    json.loads((tmp_path / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(c))


# Every range check of the schemas: (override, the key the message names).
OUT_OF_RANGE = [
    ("env.bias_deg=181", "env.bias_deg"),
    ("env.bias_deg=nan", "env.bias_deg"),
    ("env.max_steps=0", "env.max_steps"),
    ("env.screen=1.5", "env.screen"),
    ("env.screen=inf", "env.screen"),
    ("env.object_radius=0", "env.object_radius"),
    ("env.object_radius=-1", "env.object_radius"),
    ("env.target_radius=0", "env.target_radius"),
    ("env.target_radius=nan", "env.target_radius"),
    ("env.v_max=0", "env.v_max"),
    ("env.v_max=2e6", "env.v_max"),
    ("env.dt=0", "env.dt"),
    ("env.dt=inf", "env.dt"),
    ("policy.theta0_deg=361", "policy.theta0_deg"),
    ("policy.theta0_deg=nan", "policy.theta0_deg"),
    ("policy.sigma=[0.1]", "policy.sigma"),
    ("policy.sigma=[0.1,0.1,0.1]", "policy.sigma"),
    ("policy.sigma=[0,0.1]", "policy.sigma"),
    ("policy.sigma=[0.1,-0.1]", "policy.sigma"),
    ("policy.sigma=[1e-7,0.1]", "policy.sigma"),
    ("policy.sigma=[0.1,2e6]", "policy.sigma"),
    ("policy.sigma=[nan,0.1]", "policy.sigma"),
    ("estimator.gamma=-0.1", "estimator.gamma"),
    ("estimator.gamma=1.01", "estimator.gamma"),
    ("optim.lr=-0.1", "optim.lr"),
    ("optim.lr=inf", "optim.lr"),
    ("train.updates=0", "train.updates"),
    ("train.trials_per_update=0", "train.trials_per_update"),
    ("train.trials_per_update=1", "train.trials_per_update"),  # the optimal baseline needs two
    ("train.population=0", "train.population"),
    ("train.check_every=0", "train.check_every"),
    ("train.checkpoint_every=-1", "train.checkpoint_every"),
    ("log.figure_every=-1", "log.figure_every"),
    ("seed=-1", "seed"),
    ("device=cuda:99", "device"),
    ("device=tpu", "device"),
    ("human.name=robot", "human.name"),
    ("resume=' '", "resume"),
]


@pytest.fixture(scope="module")
def composed() -> DictConfig:
    """The default config, composed once: each range test merges one value into a copy."""
    return compose_config()


@pytest.mark.parametrize(("override", "key"), OUT_OF_RANGE, ids=[o for o, _ in OUT_OF_RANGE])
def test_an_out_of_range_value_is_refused_naming_the_key(
    composed: DictConfig, override: str, key: str
) -> None:
    cfg = OmegaConf.merge(composed, OmegaConf.from_dotlist([override]))  # typed merge, as an override
    with pytest.raises(ConfigError, match=rf"^{key}=.* is not allowed: {key} must be "):
        to_config(cfg)


@pytest.mark.parametrize("override", ["env.v_max=0", "policy.sigma=[0,0.1]", "device=cuda:99", "seed=-1"])
def test_out_of_range_overrides_are_refused_through_hydra_too(make_cfg, override: str) -> None:
    with pytest.raises(ConfigError, match=r" is not allowed: "):
        to_config(make_cfg(override))


@pytest.mark.parametrize(
    "override",
    [
        "dtype=float16",
        "estimator.name=ppo",
        "estimator.baseline=median",
        "optim.name=adam",
        "log.tensorboard=maybe",
        "log.progress=perhaps",
        "train.updates=1.5",
        "seed=abc",
    ],
)
def test_a_value_of_the_wrong_type_or_choice_is_refused_at_composition(make_cfg, override: str) -> None:
    with pytest.raises((ConfigCompositionException, ValidationError)):
        make_cfg(override)


def test_one_trial_is_allowed_without_the_optimal_baseline(make_cfg) -> None:
    assert (
        to_config(make_cfg("train.trials_per_update=1", "estimator.baseline=mean")).train.trials_per_update
        == 1
    )


@pytest.mark.parametrize(
    "override", ["+train.epochs=3", "+policy.mu=1", "+learning_rate=0.1", "+env.wall.bounce=true"]
)
def test_an_unknown_key_is_refused_with_the_allowed_ones(make_cfg, override: str) -> None:
    with pytest.raises(ConfigError, match=r"unknown key \S+.*; the (keys of \w+|top-level keys) are "):
        to_config(make_cfg(override))


def test_the_new_keys_compose(make_cfg) -> None:
    cfg = to_config(make_cfg("train.checkpoint_every=0", "resume=outputs/some/run"))
    assert cfg.train.checkpoint_every == 0 and cfg.resume == "outputs/some/run"
    assert to_config(make_cfg()).resume is None
