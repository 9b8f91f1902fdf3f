"""Sweeps on a real SLURM cluster (``scripts/slurm-local.sh start`` makes one), and requeued jobs.

Skipped, with the reason, where no cluster answers ``sinfo``. Without slurmdbd ``sacct`` fails, so
the job records are read with ``scontrol show job`` (kept for ``MinJobAge`` seconds after a job ends).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import pytest
from conftest import ROOT, compose_config

from torchcoadapt.train import train

pytest.importorskip("hydra_plugins.hydra_submitit_launcher")

LOCAL_CONF = Path(os.environ.get("TCA_SLURM_DIR", "/var/lib/torchcoadapt-slurm")) / "slurm.conf"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0"}
if "SLURM_CONF" not in ENV and LOCAL_CONF.is_file():
    ENV["SLURM_CONF"] = str(LOCAL_CONF)  # the cluster of scripts/slurm-local.sh


def _cluster_problem() -> str | None:
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%t"], env=ENV, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"sinfo: {err}"
    if out.returncode != 0:
        return f"sinfo failed: {out.stderr.strip()[:200]}"
    if not {"idle", "mix", "alloc"} & set(out.stdout.split()):
        return f"no node is up (sinfo: {out.stdout.strip()!r})"
    return None


PROBLEM = _cluster_problem()
pytestmark = pytest.mark.skipif(
    PROBLEM is not None, reason=f"no SLURM cluster ({PROBLEM}); start one: scripts/slurm-local.sh start"
)
JOB = ("train.population=1", "log.figure_every=0", "train.checkpoint_every=10")


STARTED: list[tuple[subprocess.Popen[str], Path]] = []
"""The sweeps this module started, and their directories."""


@pytest.fixture(autouse=True)
def _stop_sweeps():
    """A failed test leaves no sweep waiting and no job on the cluster."""
    yield
    while STARTED:
        proc, sweep_dir = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        arrays = sweep_dir / ".submitit"
        ids = [p.name.split("_")[0] for p in arrays.iterdir() if p.is_dir()] if arrays.is_dir() else []
        if ids:
            subprocess.run(["scancel", *sorted(set(ids))], env=ENV, capture_output=True)


def sweep(sweep_dir: Path, *overrides: str) -> subprocess.Popen[str]:
    """``python -m torchcoadapt.train -m hydra/launcher=slurm <overrides>`` in the background."""
    # 1 GB a job (the ready config asks 4) so that two fit on a small machine's one-node cluster
    launcher = ("hydra/launcher=slurm", "hydra.launcher.mem_gb=1")
    cmd = [sys.executable, "-m", "torchcoadapt.train", "-m", *launcher, *JOB, *overrides]
    proc = subprocess.Popen(
        [*cmd, f"hydra.sweep.dir={sweep_dir}"],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    STARTED.append((proc, sweep_dir))
    return proc


def finish(proc: subprocess.Popen[str], timeout: float = 120) -> str:
    """Wait for the sweep to end (killing it after ``timeout`` s); its output; it must succeed."""
    try:
        out = proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
        raise AssertionError(f"the sweep did not end within {timeout} s:\n{out[-3000:]}") from None
    assert proc.returncode == 0, out[-3000:]
    return out


def job_dirs(sweep_dir: Path) -> list[Path]:
    found = sweep_dir.iterdir() if sweep_dir.is_dir() else ()
    return sorted(p for p in found if p.is_dir() and not p.name.startswith("."))


def job_ids(sweep_dir: Path, n: int) -> list[str]:
    """SLURM's ids of the sweep's ``n`` jobs (``<array>_<job num>``), from submitit's folders."""
    arrays = {p.name.split("_")[0] for p in (sweep_dir / ".submitit").iterdir() if p.is_dir()}
    assert len(arrays) == 1, arrays
    (array,) = arrays
    return [f"{array}_{i}" for i in range(n)]


def record(job_id: str) -> dict[str, str]:
    """``scontrol show job <id>``'s fields (``Key=Value`` words)."""
    out = subprocess.run(
        ["scontrol", "show", "job", job_id], env=ENV, capture_output=True, text=True, check=True
    ).stdout
    return dict(re.findall(r"(\w+)=(\S*)", out))


def final_record(job_id: str, timeout: float = 30) -> dict[str, str]:
    """The job's record once it has ended (its result is written just before its process exits)."""
    deadline = time.monotonic() + timeout
    while (rec := record(job_id))["JobState"] in ("RUNNING", "COMPLETING") and time.monotonic() < deadline:
        time.sleep(0.1)
    return rec


def reference(tmp_path: Path, seed: int, updates: int) -> dict:
    """The same job, never interrupted, in this process."""
    overrides = [*JOB, f"seed={seed}", f"train.updates={updates}", "log.tensorboard=false"]
    return train(compose_config(overrides), tmp_path / f"reference_{seed}")


def wait_until(ready, proc: subprocess.Popen[str], deadline: float) -> None:
    """Poll ``ready()`` while the sweep runs; fail with its output if it ends or time runs out."""
    while not ready():
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"timed out:\n{proc.communicate()[0][-3000:]}")
        time.sleep(0.05)


def test_two_job_sweep_on_slurm(tmp_path: Path) -> None:
    proc = sweep(tmp_path / "sweep", "seed=0,1", "train.updates=10")
    refs = [reference(tmp_path, seed, 10) for seed in (0, 1)]  # meanwhile, the same jobs here
    finish(proc)
    jobs = job_dirs(tmp_path / "sweep")
    assert [p.name.split("_", 1)[0] for p in jobs] == ["0", "1"]
    for seed, (job, job_id) in enumerate(zip(jobs, job_ids(tmp_path / "sweep", 2), strict=True)):
        summary = json.loads((job / "summary.json").read_text())
        assert summary["seed"] == seed and summary["updates"] == 10 and not summary["interrupted"]
        # a job is a pure function of its config: the cluster's result is this process's, exactly
        assert summary["theta_deg_per_learner"] == refs[seed]["theta_deg_per_learner"]
        assert (job / "checkpoint.pt").is_file() and "final theta" in (job / "train.log").read_text()
        rec = final_record(job_id)
        assert rec["JobState"] == "COMPLETED" and rec["ExitCode"] == "0:0", rec
        assert rec["NumCPUs"] == "1" and rec["Requeue"] == "1", rec


def test_requeued_jobs_continue_bit_for_bit(tmp_path: Path) -> None:
    """Job 0 is requeued by SLURM (``scontrol requeue``: SIGTERM), job 1 by submitit after SIGUSR2 (a
    time limit or a preemption); each writes its checkpoint, runs again and resumes its own directory."""
    updates = 800  # seconds of training: the signals come early in it, after the first checkpoint
    proc = sweep(tmp_path / "sweep", "seed=0,1", f"train.updates={updates}", "resume=auto")
    deadline, sweep_dir = time.monotonic() + 90, tmp_path / "sweep"
    wait_until(lambda: len(job_dirs(sweep_dir)) == 2, proc, deadline)
    ids = job_ids(sweep_dir, 2)
    interrupt = (["scontrol", "requeue", ids[0]], ["scancel", "--signal=USR2", ids[1]])
    for job, command in zip(job_dirs(sweep_dir), interrupt, strict=True):
        wait_until(
            lambda job=job: (job / "checkpoint.pt").exists(), proc, deadline
        )  # running, past update 10
        subprocess.run(command, env=ENV, check=True)
    # SLURM holds a requeued job back until the old job's credential has expired (its EligibleTime,
    # cred_expire + 1 s later; slurm-local.sh sets 10 s). Forced to start sooner, slurmd kills it.
    begins = []
    for job_id in ids:
        wait_until(lambda job_id=job_id: record(job_id)["Restarts"] == "1", proc, deadline)
        begins.append(datetime.fromisoformat(record(job_id)["EligibleTime"]).timestamp())
    refs = [reference(tmp_path, seed, updates) for seed in (0, 1)]  # meanwhile, never interrupted
    finish(proc, timeout=max(begins) - time.time() + 90)
    for job, job_id, ref, signal in zip(job_dirs(sweep_dir), ids, refs, ("SIGTERM", "SIGUSR2"), strict=True):
        log = (job / "train.log").read_text()
        assert f"{signal} received" in log and f"resuming {job} after update" in log, log
        summary = json.loads((job / "summary.json").read_text())
        assert summary["updates"] == updates and not summary["interrupted"]
        assert summary["theta_deg_per_learner"] == ref["theta_deg_per_learner"]  # float64, bit for bit
        assert summary["curves"] == ref["curves"]
        rec = final_record(job_id)
        assert rec["JobState"] == "COMPLETED" and rec["Restarts"] == "1", rec
