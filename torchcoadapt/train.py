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
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor
from tqdm import tqdm

from torchcoadapt import conf_dir
from torchcoadapt.config import Config, ConfigError, register, to_config
from torchcoadapt.estimators import Estimate
from torchcoadapt.factory import (
    make_estimator,
    make_generator,
    make_human,
    make_optimizer,
    make_policy,
    make_task,
)
from torchcoadapt.logs import RunLogger, flatten, mean_std, trajectory_figure, write_json_atomic
from torchcoadapt.rollout import Rollout, rollout
from torchcoadapt.scores import set_grads

log = logging.getLogger("torchcoadapt.train")
_STARTED = time.perf_counter()
FIGURE_TRIALS = 6


def train(cfg: Config | DictConfig, run_dir: Path | str) -> dict[str, Any]:
    """Run the configured training in ``run_dir``; write and return the summary."""
    cfg = to_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    device, dtype = cfg.torch_device, cfg.torch_dtype
    P, N, U = cfg.train.population, cfg.train.trials_per_update, cfg.train.updates

    task = make_task(cfg.env).to(device, dtype)
    human = make_human(cfg.human, P, cfg.env.v_max).to(device, dtype)
    policy = make_policy(cfg.policy, P).to(device, dtype)
    optimizer = make_optimizer(cfg.optim, policy)
    generator = make_generator(cfg)
    estimate = make_estimator(cfg.estimator)
    logger = RunLogger(run_dir, enabled=cfg.log.tensorboard)
    bias = cfg.env.bias_deg

    theta_hist, grad_hist = [], []  # per update: (P,) degrees, (P,) the first element of g
    trial_steps = 0
    bar = tqdm(range(U), desc="train", disable=not (cfg.log.progress and sys.stderr.isatty()), leave=False)
    t0 = time.perf_counter()
    for update in bar:
        fig_now = cfg.log.figure_every > 0 and (update % cfg.log.figure_every == 0 or update == U - 1)
        batch = rollout(
            task,
            human,
            policy,
            N,
            cfg.estimator.gamma,
            generator,
            check_every=cfg.train.check_every,
            record=FIGURE_TRIALS if fig_now else 0,
            engine=cfg.train.engine,
        )
        est = estimate(batch)  # (P, D)
        optimizer.zero_grad(set_to_none=True)
        set_grads(policy, est.grad)
        optimizer.step()
        human.learn(batch.outcome())
        trial_steps += batch.trial_steps

        theta_deg = torch.rad2deg(policy.theta.detach())  # (P,)
        theta_hist.append(theta_deg.cpu())
        grad_hist.append(est.grad[:, 0].detach().cpu())
        values = update_scalars(theta_deg, human.compensation_deg.to(theta_deg), est, batch, bias)
        logger.scalars(values, update)
        if fig_now and batch.paths is not None:
            title = f"update {update}: theta = {float(theta_deg[0]):.2f} deg"
            fig = trajectory_figure(batch.paths, batch.path_targets, cfg.env.screen, title)
            logger.figure("task/trajectories", fig, update)
        bar.set_postfix(theta_deg=f"{values['machine/theta_deg']:.2f}")
    train_s = time.perf_counter() - t0

    thetas = torch.stack(theta_hist)  # (U, P)
    grads = torch.stack(grad_hist)  # (U, P)
    tail = thetas[-max(1, U // 10) :]  # the last 10 % of updates
    summary: dict[str, Any] = {
        "theta_deg": float(thetas[-1].mean()),
        "theta_deg_tail": float(tail.mean()),
        "theta_deg_per_learner": thetas[-1].tolist(),
        "optimum_deg": -bias,
        "updates": U,
        "population": P,
        "trials_per_update": N,
        "trials": U * N * P,
        "trial_steps": trial_steps,
        "train_s": train_s,
        "seed": cfg.seed,
        "interrupted": False,
        "curves": {
            "theta_deg_mean": thetas.mean(1).tolist(),
            "theta_deg_std": (thetas.std(1) if P > 1 else torch.zeros(U)).tolist(),
            "grad_mean": grads.mean(1).tolist(),
        },
    }
    logger.hparams(
        flatten(dataclasses.asdict(cfg)),
        {"theta_deg": summary["theta_deg"], "theta_deg_tail": summary["theta_deg_tail"]},
    )
    logger.close()
    summary["wall_s"] = time.perf_counter() - _STARTED
    write_json_atomic(run_dir / "summary.json", summary)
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


register()


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        config = to_config(cfg)
    except ConfigError as err:
        log.error("%s", err)
        _remove_fresh_run_dir(run_dir)
        sys.exit(2)
    log.info("run directory: %s", run_dir)
    summary = train(config, run_dir)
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


if __name__ == "__main__":
    main()
