"""Train the machine: ``python -m torchcoadapt.train human=ideal``.

Each update runs ``N = train.trials_per_update`` trials for all ``P = train.population`` learners
at once, estimates ``g`` with the configured estimator and steps ``theta <- theta + lr g``
(the paper's Table 1 and section V). :func:`train` does the work and returns the summary;
:func:`main` is the thin Hydra entry point around it.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import tempfile
import time
import types
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import hydra
import torch
import yaml
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

from torchcoadapt import STARTED, conf_dir
from torchcoadapt.config.compose import checked, compose_training, freeze_imports
from torchcoadapt.config.schedule import Schedule, cli_updates, run_length, schedule_of
from torchcoadapt.config.schema import Config, ConfigError, PolicyName, register, to_config
from torchcoadapt.learning import Learners, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import (
    RESUME_AUTO,
    RunDirError,
    commit_records,
    lock,
    release,
    resume_dir,
    undo,
)
from torchcoadapt.run.checkpoint import SPLIT_TAGS, CheckpointError
from torchcoadapt.run.guards import NonFiniteError, check_update, exit_code
from torchcoadapt.run.lifetime import RunLife
from torchcoadapt.run.logs import (
    flatten,
    write_json_atomic,
)
from torchcoadapt.run.metrics import schedule_scalars, update_scalars
from torchcoadapt.run.summary import build_summary, final_metrics, same_run
from torchcoadapt.run.threads import one_torch_thread
from torchcoadapt.run.trials import TrialRecorder, recorder_for
from torchcoadapt.run.writer import RunWriter

log = logging.getLogger("torchcoadapt.train")
FIGURE_TRIALS = 6


def train(
    cfg: Config | DictConfig | Sequence[str] | None = None,
    run_dir: Path | str | None = None,
    *,
    cli_updates: int | None = None,
    ready: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run the configured training in ``run_dir``; write and return the summary.

    ``cfg`` is a config, or the overrides of ``python -m torchcoadapt.train`` (``["human=ideal",
    "train.updates=20"]``; None: the defaults); ``run_dir`` None: a new temporary directory
    (``summary["run_dir"]`` names it). With ``schedule.blocks`` the task changes at the blocks'
    boundaries (and along a drift), the machine does not learn in error-clamp blocks, and the run
    lasts the blocks' total; a ``train.updates`` given on the command line (``cli_updates``) must
    equal it. ``ready`` is called once the config and the checkpoint (or its absence) were
    accepted, before the first update (the entry point then keeps Hydra's records of the command).

    With ``cfg.resume`` (which must be ``run_dir``) the run continues from its checkpoint; with
    ``resume=auto`` it does so where ``run_dir`` holds a checkpoint and starts afresh otherwise. A
    SIGINT/SIGTERM ends it after the current update with ``summary["interrupted"] = True``;
    :class:`CheckpointError` and :class:`NonFiniteError` stop it with a message. torch runs on
    one thread meanwhile (:mod:`torchcoadapt.run.threads`).
    """
    if cfg is None or (isinstance(cfg, Sequence) and not isinstance(cfg, str)):
        cfg = compose_training(list(cfg or []))
    cfg = to_config(cfg)
    schedule = schedule_of(
        cfg, cli_updates, straddle=True
    )  # refused, if it is, before the run directory is made
    temporary = run_dir is None
    run_dir = Path(tempfile.mkdtemp(prefix="torchcoadapt-")) if run_dir is None else Path(run_dir)
    # The run's files are written by a second process: the one the program started as it began
    # (RunWriter.prestart), or one started now, while the learners are built.
    with RunWriter.take() as writer, one_torch_thread():
        summary = _train(cfg, run_dir, schedule, ready, writer)
    if temporary:
        summary["run_dir"] = str(run_dir)
    return summary


def _train(
    cfg: Config, run_dir: Path, schedule: Schedule, ready: Callable[[], None] | None, writer: RunWriter
) -> dict[str, Any]:
    U = run_length(cfg, schedule)
    learners = make_learners(cfg)
    # With a schedule the run's length is the blocks' total: the checkpoint knows it as train.updates.
    run_cfg = cfg if cfg.train.updates == U else replace(cfg, train=replace(cfg.train, updates=U))
    with RunLife(run_dir, run_cfg, learners, writer, ready=ready) as life:
        engines = life.state.engines  # the engine that ran -> updates it ran (checkpointed)
        recorder = recorder_for(run_dir, cfg, learners, schedule, resumed=life.start > 0)  # record_trials
        try:
            last = _loop(cfg, schedule, learners, life, engines, U, recorder)
        except BaseException:
            if recorder is not None:
                recorder.close("error")
            raise
        if recorder is not None:
            recorder.close("closed" if life.stop.requested else "completed")
        life.stop.restore()
        life.save_last()
        summary = build_summary(cfg, learners, life.state, schedule, engines, life.stop.name)
        if not life.stop.requested and life.recorded is None:  # once per run, also if killed before it
            metrics = final_metrics(summary, last)
            life.logger.hparams(flatten(dataclasses.asdict(cfg)), metrics, step=life.state.update)
        life.close()  # the events and the checkpoint are on disk before the summary is
    if life.recorded is not None and same_run(life.recorded, summary):
        summary = life.recorded  # resumed at its recorded end: the summary stays as it was written
    else:
        summary["wall_s"] = time.perf_counter() - STARTED
        write_json_atomic(run_dir / "summary.json", summary)
    life.stop.forward()  # a job manager's handler (submitit requeues on SIGUSR2), now that all is saved
    return summary


def _loop(
    cfg: Config,
    schedule: Schedule,
    learners: Learners,
    life: RunLife,
    engines: dict[str, int],
    U: int,
    recorder: TrialRecorder | None = None,
) -> dict[str, float]:
    """The updates from the run's state to ``U`` (or to a signal); the last update's scalars.

    The run's last checkpoint is written after the loop, outside the training clock, as a run with
    ``checkpoint_every=0`` writes its only one."""
    state, values = life.state, life.state.last
    bar = tqdm(
        range(state.update, U),
        desc="train",
        disable=not (cfg.log.progress and sys.stderr.isatty()),
        leave=False,
        initial=state.update,
        total=U,
    )
    learners.prepare()  # the engine is loaded (built once) before the clock starts
    t0 = time.perf_counter()
    for update in bar:
        values = state.last = _update(cfg, schedule, learners, life, engines, update, U, recorder)
        bar.set_postfix(theta_deg=f"{values['machine/theta_deg']:.2f}")
        state.update = update + 1
        if (life.ckpt.due(state.update) and state.update < U) or life.stop.requested:
            state.train_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            life.save()
        if life.stop.requested:
            break
    if state.update > life.start:  # a run resumed at its end adds no time
        state.train_s += time.perf_counter() - t0
    return values


def _update(
    cfg: Config,
    schedule: Schedule,
    learners: Learners,
    life: RunLife,
    engines: dict[str, int],
    update: int,
    U: int,
    recorder: TrialRecorder | None = None,
) -> dict[str, float]:
    """One update: N trials (or chunks of N until g converged) -> estimate -> machine step ->
    human learns (the machine does not learn from error-clamp trials); its scalars, logged."""
    state, stop = life.state, life.stop
    fig_now = cfg.log.figure_every > 0 and (update % cfg.log.figure_every == 0 or update == U - 1)
    params = schedule.params_at(update)
    if schedule.given:
        learners.task.configure(params)  # this update's block (and drift step)
    tasks = schedule.tasks_of_update(update) if schedule.given else None  # each trial's, on a person's clock
    record = FIGURE_TRIALS if fig_now else 0
    upd = learning_step(
        learners, record=record, adapt=not params.clamp, stop=lambda: stop.requested, tasks=tasks
    )
    assert upd is not None  # simulated trials always complete the update
    if recorder is not None:
        recorder.update(upd, update)
    batch, est = upd.batch, upd.est  # est: (P, D)
    engines[upd.engine] = engines.get(upd.engine, 0) + 1
    state.trials += int(upd.trials.sum())  # summed over learners
    parts = {"policy": learners.policy, "human": learners.human}
    rewards = {"reward": batch.reward, "return": batch.ret}
    check_update(update, rewards, est.grad, parts, life.ckpt.describe_last, life.close)
    state.trial_steps += upd.trial_steps
    theta_deg = machine_angle_deg(
        learners.policy
    )  # (P,) after the step: theta, or the linear machine's nearest rotation
    met = upd.met.theta_deg if upd.met is not None else theta_deg  # (P,) the theta this update's trials met
    state.history["theta_deg"].append(met.detach().cpu())
    state.history["grad"].append(est.grad[:, 0].detach().cpu())
    human_deg = learners.human.compensation_deg.to(theta_deg)
    values = update_scalars(learners, upd, theta_deg, human_deg, params.bias_deg)
    if schedule.given:
        values |= schedule_scalars(schedule, update)
    life.logger.scalars(values, update)
    row = torch.tensor([values[tag] for tag in SPLIT_TAGS], dtype=torch.float64).reshape(-1, 1)
    for tag, value in zip(SPLIT_TAGS, row.unbind(0), strict=True):  # (1,) each
        state.history[tag].append(value)
    if fig_now and batch.paths is not None and batch.path_targets is not None:
        title = f"update {update}: theta = {float(met[0]):.2f} deg"
        life.logger.trajectories(
            "task/trajectories", batch.paths, batch.path_targets, cfg.env.screen, title, update
        )
    return values


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def resume_config(resume: str) -> DictConfig:
    """The config of ``resume=<dir>``: that run's own overrides, then this command's on top.

    So ``resume=<dir>`` alone continues the run as it was started; a changed key other than
    :data:`~torchcoadapt.run.checkpoint.RESUMABLE_KEYS` is then refused against the checkpoint.
    A ``.hydra/overrides.yaml`` that is not a YAML list of overrides is refused with a
    :class:`ConfigError`.
    """
    saved = Path(resume) / ".hydra" / "overrides.yaml"
    bad = ConfigError(
        f"{saved} is not a YAML list of overrides (key=value strings), so the run's own config "
        f"cannot be rebuilt; repair it, or remove it and give every override on the command line"
    )
    try:
        own = OmegaConf.load(saved) if saved.is_file() else []
    except (OSError, yaml.YAMLError, OmegaConfBaseException, ValueError):
        raise bad from None
    if not isinstance(own, list | ListConfig) or not all(isinstance(o, str) and "=" in o for o in own):
        raise bad
    merged = {_override_key(o): o for o in own}
    merged |= {_override_key(o): o for o in HydraConfig.get().overrides.task}
    try:
        return compose(config_name="config", overrides=list(merged.values()))
    except HydraException as err:
        raise ConfigError(f"the overrides of {saved} and this command do not compose: {err}") from None


register()


@checked("config", to_config)
@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        _main(cfg)
    finally:  # the run directory is free again once the command ends
        release(Path(HydraConfig.get().runtime.output_dir))


def _main(cfg: DictConfig) -> None:
    hydra_cfg = HydraConfig.get()
    run_dir, records = Path(hydra_cfg.runtime.output_dir), hydra_cfg.output_subdir
    accepted = False  # once true, the run's files are the user's: nothing is removed any more

    def ready() -> None:  # the config and the checkpoint were accepted: keep Hydra's records
        nonlocal accepted
        accepted = True
        commit_records(run_dir, records)

    try:
        lock(run_dir, app="train")  # held since the run started (multirun jobs: taken here)
        resuming = resume_dir(cfg.resume, run_dir) is not None  # resume=auto: the run's own command again
        config = to_config(resume_config(cfg.resume) if resuming and cfg.resume != RESUME_AUTO else cfg)
        log.info("run directory: %s", run_dir)
        updates = cli_updates(HydraConfig.get().overrides.task)
        summary = train(config, run_dir, cli_updates=updates, ready=ready)
    except (ConfigError, CheckpointError, HydraException, RunDirError) as err:
        log.error("%s", err)
        if not accepted:
            undo(run_dir, records)
        sys.exit(2)
    except NonFiniteError as err:
        log.error("%s", err)
        sys.exit(3)
    except OSError as err:  # a full disk, a read-only directory: the last checkpoint stays
        log.error(
            "cannot write in %s (%s): %s", run_dir, err.strerror or type(err).__name__, err.filename or ""
        )
        if not accepted:
            undo(run_dir, records)
        sys.exit(2)
    except KeyboardInterrupt:
        if (run_dir / "checkpoint.pt").is_file():
            log.warning("stopped at once by a second signal; the last checkpoint stays: resume=%s", run_dir)
        else:
            log.warning("interrupted before the first checkpoint: nothing to resume, the run is not kept")
            undo(run_dir, records)
        sys.exit(130)
    _report(summary, run_dir, config)


def _report(summary: dict[str, Any], run_dir: Path, cfg: Config) -> None:
    """The run's last console line, naming the quantity the run is about; a stopped run exits with
    its signal's code."""
    log.info(
        "%s after %d updates of %d trials x %d learners, %.1f s",
        headline(summary, cfg),
        summary["updates"],
        summary["trials_per_update"],
        summary["population"],
        summary["train_s"],
    )
    if summary["interrupted"]:
        log.warning("stopped by %s; continue with: resume=%s", summary["signal"], run_dir)
        sys.exit(exit_code(summary["signal"]))


def headline(summary: dict[str, Any], cfg: Config) -> str:
    """What the run was for, in its tail means (the last 10 % of updates, as their trials met them):
    the direction error for a linear machine, the human's compensation where only the human
    learned (``optim.lr=0``), the residual twist where both learned, else the machine's theta."""
    tail = summary["tail"]
    human, machine = tail["human/compensation_deg"], tail["machine/compensation_deg"]
    human_learned = any(abs(v) > 0 for v in summary["curves"]["human/compensation_deg"])
    if cfg.policy.name == PolicyName.linear:
        error = tail["task/direction_error_deg"]
        return f"direction error {error:.2f} deg (tail mean; a machine that undoes the distortion: 0)"
    if human_learned and cfg.optim.lr == 0:
        return f"human's compensation {human:.2f} deg (tail mean; the machine is frozen)"
    if human_learned:
        residual = tail["task/residual_deg"]
        return f"residual {residual:.2f} deg (tail mean; human {human:.2f}, machine {machine:.2f})"
    return (
        f"final theta = {summary['theta_deg']:.3f} deg (tail mean {summary['theta_deg_tail']:.3f},"
        f" optimum {summary['optimum_deg']:.1f})"
    )


class _CallableModule(types.ModuleType):
    """``torchcoadapt.train`` is this module and the one-call API at once:
    ``from torchcoadapt import train; train(["human=ideal"])`` runs :func:`train`."""

    def __call__(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        return train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    freeze_imports()
    RunWriter.prestart()  # its start-up (some 60 ms) beside Hydra's composition, not the training
    sys.exit(run_app("train", main))
