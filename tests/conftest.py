"""Shared fixtures: compose the real config (as the CLI does) and run the real CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hypothesis import settings
from omegaconf import DictConfig

from torchcoadapt import conf_dir
from torchcoadapt.config.schema import register

ROOT = Path(__file__).resolve().parent.parent

register()

# Property tests draw the same examples on every run (a fixed seed, derived from each test), so
# that the suite passes or fails alike on every machine; a new example is a change to the test.
settings.register_profile("fixed", derandomize=True)
settings.load_profile("fixed")


def compose_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The config ``python -m torchcoadapt.train <overrides>`` would see."""
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture
def make_cfg() -> Callable[..., DictConfig]:
    """``make_cfg("human=ideal", ...)``: a composed config, shrunk by ``debug=smoke`` unless told not to."""

    def _make(*overrides: str, smoke: bool = True) -> DictConfig:
        return compose_config((["debug=smoke"] if smoke else []) + list(overrides))

    return _make


def run_cli(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``python -m <module> <args>`` from the repository root, as a user would."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread for tests of many tiny tensor ops (no oversubscription of a shared machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
