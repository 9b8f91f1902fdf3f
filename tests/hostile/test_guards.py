"""torchcoadapt/run/guards.py: a value that leaves float32 stops the run where it is produced, in
one line naming it; a signal ends even an until-converged update within seconds."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from torchcoadapt.config.compose import compose_training
from torchcoadapt.train import train

from .conftest import TINY

Cli = Callable[..., tuple[int, str]]


def test_a_learning_rate_that_takes_theta_beyond_float32_stops_in_one_line(
    tmp_path: Path, train_app: Any, cli: Cli
) -> None:
    """``optim.lr=1e100``: theta was finite but above float32's maximum, the writer died packing
    it, and the run stopped with "writer ended unexpectedly"."""
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, "optim.lr=1e100", f"hydra.run.dir={run_dir}")
    errors = [ln for ln in text.splitlines() if "ERROR" in ln or ln.startswith("error")]
    assert code == 3 and len(errors) == 1, text
    assert "policy parameter theta beyond float32's range" in errors[0]
    assert "writer" not in text


def _until_converged_child(run_dir: str) -> None:
    torch.set_num_threads(1)
    try:
        overrides = (
            *TINY,
            "estimator.until_converged=true",
            "estimator.max_trials=10000000",
            "estimator.tol=0",
        )
        train(compose_training(overrides), run_dir)
    finally:
        os._exit(0)


def test_sigterm_ends_an_until_converged_update_within_seconds(tmp_path: Path, one_thread: None) -> None:
    ctx = multiprocessing.get_context("fork")
    child = ctx.Process(target=_until_converged_child, args=(str(tmp_path / "run"),))
    child.start()
    deadline = time.monotonic() + 60  # the run directory is made as the run starts (its handlers set)
    while not (tmp_path / "run").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(1.0)  # inside the first update: 10 million trials would take hours
    t0 = time.monotonic()
    os.kill(child.pid, signal.SIGTERM)  # type: ignore[arg-type]
    child.join(20)
    if child.exitcode is None:  # it did not stop: do not leave it running
        child.kill()
        child.join()
    assert child.exitcode == 0 and time.monotonic() - t0 < 10
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] and summary["signal"] == "SIGTERM" and summary["updates"] == 1
