"""Exact resume: a run killed hard and resumed ends bit for bit where the same run never stopped."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import torch
from cli_runs import FAST, checkpoint_update, scalars, start_cli, wait_for_checkpoint
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchcoadapt.run import checkpoint as ck
from torchcoadapt.train import train


def test_sigkill_between_checkpoints_then_resume_is_bit_for_bit(make_cfg, tmp_path: Path) -> None:
    run_dir, ref_dir = tmp_path / "killed", tmp_path / "reference"
    # A run that would go on for ever, killed without warning a little after a checkpoint.
    proc = start_cli(*FAST, "train.updates=100000", f"hydra.run.dir={run_dir}")
    wait_for_checkpoint(proc, run_dir, at_least=3)
    time.sleep(0.05)  # into the updates after the checkpoint, which the kill loses
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    saved = checkpoint_update(run_dir)
    assert saved is not None and saved % 3 == 0
    total = saved + 4  # the resumed run redoes what the kill lost, then goes a little further

    resumed = start_cli(f"resume={run_dir}", f"train.updates={total}")
    # Meanwhile, the same run never interrupted, in this process.
    reference = train(make_cfg(*FAST, f"train.updates={total}"), ref_dir)
    out = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, out
    assert f"resuming {run_dir} after update {saved} of {total}" in out

    theta = read_theta(run_dir)
    assert theta.dtype == torch.float64
    assert torch.equal(theta, read_theta(ref_dir))  # bit for bit
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in ("theta_deg_per_learner", "curves", "trial_steps", "updates", "trials"):
        assert summary[key] == reference[key], key
    # TensorBoard: every update once, the events the kill left after the checkpoint purged.
    got, want = scalars(run_dir, "machine/theta_deg"), scalars(ref_dir, "machine/theta_deg")
    assert [s for s, _ in got] == list(range(total))
    assert got == want


def read_theta(run_dir: Path) -> torch.Tensor:
    return ck.read_checkpoint(run_dir / ck.FILENAME)["policy"]["theta"]


def test_same_config_and_seed_give_identical_summary_and_scalars(make_cfg, tmp_path: Path) -> None:
    cfg = make_cfg("env.max_steps=15", "log.figure_every=0", "train.updates=3")
    a, b = train(cfg, tmp_path / "a"), train(cfg, tmp_path / "b")
    timing = {"train_s", "wall_s"}
    assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    acc = EventAccumulator(str(tmp_path / "a"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "machine/theta_deg" in tags and "task/return" in tags
    for tag in tags:
        if tag == "summary/train_s":  # a timing, like train_s and wall_s above
            continue
        assert scalars(tmp_path / "a", tag) == scalars(tmp_path / "b", tag), tag
