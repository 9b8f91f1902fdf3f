"""Which estimator to use: ``python -m torchcoadapt.estimator_study``.

Two parts, for every estimator x baseline (``reinforce | gpomdp | enac`` x ``optimal | mean | none``):

``fixed``
    At fixed ``theta`` (the start ``policy.theta0_deg`` and the optimum ``-env.bias_deg``), one
    rollout of ``repeats`` independent batches of ``N = train.trials_per_update`` trials; every
    estimator sees the **same** trials. Reported: the mean of the estimates, their standard
    deviation (the noise of one update) and the signal-to-noise ratio ``|mean| / std``.
``converge``
    ``train.population`` learners trained from ``theta0`` for ``train.updates`` updates with each
    estimator; reported per learner: the trials used until ``theta`` enters
    ``optimum +- within`` deg and stays there to the end of the run, at least for the last 20 %
    of the updates (median over the learners that do, and their fraction), and the RMS distance
    to the optimum over the last 20 % of updates.
    eNAC's natural gradient is ``F`` times smaller than the vanilla one, so its learning rate is
    ``optim.lr x F_bar`` and its ``estimator.tol`` is ``tol / F_bar``, ``F_bar = <psi^2>`` measured
    at the optimum (one trial's Fisher information per element).

Arguments are ``key=value``: ``part=all|fixed|converge``, ``repeats=64``, ``within=0.5``,
``estimators=reinforce,gpomdp,enac``, ``baselines=optimal,mean,none``, ``out=DIR`` (default
``outputs/estimator_study/<date>/<time>``), ``threads=1``; all others are config overrides
(``estimator.until_converged=true``, ``debug=smoke``, ...). Writes ``study.json``, ``study.md``
(the tables) and ``estimators.png``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from torchcoadapt.config import compose as cli
from torchcoadapt.config.compose import (
    UsageError,
    compose_training,
    default_out,
    freeze_imports,
    parse_floats,
)
from torchcoadapt.config.schema import Config, ConfigError, EstimatorName
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning.factory import make_generator, make_human, make_policy, make_task
from torchcoadapt.model.estimators import BASELINES, Baseline, Estimate, enac, gpomdp, reinforce
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.curves import learning_curves
from torchcoadapt.studies.plotting import pyplot, save_png

ESTIMATORS = tuple(e.value for e in EstimatorName)


@dataclass
class StudyArgs:
    parts: tuple[str, ...]
    repeats: int
    within: float
    estimators: tuple[str, ...]
    baselines: tuple[str, ...]
    out: Path | None
    threads: int
    overrides: list[str]


def _names(key: str, value: str, allowed: Sequence[str]) -> tuple[str, ...]:
    names = tuple(v for v in value.strip("[]").split(",") if v)
    if not names or any(n not in allowed for n in names):
        raise UsageError(
            f"{key}={value!r} is not allowed: {key} must be a comma list of {', '.join(allowed)}"
        )
    return names


def parse_study_args(argv: Sequence[str]) -> StudyArgs:
    a = StudyArgs(("fixed", "converge"), 64, 0.5, ESTIMATORS, BASELINES, None, 1, [])
    for arg in argv:
        key, eq, value = arg.partition("=")
        if not eq:
            raise UsageError(f"{arg!r} is not allowed here: arguments are key=value")
        if key == "part":
            if value not in ("all", "fixed", "converge"):
                raise UsageError(f"part={value!r} is not allowed: part must be one of all, fixed, converge")
            a.parts = ("fixed", "converge") if value == "all" else (value,)
        elif key in ("repeats", "threads"):
            least = 2 if key == "repeats" else 1
            if not value.isdigit() or int(value) < least:
                raise UsageError(f"{key}={value!r} is not allowed: {key} must be an integer >= {least}")
            setattr(a, key, int(value))
        elif key == "within":
            a.within = parse_floats(key, value, lambda v: v > 0, "> 0")[0]
        elif key == "estimators":
            a.estimators = _names(key, value, ESTIMATORS)
        elif key == "baselines":
            a.baselines = _names(key, value, BASELINES)
        elif key == "out":
            if not value:
                raise UsageError("out='' is not allowed: out must name a directory")
            a.out = Path(value)
        else:
            a.overrides.append(arg)
    return a


def fixed_theta(
    cfg: Config, theta_deg: float, repeats: int, combos: Sequence[tuple[str, str]]
) -> dict[str, Any]:
    """Every estimator on the same ``repeats x N`` trials at ``theta``; their means and spreads."""
    device, dtype = cfg.torch_device, cfg.torch_dtype
    N = cfg.train.trials_per_update
    task = make_task(cfg.env).to(device, dtype)
    human = make_human(cfg.human, repeats, cfg.env.v_max).to(device, dtype)
    policy = make_policy(replace(cfg.policy, theta0_deg=theta_deg), repeats).to(device, dtype)
    batch = rollout(
        task,
        human,
        policy,
        N,
        cfg.estimator.gamma,
        make_generator(cfg),
        step_sums=True,
        engine=cfg.train.engine.value,
    )
    assert batch.step_sums is not None
    F_bar = float(batch.psi.square().mean())  # <psi^2>: a trial's Fisher information per element

    def estimate(name: str, kind: str) -> Estimate:
        if name == "gpomdp":
            return gpomdp(batch.step_sums, kind)  # type: ignore[arg-type]
        return (reinforce if name == "reinforce" else enac)(batch.psi, batch.ret, kind)

    rows = []
    for name, kind in combos:
        g = estimate(name, kind).grad[:, 0].double()  # (repeats,)
        scale = F_bar if name == "enac" else 1.0  # eNAC in vanilla units: F_bar w
        mean, std = float(g.mean()) * scale, float(g.std()) * scale
        rows.append(
            {
                "estimator": name,
                "baseline": kind,
                "mean": mean,
                "se": std / math.sqrt(repeats),
                "std": std,
                "snr": abs(mean) / std if std > 0 else math.inf,
            }
        )
    return {"theta_deg": theta_deg, "repeats": repeats, "trials": N, "F_bar": F_bar, "rows": rows}


def converge(
    cfg: Config, combos: Sequence[tuple[str, str]], within: float, F_bar: float, log: Callable[[str], None]
) -> dict[str, Any]:
    """Train each estimator from ``theta0``; the trials until ``theta`` stays within ``within`` deg."""
    optimum = -cfg.env.bias_deg
    rows, curves = [], {}
    for name, kind in combos:
        scale = F_bar if name == "enac" else 1.0  # eNAC's w is F_bar times smaller than g
        lr = cfg.optim.lr * scale
        est_cfg = replace(
            cfg.estimator, name=EstimatorName(name), baseline=Baseline(kind), tol=cfg.estimator.tol / scale
        )
        c_cfg = replace(cfg, estimator=est_cfg, optim=replace(cfg.optim, lr=lr))
        t = time.perf_counter()
        c = learning_curves(c_cfg)
        U = c.grad.shape[0]
        used = c.stays_within(optimum, within, min_stay=max(1, U // 5))  # (P,)
        reached = used[torch.isfinite(used)]
        err = c.theta_deg.double() - optimum  # (U + 1, P)
        tail_rms = float(err[-max(1, U // 5) :].square().mean().sqrt())
        rms = err.square().mean(1).sqrt()  # (U + 1,)
        rows.append(
            {
                "estimator": name,
                "baseline": kind,
                "lr": lr,
                "reached": float(torch.isfinite(used).double().mean()),
                "median_trials": float(reached.median()) if reached.numel() else None,
                "trials_per_learner": float(c.trials.double().sum(0).mean()),
                "tail_rms_deg": tail_rms,
            }
        )
        curves[f"{name}/{kind}"] = rms.tolist()
        log(f"converge {name}/{kind}: {time.perf_counter() - t:.1f} s, reached {rows[-1]['reached']:.2f}")
    return {
        "within_deg": within,
        "population": cfg.train.population,
        "updates": cfg.train.updates,
        "trials_per_update": cfg.train.trials_per_update,
        "until_converged": cfg.estimator.until_converged,
        "tol": cfg.estimator.tol,
        "max_trials": cfg.estimator.max_trials,
        "rows": rows,
        "rms_curves": curves,
    }


def tables(data: dict[str, Any]) -> str:
    """The study as markdown tables."""
    lines = []
    for fx in data.get("fixed", []):
        lines += [
            f"At theta = {fx['theta_deg']:g} deg: {fx['repeats']} batches of {fx['trials']} trials"
            f" (eNAC shown as F_bar w, F_bar = {fx['F_bar']:.0f}).",
            "",
            "| estimator | baseline | mean g | SE of mean | std of one estimate | SNR |",
            "| --- | --- | ---: | ---: | ---: | ---: |",
        ]
        for r in fx["rows"]:
            lines.append(
                f"| {r['estimator']} | {r['baseline']} | {r['mean']:+.4f} | {r['se']:.4f}"
                f" | {r['std']:.4f} | {r['snr']:.2f} |"
            )
        lines.append("")
    cv = data.get("converge")
    if cv:
        rule = (
            f"until converged (tol {cv['tol']}, cap {cv['max_trials']}, chunks of {cv['trials_per_update']})"
            if cv["until_converged"]
            else f"{cv['trials_per_update']} trials per update"
        )
        lines += [
            f"From theta0, {cv['population']} learners, {cv['updates']} updates, {rule}:"
            f" trials until theta stays within {cv['within_deg']:g} deg of the optimum to the end"
            " (and for at least the last 20 % of the updates).",
            "",
            "| estimator | baseline | lr | learners that stay | median trials (those)"
            " | trials per learner | tail RMS error (deg) |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in cv["rows"]:
            med = "-" if r["median_trials"] is None else f"{r['median_trials']:.0f}"
            lines.append(
                f"| {r['estimator']} | {r['baseline']} | {r['lr']:.3g} | {r['reached']:.0%} | {med}"
                f" | {r['trials_per_learner']:.0f} | {r['tail_rms_deg']:.2f} |"
            )
        lines.append("")
    return "\n".join(lines)


def study_figure(data: dict[str, Any]) -> Any:
    plt = pyplot()
    parts = [p for p in ("fixed", "converge") if p in data]
    fig, axes = plt.subplots(1, len(parts), figsize=(5 * len(parts), 3.8), squeeze=False)
    if "fixed" in data:
        ax = axes[0][0]
        labels = [f"{r['estimator']}\n{r['baseline']}" for r in data["fixed"][0]["rows"]]
        x = torch.arange(len(labels)).double()
        for i, fx in enumerate(data["fixed"]):
            ax.bar(
                (x + 0.4 * i - 0.2).tolist(),
                [r["std"] for r in fx["rows"]],
                width=0.4,
                label=f"theta = {fx['theta_deg']:g} deg",
            )
        ax.set_xticks(x.tolist(), labels, fontsize=6)
        ax.set(yscale="log", ylabel="std of one update's g", title="noise of one estimate (same trials)")
        ax.title.set_fontsize(9)
        ax.legend(fontsize=7)
    if "converge" in data:
        ax = axes[0][-1]
        styles = {"optimal": "-", "mean": "--", "none": ":"}
        colors = {name: f"C{i}" for i, name in enumerate(ESTIMATORS)}
        for label, rms in data["converge"]["rms_curves"].items():
            name, kind = label.split("/")
            ax.plot(range(len(rms)), rms, lw=1.2, label=label, color=colors[name], ls=styles[kind])
        ax.axhline(data["converge"]["within_deg"], color="k", lw=0.8, ls=":")
        ax.set(
            yscale="log", xlabel="update", ylabel="RMS |theta - optimum| (deg)", title="learning from theta0"
        )
        ax.title.set_fontsize(9)
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def run_study(cfg: Config, a: StudyArgs, out: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    combos = [(e, b) for e in a.estimators for b in a.baselines]
    optimum = -cfg.env.bias_deg
    data: dict[str, Any] = {"gamma": cfg.estimator.gamma, "sigma": list(cfg.policy.sigma), "lr": cfg.optim.lr}
    t0 = time.perf_counter()
    at_opt = None
    if "fixed" in a.parts:
        data["fixed"] = []
        for theta in dict.fromkeys((cfg.policy.theta0_deg, optimum)):
            data["fixed"].append(fixed_theta(cfg, theta, a.repeats, combos))
            log(f"fixed theta = {theta:g}: done")
        at_opt = data["fixed"][-1]["F_bar"]
    if "converge" in a.parts:
        if at_opt is None:
            at_opt = fixed_theta(cfg, optimum, 8, combos[:1])["F_bar"]
        data["converge"] = converge(cfg, combos, a.within, at_opt, log)
    data["wall_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "study.json", data)
    md = tables(data)
    tmp = out / ".study.md.tmp"
    tmp.write_text(md)
    tmp.replace(out / "study.md")
    save_png(study_figure(data), out / "estimators.png")
    return data


def help_text() -> str:
    """``python -m torchcoadapt.estimator_study --help``."""
    own = {
        "part": "all (fixed, converge)",
        "repeats": 64,
        "within": 0.5,
        "estimators": ",".join(ESTIMATORS),
        "baselines": ",".join(BASELINES),
        "out": "outputs/estimator_study/<date>/<time>",
        "threads": 1,
    }
    keys = ("train.population", "train.updates", "train.trials_per_update", "estimator.gamma", "optim.lr")
    examples = (
        "python -m torchcoadapt.estimator_study",
        "python -m torchcoadapt.estimator_study part=fixed repeats=16 debug=smoke",
    )
    return cli.help_page(__doc__ or "", own | cli.config_defaults(compose_training([]), keys), examples)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if cli.wants_help(argv):
        print(help_text())
        return 0
    try:
        a = parse_study_args(argv)
        cfg = compose_training(a.overrides)
    except (UsageError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    out = a.out or default_out("estimator_study")
    print(f"estimator study ({', '.join(a.parts)}) -> {out}")
    data = run_study(cfg, a, out)
    print(tables(data))
    print(f"{out / 'estimators.png'}\ndone in {data['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(main())
