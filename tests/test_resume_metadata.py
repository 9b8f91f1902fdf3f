"""What a run reports of itself is part of its state: a resume at its end changes nothing, a run
killed before its summary gets its summary and HParams entry at its resume, and a sweep's job
directory does not depend on how far the job goes."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import pytest
from cli_runs import FAST, checkpoint_update
from conftest import run_cli
from hydra import compose, initialize_config_dir
from tensorboard.backend.event_processing import plugin_event_accumulator
from tensorboard.util import tensor_util

from torchcoadapt import conf_dir
from torchcoadapt.run import checkpoint as ck
from torchcoadapt.run.checkpoint import CheckpointError
from torchcoadapt.run.lifetime import RunLife
from torchcoadapt.run.logs import RunLogger
from torchcoadapt.run.summary import PROCESS_KEYS
from torchcoadapt.train import train

train_module = importlib.import_module("torchcoadapt.train")

# plain: 4 updates; drift: a sinusoidal drift of the twist, cut to 2 updates by debug=smoke, whose
# optimum at the end is not the configured task's
RUNS = {"plain": ("train.updates=4",), "drift": ("experiment=drift_machine",)}


def files(run_dir: Path) -> dict[str, bytes]:
    """Every file of a run directory but its log (which each command appends to) and Hydra's records."""
    return {
        p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file() and p.name != "train.log"
    }


def events(run_dir: Path) -> plugin_event_accumulator.EventAccumulator:
    """The run's events as TensorBoard's server reads them (every value, restarts purged)."""
    acc = plugin_event_accumulator.EventAccumulator(str(run_dir), size_guidance={"tensors": 0})
    acc.Reload()
    return acc


def steps(run_dir: Path, tag: str) -> list[int]:
    """The steps at which TensorBoard shows ``tag`` in ``run_dir``."""
    acc = events(run_dir)
    return [e.step for e in acc.Tensors(tag)] if tag in acc.Tags()["tensors"] else []


def hparams_entries(run_dir: Path) -> list[int]:
    """The steps of the HParams entries (session starts) TensorBoard shows in ``run_dir``."""
    return steps(run_dir, "_hparams_/session_start_info")


def metric_steps(run_dir: Path) -> list[int]:
    return steps(run_dir, "summary/theta_deg")


def without_process_keys(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in json.loads(json.dumps(summary)).items() if k not in PROCESS_KEYS}


@pytest.mark.parametrize("kind", list(RUNS))
def test_resuming_a_finished_run_changes_none_of_its_files(make_cfg, tmp_path: Path, kind: str) -> None:
    run_dir = tmp_path / "run"
    args = (*FAST, *RUNS[kind])
    first = train(make_cfg(*args), run_dir)
    U = first["updates"]
    assert sum(first["engines"].values()) == U and first["engine"] is not None
    before = files(run_dir)
    assert hparams_entries(run_dir) == [U] and metric_steps(run_dir) == [U]

    again = train(make_cfg(*args, f"resume={run_dir}"), run_dir)
    assert files(run_dir) == before  # summary.json byte for byte, no new event file, the same checkpoint
    assert again == json.loads(before["summary.json"])
    # TensorBoard still shows the HParams entry with its metrics (a new event file would purge them)
    assert hparams_entries(run_dir) == [U] and metric_steps(run_dir) == [U]


def test_a_summary_that_says_otherwise_is_written_again_from_the_checkpoint(make_cfg, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    args = (*FAST, "train.updates=3")
    first = train(make_cfg(*args), run_dir)
    edited = json.loads((run_dir / "summary.json").read_text()) | {"engines": {}, "engine": None}
    (run_dir / "summary.json").write_text(json.dumps(edited))
    again = train(make_cfg(*args, f"resume={run_dir}"), run_dir)
    assert without_process_keys(again) == without_process_keys(first)
    assert without_process_keys(json.loads((run_dir / "summary.json").read_text())) == without_process_keys(
        first
    )
    assert hparams_entries(run_dir) == [3]  # the file recorded the run's end: its entry stands, once


def test_the_engines_count_every_update_across_a_resume(make_cfg, tmp_path: Path) -> None:
    run_dir, ref_dir = tmp_path / "run", tmp_path / "reference"
    train(make_cfg(*FAST, "train.updates=3"), run_dir)
    resumed = train(make_cfg(*FAST, "train.updates=7", f"resume={run_dir}"), run_dir)
    reference = train(make_cfg(*FAST, "train.updates=7"), ref_dir)
    assert resumed["engines"] == reference["engines"] and sum(resumed["engines"].values()) == 7
    assert resumed["engine"] == reference["engine"]
    assert hparams_entries(run_dir) == [7] and metric_steps(run_dir) == [7]  # the entry of update 3 purged
    assert steps(run_dir, "machine/theta_deg") == steps(ref_dir, "machine/theta_deg") == list(range(7))


class Killed(BaseException):
    """The process dying: nothing after this point of the run happens."""


@pytest.mark.parametrize("kind", list(RUNS))
@pytest.mark.parametrize("before", ["hparams", "summary"])
def test_a_run_killed_after_its_last_checkpoint_gets_its_summary_and_hparams_at_its_resume(
    make_cfg, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str, before: str
) -> None:
    run_dir = tmp_path / "run"
    args = (*FAST, *RUNS[kind])
    built: dict[str, Any] = {}
    build = train_module.build_summary

    def keep(*a: Any, **kw: Any) -> dict[str, Any]:
        summary = build(*a, **kw)
        built.update(summary)
        return summary

    def die(*a: Any, **kw: Any) -> None:  # the kill, after the last checkpoint
        raise Killed

    monkeypatch.setattr(train_module, "build_summary", keep)
    if before == "hparams":  # before the HParams entry is handed over
        monkeypatch.setattr(RunLogger, "hparams", die)
    else:  # the entry on disk, before the summary
        monkeypatch.setattr(train_module, "write_json_atomic", die)
    with pytest.raises(Killed):
        train(make_cfg(*args), run_dir)
    monkeypatch.undo()
    U = built["updates"]
    # what a kill there leaves: the last checkpoint and the events before it; no summary
    assert checkpoint_update(run_dir) == U and not (run_dir / "summary.json").exists()
    entry = [U] if before == "summary" else []
    assert hparams_entries(run_dir) == entry and metric_steps(run_dir) == entry
    assert steps(run_dir, "machine/theta_deg") == list(range(U))

    resumed = train(make_cfg(*args, f"resume={run_dir}"), run_dir)
    # the summary the killed process would have written (the engines, the last task's optimum)
    assert without_process_keys(resumed) == without_process_keys(built)
    assert json.loads((run_dir / "summary.json").read_text()) == resumed
    assert hparams_entries(run_dir) == [U] and metric_steps(run_dir) == [U]  # once
    theta = float(tensor_util.make_ndarray(events(run_dir).Tensors("summary/theta_deg")[0].tensor_proto))
    assert theta == pytest.approx(resumed["theta_deg"], abs=1e-5)  # a float32 scalar
    # and its resume at the end it now records changes nothing
    before = files(run_dir)
    train(make_cfg(*args, f"resume={run_dir}"), run_dir)
    assert files(run_dir) == before and hparams_entries(run_dir) == [U]


def test_tensorboard_hides_the_events_a_kill_left_after_the_last_checkpoint(
    make_cfg, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """TensorBoard takes only a second session start for a restart: a new run's file starts one at 0."""
    run_dir, ref_dir = tmp_path / "run", tmp_path / "reference"
    args = (*FAST, "train.updates=5")  # checkpoints after 3 updates, then at the end

    def die(*a: Any, **kw: Any) -> None:  # killed after update 5's events, before its checkpoint
        raise Killed

    monkeypatch.setattr(RunLife, "save_last", die)
    with pytest.raises(Killed):
        train(make_cfg(*args), run_dir)
    monkeypatch.undo()
    assert checkpoint_update(run_dir) == 3 and len(list(run_dir.glob("events.out.tfevents.*"))) == 1
    train(make_cfg(*args, f"resume={run_dir}"), run_dir)
    train(make_cfg(*args), ref_dir)
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 2  # the resume's own file beside the first
    assert steps(run_dir, "machine/theta_deg") == list(range(5))  # updates 3 and 4 once, as written again
    acc, ref = events(run_dir), events(ref_dir)
    for tag in ("machine/theta_deg", "task/return"):
        got = [float(tensor_util.make_ndarray(e.tensor_proto)) for e in acc.Tensors(tag)]
        assert got == [float(tensor_util.make_ndarray(e.tensor_proto)) for e in ref.Tensors(tag)], tag


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("engines", {"native": -1}),
        ("engines", {"native": "3"}),
        ("engines", {"native": 5}),  # more updates than the checkpoint's 4
        ("engines", [("native", 4)]),
        ("last", {"task/return": "x"}),
        ("last", {"task/return": True}),
        ("last", [1.0]),
    ],
)
def test_a_checkpoint_with_bad_resume_metadata_is_refused_naming_the_field(
    make_cfg, tmp_path: Path, field: str, value: Any
) -> None:
    run_dir = tmp_path / "run"
    train(make_cfg(*FAST, "train.updates=4"), run_dir)
    payload = ck.read_checkpoint(run_dir / ck.FILENAME)
    assert sum(payload["engines"].values()) == 4 and {"task/return", "task/success"} <= set(payload["last"])
    ck.check_payload(run_dir / ck.FILENAME, payload)  # the file as written passes
    with pytest.raises(CheckpointError, match=f"its {field} must be"):
        ck.check_payload(run_dir / ck.FILENAME, payload | {field: value})


def test_a_checkpoint_without_resume_metadata_still_resumes(make_cfg, tmp_path: Path) -> None:
    """A checkpoint written before the engines and the last scalars were kept: they count from the resume."""
    run_dir = tmp_path / "run"
    train(make_cfg(*FAST, "train.updates=3"), run_dir)
    payload = ck.read_checkpoint(run_dir / ck.FILENAME)
    del payload["engines"], payload["last"]
    ck.write_checkpoint(run_dir / ck.FILENAME, payload)
    resumed = train(make_cfg(*FAST, "train.updates=5", f"resume={run_dir}"), run_dir)
    assert resumed["updates"] == 5 and sum(resumed["engines"].values()) == 2


def test_a_jobs_directory_name_leaves_out_every_key_a_resume_may_change() -> None:
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        hydra = compose(config_name="config", return_hydra_config=True).hydra
    assert list(hydra.job.config.override_dirname.exclude_keys) == list(ck.RESUMABLE_KEYS)


@pytest.mark.slow  # three multiruns of two tiny jobs, some 8 s
def test_a_multirun_goes_further_in_the_same_job_directories(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep"
    args = ("-m", *FAST, "resume=auto", "seed=0,1", f"hydra.sweep.dir={sweep}")
    first = run_cli("torchcoadapt.train", *args, "train.updates=3")
    assert first.returncode == 0, first.stderr[-2000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in jobs] == [
        f"{n}_debug=smoke,env.max_steps=15,log.figure_every=0,seed={n}" for n in (0, 1)
    ]
    before = [files(job) for job in jobs]

    again = run_cli("torchcoadapt.train", *args, "train.updates=3")  # a requeued sweep: the same command
    assert again.returncode == 0, again.stderr[-2000:]
    assert [files(job) for job in jobs] == before  # summary.json (engines and all) byte for byte

    further = run_cli("torchcoadapt.train", *args, "train.updates=5")
    assert further.returncode == 0, further.stderr[-2000:]
    assert sorted(p for p in sweep.iterdir() if p.is_dir()) == jobs  # no new job directory
    for job, old in zip(jobs, before, strict=True):
        assert f"resuming {job} after update 3 of 5" in further.stdout + further.stderr
        summary = json.loads((job / "summary.json").read_text())
        assert summary["updates"] == 5 and sum(summary["engines"].values()) == 5
        assert (
            summary["curves"]["theta_deg_mean"][:3]
            == json.loads(old["summary.json"])["curves"]["theta_deg_mean"]
        )
        assert checkpoint_update(job) == 5
