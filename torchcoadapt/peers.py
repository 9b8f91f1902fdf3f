"""Peer comparison: Stable-Baselines3 PPO and SAC against this project's REINFORCE, on the same task.

``python -m torchcoadapt.peers --seeds 3 human=ideal``

Every agent learns the machine's side of ``torchcoadapt/Reach-v0`` (:mod:`torchcoadapt.gym`) with
the same configured human and twist. REINFORCE with the optimal baseline (Table 1) runs through
the project's batched :func:`~torchcoadapt.engines.generic.rollout` with one learner (``P = 1``) and
``train.trials_per_update`` trials per update; PPO and SAC run at Stable-Baselines3's defaults on
the single-trial Gymnasium env.

The criterion, the same for every agent: on ``K`` fixed evaluation states (object, target and the
human's joystick velocity, drawn once with a fixed seed), the agent's **mean** action (PPO and
SAC: ``deterministic=True``; REINFORCE: ``mu = R(theta) x``) is compared with the direction to the
target,

    e_k = angle(a_k) - angle(target_k - pos_k),      error = (1/K) sum_k |e_k|   (degrees)

and an agent has converged the first time ``error <= --tolerance-deg`` (1 deg). For the
rotation policy every ``e_k`` equals ``theta + gamma_bias``, so the error is ``|theta - theta*|``.
Reported: environment steps (live trial steps) and wall time until then, per seed, or the cap.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from torchcoadapt.config.compose import ArgumentParser, fail, freeze_imports
from torchcoadapt.config.schema import Config, ConfigError
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.task import signed_angle
from torchcoadapt.records.durable import write_atomic
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic

log = logging.getLogger("torchcoadapt.peers")

AGENTS = ("reinforce", "ppo", "sac")
DEFAULT_MAX_STEPS = {"reinforce": 200_000, "ppo": 40_000, "sac": 3_000}
EVAL_SEED = 2**31 - 1
Act = Callable[[np.ndarray, torch.Tensor], np.ndarray]  # (obs (K, obs_dim), x (1, K, 2)) -> a (K, 2)


@dataclass
class Evaluator:
    """The fixed evaluation states and the direction error of an agent's mean action on them."""

    obs: np.ndarray  # (K, obs_dim) what the agent sees
    x: torch.Tensor  # (1, K, 2) the joystick velocities
    direction: torch.Tensor  # (K, 2) target - pos

    @classmethod
    def draw(cls, cfg: Config, K: int, observe_positions: bool) -> Evaluator:
        # gym needs the [peers] extra (gymnasium), imported only when used
        from torchcoadapt.gym import TrialBatch

        batch = TrialBatch(cfg, K, observe_positions, what="--eval-states")
        batch.seed(EVAL_SEED)
        obs = batch.reset_all()  # (K, obs_dim)
        s = batch.state
        assert s is not None and batch.x is not None
        return cls(obs=obs, x=batch.x.clone(), direction=(s.target - s.pos)[0].double())

    def error_deg(self, act: Act) -> float:
        """``(1/K) sum_k |angle(a_k) - angle(target_k - pos_k)|`` in degrees."""
        a = torch.as_tensor(np.asarray(act(self.obs, self.x), dtype=np.float64)).reshape(-1, 2)  # (K, 2)
        return math.degrees(float(signed_angle(a, self.direction).abs().mean()))


@dataclass
class Result:
    """One agent and seed."""

    agent: str
    seed: int
    reached: bool
    env_steps: int
    """Environment steps until the criterion was first met (or the cap when it was not)."""
    wall_s: float
    """Wall time until then, including building the agent."""
    final_error_deg: float
    curve: list[tuple[int, float]] = field(default_factory=list)
    """(env steps, error in degrees) at every evaluation."""


def run_reinforce(cfg: Config, seed: int, cap: int, tol: float, ev: Evaluator) -> Result:
    """This project's learner, one learner (P = 1), stepped until the criterion or the cap."""
    t0 = time.perf_counter()
    device, dtype = cfg.torch_device, cfg.torch_dtype
    learners = make_learners(cfg, population=1, seed=seed)
    policy = learners.policy

    def act(obs: np.ndarray, x: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            return policy.mean(x.to(device, dtype))[0].cpu().numpy()  # (K, 2)

    steps, curve = 0, []
    err = ev.error_deg(act)
    while err > tol and steps < cap:
        upd = learning_step(learners)
        assert upd is not None  # simulated trials always complete the update
        steps += upd.trial_steps
        err = ev.error_deg(act)
        curve.append((steps, err))
    return Result("reinforce", seed, err <= tol, steps, time.perf_counter() - t0, err, curve)


def run_sb3(
    name: str,
    cfg: Config,
    seed: int,
    cap: int,
    tol: float,
    ev: Evaluator,
    eval_every: int,
    obs_pos: bool,
    library: dict[str, Any] | None = None,
) -> Result:
    """A Stable-Baselines3 agent at its library defaults (``library``: the ones changed) on the
    single-trial env."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback

    # gym needs the [peers] extra (gymnasium), imported only when used
    from torchcoadapt.gym import ReachEnv

    t0 = time.perf_counter()
    cls = {"ppo": PPO, "sac": SAC}[name]
    env = ReachEnv(cfg=cfg, observe_positions=obs_pos)
    model = cls("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **(library or {}).get(name, {}))

    def act(obs: np.ndarray, x: torch.Tensor) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    class Check(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.err, self.curve, self.at = ev.error_deg(act), [], 0

        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every:
                return True
            self.err = ev.error_deg(act)
            self.curve.append((self.num_timesteps, self.err))
            self.at = self.num_timesteps
            return self.err > tol  # False stops training

    check = Check()
    if check.err > tol:
        model.learn(total_timesteps=cap, callback=check)
    if check.at != model.num_timesteps:  # the cap fell between two evaluations
        check.err, check.at = ev.error_deg(act), model.num_timesteps
        check.curve.append((check.at, check.err))
    return Result(name, seed, check.err <= tol, check.at, time.perf_counter() - t0, check.err, check.curve)


def summarize(results: Sequence[Result]) -> list[dict[str, Any]]:
    """One row per agent: how many seeds reached the tolerance, and their steps and wall time."""
    rows = []
    for agent in dict.fromkeys(r.agent for r in results):
        rs = [r for r in results if r.agent == agent]
        ok = [r for r in rs if r.reached]
        rows.append(
            {
                "agent": agent,
                "reached": f"{len(ok)}/{len(rs)}",
                "env_steps_median": float(np.median([r.env_steps for r in ok])) if ok else None,
                "env_steps_per_seed": [r.env_steps if r.reached else None for r in rs],
                "wall_s_median": float(np.median([r.wall_s for r in ok])) if ok else None,
                "wall_s_per_seed": [round(r.wall_s, 1) for r in rs],
                "final_error_deg_per_seed": [round(r.final_error_deg, 2) for r in rs],
            }
        )
    return rows


def markdown_table(rows: Sequence[dict[str, Any]], caps: dict[str, int]) -> str:
    def fmt(v: Any, nd: int = 0) -> str:
        return "not reached" if v is None else f"{v:,.{nd}f}"

    lines = [
        "| agent | seeds within tolerance | env steps (median) | wall s (median) | env steps per seed | "
        "wall s per seed | final error deg per seed | step cap |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        per = ", ".join("-" if s is None else f"{s:,}" for s in r["env_steps_per_seed"])
        lines.append(
            f"| {r['agent']} | {r['reached']} | {fmt(r['env_steps_median'])} | "
            f"{fmt(r['wall_s_median'], 1)} | "
            f"{per} | {', '.join(map(str, r['wall_s_per_seed']))} | "
            f"{', '.join(map(str, r['final_error_deg_per_seed']))} | {caps[r['agent']]:,} |"
        )
    return "\n".join(lines)


def parse_caps(items: Sequence[str], defaults: dict[str, int] = DEFAULT_MAX_STEPS) -> dict[str, int]:
    """``["50000"]`` sets every agent's cap; ``["sac=5000"]`` one agent's; the others keep ``defaults``."""
    caps = dict(defaults)
    for item in items:
        agent, _, value = item.rpartition("=")
        try:
            n = int(value)
        except ValueError:
            raise ConfigError(
                f"--max-steps {item!r} is not allowed: give N or AGENT=N, N an integer"
            ) from None
        if n < 1 or (agent and agent not in AGENTS):
            raise ConfigError(
                f"--max-steps {item!r} is not allowed: N must be >= 1 and AGENT one of {', '.join(AGENTS)}"
            )
        caps.update({agent: n} if agent else dict.fromkeys(caps, n))
    return caps


SMOKE: dict[str, Any] = {
    "seeds": 1,
    "eval_states": 32,
    "eval_every": 100,
    "caps": {"reinforce": 400, "ppo": 128, "sac": 150},
    "library": {"ppo": {"n_steps": 128}},
}
"""What ``debug=smoke`` changes: of the options left at their defaults, one seed, small caps and
32 evaluation states (SAC's first 100 steps are its default ``learning_starts``: 50 gradient steps
follow); of PPO's defaults, a rollout of 128 steps (not 2,048) to fit the cap."""


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="python -m torchcoadapt.peers",
        examples=[
            "python -m torchcoadapt.peers --seeds 3 human=ideal",
            "python -m torchcoadapt.peers debug=smoke  # one seed, small caps: seconds",
            "python -m torchcoadapt.peers --agents reinforce ppo --max-steps ppo=20000 env.bias_deg=20",
        ],
        description=__doc__.split("\n\n")[0] if __doc__ else None,
        epilog="Remaining arguments are Hydra overrides of the task, e.g. human=ideal env.bias_deg=10;"
        " debug=smoke also shrinks the comparison (1 seed, caps of a few hundred steps, 32 states).",
    )
    p.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS, help="agents to compare")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 per agent (default 3; smoke: 1)")
    p.add_argument(
        "--max-steps",
        nargs="+",
        default=[],
        metavar="[AGENT=]N",
        help=f"environment-step cap, for all agents or one (a default per agent: {DEFAULT_MAX_STEPS})",
    )
    p.add_argument("--tolerance-deg", type=float, default=1.0, help="the criterion, degrees")
    p.add_argument("--eval-states", type=int, default=None, help="K fixed evaluation states (default 256)")
    p.add_argument("--eval-every", type=int, default=None, help="SB3 agents: steps between checks (1000)")
    p.add_argument("--observe-positions", action="store_true", help="SB3 agents also see the positions")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: outputs/peers/<time>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse(argv: Sequence[str] | None) -> tuple[argparse.Namespace, dict[str, int], Config]:
    """The options, the step caps and the task's config; a refusal exits in one line (status 2)."""
    parser = build_parser()
    args, overrides = parser.parse_with_overrides(argv)
    args.overrides = overrides
    args.smoke = "debug=smoke" in overrides
    small = SMOKE if args.smoke else {"seeds": 3, "eval_states": 256, "eval_every": 1000}
    for key in ("seeds", "eval_states", "eval_every"):
        if getattr(args, key) is None:
            setattr(args, key, small[key])
    try:
        caps = parse_caps(args.max_steps, SMOKE["caps"] if args.smoke else DEFAULT_MAX_STEPS)
        for key, value, ok in [
            ("--seeds", args.seeds, args.seeds >= 1),
            ("--tolerance-deg", args.tolerance_deg, args.tolerance_deg > 0),
            ("--eval-states", args.eval_states, args.eval_states >= 1),
            ("--eval-every", args.eval_every, args.eval_every >= 1),
            ("--threads", args.threads, args.threads >= 1),
        ]:
            if not ok:
                raise ConfigError(f"{key}={value} is not allowed: {key} must be > 0")
        if set(args.agents) & {"ppo", "sac"}:
            try:
                import stable_baselines3  # noqa: F401
            except ImportError:
                raise ConfigError(
                    "--agents ppo/sac need Stable-Baselines3: pip install -e '.[peers]'"
                ) from None
        from torchcoadapt.gym import check_trials, compose

        cfg = compose(overrides)
        check_trials(f"--eval-states={args.eval_states}", args.eval_states, cfg)
    except ConfigError as err:  # a refused option or override: one line, nothing written
        fail(str(err))
    return args, caps, cfg


def run_all(args: argparse.Namespace, caps: dict[str, int], cfg: Config) -> list[Result]:
    """Every agent x seed, in turn, one log line each."""
    ev = Evaluator.draw(cfg, args.eval_states, args.observe_positions)
    jobs = [(agent, seed) for agent in args.agents for seed in range(args.seeds)]
    log.info(
        "%d runs: %s x seeds 0..%d, caps %s; overrides %s",
        len(jobs),
        args.agents,
        args.seeds - 1,
        caps,
        args.overrides,
    )
    quiet = args.no_progress or not sys.stderr.isatty()
    results = []
    for agent, seed in (bar := tqdm(jobs, desc="peers", disable=quiet, leave=False)):
        bar.set_postfix(agent=agent, seed=seed)
        if agent == "reinforce":
            r = run_reinforce(cfg, seed, caps[agent], args.tolerance_deg, ev)
        else:
            r = run_sb3(
                agent,
                cfg,
                seed,
                caps[agent],
                args.tolerance_deg,
                ev,
                args.eval_every,
                args.observe_positions,
                SMOKE["library"] if args.smoke else None,
            )
        log.info(
            "%s seed %d: %s after %d env steps, %.1f s (error %.2f deg)",
            agent,
            seed,
            "within tolerance" if r.reached else "NOT within tolerance",
            r.env_steps,
            r.wall_s,
            r.final_error_deg,
        )
        results.append(r)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s")
    args, caps, cfg = parse(argv)
    torch.set_num_threads(args.threads)
    out = args.out or Path("outputs/peers") / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    try:  # the run-directory contract (torchcoadapt.records.rundir): claimed, or refused in one line
        with claim_run(
            out, app="peers", key="--out", outputs=("results.json",), unique=args.out is None
        ) as run:
            run.accept()
            write_results(run.path, args, caps, run_all(args, caps, cfg), argv)
    except RunDirError as err:
        fail(str(err))
    return 0


def write_results(
    out: Path,
    args: argparse.Namespace,
    caps: dict[str, int],
    results: list[Result],
    argv: Sequence[str] | None,
) -> None:
    """``results.json`` (every run) and ``results.md`` (the table) in ``out``."""
    rows = summarize(results)
    table = markdown_table(rows, caps)
    write_json_atomic(
        out / "results.json",
        {
            "command": "python -m torchcoadapt.peers " + " ".join(argv if argv is not None else sys.argv[1:]),
            "overrides": list(args.overrides),
            "smoke": args.smoke,
            "tolerance_deg": args.tolerance_deg,
            "eval_states": args.eval_states,
            "caps": caps,
            "summary": rows,
            "runs": [asdict(r) for r in results],
        },
    )
    write_atomic(out / "results.md", (table + "\n").encode())
    log.info("results in %s\n%s", out, table)


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("peers", main))
