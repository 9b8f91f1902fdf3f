"""Run the real CLI in the background and watch its run directory: the helpers of the stop tests."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchcoadapt.run import checkpoint as ck

# Short trials and no figures keep an update at a few tens of milliseconds.
FAST = ("debug=smoke", "env.max_steps=15", "log.figure_every=0", "train.checkpoint_every=3")


def start_cli(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0"}
    return subprocess.Popen(
        [sys.executable, "-m", "torchcoadapt.train", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def checkpoint_update(run_dir: Path) -> int | None:
    """The update index in the checkpoint's header line, or None while there is none."""
    try:
        with open(run_dir / ck.FILENAME, "rb") as f:
            words = f.readline().decode().split()
    except FileNotFoundError:
        return None
    return int(dict(w.split("=", 1) for w in words[2:])["update"])


def wait_for_checkpoint(
    proc: subprocess.Popen[str], run_dir: Path, at_least: int, timeout: float = 120
) -> int:
    """Poll until the running ``proc`` has written a checkpoint after ``at_least`` updates."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        u = checkpoint_update(run_dir)
        if u is not None and u >= at_least:
            return u
        assert proc.poll() is None, f"the run ended early:\n{proc.communicate()[0]}"
        time.sleep(0.01)
    proc.kill()
    raise AssertionError(f"no checkpoint after {at_least} updates within {timeout} s")


def scalars(run_dir: Path, tag: str) -> list[tuple[int, float]]:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]
