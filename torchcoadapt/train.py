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
import time
from collections.abc import Callable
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
from torchcoadapt.config.compose import checked, freeze_imports
from torchcoadapt.config.schedule import Schedule, cli_updates, run_length, schedule_of
from torchcoadapt.config.schema import Config, ConfigError, register, to_config
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.distortion import linear_optimum, rotation_optimum_of
from torchcoadapt.model.policy import LinearPolicy, machine_angle_deg
from torchcoadapt.records.rundir import (
    RESUME_AUTO,
    RunDirError,
    commit_records,
    lock,
    release,
    resume_dir,
    undo,
)
from torchcoadapt.run.checkpoint import SPLIT_TAGS, Checkpointer, CheckpointError, RunState
from torchcoadapt.run.guards import NonFiniteError, SignalStop, check_update, exit_code
from torchcoadapt.run.logs import (
    RunLogger,
    flatten,
    write_json_atomic,
)
from torchcoadapt.run.metrics import schedule_scalars, scheduled_keys, update_scalars
from torchcoadapt.run.threads import one_torch_thread
from torchcoadapt.run.writer import RunWriter

log = logging.getLogger("torchcoadapt.train")
FIGURE_TRIALS = 6


def train(
    cfg: Config | DictConfig,
    run_dir: Path | str,
    *,
    cli_updates: int | None = None,
    ready: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run the configured training in ``run_dir``; write and return the summary.

    With ``schedule.blocks`` the task changes at the blocks' boundaries (and along a drift), the
    machine does not learn in error-clamp blocks, and the run lasts the blocks' total; a
    ``train.updates`` given on the command line (``cli_updates``) must equal it. ``ready`` is
    called once the config and the checkpoint (or its absence) were accepted, before the first
    update (the entry point then keeps Hydra's records of the command).

    With ``cfg.resume`` (which must be ``run_dir``) the run continues from its checkpoint; with
    ``resume=auto`` it does so where ``run_dir`` holds a checkpoint and starts afresh otherwise. A
    SIGINT/SIGTERM ends it after the current update with ``summary["interrupted"] = True``;
    :class:`CheckpointError` and :class:`NonFiniteError` stop it with a message. torch runs on
    one thread meanwhile (:mod:`torchcoadapt.run.threads`).
    """
    cfg = to_config(cfg)
    schedule = schedule_of(cfg, cli_updates)  # refused, if it is, before the run directory is made
    # The run's files are written by a second process: the one the program started as it began
    # (RunWriter.prestart), or one started now, while the learners are built.
    with RunWriter.take() as writer, one_torch_thread():
        return _train(cfg, Path(run_dir), schedule, ready, writer)


def _train(
    cfg: Config, run_dir: Path, schedule: Schedule, ready: Callable[[], None] | None, writer: RunWriter
) -> dict[str, Any]:
    run_dir = Path(run_dir)
    resume = resume_dir(cfg.resume, run_dir)
    if resume is None:  # a resumed run's directory must exist already
        run_dir.mkdir(parents=True, exist_ok=True)
    P, N, U = cfg.train.population, cfg.train.trials_per_update, run_length(cfg, schedule)

    learners = make_learners(cfg)
    human, policy, optimizer, generator = (
        learners.human,
        learners.policy,
        learners.optimizer,
        learners.generator,
    )
    engines: dict[str, int] = {}  # the engine that ran -> updates it ran
    # With a schedule the run's length is the blocks' total: the checkpoint knows it as train.updates.
    run_cfg = (
        cfg
        if cfg.train.updates == U
        else dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, updates=U))
    )
    ckpt, state = Checkpointer(run_dir, run_cfg), RunState()
    if resume is not None:  # refused, if it is, before anything in run_dir changes
        state = ckpt.restore(resume, policy, human, optimizer, generator)
        log.info("resuming %s after update %d of %d", run_dir, state.update, U)
    else:
        ckpt.refuse_existing()
    if ready is not None:
        ready()
    logger = RunLogger(run_dir, enabled=cfg.log.tensorboard, purge_step=state.update or None, writer=writer)

    # per update: (P,) degrees, (P,) the first element of g
    theta_hist, grad_hist = state.history["theta_deg"], state.history["grad"]
    # per update: the population mean of each split tag, as a (1,) tensor
    split_hist = {tag: state.history[tag] for tag in SPLIT_TAGS}
    stop = SignalStop().install()

    def wait_saved() -> None:
        """Wait for the checkpoints handed over to be on disk; an error writing one is raised here."""
        saved = writer.wait_saved()
        if saved is not None:
            ckpt.last_update = saved

    def save() -> None:
        """A checkpoint of the run as it is now: serialised here, written and synced by the writer
        process (atomically, after the events logged before it; the previous one stays until it is
        replaced) while the run goes on."""
        wait_saved()
        writer.checkpoint(ckpt.path, ckpt.encode(state, policy, human, optimizer, generator), state.update)
        ckpt.last_update = state.update  # handed over: not due again (wait_saved says if it failed)

    def cleanup() -> None:
        wait_saved()
        logger.close()
        writer.close()
        stop.restore()

    bar = tqdm(
        range(state.update, U),
        desc="train",
        disable=not (cfg.log.progress and sys.stderr.isatty()),
        leave=False,
        initial=state.update,
        total=U,
    )
    learners.prepare()  # the engine is loaded (built once) before the clock starts
    start, t0 = state.update, time.perf_counter()
    for update in bar:
        fig_now = cfg.log.figure_every > 0 and (update % cfg.log.figure_every == 0 or update == U - 1)
        params = schedule.params_at(update)
        if schedule.given:
            learners.task.configure(params)  # this update's block (and drift step)
        # N trials (or chunks of N until g converged) -> estimate -> machine step -> human learns;
        # the machine does not learn from error-clamp trials.
        upd = learning_step(
            learners,
            record=FIGURE_TRIALS if fig_now else 0,
            adapt=not params.clamp,
            stop=lambda: stop.requested,
        )
        assert upd is not None  # simulated trials always complete the update
        batch, est = upd.batch, upd.est  # est: (P, D)
        engines[upd.engine] = engines.get(upd.engine, 0) + 1
        state.trials += int(upd.trials.sum())  # summed over learners
        rewards = {"reward": batch.reward, "return": batch.ret}
        check_update(
            update, rewards, est.grad, {"policy": policy, "human": human}, ckpt.describe_last, cleanup
        )
        state.trial_steps += upd.trial_steps

        theta_deg = machine_angle_deg(policy)  # (P,) theta, or the linear machine's nearest rotation
        theta_hist.append(theta_deg.cpu())
        grad_hist.append(est.grad[:, 0].detach().cpu())
        human_deg = human.compensation_deg.to(theta_deg)
        values = update_scalars(learners, upd, theta_deg, human_deg, params.bias_deg)
        if schedule.given:
            values |= schedule_scalars(schedule, update)
        logger.scalars(values, update)
        row = torch.tensor([values[tag] for tag in SPLIT_TAGS], dtype=torch.float64).reshape(-1, 1)
        for tag, value in zip(SPLIT_TAGS, row.unbind(0), strict=True):  # (1,) each
            split_hist[tag].append(value)
        if fig_now and batch.paths is not None and batch.path_targets is not None:
            title = f"update {update}: theta = {float(theta_deg[0]):.2f} deg"
            paths, targets = batch.paths, batch.path_targets
            logger.trajectories("task/trajectories", paths, targets, cfg.env.screen, title, update)
        bar.set_postfix(theta_deg=f"{values['machine/theta_deg']:.2f}")
        state.update = update + 1
        # The run's last checkpoint is written after the loop, outside the training clock, as a
        # run with checkpoint_every=0 writes its only one.
        if (ckpt.due(state.update) and state.update < U) or stop.requested:
            state.train_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            save()
        if stop.requested:
            break
    stop.restore()
    state.train_s += time.perf_counter() - t0
    wait_saved()
    if ckpt.last_update != state.update:
        save()
    wait_saved()
    train_s = state.train_s

    U = state.update  # updates done: fewer than the run's length after a signal
    thetas = torch.stack(theta_hist)  # (U, P)
    grads = torch.stack(grad_hist)  # (U, P)
    tail = thetas[-max(1, U // 10) :]  # the last 10 % of updates
    split = {tag: [float(v) for v in curve] for tag, curve in split_hist.items()}  # tag -> (U,) floats
    summary: dict[str, Any] = {
        "theta_deg": float(thetas[-1].mean()),
        "theta_deg_tail": float(tail.mean()),
        "theta_deg_per_learner": thetas[-1].tolist(),
        "optimum_deg": rotation_optimum_of(learners.task.params),
        "theta0_deg": cfg.policy.theta0_deg,
        "updates": U,
        "population": P,
        "trials_per_update": N,
        "trials": state.trials,
        "trial_steps": state.trial_steps,
        "train_s": train_s,
        "engine": max(engines, key=engines.__getitem__) if engines else None,
        "engines": engines,
        "seed": cfg.seed,
        "interrupted": stop.requested,
        "curves": {
            "theta_deg_mean": thetas.mean(1).tolist(),
            "theta_deg_std": (thetas.std(1) if P > 1 else torch.zeros(U)).tolist(),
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
    if isinstance(policy, LinearPolicy):
        summary["matrix"] = policy.M.detach().mean(0).reshape(4).tolist()
        summary["matrix_per_learner"] = policy.M.detach().reshape(P, 4).tolist()
        summary["optimum_matrix"] = linear_optimum(learners.task.twist.double().cpu()).reshape(4).tolist()
    if stop.requested:
        summary["signal"] = stop.name
    elif state.update > start:  # once per run: its interrupted sessions wrote none
        logger.hparams(
            flatten(dataclasses.asdict(cfg)),
            {
                "theta_deg": summary["theta_deg"],
                "theta_deg_tail": summary["theta_deg_tail"],
                # final metrics for comparing a sweep's runs side by side in the HParams tab
                "error_deg": abs(summary["theta_deg_tail"] - summary["optimum_deg"]),
                "success": values["task/success"],
                "return": values["task/return"],
                "train_s": train_s,
            },
            step=U,
        )
    logger.close()
    writer.close()  # the events and the checkpoint are on disk before the summary is
    summary["wall_s"] = time.perf_counter() - STARTED
    write_json_atomic(run_dir / "summary.json", summary)
    stop.forward()  # a job manager's handler (submitit requeues on SIGUSR2), now that all is saved
    return summary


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
        lock(run_dir)  # held since the run started (multirun jobs: taken here)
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
    log.info(
        "final theta = %.3f deg (tail mean %.3f, optimum %.1f) after %d updates"
        " of %d trials x %d learners, %.1f s",
        summary["theta_deg"],
        summary["theta_deg_tail"],
        summary["optimum_deg"],
        summary["updates"],
        summary["trials_per_update"],
        summary["population"],
        summary["train_s"],
    )
    if summary["interrupted"]:
        log.warning("stopped by %s; continue with: resume=%s", summary["signal"], run_dir)
        sys.exit(exit_code(summary["signal"]))


if __name__ == "__main__":
    freeze_imports()
    RunWriter.prestart()  # its start-up (some 60 ms) beside Hydra's composition, not the training
    main()
