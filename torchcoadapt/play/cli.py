"""The thin Hydra entry point of ``python -m torchcoadapt.play`` (``--help``: conf/hydra/help/play.yaml)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import checked, fail, plural
from torchcoadapt.config.schema import ConfigError, PlaySessionConfig, register, to_play_config
from torchcoadapt.play.inputs import PlayError
from torchcoadapt.play.session import play
from torchcoadapt.records.rundir import RunDirError, claim_run

log = logging.getLogger("torchcoadapt.play")

register()


@checked("play", to_play_config)
@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="play")
def main(cfg: DictConfig) -> None:
    """Claim the run directory (refused when it holds a session or another app's run), play the
    session there, and say in the last line what it was for and where it ended."""
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        with claim_run(
            run_dir, app="play", outputs=("session.jsonl",), records=hydra_cfg.output_subdir
        ) as run:
            config = to_play_config(cfg)
            log.info("%s", purpose(config))
            log.info("run directory: %s", run_dir)
            summary = play(config, run_dir, on_start=run.accept)
    except (ConfigError, PlayError, RunDirError) as err:
        fail(str(err))
    log.info("%s", closing_line(config, summary, run_dir))


def purpose(cfg: PlaySessionConfig) -> str:
    """What the session is for, in one line."""
    p = cfg.play
    who = f"the human model human={cfg.human.name}" if p.input == "auto" else f"a person ({p.input.value})"
    machine = (
        f"the machine learns theta by {cfg.estimator.name.value} every {cfg.train.trials_per_update} trials "
        f"(optim.lr={cfg.optim.lr:g})"
        if p.adapt
        else f"the machine is frozen at theta={cfg.policy.theta0_deg:g} deg (the control condition)"
    )
    return f"play: {p.trials} reaches by {who} with a {cfg.env.bias_deg:g} deg twist; {machine}"


def closing_line(cfg: PlaySessionConfig, summary: dict[str, Any], run_dir: Path) -> str:
    """The last line: the machine's theta against its optimum, and the session's file."""
    theta, optimum = summary["theta_deg"], summary["optimum_deg"]
    trials, updates = plural(summary["trials"], "trial"), plural(summary["updates"], "update")
    return (
        f"{trials} ({summary['reason']}), {updates}: the machine's theta {theta:.2f} deg, "
        f"{abs(theta - optimum):.2f} deg from the optimum {optimum:.1f}; session: {run_dir / 'session.jsonl'}"
    )
