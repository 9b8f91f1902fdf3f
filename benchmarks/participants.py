"""Simulated participants with a person's timing play ``play``'s session: the table behind play's defaults.

``python benchmarks/participants.py``: a population of simulated participants (``human=person``,
conf/human/person.yaml: the noisy user with a 240 ms reaction, a ramp and hesitations) plays
``play``'s default session (conf/play.yaml) for each row of a grid of estimators, trials per
update ``N``, learning rates and session lengths, and the table says, per row, the share of
participants whose machine ends within 2 deg of the optimum (theta = -env.bias_deg), the share
that diverged (|theta - optimum| > 30 deg at the end), and the median end error.

Every participant is one learner of a population on a person's clock (``train.timeline=person``
on the generic engine, the only one that honours a reaction time): its trials one after
another, the machine learning after every ``N``, with its own draws of the task, the policy's
noise and the person's noise and hesitations. That is what a headless session of
``python -m torchcoadapt.play play.input=auto human=person`` plays, trial for trial and draw for
draw (tests/test_participants.py checks a session against a one-participant population);
``--sessions K`` plays ``K`` of the rows' sessions through ``play`` itself (SDL_VIDEODRIVER=dummy)
as well, one seed each, about 20 s a session.

``--population P`` participants (default 100) for each of ``--seeds`` population seeds (default
1); ``--rows defaults`` plays conf/play.yaml's defaults alone; ``--rows grid`` (default) the grid;
``--rows 8`` (or ``0,4``) rows of it. ``--snr``: each estimator's per-trial signal-to-noise ratio
around the optimum (:func:`signal_to_noise`), the reason for gamma 0.3.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass

import torch

from torchcoadapt import conf_dir
from torchcoadapt.config.schema import PlaySessionConfig, register, to_play_config
from torchcoadapt.learning import estimate, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.policy import machine_angle_deg

WITHIN_DEG = 2.0
"""A participant's machine that ends this close to the optimum counts as landed."""
DIVERGED_DEG = 30.0
"""A participant's machine that ends this far from the optimum counts as diverged."""


@dataclass
class Row:
    """One setting of play's learning: the estimator, N, the learning rate and the session length."""

    estimator: str
    N: int
    lr: float
    trials: int
    gamma: float = 0.5

    def overrides(self) -> list[str]:
        return [
            f"estimator={self.estimator}",
            f"estimator.gamma={self.gamma:g}",
            f"train.trials_per_update={self.N}",
            f"optim.lr={self.lr:g}",
            f"play.trials={self.trials}",
        ]


def play_config(*overrides: str) -> PlaySessionConfig:
    """The config ``python -m torchcoadapt.play human=person play.input=auto <overrides>`` sees."""
    from hydra import compose, initialize_config_dir

    register()
    base = ["human=person", "play.input=auto", "log.tensorboard=false"]
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return to_play_config(compose(config_name="play", overrides=[*base, *overrides]))


def population_end(cfg: PlaySessionConfig, population: int, seed: int) -> torch.Tensor:
    """The machines' end angles (P,), degrees, of ``population`` participants who each play
    ``play.trials`` trials of ``cfg`` (updates of ``train.trials_per_update``; a last,
    incomplete update is not taken, as in play)."""
    cfg.train.engine = type(cfg.train.engine)("generic")
    learners = make_learners(cfg, population=population, seed=seed)
    for _ in range(cfg.play.trials // cfg.train.trials_per_update):
        learning_step(learners, adapt=cfg.play.adapt)
    return machine_angle_deg(learners.policy).detach().cpu()


@dataclass
class Result:
    """What a population's end angles say."""

    landed: float  # share within WITHIN_DEG of the optimum
    diverged: float  # share beyond DIVERGED_DEG
    median_error: float  # median |theta - optimum|, degrees
    participants: int

    @staticmethod
    def of(theta_deg: torch.Tensor, optimum_deg: float) -> Result:
        err = (theta_deg - optimum_deg).abs()
        err = torch.where(torch.isfinite(err), err, torch.full_like(err, math.inf))
        return Result(
            landed=float((err <= WITHIN_DEG).double().mean()),
            diverged=float((err > DIVERGED_DEG).double().mean()),
            median_error=float(err.median()),
            participants=err.numel(),
        )


def measure(row: Row, population: int, seeds: int, extra: list[str] | None = None) -> Result:
    """``row`` played by ``population`` participants for each of ``seeds`` population seeds."""
    cfg = play_config(*row.overrides(), *(extra or []))
    ends = [population_end(cfg, population, seed) for seed in range(seeds)]
    return Result.of(torch.cat(ends), -cfg.env.bias_deg)


def session_end(row: Row | None, seed: int, extra: list[str] | None = None) -> float:
    """The machine's end angle, degrees, of one headless session of ``play`` itself."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    from torchcoadapt.play import play

    small = ["play.step_hz=0", "play.instructions=false", "play.summary_s=0", "play.window_px=140"]
    rows = [] if row is None else row.overrides()
    cfg = play_config(*rows, *small, *(extra or []), f"seed={seed}")
    with tempfile.TemporaryDirectory() as run_dir:
        return float(play(cfg, run_dir)["theta_deg"])


GRID = [
    Row("reinforce", 10, 0.1, 150),  # play's defaults before this measurement
    Row("gpomdp", 10, 0.1, 150),
    Row("gpomdp", 20, 0.1, 200),
    Row("gpomdp", 20, 0.1, 300),
    Row("reinforce", 20, 0.05, 400),
    Row("gpomdp", 20, 0.1, 400),
    Row("gpomdp", 40, 0.1, 600),
    Row("gpomdp", 20, 0.12, 300, gamma=0.3),
    Row("gpomdp", 20, 0.12, 400, gamma=0.3),
    Row("gpomdp", 20, 0.15, 400, gamma=0.3),
]
"""The rows of the table in docs/play.md, in the order they were measured."""


def signal_to_noise(
    estimator: str, gamma: float, population: int = 200, N: int = 20
) -> tuple[float, float, float]:
    """The per-trial signal-to-noise ratio ``k^2 / s^2`` of an estimator around the optimum, with
    ``k`` the slope of the expected gradient between theta = -13 and -7 deg (per radian) and ``s``
    one trial's standard deviation of it (``population`` updates of ``N`` trials at each end)."""
    cfg = play_config(f"estimator={estimator}", f"estimator.gamma={gamma:g}", f"train.trials_per_update={N}")
    cfg.train.engine = type(cfg.train.engine)("generic")
    means, sds = [], []
    for theta in (-13.0, -7.0):
        cfg.policy.theta0_deg = theta
        learners = make_learners(cfg, population=population, seed=1)
        g = estimate(cfg.estimator, learners.simulate()).grad[:, 0]  # (P,)
        means.append(float(g.mean()))
        sds.append(float(g.std()))
    k = (means[0] - means[1]) / math.radians(6.0)
    s = math.sqrt(N) * (sds[0] + sds[1]) / 2
    return k, s, k * k / (s * s)


def defaults_row() -> Row:
    """conf/play.yaml's defaults as a row."""
    cfg = play_config()
    e = cfg.estimator
    return Row(e.name.value, cfg.train.trials_per_update, cfg.optim.lr, cfg.play.trials, e.gamma)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--population", type=int, default=100, help="participants per population")
    parser.add_argument("--seeds", type=int, default=1, help="population seeds per row")
    parser.add_argument("--rows", default="grid", help="grid, defaults, or row numbers of the grid, e.g. 0,4")
    parser.add_argument("--sessions", type=int, default=0, help="sessions of play itself per row")
    parser.add_argument("--snr", action="store_true", help="print each estimator's signal-to-noise ratio")
    parser.add_argument(
        "overrides", nargs="*", help="further overrides of play's config, e.g. env.bias_deg=20"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.snr:
        print("| estimator | gamma | k (per rad) | s (one trial) | k^2 / s^2 |\n|---|---|---|---|---|")
        for est, gamma in [("gpomdp", g) for g in (0.0, 0.1, 0.2, 0.3, 0.5, 0.7)] + [("reinforce", 0.5)]:
            k, s, ratio = signal_to_noise(est, gamma)
            print(f"| {est} | {gamma:g} | {k:.3f} | {s:.3f} | {ratio:.2f} |", flush=True)
        return 0
    if args.rows in ("grid", "defaults"):
        rows = GRID if args.rows == "grid" else [defaults_row()]
    else:
        rows = [GRID[int(i)] for i in args.rows.split(",")]
    print(f"{args.population} x {args.seeds} participants (human=person) per row; within {WITHIN_DEG:g} deg, "
          f"diverged beyond {DIVERGED_DEG:g} deg of the optimum at the session's end")  # fmt: skip
    head = "| estimator | gamma | N | lr | trials | within 2 deg | diverged | median error (deg) | s |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for row in rows:
        started = time.perf_counter()
        r = measure(row, args.population, args.seeds, args.overrides)
        took = time.perf_counter() - started
        print(
            f"| {row.estimator} | {row.gamma:g} | {row.N} | {row.lr:g} | {row.trials} | "
            f"{100 * r.landed:.0f} % | {100 * r.diverged:.0f} % | {r.median_error:.2f} | {took:.0f} |",
            flush=True,
        )
        if args.sessions:
            ends = [session_end(row, s, args.overrides) for s in range(args.sessions)]
            print(f"|   play itself, {args.sessions} sessions: ends {', '.join(f'{e:+.2f}' for e in ends)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
