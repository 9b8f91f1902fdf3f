"""Sweeps: where they land, the ready launcher configs, and a real two-job submitit_local sweep."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from tests.conftest import run_cli
from torchcoadapt import conf_dir

TINY = ["debug=smoke", "train.updates=1", "log.figure_every=0"]


def hydra_cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=True).hydra


def test_multirun_lands_under_outputs_with_readable_job_dirs() -> None:
    sweep = OmegaConf.to_container(hydra_cfg().sweep, resolve=False)
    assert sweep["dir"].startswith("outputs/multirun/")  # so `tensorboard --logdir outputs` shows sweeps
    assert sweep["subdir"] == "${hydra.job.num}_${hydra.job.override_dirname}"


def test_ready_slurm_config_composes_with_one_thread_jobs() -> None:
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    launcher = hydra_cfg("hydra/launcher=slurm", "hydra.launcher.partition=short").launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert launcher.partition == "short" and launcher.cpus_per_task == 1 and launcher.timeout_min == 60
    assert "export OMP_NUM_THREADS=1" in launcher.setup
    # preempted or timed-out jobs are requeued (submitit's checkpoint(), then resume=auto)
    assert launcher.max_num_timeout > 0 and launcher.additional_parameters.requeue is True
    assert launcher.signal_delay_s > 0


def test_joblib_launcher_composes() -> None:
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    assert hydra_cfg("hydra/launcher=joblib").launcher._target_.endswith("JoblibLauncher")


@pytest.mark.slow
def test_two_job_sweep_through_submitit_local(tmp_path: Path) -> None:
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep = tmp_path / "sweep"
    proc = run_cli(
        "torchcoadapt.train",
        "-m",
        "hydra/launcher=submitit_local",
        *TINY,
        "seed=0,1",
        f"hydra.sweep.dir={sweep}",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert jobs == [
        "0_debug=smoke,log.figure_every=0,seed=0",  # train.updates says how far, not what: left out
        "1_debug=smoke,log.figure_every=0,seed=1",
    ]
    seeds = []
    for job in jobs:
        summary = json.loads((sweep / job / "summary.json").read_text())
        seeds.append(summary["seed"])
        assert list((sweep / job).glob("events.out.tfevents.*")), f"no TensorBoard events in {job}"
        # messages go through Hydra's logger into the job's log file; no progress bar off a terminal
        assert "final theta" in (sweep / job / "train.log").read_text()
    assert seeds == [0, 1]
    assert (sweep / ".submitit").is_dir()  # the jobs really went through submitit
    job_output = "".join(p.read_text() for p in (sweep / ".submitit").glob("*/*_log.*"))
    assert "it/s" not in job_output and "it/s" not in proc.stderr
