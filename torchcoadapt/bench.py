"""Benchmark one full update: ``python -m torchcoadapt.bench`` prints a table and writes JSON.

A **full update** is what one iteration of ``python -m torchcoadapt.train`` does: the trials of
the task with the ideal human, the autograd scores, the optimal-baseline estimate (Table 1) and
the parameter step ``theta <- theta + lr g``. It is timed for every execution path the project
offers (``train.engine``: native, eager, compiled, generic), and for two references that live here:

- :func:`numpy_update`: a plain, vectorised numpy implementation of the same update (the whole
  batch per array operation, closed-form score, since numpy has no autograd);
- :func:`naive_update`: one trial and one step at a time in Python floats, as a direct port of
  the paper's MATLAB procedure would run.

Throughput is **trial-steps per second**: one simulated step of one live trial (steps of trials
that already ended do not count). Each repeat times enough updates to last ``--min-time``
seconds; figures are medians over ``--repeats`` repeats, taken in turn for every method so that
the ratios compare work measured in the same stretch of time. Peak memory is the process's peak
resident set (VmHWM, reset before each method's first update where Linux allows it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcoadapt.config.compose import ArgumentParser, fail, freeze_imports
from torchcoadapt.config.schema import (
    BYTES_PER_TRIAL,
    Config,
    ConfigError,
    Dtype,
    Engine,
    EstimatorConfig,
    EstimatorName,
    IdealHumanConfig,
    OptimConfig,
    PolicyConfig,
    TrainConfig,
    check_allocation,
)
from torchcoadapt.engines.native import available as native_available
from torchcoadapt.learning import Learners, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.task import TaskParams
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic

SIZES = (16, 1024, 65536)
CUDA_SIZE = 2**20
MAX_SECONDS = 86400.0
"""Longest ``--min-time`` or ``--train-timeout`` accepted (a day): beyond it a run would never end."""
TRIALS = 64
"""Trials per learner ``N``; a batch of ``B`` trials is ``P = B / N`` learners (one learner below N)."""


# ---------------------------------------------------------------------------------------------
# The two references
# ---------------------------------------------------------------------------------------------


@dataclass
class Paper(TaskParams):
    """The constants of the update: the task's (:class:`TaskParams`) and the config's defaults
    for the policy's sigma, the reward factor gamma and the learning rate."""

    sigma: tuple[float, ...] = field(default_factory=lambda: tuple(PolicyConfig().sigma))
    gamma: float = EstimatorConfig.gamma
    lr: float = OptimConfig.lr


def numpy_update(
    theta: np.ndarray, N: int, rng: np.random.Generator, c: Paper, check_every: int = 1
) -> tuple[np.ndarray, int]:
    """One full update of ``P = len(theta)`` learners with ``N`` trials each, in vectorised numpy.

    Same task, human, policy and estimator as the package; the score is the paper's closed form
    ``d log pi / d theta = (e / sigma^2) . dmu/dtheta`` with ``dmu/dtheta = (mu_y, -mu_x)``.
    The trials are one flat batch; once at most half of it is live, the live trials are gathered
    into a smaller one (their sums of the ended ones kept), as the package's fused loop does:
    1.8x the rate of masking the ended trials to the end at 65 536 trials.
    Returns the new ``theta`` (P,) and the live trial-steps simulated.
    """
    dtype = theta.dtype
    P = theta.shape[0]
    B = P * N
    lo, hi = c.object_radius, c.screen - c.object_radius
    (px, py), (tx, ty) = _numpy_starts_and_targets(rng, B, dtype, c)  # (B,) each
    dist = np.hypot(tx - px, ty - py)  # (n,) for the n trials of the current batch
    done = dist <= c.target_radius
    steps = np.zeros(B, dtype=np.int64)
    cs = np.repeat(np.cos(theta).astype(dtype), N)  # (B,) each trial's learner's cos, sin
    sn = np.repeat(np.sin(theta).astype(dtype), N)
    b = math.radians(c.bias_deg)
    cb, sb = dtype.type(math.cos(b)), dtype.type(math.sin(b))
    s1, s2 = (dtype.type(s) for s in c.sigma)
    psi = np.zeros(B, dtype=dtype)
    ret = np.zeros(B, dtype=dtype)
    psi_all, ret_all, steps_all = np.zeros(B, dtype=dtype), np.zeros(B, dtype=dtype), np.zeros(B, np.int64)
    index = np.arange(B)  # each trial's place in the full batch
    buf = np.empty(2 * B, dtype=dtype)
    tiny = np.finfo(dtype).tiny
    discount = dtype.type(1.0)
    for t in range(c.max_steps):
        if t % check_every == 0:
            live = ~done
            n_live = int(live.sum())
            if n_live == 0:
                break
            if 2 * n_live <= len(live):  # gather the live trials; keep the ended ones' sums
                ended = index[done]
                psi_all[ended], ret_all[ended], steps_all[ended] = psi[done], ret[done], steps[done]
                px, py, tx, ty, dist, steps, psi, ret, cs, sn, index = (
                    a[live] for a in (px, py, tx, ty, dist, steps, psi, ret, cs, sn, index)
                )
                done = np.zeros(n_live, dtype=bool)
        live = ~done
        n = len(live)
        scale = c.v_max / np.maximum(dist, tiny)  # the human aims at the target, full speed
        ux, uy = (tx - px) * scale, (ty - py) * scale
        xx, xy = cb * ux + sb * uy, -sb * ux + cb * uy  # the twisted joystick R(bias) u
        mx, my = cs * xx + sn * xy, -sn * xx + cs * xy  # mu = R(theta) x
        eps = buf[: 2 * n].reshape(2, n)
        rng.standard_normal(out=eps, dtype=dtype)
        ex, ey = s1 * eps[0], s2 * eps[1]  # a - mu
        psi += np.where(live, ex / (s1 * s1) * my - ey / (s2 * s2) * mx, 0)
        nx = np.where(live, np.clip(px + (mx + ex) * c.dt, lo, hi), px)
        ny = np.where(live, np.clip(py + (my + ey) * c.dt, lo, hi), py)
        ndist = np.hypot(tx - nx, ty - ny)
        travel = np.hypot(nx - px, ny - py)
        r = np.where(travel > 0, (dist - ndist) / np.maximum(travel, tiny), 0).clip(-1, 1)
        ret += discount * r
        steps += live
        done = done | (ndist <= c.target_radius) | (steps >= c.max_steps)
        px, py, dist = nx, ny, ndist
        discount *= dtype.type(c.gamma)
    psi_all[index], ret_all[index], steps_all[index] = psi, ret, steps
    g = _numpy_estimate(psi_all.reshape(P, N), ret_all.reshape(P, N))
    return theta + dtype.type(c.lr) * g, int(steps_all.sum())


def _numpy_starts_and_targets(
    rng: np.random.Generator, B: int, dtype: np.dtype, c: Paper
) -> tuple[np.ndarray, np.ndarray]:
    """``B`` starts and targets, uniform on the screen, (2, B) each (in that order from ``rng``)."""
    start = c.object_radius + rng.random((2, B), dtype=dtype) * (c.screen - 2 * c.object_radius)
    goal = c.target_radius + rng.random((2, B), dtype=dtype) * (c.screen - 2 * c.target_radius)
    return start, goal


def _numpy_estimate(psi: np.ndarray, ret: np.ndarray) -> np.ndarray:
    """REINFORCE with the optimal baseline (Table 1) of each learner's trials, ``(P, N)`` -> ``(P,)``."""
    tiny = np.finfo(psi.dtype).tiny
    w = psi * psi
    den = w.mean(1)  # (P,)
    base = np.where(den > 0, (w * ret).mean(1) / np.maximum(den, tiny), 0)  # optimal baseline
    return (psi * (ret - base[:, None])).mean(1)


def naive_update(theta: list[float], N: int, rnd: random.Random, c: Paper) -> tuple[list[float], int]:
    """One full update, one trial and one step at a time in Python floats (the MATLAB procedure)."""
    b = math.radians(c.bias_deg)
    lo, hi = c.object_radius, c.screen - c.object_radius
    s1, s2 = c.sigma
    new, trial_steps = [], 0
    for th in theta:
        psis, rets = [], []
        for _ in range(N):
            px = lo + rnd.random() * (c.screen - 2 * c.object_radius)
            py = lo + rnd.random() * (c.screen - 2 * c.object_radius)
            tx = c.target_radius + rnd.random() * (c.screen - 2 * c.target_radius)
            ty = c.target_radius + rnd.random() * (c.screen - 2 * c.target_radius)
            psi = ret = 0.0
            discount = 1.0
            dist = math.hypot(tx - px, ty - py)
            for _t in range(c.max_steps):
                if dist <= c.target_radius:
                    break
                gamma_target = math.atan2(ty - py, tx - px)
                xx = c.v_max * math.cos(gamma_target - b)
                xy = c.v_max * math.sin(gamma_target - b)
                mx = math.cos(th) * xx + math.sin(th) * xy
                my = -math.sin(th) * xx + math.cos(th) * xy
                ax, ay = rnd.gauss(mx, s1), rnd.gauss(my, s2)
                psi += (ax - mx) * my / s1**2 - (ay - my) * mx / s2**2
                nx = min(max(px + ax * c.dt, lo), hi)
                ny = min(max(py + ay * c.dt, lo), hi)
                ndist = math.hypot(tx - nx, ty - ny)
                travel = math.hypot(nx - px, ny - py)
                r = max(-1.0, min(1.0, (dist - ndist) / travel)) if travel > 0 else 0.0
                ret += discount * r
                discount *= c.gamma
                px, py, dist = nx, ny, ndist
                trial_steps += 1
            psis.append(psi)
            rets.append(ret)
        den = sum(p * p for p in psis) / N
        base = sum(p * p * r for p, r in zip(psis, rets, strict=True)) / N / den if den > 0 else 0.0
        g = sum(p * (r - base) for p, r in zip(psis, rets, strict=True)) / N
        new.append(th + c.lr * g)
    return new, trial_steps


# ---------------------------------------------------------------------------------------------
# The package's own update
# ---------------------------------------------------------------------------------------------


class TorchUpdate:
    """One full update of the package per call; returns the trial-steps. ``learners``: what it trains."""

    def __init__(self, learners: Learners) -> None:
        self.learners = learners
        self.policy = learners.policy

    def __call__(self) -> int:
        upd = learning_step(self.learners)
        assert upd is not None  # simulated trials always complete the update
        if self.learners.policy.theta.device.type == "cuda":
            torch.cuda.synchronize(self.learners.policy.theta.device)
        return upd.trial_steps


def torch_updater(
    P: int, N: int, dtype: str, engine: str, device: str, seed: int = 0, estimator: str = "reinforce"
) -> TorchUpdate:
    """The package's update (:func:`~torchcoadapt.learning.learning_step`, as training runs it) for
    ``P`` learners x ``N`` trials with the given dtype, engine, device and estimator; each call
    returns the live trial-steps it simulated."""
    cfg = Config(
        human=IdealHumanConfig(),
        estimator=EstimatorConfig(name=EstimatorName(estimator)),
        train=TrainConfig(trials_per_update=N, population=P, engine=Engine(engine)),
        dtype=Dtype(dtype),
        device=device,
        seed=seed,
    )
    return TorchUpdate(make_learners(cfg))


# ---------------------------------------------------------------------------------------------
# Measuring
# ---------------------------------------------------------------------------------------------


def _rss_mb(field_name: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark to the current RSS (Linux ``clear_refs`` 5)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float:
    """The process's peak resident set, MB (VmHWM; ``ru_maxrss`` where /proc is missing)."""
    hwm = _rss_mb("VmHWM")
    if hwm is not None:
        return hwm
    scale = 1 / 2**20 if sys.platform == "darwin" else 1 / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale


@dataclass
class Method:
    """One thing to time at one batch size and dtype."""

    name: str
    run: Callable[[], int]  # one update; returns the live trial-steps it simulated
    trials: int  # trials per update (the naive loop runs a sample of the batch)
    device: str = "cpu"
    rates: list[float] = field(default_factory=list)  # trial-steps/s, one per repeat
    first_s: float = 0.0  # the first update (compiles, allocates)
    rss_peak_mb: float | None = None
    rss_delta_mb: float | None = None
    cuda_peak_mb: float | None = None


def measure_once(m: Method, min_time: float) -> float:
    steps, t0 = 0, time.perf_counter()
    while True:
        steps += m.run()
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time:
            return steps / elapsed


def first_update(m: Method) -> None:
    """Run the first update alone: its time (compilation included) and the peak memory it needs."""
    cuda = m.device.startswith("cuda")
    if cuda:
        torch.cuda.reset_peak_memory_stats(m.device)
    reset = _reset_peak_rss()
    before = _rss_mb("VmRSS")
    t0 = time.perf_counter()
    m.run()
    m.first_s = time.perf_counter() - t0
    m.rss_peak_mb = peak_rss_mb()
    if reset and before is not None:
        m.rss_delta_mb = m.rss_peak_mb - before
    if cuda:
        m.cuda_peak_mb = torch.cuda.max_memory_allocated(m.device) / 2**20


def split(batch: int, trials: int) -> tuple[int, int]:
    """Learners ``P`` and trials ``N`` of a batch of ``batch = P x N`` trials."""
    N = min(batch, trials)
    if batch % N:
        raise ValueError(f"batch {batch} is not a multiple of {N} trials per learner")
    return batch // N, N


def methods_for(
    batch: int, dtype: str, engines: list[str], device: str, args: argparse.Namespace
) -> list[Method]:
    P, N = split(batch, args.trials)
    c = Paper()
    suffix = "" if device == "cpu" else f"@{device}"
    # native is a CPU kernel: elsewhere, or without a C compiler, it would run another engine
    # under its name, so it is left out there.
    engines = [e for e in engines if e != "native" or (device == "cpu" and native_available())]
    out = [
        Method(f"torch-{e}{suffix}", torch_updater(P, N, dtype, e, device), batch, device) for e in engines
    ]
    # One row per other estimator, on the default engine (native) where it runs, else the first asked.
    main = "native" if "native" in engines else engines[0] if engines else None
    out += [
        Method(
            f"torch-{main}/{name}{suffix}",
            torch_updater(P, N, dtype, main, device, estimator=name),
            batch,
            device,
        )
        for name in args.estimators
        if name != "reinforce" and main is not None
    ]
    if device != "cpu":
        return out
    np_dtype = np.float32 if dtype == "float32" else np.float64
    state: dict[str, Any] = {"theta": np.zeros(P, dtype=np_dtype), "rng": np.random.default_rng(0)}

    def run_numpy() -> int:
        state["theta"], steps = numpy_update(state["theta"], N, state["rng"], c)
        return steps

    out.append(Method("numpy", run_numpy, batch))
    if dtype == "float64" and args.naive_trials > 0:  # Python floats are float64
        nN = min(N, args.naive_trials)
        nP = max(1, min(P, args.naive_trials // nN))
        naive: dict[str, Any] = {"theta": [0.0] * nP, "rnd": random.Random(0)}

        def run_naive() -> int:
            naive["theta"], steps = naive_update(naive["theta"], nN, naive["rnd"], c)
            return steps

        out.append(Method("naive", run_naive, nP * nN))
    return out


def time_train(overrides: list[str], timeout: float, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Wall time of ``python -m torchcoadapt.train <overrides>``, split into startup and training;
    ``env`` adds to the environment it runs in."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "torchcoadapt.train", *overrides, f"hydra.run.dir={tmp}/run"]
        t0 = time.perf_counter()
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        summary = json.loads((Path(tmp) / "run" / "summary.json").read_text())
    return {
        "command": "python -m torchcoadapt.train " + " ".join(overrides),
        "wall_s": wall,
        "train_s": summary["train_s"],
        "startup_s": wall - summary["train_s"],
        "trial_steps": summary["trial_steps"],
        "trial_steps_per_s": summary["trial_steps"] / summary["train_s"],
        "engine": summary.get("engine"),
    }


def time_train_median(
    overrides: list[str],
    timeout: float,
    runs: int,
    env: dict[str, str] | None = None,
    reference: Callable[[], float] | None = None,
) -> dict[str, Any]:
    """:func:`time_train` ``runs`` times: each figure (wall, train_s, startup) is its median, the
    rate that of the median ``train_s`` (one run of some 50 ms of training is noise).
    ``reference`` (e.g. the numpy reference's rate) is measured right after each run: its median
    is ``out["reference"]``, and ``out["ratio"]`` the median of each run's rate over the reference
    taken after it (on a shared machine whose load drifts, a ratio of figures taken in turn is
    steadier than one of figures taken minutes apart)."""
    return time_train_alternating([overrides], timeout, runs, env, reference)[0]


def time_train_alternating(
    commands: list[list[str]],
    timeout: float,
    runs: int,
    env: dict[str, str] | None = None,
    reference: Callable[[], float] | None = None,
) -> list[dict[str, Any]]:
    """:func:`time_train_median` of several commands (override lists), their runs taken in turn
    (one of each, ``runs`` times over), so that their figures compare the same stretch of time."""
    got: list[list[dict[str, Any]]] = [[] for _ in commands]
    refs: list[float] = []
    for _ in range(runs):
        for out, overrides in zip(got, commands, strict=True):
            out.append(time_train(overrides, timeout, env))
        if reference is not None:
            refs.append(reference())
    medians = []
    for runs_of in got:
        out = dict(runs_of[0])
        for key in ("wall_s", "train_s", "startup_s"):
            out[key] = statistics.median(r[key] for r in runs_of)
        out["trial_steps_per_s"] = out["trial_steps"] / out["train_s"]
        out["runs"] = runs
        out["train_s_runs"] = [r["train_s"] for r in runs_of]  # in the order they ran
        if refs:  # the ratio run by run, each against the reference taken right after it
            out["reference"] = statistics.median(refs)
            out["ratio"] = statistics.median(
                r["trial_steps"] / r["train_s"] / ref for r, ref in zip(runs_of, refs, strict=True)
            )
        medians.append(out)
    return medians


def paired_share(logged: dict[str, Any], quiet: dict[str, Any]) -> float:
    """Logging's share of ``train_s`` from runs taken in turn (:func:`time_train_alternating`):
    the median over the rounds of ``1 - quiet / logged``, each round's two runs some 4 s apart. A
    slow stretch of a shared machine (2x to 3x for seconds) then slows both runs of a round; in a
    ratio of the two medians it could land on the runs of one side only."""
    pairs = zip(logged["train_s_runs"], quiet["train_s_runs"], strict=True)
    return max(0.0, statistics.median(1 - q / lo for lo, q in pairs))


HEADLINE_SIZES = (16, 1024, 65536)
"""Trials per update of the headline: one learner (``train.population=1``), the command's defaults."""
HEADLINE_UPDATES = 20


class BusyCore:
    """Another process keeping one core busy (a spinning Python loop), for as long as the block runs."""

    def __enter__(self) -> BusyCore:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.2)  # let it start spinning
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def numpy_rate(P: int, N: int, updates: int, dtype: type = np.float64, repeats: int = 5) -> float:
    """The numpy reference's trial-steps/s over ``updates`` updates of ``P`` learners x ``N`` trials,
    the median of ``repeats`` (a 20-update run of 16 trials lasts some 50 ms: one is noise)."""
    rates = []
    for seed in range(repeats):
        theta, rng, steps = np.zeros(P, dtype=dtype), np.random.default_rng(seed), 0
        t0 = time.perf_counter()
        for _ in range(updates):
            theta, n = numpy_update(theta, N, rng, Paper())
            steps += n
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def _command(N: int, updates: int) -> list[str]:
    """The headline's training command at ``N`` trials per update: one learner, the ideal human."""
    return ["human=ideal", "train.population=1", f"train.trials_per_update={N}", f"train.updates={updates}"]


def _size_row(N: int, updates: int, timeout: float, runs: int) -> dict[str, Any]:
    """The command at ``N`` trials, idle and beside a busy core, each against the numpy reference
    taken right after each run."""

    def reference() -> float:
        return numpy_rate(1, N, updates, repeats=2)

    idle = time_train_median(_command(N, updates), timeout, runs, reference=reference)
    with BusyCore():
        busy = time_train_median(_command(N, updates), timeout, runs, reference=reference)
    return {"trials_per_update": N, "idle": idle, "numpy": idle["reference"], "busy": busy,
            "numpy_busy": busy["reference"]}  # fmt: skip


def _no_compiler_rows(
    sizes: tuple[int, ...], updates: int, timeout: float, runs: int
) -> list[dict[str, Any]]:
    """Without a C compiler: the native engine's fallback (eager), from an empty kernel cache."""
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = {"CC": "no-such-c-compiler", "TORCHCOADAPT_CACHE": cache}
        for N in sizes:
            run = time_train_median(
                _command(N, updates),
                timeout,
                runs,
                env,
                reference=lambda N=N: numpy_rate(1, N, updates, repeats=2),
            )
            rows.append({"trials_per_update": N, "run": run, "numpy": run["reference"]})
    return rows


def headline(
    timeout: float, updates: int = HEADLINE_UPDATES, sizes: tuple[int, ...] = HEADLINE_SIZES, runs: int = 5
) -> dict[str, Any]:
    """The training command as users run it, with default logging, checkpoints and figures.

    For each size: ``python -m torchcoadapt.train human=ideal train.population=1
    train.trials_per_update=N train.updates=20``, its ``trial_steps / train_s`` and wall time,
    against the numpy reference's rate on the same trials per update (two repeats right after
    each run; the ratio is the median of each run's), and the same with another process keeping
    one core busy. Then the default run and ``estimator=gpomdp``'s (idle and busy), ``debug=smoke``, and
    logging's share of ``train_s`` at 16 trials (the run with its default logging and with
    TensorBoard, figures and checkpoints off, taken in turn, ``2 runs + 3`` times, the median of
    the rounds' shares: :func:`paired_share`). Each command
    runs ``runs`` times, its figures the medians (:func:`time_train_median`,
    :func:`time_train_alternating`).
    """
    rows = [_size_row(N, updates, timeout, runs) for N in sizes]
    # Logging's share: the 16-trial command with its default logging and with none, in turn, more
    # often than the others (2 runs + 3): it is the difference of two runs of some 30 ms of training.
    logged_16 = _command(16, updates)
    logged, quiet = time_train_alternating(
        [logged_16, [*logged_16, "log.tensorboard=false", "log.figure_every=0", "train.checkpoint_every=0"]],
        timeout, 2 * runs + 3,
    )  # fmt: skip
    commands: dict[str, dict[str, Any]] = {}
    for name, overrides in (("default", ["human=ideal"]), ("gpomdp", ["human=ideal", "estimator=gpomdp"])):
        commands[name] = {"idle": time_train_median(overrides, timeout, runs)}
        with BusyCore():
            commands[name]["busy"] = time_train_median(overrides, timeout, runs)
    smoke = time_train_median(["debug=smoke"], timeout, runs)
    no_compiler = _no_compiler_rows((sizes[0], sizes[-1]), updates, timeout, runs)
    return {
        "updates": updates,
        "runs": runs,
        "sizes": rows,
        "default": commands["default"],
        "gpomdp": commands["gpomdp"],
        "smoke": smoke,
        "no_compiler": no_compiler,
        "logging_share_16": paired_share(logged, quiet),
        "logged_16": logged,
        "quiet_16": quiet,
    }


def print_headline(h: dict[str, Any]) -> None:
    head = f"{'train':>10} {'numpy':>10} {'x numpy':>8} {'wall s':>7}"
    print(
        f"\nThe training command ({h['updates']} updates, one learner, default logging;"
        f" medians of {h['runs']} runs; x numpy: the median of each run's rate over the numpy"
        f" reference's taken right after it):"
    )
    print(f"{'trials':>7} {head} | {head} (one core busy)")

    def cells(run: dict[str, Any], ref: float) -> str:
        rate = run["trial_steps_per_s"]
        return f"{rate:10.3g} {ref:10.3g} {run.get('ratio', rate / ref):8.2f} {run['wall_s']:7.2f}"

    for r in h["sizes"]:
        idle, busy = cells(r["idle"], r["numpy"]), cells(r["busy"], r["numpy_busy"])
        print(f"{r['trials_per_update']:>7} {idle} | {busy}")
    for name in ("default", "gpomdp"):
        i, b = h[name]["idle"], h[name]["busy"]
        print(
            f"{i['command']}: wall {i['wall_s']:.2f} s, train_s {i['train_s']:.2f} s"
            f" ({i['trial_steps_per_s']:.3g} trial-steps/s); one core busy: train_s {b['train_s']:.2f} s"
            f" ({b['train_s'] / i['train_s']:.2f}x idle)"
        )
    ratio = h["gpomdp"]["idle"]["trial_steps_per_s"] / h["default"]["idle"]["trial_steps_per_s"]
    print(f"estimator=gpomdp / reinforce, trial-steps/s of the default run: {ratio:.2f}")
    print(f"{h['smoke']['command']}: wall {h['smoke']['wall_s']:.2f} s")
    for r in h["no_compiler"]:
        where = f"without a C compiler ({r['run']['engine']}), {r['trials_per_update']} trials"
        print(f"{where}: {cells(r['run'], r['numpy'])}")
    if h["logging_share_16"] is not None:
        rounds = len(h["logged_16"]["train_s_runs"])
        of_medians = max(0.0, 1 - h["quiet_16"]["train_s"] / h["logged_16"]["train_s"])
        print(
            f"logging's share of train_s at 16 trials: {100 * h['logging_share_16']:.0f} % (median of "
            f"{rounds} rounds; 1 - the ratio of the medians: {100 * of_medians:.0f} %)"
        )


def environment() -> dict[str, Any]:
    cuda = torch.cuda.is_available()
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "cuda_device": torch.cuda.get_device_name(0) if cuda else None,
    }


def measure_cell(batch: int, dtype: str, device: str, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every method at one batch size, dtype and device, timed in turn; one printed row each."""
    methods = methods_for(batch, dtype, args.engines, device, args)
    for m in methods:
        first_update(m)
    for _ in range(args.repeats):
        for m in methods:
            m.rates.append(measure_once(m, args.min_time))
    ref = {m.name: statistics.median(m.rates) for m in methods}
    rows = []
    for m in methods:
        rate = ref[m.name]
        rows.append(
            {
                "batch": batch,
                "dtype": dtype,
                "device": device,
                "method": m.name,
                "trials_timed": m.trials,
                "trial_steps_per_s": rate,
                "rates": m.rates,
                "vs_numpy": rate / ref["numpy"] if "numpy" in ref else None,
                "vs_naive": rate / ref["naive"] if "naive" in ref else None,
                "first_update_s": m.first_s,
                "rss_peak_mb": m.rss_peak_mb,
                "rss_delta_mb": m.rss_delta_mb,
                "cuda_peak_mb": m.cuda_peak_mb,
            }
        )
        print(_row(rows[-1]), flush=True)
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything the arguments ask for; returns the JSON document."""
    if args.threads:
        torch.set_num_threads(args.threads)
    results: list[dict[str, Any]] = []
    cells: list[tuple[int, str, str]] = [(b, d, "cpu") for b in args.sizes for d in args.dtypes]
    if torch.cuda.is_available() and not args.no_cuda:
        cells += [(b, d, "cuda") for b in [*args.sizes, CUDA_SIZE] for d in args.dtypes]
    if args.headline_only:
        cells, args.headline = [], True
    for batch, dtype, device in cells:
        results += measure_cell(batch, dtype, device, args)
    head = headline(args.train_timeout, runs=args.headline_runs) if args.headline else None
    if head is not None:
        print_headline(head)
    train = [time_train(list(o.split()), args.train_timeout) for o in args.train] if args.train else []
    for t in train:
        print(
            f"{t['command']}: {t['wall_s']:.1f} s wall = {t['startup_s']:.1f} s startup"
            f" + {t['train_s']:.1f} s training ({t['trial_steps_per_s']:.3g} trial-steps/s)",
            flush=True,
        )
    return {
        "command": "python -m torchcoadapt.bench " + " ".join(args.argv),
        "environment": environment(),
        "settings": {
            "sizes": args.sizes,
            "dtypes": args.dtypes,
            "engines": args.engines,
            "estimators": args.estimators,
            "repeats": args.repeats,
            "min_time_s": args.min_time,
            "trials_per_learner": args.trials,
        },
        "results": results,
        "headline": head,
        "train": train,
    }


HEADER = (
    f"{'batch':>7} {'dtype':>7} {'method':>22} {'trial-steps/s':>14} {'x numpy':>8} {'x naive':>8}"
    f" {'1st s':>6} {'RSS MB':>7}"
)


def _row(r: dict[str, Any]) -> str:
    def ratio(x: float | None) -> str:
        return f"{x:8.2f}" if x is not None else f"{'-':>8}"

    rss = f"{r['rss_peak_mb']:7.0f}" if r["rss_peak_mb"] is not None else f"{'-':>7}"
    return (
        f"{r['batch']:>7} {r['dtype']:>7} {r['method']:>22} {r['trial_steps_per_s']:14.3g}"
        f" {ratio(r['vs_numpy'])} {ratio(r['vs_naive'])} {r['first_update_s']:6.2f} {rss}"
    )


def _settle(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """The defaults that depend on other options (``--quick``), then the range checks (a refusal
    exits in one line)."""
    if args.engines is None:  # torch.compile's first calls take minutes: a quick run leaves it out
        args.engines = [e.value for e in Engine if not (args.quick and e == Engine.compiled)]
    if args.quick:
        args.sizes, args.repeats, args.min_time, args.naive_trials = [16, 64], 1, 0.0, 16
        args.headline = False
        args.train = [f"{o} debug=smoke log.tensorboard=false" for o in args.train[:1]]
    for key, value, ok, allowed in [
        ("--sizes", args.sizes, all(b >= 2 for b in args.sizes), "integers >= 2"),
        ("--trials", args.trials, args.trials >= 2, "an integer >= 2"),
        ("--repeats", args.repeats, args.repeats >= 1, "an integer >= 1"),
        ("--headline-runs", args.headline_runs, args.headline_runs >= 1, "an integer >= 1"),
        (
            "--min-time",
            args.min_time,
            0 <= args.min_time <= MAX_SECONDS,
            f"a number of seconds in [0, {MAX_SECONDS:g}]",
        ),
        (
            "--train-timeout",
            args.train_timeout,
            0 < args.train_timeout <= MAX_SECONDS,
            f"a number of seconds in (0, {MAX_SECONDS:g}]",
        ),
        ("--naive-trials", args.naive_trials, args.naive_trials >= 0, "an integer >= 0"),
        ("--threads", args.threads, args.threads >= 0, "an integer >= 0"),
    ]:
        if not ok:
            p.error(f"{key}={value} is not allowed: {key} must be {allowed}")
    for b in args.sizes:
        if b % min(b, args.trials):
            p.error(f"--sizes: {b} is not a multiple of --trials {args.trials}")
    try:  # every batch is allocated at once by each method timed: refused before any is
        for b in args.sizes:
            check_allocation(f"--sizes {b}", b * BYTES_PER_TRIAL)
    except ConfigError as err:
        p.error(str(err))
    if args.out.is_dir():
        p.error(f"--out {args.out} is a directory: --out must name the JSON file to write")


def parse(argv: list[str]) -> argparse.Namespace:
    p = ArgumentParser(
        prog="python -m torchcoadapt.bench",
        description=__doc__.split("\n\n")[0],
        examples=[
            "python -m torchcoadapt.bench --quick",
            "python -m torchcoadapt.bench --sizes 1024 --engines native",
        ],
    )
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="total batch sizes P x N")
    dtypes = [d.value for d in Dtype]
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=dtypes, help="dtypes")
    p.add_argument(
        "--engines",
        nargs="+",
        default=None,
        choices=[e.value for e in Engine],
        help="engines timed (default: all; with --quick all but compiled, whose first calls take minutes)",
    )
    p.add_argument(
        "--estimators",
        nargs="+",
        default=[e.value for e in EstimatorName],
        choices=[e.value for e in EstimatorName],
        help="estimators timed (reinforce on every engine, the others on native, else the first engine)",
    )
    p.add_argument("--trials", type=int, default=TRIALS, help="trials per learner N")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per method (median)")
    p.add_argument("--min-time", type=float, default=0.5, help="seconds per repeat, at least")
    p.add_argument("--naive-trials", type=int, default=512, help="trials the naive loop runs (0: skip)")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument(
        "--train",
        nargs="*",
        default=[
            "human=ideal",
            "human=ideal estimator=gpomdp",
            "human=ideal estimator=enac",
            "experiment=both_adaptive train.timeline=person",  # a person's clock: trials in turn
        ],
        help="override sets of python -m torchcoadapt.train to time, each one quoted string",
    )
    p.add_argument("--train-timeout", type=float, default=600, help="seconds per timed train command")
    p.add_argument(
        "--headline",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="time the training command itself at 16, 1024, 65536 trials, idle and with a busy core",
    )
    p.add_argument("--headline-runs", type=int, default=5, help="runs of each headline command (medians)")
    p.add_argument("--headline-only", action="store_true", help="the headline alone (no engine table)")
    p.add_argument("--no-cuda", action="store_true", help="skip CUDA even when a device is present")
    p.add_argument("--quick", action="store_true", help="a reduced run for tests: tiny sizes, one repeat")
    p.add_argument("--out", type=Path, default=Path("outputs/bench.json"), help="where the JSON goes")
    args = p.parse_args(argv)
    _settle(args, p)
    args.argv = argv
    return args


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parse(argv)
    try:  # the --out file's directory (the run-directory contract), claimed before any work
        with claim_run(args.out.parent, app="bench", key="--out", mark=False):
            print(HEADER, flush=True)
            doc = run(args)
            write_json_atomic(args.out, doc)
    except RunDirError as err:
        fail(str(err))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("bench", main))
