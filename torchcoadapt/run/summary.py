"""A training run's ``summary.json``, built by one function from the run's state and histories."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from torchcoadapt.config.schedule import Schedule
from torchcoadapt.config.schema import Config
from torchcoadapt.learning import Learners
from torchcoadapt.model.distortion import linear_optimum, rotation_optimum_of
from torchcoadapt.model.policy import LinearPolicy, machine_angle_deg
from torchcoadapt.run.checkpoint import SPLIT_TAGS, RunState
from torchcoadapt.run.metrics import circular_mean_deg, circular_std_deg, scheduled_keys, wrap_deg


def build_summary(
    cfg: Config,
    learners: Learners,
    state: RunState,
    schedule: Schedule,
    engines: dict[str, int],
    signal: str | None,
) -> dict[str, Any]:
    """The summary of a run after ``state.update`` updates (fewer than its length after a signal).

    Every figure describes the trials as they were met: ``theta_deg`` is the machine the last
    update's trials met (its state after that update's step is ``theta_deg_after``), the tail the
    last 10 % of updates, the curves every update's. Angles are summarised on the circle (wrapped to
    (-180, 180]: a learner that slipped a full turn is where it was); the histories keep the
    unwrapped values. Also: the engines that ran, the blocks of a schedule, the linear machine's
    matrix. ``signal``: the one that stopped the run.

    Everything comes from the config, the learners and ``state`` (which the checkpoint holds: the
    engines too), so that the summary of a run resumed at its end is the one it wrote then; only
    ``wall_s``, added by the caller, is the process's own."""
    U, P = state.update, cfg.train.population
    thetas = torch.stack(state.history["theta_deg"]).double()  # (U, P), as met
    grads = torch.stack(state.history["grad"])  # (U, P)
    tail = thetas[-max(1, U // 10) :]  # the last 10 % of updates
    split = {tag: [float(v) for v in state.history[tag]] for tag in SPLIT_TAGS}  # tag -> (U,) floats
    after = machine_angle_deg(learners.policy).detach().double().cpu()  # (P,)
    summary: dict[str, Any] = {
        "theta_deg": float(circular_mean_deg(thetas[-1])),
        "theta_deg_tail": float(circular_mean_deg(tail)),
        "theta_deg_per_learner": thetas[-1].tolist(),  # unwrapped, as the history
        "theta_deg_after": float(circular_mean_deg(after)),
        # the task the last update met (a schedule's last block, or drift step): also where no update ran
        "optimum_deg": rotation_optimum_of(
            schedule.params_at(U - 1) if schedule.given else learners.task.params
        ),
        "theta0_deg": cfg.policy.theta0_deg,
        "updates": U,
        "population": P,
        "trials_per_update": cfg.train.trials_per_update,
        "trials": state.trials,
        "trial_steps": state.trial_steps,
        "train_s": state.train_s,
        "engine": max(engines, key=engines.__getitem__) if engines else None,
        "engines": engines,
        "seed": cfg.seed,
        "interrupted": signal is not None,
        "curves": {
            "theta_deg_mean": circular_mean_deg(thetas, 1).tolist(),
            "theta_deg_std": circular_std_deg(thetas, 1).tolist(),
            "grad_mean": grads.mean(1).tolist(),
            **split,
        },
        "final": {tag: curve[-1] for tag, curve in split.items()},
        "tail": {tag: sum(curve[-len(tail) :]) / len(tail) for tag, curve in split.items()},
    }
    if schedule.given:  # the blocks (first and end update of each) and each update's block and task
        summary["blocks"] = schedule.describe()
        summary["curves"]["schedule/block"] = [schedule.block_at(u).index for u in range(U)]
        for key in scheduled_keys(schedule):
            summary["curves"][f"schedule/{key}"] = [getattr(schedule.params_at(u), key) for u in range(U)]
    policy = learners.policy
    if isinstance(policy, LinearPolicy):
        summary["matrix"] = policy.M.detach().mean(0).reshape(4).tolist()
        summary["matrix_per_learner"] = policy.M.detach().reshape(P, 4).tolist()
        summary["optimum_matrix"] = linear_optimum(learners.task.twist.double().cpu()).reshape(4).tolist()
    if signal is not None:
        summary["signal"] = signal
    return summary


def final_metrics(summary: dict[str, Any], last: dict[str, float]) -> dict[str, float]:
    """The HParams tab's metrics of a run: its final theta, error against the optimum, success,
    return and training time, for comparing a sweep's runs side by side."""
    return {
        "theta_deg": summary["theta_deg"],
        "theta_deg_tail": summary["theta_deg_tail"],
        "error_deg": abs(float(wrap_deg(torch.tensor(summary["theta_deg_tail"] - summary["optimum_deg"])))),
        "success": last["task/success"],
        "return": last["task/return"],
        "train_s": summary["train_s"],
    }


PROCESS_KEYS = ("wall_s",)
"""The keys of ``summary.json`` that describe the process that wrote it, not the run: the
seconds from the program's start to the summary."""
MAX_SUMMARY_BYTES = 1 << 28
"""The largest ``summary.json`` read back at a resume (a larger one is written again, from the
checkpoint, with the HParams entry, which then replaces the one before it)."""


def recorded_summary(run_dir: Path, update: int) -> dict[str, Any] | None:
    """The ``summary.json`` in ``run_dir`` where it records the run's end after ``update`` updates
    (not interrupted): the run then wrote its HParams entry too, before the summary. None where it
    does not (none, another length, a signal's, unreadable): a run resumed at its end then writes
    both."""
    path = Path(run_dir) / "summary.json"
    try:
        if path.stat().st_size > MAX_SUMMARY_BYTES:
            return None
        data = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or data.get("interrupted") is not False:
        return None
    updates = data.get("updates")
    return data if isinstance(updates, int) and not isinstance(updates, bool) and updates == update else None


def same_run(written: dict[str, Any], summary: dict[str, Any]) -> bool:
    """Whether a ``summary.json`` read back says what ``summary`` says of the run (as JSON: floats
    round-trip exactly), apart from :data:`PROCESS_KEYS`."""
    now = json.loads(json.dumps(summary))
    drop = set(PROCESS_KEYS)
    return {k: v for k, v in written.items() if k not in drop} == {
        k: v for k, v in now.items() if k not in drop
    }
