"""The HParams entry of a run, read back from its event files as TensorBoard reads them."""

from __future__ import annotations

from pathlib import Path

import pytest
from tensorboard.backend.event_processing import event_accumulator
from tensorboard.plugins.hparams import api_pb2, metadata

from torchcoadapt.train import train


def read_run(run_dir: Path) -> event_accumulator.EventAccumulator:
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from tests.conftest import compose_config

    run_dir = tmp_path_factory.mktemp("run")
    cfg = compose_config(["debug=smoke", "human=ideal", "seed=3", "optim.lr=0.05", "log.figure_every=0"])
    return run_dir, train(cfg, run_dir)


def test_hyperparameters_are_read_back_with_their_types(run: tuple[Path, dict]) -> None:
    run_dir, _ = run
    content = read_run(run_dir).PluginTagToContent(metadata.PLUGIN_NAME)
    start = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
    hp = {k: v for k, v in start.hparams.items()}
    assert hp["seed"].number_value == 3
    assert hp["optim.lr"].number_value == pytest.approx(0.05)
    assert hp["train.trials_per_update"].number_value == 4
    assert hp["human.name"].string_value == "ideal"
    assert hp["estimator.baseline"].string_value == "optimal"  # an enum, by its value
    assert hp["dtype"].string_value == "float64"
    assert hp["log.tensorboard"].WhichOneof("kind") == "bool_value" and hp["log.tensorboard"].bool_value
    assert hp["policy.sigma"].string_value == "[0.1, 0.1]"
    assert start.start_time_secs > 0
    end = metadata.parse_session_end_info_plugin_data(content[metadata.SESSION_END_INFO_TAG])
    assert end.status == api_pb2.STATUS_SUCCESS


def test_no_experiment_summary_so_tensorboard_takes_the_union_of_a_sweeps_keys(
    run: tuple[Path, dict],
) -> None:
    run_dir, _ = run
    assert metadata.EXPERIMENT_TAG not in read_run(run_dir).PluginTagToContent(metadata.PLUGIN_NAME)
    # and no stray timestamped sub-run: the entry belongs to the run directory itself
    assert [p for p in run_dir.iterdir() if p.is_dir()] == []


def test_final_metrics_are_the_summarys(run: tuple[Path, dict]) -> None:
    run_dir, summary = run
    acc = read_run(run_dir)
    last = {tag: acc.Scalars(tag)[-1] for tag in acc.Tags()["scalars"] if tag.startswith("hparam/")}
    assert set(last) == {
        f"hparam/{k}" for k in ("theta_deg", "theta_deg_tail", "error_deg", "success", "return", "train_s")
    }
    assert last["hparam/theta_deg"].value == pytest.approx(summary["theta_deg"], rel=1e-6)
    assert last["hparam/error_deg"].value == pytest.approx(abs(summary["theta_deg_tail"] + 10.0), rel=1e-6)
    assert 0 <= last["hparam/success"].value <= 1
    assert last["hparam/theta_deg"].step == summary["updates"]
