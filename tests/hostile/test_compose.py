"""torchcoadapt/config/compose.py: every bad command line refused in one line before any work,
OmegaConf interpolations and over-long keys included; Hypothesis over every app's keys."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchcoadapt.config.compose import MAX_KEY, compose_checked, known_keys
from torchcoadapt.config.schema import ConfigError, to_config, to_play_config

from .conftest import TINY

Cli = Callable[..., tuple[int, str]]


@pytest.mark.parametrize("config", ["config", "play", "coadapt"])
@pytest.mark.parametrize("value", ["${oc.env:HOME}", "${seed}", "a${x}b"])
def test_an_interpolation_on_the_command_line_is_refused_in_one_line(config: str, value: str) -> None:
    """Any OmegaConf interpolation (``'env.bias_deg=${oc.env:HOME}'``) was a traceback in train,
    play, coadapt and figures."""
    with pytest.raises(ConfigError, match=r"interpolations \(\$\{...\}\) are not read from the command line"):
        compose_checked(config, [f"env.bias_deg={value}"])


def test_an_interpolation_is_refused_by_the_app_in_one_line(
    tmp_path: Path, train_app: Any, cli: Cli, one_line: Any
) -> None:
    code, text = cli(train_app, *TINY, "env.bias_deg=${oc.env:HOME}", f"hydra.run.dir={tmp_path / 'r'}")
    one_line(code, text)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("length", [MAX_KEY + 1, 256, 5000])
def test_a_key_of_256_characters_or_more_is_refused(length: int) -> None:
    with pytest.raises(ConfigError, match=f"a key of {length} characters"):
        compose_checked("config", ["x" * length + "=1"])


CHECKS = {"config": to_config, "play": to_play_config}
VALUES = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(
        ["true", "null", "[]", "[1,2]", "{a: 1}", "x", "''", "inf", "-inf", "nan", "1e308", "${x}"]
    ),
    st.text(alphabet=st.characters(codec="ascii", exclude_categories=["Cc"]), max_size=6),
)


@pytest.fixture(scope="module")
def app_keys() -> dict[str, list[str]]:
    return {name: [k for k in known_keys(name) if "." in k] for name in CHECKS}


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_value_of_any_key_is_accepted_or_refused_in_one_line(
    app_keys: dict[str, list[str]], data: st.DataObject, capped: Any
) -> None:
    """Hypothesis over every key of the training's and play's configs: a composed config or a
    ConfigError of one line, within the caps, never another exception."""
    name = data.draw(st.sampled_from(sorted(CHECKS)))
    key = data.draw(st.sampled_from(app_keys[name]))
    value = data.draw(VALUES)
    with capped(30):
        try:
            compose_checked(name, ["debug=smoke", f"{key}={value}"], CHECKS[name])
        except ConfigError as err:
            assert "\n" not in str(err) and str(err).strip()
