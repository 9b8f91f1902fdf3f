"""Train the machine: ``python -m torchcoadapt.train human=ideal``.

Each update runs ``N = train.trials_per_update`` trials for all ``P = train.population`` learners
at once, estimates ``g`` with the configured estimator and steps ``theta <- theta + lr g``
(the paper's Table 1 and section V). :func:`train` does the work and returns the summary;
:func:`main` is the thin Hydra entry point around it.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from torch import Tensor
from tqdm import tqdm

from torchcoadapt import STARTED, conf_dir
from torchcoadapt.engines.result import Rollout
from torchcoadapt.factory import make_learners
from torchcoadapt.infra.checkpoint import SPLIT_TAGS, Checkpointer, CheckpointError, RunState
from torchcoadapt.infra.config import RESUME_AUTO, Config, ConfigError, register, resume_dir, to_config
from torchcoadapt.infra.guards import NonFiniteError, SignalStop, check_update, exit_code
from torchcoadapt.infra.logs import RunLogger, flatten, mean_std, trajectory_figure, write_json_atomic
from torchcoadapt.learning import learning_step
from torchcoadapt.model.estimators import Estimate

log = logging.getLogger("torchcoadapt.train")
FIGURE_TRIALS = 6


def train(cfg: Config | DictConfig, run_dir: Path | str) -> dict[str, Any]:
    """Run the configured training in ``run_dir``; write and return the summary.

    With ``cfg.resume`` (which must be ``run_dir``) the run continues from its checkpoint; with
    ``resume=auto`` it does so where ``run_dir`` holds a checkpoint and starts afresh otherwise. A
    SIGINT/SIGTERM ends it after the current update with ``summary["interrupted"] = True``;
    :class:`CheckpointError` and :class:`NonFiniteError` stop it with a message.
    """
    cfg = to_config(cfg)
    run_dir = Path(run_dir)
    resume = resume_dir(cfg.resume, run_dir)
    if resume is None:  # a resumed run's directory must exist already
        run_dir.mkdir(parents=True, exist_ok=True)
    P, N, U = cfg.train.population, cfg.train.trials_per_update, cfg.train.updates

    learners = make_learners(cfg)
    human, policy, optimizer, generator = (
        learners.human,
        learners.policy,
        learners.optimizer,
        learners.generator,
    )
    engines: dict[str, int] = {}  # the engine that ran -> updates it ran
    ckpt, state = Checkpointer(run_dir, cfg), RunState()
    if resume is not None:  # refused, if it is, before anything in run_dir changes
        state = ckpt.restore(resume, policy, human, optimizer, generator)
        log.info("resuming %s after update %d of %d", run_dir, state.update, U)
    else:
        ckpt.refuse_existing()
    logger = RunLogger(run_dir, enabled=cfg.log.tensorboard, purge_step=state.update or None)
    bias = cfg.env.bias_deg

    # per update: (P,) degrees, (P,) the first element of g
    theta_hist, grad_hist = state.history["theta_deg"], state.history["grad"]
    # per update: the population mean of each split tag, as a (1,) tensor
    split_hist = {tag: state.history[tag] for tag in SPLIT_TAGS}
    stop = SignalStop().install()

    def save() -> None:
        ckpt.save(state, policy, human, optimizer, generator)

    def cleanup() -> None:
        logger.close()
        stop.restore()

    bar = tqdm(
        range(state.update, U),
        desc="train",
        disable=not (cfg.log.progress and sys.stderr.isatty()),
        leave=False,
        initial=state.update,
        total=U,
    )
    start, t0 = state.update, time.perf_counter()
    for update in bar:
        fig_now = cfg.log.figure_every > 0 and (update % cfg.log.figure_every == 0 or update == U - 1)
        # N trials (or chunks of N until g converged) -> estimate -> machine step -> human learns.
        upd = learning_step(learners, record=FIGURE_TRIALS if fig_now else 0)
        assert upd is not None  # simulated trials always complete the update
        batch, est = upd.batch, upd.est  # est: (P, D)
        engines[upd.engine] = engines.get(upd.engine, 0) + 1
        state.trials += int(upd.trials.sum())  # summed over learners
        rewards = {"reward": batch.reward, "return": batch.ret}
        check_update(
            update, rewards, est.grad, {"policy": policy, "human": human}, ckpt.describe_last(), cleanup
        )
        state.trial_steps += upd.trial_steps

        theta_deg = torch.rad2deg(policy.theta.detach())  # (P,)
        theta_hist.append(theta_deg.cpu())
        grad_hist.append(est.grad[:, 0].detach().cpu())
        values = update_scalars(theta_deg, human.compensation_deg.to(theta_deg), est, batch, bias)
        values["machine/trials"], values["machine/trials_std"] = mean_std(upd.trials.double())
        logger.scalars(values, update)
        for tag in SPLIT_TAGS:
            split_hist[tag].append(torch.tensor([values[tag]], dtype=torch.float64))
        if fig_now and batch.paths is not None:
            title = f"update {update}: theta = {float(theta_deg[0]):.2f} deg"
            fig = trajectory_figure(batch.paths, batch.path_targets, cfg.env.screen, title)
            logger.figure("task/trajectories", fig, update)
        bar.set_postfix(theta_deg=f"{values['machine/theta_deg']:.2f}")
        state.update = update + 1
        if ckpt.due(state.update) or stop.requested:
            state.train_s += time.perf_counter() - t0
            t0 = time.perf_counter()
            save()
        if stop.requested:
            break
    stop.restore()
    state.train_s += time.perf_counter() - t0
    if ckpt.last_update != state.update:
        save()
    train_s = state.train_s

    U = state.update  # updates done: fewer than train.updates after a signal
    thetas = torch.stack(theta_hist)  # (U, P)
    grads = torch.stack(grad_hist)  # (U, P)
    tail = thetas[-max(1, U // 10) :]  # the last 10 % of updates
    split = {tag: [float(v) for v in curve] for tag, curve in split_hist.items()}  # tag -> (U,) floats
    summary: dict[str, Any] = {
        "theta_deg": float(thetas[-1].mean()),
        "theta_deg_tail": float(tail.mean()),
        "theta_deg_per_learner": thetas[-1].tolist(),
        "optimum_deg": -bias,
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
    summary["wall_s"] = time.perf_counter() - STARTED
    write_json_atomic(run_dir / "summary.json", summary)
    stop.forward()  # a job manager's handler (submitit requeues on SIGUSR2), now that all is saved
    return summary


def update_scalars(
    theta_deg: Tensor, human_deg: Tensor, est: Estimate, batch: Rollout, bias_deg: float
) -> dict[str, float]:
    """The TensorBoard scalars of one update: each tag's mean over learners, and ``<tag>_std``."""
    per_learner = {  # tag -> (P,)
        "machine/theta_deg": theta_deg,
        "machine/compensation_deg": -theta_deg,
        "machine/grad": est.grad[:, 0],
        "machine/baseline": est.baseline[:, 0],
        "human/compensation_deg": human_deg,
        "task/residual_deg": bias_deg - human_deg + theta_deg,
        "task/return": batch.ret.mean(1),
        "task/reward": batch.reward.mean(1),
        "task/steps": batch.steps.double().mean(1),
        "task/success": batch.success.double().mean(1),
        "task/path_efficiency": batch.path_efficiency.mean(1),
    }
    values: dict[str, float] = {}
    for tag, x in per_learner.items():
        values[tag], values[f"{tag}_std"] = mean_std(x)
    return values


def _remove_fresh_run_dir(run_dir: Path) -> None:
    """Remove a run directory that holds nothing but Hydra's own records of a refused run."""
    if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {".hydra", "train.log"}:
        shutil.rmtree(run_dir, ignore_errors=True)


def _remove_refused_resume(run_dir: Path) -> None:
    """Undo what Hydra wrote for a refused ``resume=``: this session's records (and a dir it made)."""
    shutil.rmtree(run_dir / HydraConfig.get().output_subdir, ignore_errors=True)
    records = run_dir / ".hydra"
    if records.is_dir() and not any(records.iterdir()):
        records.rmdir()
    if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {"train.log"}:
        shutil.rmtree(run_dir, ignore_errors=True)  # the directory did not exist before this attempt


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def resume_config(resume: str) -> DictConfig:
    """The config of ``resume=<dir>``: that run's own overrides, then this command's on top.

    So ``resume=<dir>`` alone continues the run as it was started; a changed key other than
    :data:`~torchcoadapt.infra.checkpoint.RESUMABLE_KEYS` is then refused against the checkpoint.
    """
    saved = Path(resume) / ".hydra" / "overrides.yaml"
    merged = {_override_key(o): o for o in (OmegaConf.load(saved) if saved.is_file() else [])}
    merged |= {_override_key(o): o for o in HydraConfig.get().overrides.task}
    return compose(config_name="config", overrides=list(merged.values()))


register()


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    resuming = resume_dir(cfg.resume, run_dir) is not None  # resume=auto: the run's own command again
    try:
        config = to_config(resume_config(cfg.resume) if resuming and cfg.resume != RESUME_AUTO else cfg)
        log.info("run directory: %s", run_dir)
        summary = train(config, run_dir)
    except (ConfigError, CheckpointError, HydraException) as err:
        log.error("%s", err)
        (_remove_refused_resume if resuming else _remove_fresh_run_dir)(run_dir)
        sys.exit(2)
    except NonFiniteError as err:
        log.error("%s", err)
        sys.exit(3)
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
    main()
