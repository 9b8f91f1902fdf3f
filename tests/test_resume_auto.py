"""resume=auto: continue from the run directory's own checkpoint when it holds one, else start afresh."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_runs import FAST
from conftest import run_cli

from torchcoadapt.run import checkpoint as ck
from torchcoadapt.run.checkpoint import CheckpointError
from torchcoadapt.train import train


def test_auto_starts_afresh_then_continues_bit_for_bit(make_cfg, tmp_path: Path) -> None:
    run_dir, ref_dir = tmp_path / "auto", tmp_path / "reference"
    first = train(make_cfg(*FAST, "resume=auto", "train.updates=4"), run_dir)  # no checkpoint: a new run
    assert first["updates"] == 4 and (run_dir / ck.FILENAME).exists()
    # The same command again, asking for more: it continues where the directory's checkpoint stands.
    resumed = train(make_cfg(*FAST, "resume=auto", "train.updates=9"), run_dir)
    reference = train(make_cfg(*FAST, "train.updates=9"), ref_dir)
    assert resumed["theta_deg_per_learner"] == reference["theta_deg_per_learner"]  # float64, bit for bit
    assert resumed["curves"] == reference["curves"] and resumed["trials"] == reference["trials"]


def test_auto_refuses_a_config_mismatch_as_resume_dir_does(make_cfg, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train(make_cfg(*FAST, "train.updates=3"), run_dir)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != "train.log"}
    with pytest.raises(CheckpointError) as refused:  # resume=<dir>'s refusal of another seed
        train(make_cfg(*FAST, "train.updates=3", "seed=1", f"resume={run_dir}"), run_dir)
    proc = run_cli(
        "torchcoadapt.train", *FAST, "train.updates=3", "seed=1", "resume=auto", f"hydra.run.dir={run_dir}"
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "(seed: 0 in the checkpoint, 1 now)" in str(refused.value)
    assert f"[ERROR] - {refused.value}" in proc.stdout + proc.stderr  # the same refusal
    assert not list((run_dir / ".hydra").glob("resume-*"))  # the attempt's records removed again
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != "train.log"}
    assert after == before


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_each_job_of_a_multirun_resumes_its_own_directory(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    args = ("-m", *FAST, "train.updates=3", "resume=auto", "seed=0,1", f"hydra.sweep.dir={sweep}")
    first = run_cli("torchcoadapt.train", *args)
    assert first.returncode == 0, first.stderr[-2000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    # resume=auto is not part of a job's name (nor how far it goes): a requeued job finds the same directory
    names = [f"{n}_debug=smoke,env.max_steps=15,log.figure_every=0,seed={n}" for n in (0, 1)]
    assert [p.name for p in jobs] == names
    summaries = [json.loads((job / "summary.json").read_text()) for job in jobs]
    again = run_cli("torchcoadapt.train", *args)  # as a requeued array does: the same command
    assert again.returncode == 0, again.stderr[-2000:]
    for job, summary in zip(jobs, summaries, strict=True):
        assert f"resuming {job} after update 3 of 3" in again.stdout + again.stderr
        assert (
            json.loads((job / "summary.json").read_text())["theta_deg_per_learner"]
            == (summary["theta_deg_per_learner"])
        )
        assert (job / ".hydra" / "overrides.yaml").exists() and list((job / ".hydra").glob("resume-*"))
