"""SIGINT, SIGTERM, SIGUSR2: the current update finishes, then checkpoint, TensorBoard, summary, exit."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from cli_runs import FAST, checkpoint_update, scalars, start_cli, wait_for_checkpoint

from torchcoadapt.run.guards import exit_code
from torchcoadapt.train import train


def test_sigint_and_sigterm_stop_cleanly(tmp_path: Path) -> None:
    # Both runs at once: each spends most of its time starting up.
    sigs = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM}
    dirs = {name: tmp_path / name for name in sigs}
    procs = {name: start_cli(*FAST, "train.updates=100000", f"hydra.run.dir={dirs[name]}") for name in sigs}
    for name, sig in sigs.items():
        wait_for_checkpoint(procs[name], dirs[name], at_least=3)
        procs[name].send_signal(sig)
    for name in sigs:
        out = procs[name].communicate(timeout=120)[0]
        run_dir = dirs[name]
        assert procs[name].returncode == {"SIGINT": 130, "SIGTERM": 143}[name] == exit_code(name), out
        assert f"stopped by {name}; continue with: resume={run_dir}" in out
        assert "Traceback" not in out

        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["interrupted"] is True and summary["signal"] == name
        done = summary["updates"]
        assert 3 <= done < 100000
        # The checkpoint is of the last finished update, and TensorBoard was flushed up to it.
        assert checkpoint_update(run_dir) == done
        assert len(summary["curves"]["theta_deg_mean"]) == done
        steps = [s for s, _ in scalars(run_dir, "machine/theta_deg")]
        assert steps == list(range(done))
        last = scalars(run_dir, "machine/theta_deg")[-1][1]
        assert last == pytest.approx(summary["curves"]["theta_deg_mean"][-1], rel=1e-6)  # TB keeps float32


def test_sigusr2_checkpoints_then_hands_on_to_the_job_managers_handler(make_cfg, tmp_path: Path) -> None:
    """As under submitit: a Python handler for SIGUSR2 is installed (its requeue); the run stops
    cleanly first, and that handler is called once the checkpoint and the summary are on disk."""
    run_dir = tmp_path / "run"
    seen: list[tuple[int, int | None, bool]] = []  # (signal, checkpoint's update, summary written)

    def job_manager(signum: int, frame: object) -> None:
        seen.append((signum, checkpoint_update(run_dir), (run_dir / "summary.json").exists()))

    def send_when_checkpointed() -> None:
        while checkpoint_update(run_dir) is None:
            time.sleep(0.005)
        os.kill(os.getpid(), signal.SIGUSR2)

    previous = signal.signal(signal.SIGUSR2, job_manager)
    try:
        threading.Thread(target=send_when_checkpointed, daemon=True).start()
        summary = train(make_cfg(*FAST, "train.updates=100000", "log.tensorboard=false"), run_dir)
        assert signal.getsignal(signal.SIGUSR2) is job_manager  # put back for the job manager
    finally:
        signal.signal(signal.SIGUSR2, previous)
    assert summary["interrupted"] is True and summary["signal"] == "SIGUSR2"
    assert seen == [(signal.SIGUSR2, summary["updates"], True)]  # once, after checkpoint and summary
    assert exit_code("SIGUSR2") == 140
