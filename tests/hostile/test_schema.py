"""torchcoadapt/config/schema.py: every value in range or refused in one line; a screen that
cannot make a trial is refused; the memory check covers every size that allocates."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcoadapt.config.compose import compose_checked, compose_training
from torchcoadapt.config.schema import (
    AdaptiveHumanConfig,
    ConfigError,
    EnvConfig,
    EstimatorConfig,
    NoisyHumanConfig,
    PGHumanConfig,
    check_allocation,
    outside_share,
    to_config,
)

HUMAN_KEYS = {
    "noisy": ["planning_deg", "execution_deg", "signal_dependent"],
    "adaptive": ["a_fast", "b_fast", "a_slow", "b_slow", "error_clip_deg", "x0_deg"],
    "pg": ["sigma_deg", "lr", "decay", "phi0_deg"],
}
ESTIMATOR_KEYS = ["gamma", "tol"]
SCHEMAS = {"noisy": NoisyHumanConfig, "adaptive": AdaptiveHumanConfig, "pg": PGHumanConfig}


@pytest.mark.parametrize(
    "override",
    [
        "human=noisy human.planning_deg=inf",
        "human=noisy human.signal_dependent=inf",
        "human=adaptive human.b_fast=inf",
        "human=adaptive human.x0_deg=1e9",
        "human=pg human.sigma_deg=inf",
        "human=pg human.lr=inf",
        "human=pg human.phi0_deg=-inf",
        "estimator.tol=nan",
        "estimator.max_trials=1000000000000",
    ],
)
def test_a_non_finite_or_absurd_value_on_the_command_line_is_refused(override: str) -> None:
    with pytest.raises(ConfigError, match="is not allowed"):
        compose_training(["debug=smoke", *override.split()])


@pytest.mark.parametrize(
    ("schema", "key", "value"),
    [
        (schema, k, v)
        for schema, keys in [*HUMAN_KEYS.items(), ("estimator", ESTIMATOR_KEYS)]
        for k in keys
        for v in (math.nan, math.inf, -math.inf, 1e308)
        if not (k == "tol" and v == 1e308)  # a huge finite tol is legal: two chunks, then stop
    ],
)
def test_every_human_and_estimator_key_refuses_non_finite_values(schema: str, key: str, value: float) -> None:
    make = EstimatorConfig if schema == "estimator" else SCHEMAS[schema]
    with pytest.raises(ConfigError, match=f"{schema if schema == 'estimator' else 'human'}.{key}="):
        make(**{key: value})


@settings(max_examples=300, deadline=None)
@given(
    human=st.sampled_from(sorted(HUMAN_KEYS)),
    values=st.dictionaries(
        st.sampled_from(sorted({k for keys in HUMAN_KEYS.values() for k in keys})),
        st.floats(allow_nan=True, allow_infinity=True),
    ),
    est=st.dictionaries(st.sampled_from(ESTIMATOR_KEYS), st.floats(allow_nan=True, allow_infinity=True)),
)
def test_any_config_is_accepted_in_range_or_refused_in_one_line(
    human: str, values: dict[str, float], est: dict[str, float]
) -> None:
    values = {k: v for k, v in values.items() if k in HUMAN_KEYS[human] or k in HUMAN_KEYS["noisy"]}
    try:
        h, e = SCHEMAS[human](**values), EstimatorConfig(**est)
    except ConfigError as err:
        assert "\n" not in str(err) and "is not allowed" in str(err)
        return
    for v in [*(getattr(h, k) for k in values), e.gamma]:
        assert v is None or (math.isfinite(v) and abs(v) <= 1e6)
    assert math.isfinite(e.tol) and e.tol >= 0


# --- configs that cannot make a trial -----------------------------------------------------------------


def test_a_screen_on_which_every_start_lies_inside_the_target_is_refused() -> None:
    """``env.screen=2.1 env.target_radius=1 env.object_radius=0.5`` looped forever in play's
    ``_new_trial`` and gym's ``_draw``, and train accepted it and learned nothing."""
    with pytest.raises(ConfigError, match=r"env.screen=2.1 is not allowed: .*0.0% of them do"):
        compose_training(["debug=smoke", "env.screen=2.1", "env.target_radius=1", "env.object_radius=0.5"])
    with pytest.raises(ConfigError, match=r"env.screen=2.1"):
        compose_checked(
            "play", ["env.screen=2.1", "env.target_radius=1", "env.object_radius=0.5"], _play_check()
        )


def test_the_share_of_starts_outside_agrees_with_a_direct_count() -> None:
    """outside_share against a direct count of the same lattice's pairs (four nested loops)."""
    for screen, r_o, r_t in [(70.0, 0.5, 1.0), (3.0, 0.5, 1.0), (2.5, 0.5, 1.0), (5.0, 2.0, 0.5)]:
        g = 12
        starts = [r_o + (screen - 2 * r_o) * (i + 0.5) / g for i in range(g)]
        targets = [r_t + (screen - 2 * r_t) * (i + 0.5) / g for i in range(g)]
        out = sum(
            (sx - tx) ** 2 + (sy - ty) ** 2 > r_t**2
            for sx in starts
            for sy in starts
            for tx in targets
            for ty in targets
        )
        assert outside_share(screen, r_o, r_t, g) == pytest.approx(out / g**4, abs=1e-12)


def test_a_target_the_object_cannot_reach_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"env.object_radius=3.0 is not allowed: .* cannot be reached"):
        EnvConfig(object_radius=3.0, target_radius=1.0)
    EnvConfig(object_radius=1.7, target_radius=1.0)  # the corner's target still within reach


@pytest.mark.parametrize(
    ("config", "override", "says"),
    [
        ("play", "play.step_hz=inf", "play.step_hz=inf is not allowed"),
        ("play", "env.max_steps=2000000", "env.max_steps=2000000 is not allowed"),
        ("config", "env.max_steps=2000000", "env.max_steps=2000000 is not allowed"),
    ],
)
def test_a_value_the_apps_readers_would_refuse_is_refused_first(
    config: str, override: str, says: str
) -> None:
    """play accepted ``env.max_steps=2000000``, then refused its own session (its reader caps a
    trial at 10^6 steps); ``play.step_hz=inf`` was a traceback."""
    with pytest.raises(ConfigError, match=says):
        compose_checked(config, [override], to_config if config == "config" else _play_check())


def _play_check() -> Any:
    from torchcoadapt.config.schema import to_play_config

    return to_play_config


# --- memory ---------------------------------------------------------------------------------------------


def test_a_population_that_cannot_fit_in_memory_is_refused_before_any_work() -> None:
    with pytest.raises(ConfigError, match=r"needs about .* GiB, more than this machine's"):
        to_config(
            __import__("conftest").compose_config(
                ["train.population=100000", "train.trials_per_update=100000"]
            )
        )


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        (["train.updates=2000000000"], "train.updates=2000000000 of histories"),
        (
            ["schedule.blocks=[{updates:500000000,drift:{kind:walk,key:bias_deg,sd:1}}]"],
            "random walks of 500000000 updates",
        ),
    ],
    ids=["histories", "walk drift"],
)
def test_every_size_that_allocates_is_in_the_memory_check(overrides: list[str], says: str) -> None:
    """The memory check ignored walk-drift lengths (16 GB) and the run's histories."""
    with pytest.raises(ConfigError, match=says):
        compose_training(overrides)


def test_the_maps_population_is_in_the_memory_check() -> None:
    from torchcoadapt.config.schema import CoadaptConfig

    with pytest.raises(ConfigError, match=r"the map's 1 x 1 x 100000000 learners"):
        compose_checked(
            "coadapt",
            ["map.machine_lr=[0.1]", "map.human_rate=[0.1]", "map.learners=100000000"],
            lambda c: to_config(c, CoadaptConfig),
        )


def test_an_apps_own_size_is_checked_before_it_allocates() -> None:
    with pytest.raises(ConfigError, match=r"num_envs=10\^12 needs about"):
        check_allocation("num_envs=10^12", 10**12 * 1024)
    check_allocation("num_envs=64", 64 * 1024)
