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

from torchcoadapt.config.compose import (
    ArgumentParser,
    compose_training,
    config_defaults,
    default_out,
    directory_option,
    fail,
    floats_option,
    freeze_imports,
    int_option,
    names_option,
)
from torchcoadapt.config.schema import Config, ConfigError, EstimatorName
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning.factory import make_generator, make_human, make_policy, make_task
from torchcoadapt.model.estimators import BASELINES, Baseline, Estimate, enac, gpomdp, reinforce
from torchcoadapt.records.durable import write_atomic
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.curves import learning_curves
from torchcoadapt.studies.plotting import pyplot, save_png

ESTIMATORS = tuple(e.value for e in EstimatorName)
DIVERGED_DEG = 90.0
"""A learner whose tail RMS distance to the optimum exceeds this (a quarter turn) has diverged."""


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


def build_parser() -> ArgumentParser:
    keys = ("train.population", "train.updates", "train.trials_per_update", "estimator.gamma", "optim.lr")
    p = ArgumentParser(
        prog="python -m torchcoadapt.estimator_study",
        description=(__doc__ or "").split("\n\nArguments are")[0].replace("``", ""),
        epilog="Every other key=value argument is a config override as for python -m torchcoadapt.train"
        " (estimator.until_converged=true, debug=smoke, ...); its main keys now: "
        + ", ".join(f"{k}={v}" for k, v in config_defaults(compose_training([]), keys).items())
        + ".\nThe options can be written key=value too (part=fixed, out=DIR).",
        examples=[
            "python -m torchcoadapt.estimator_study",
            "python -m torchcoadapt.estimator_study part=fixed repeats=16 debug=smoke",
        ],
    )
    add = p.add_argument
    add(
        "--part", type=names_option("part", ("all", "fixed", "converge")), default="all", help="the parts run"
    )
    add("--repeats", type=int_option("repeats", 2), default=64, help="fixed: independent batches per theta")
    add("--within", type=floats_option("within", lambda v: v > 0, "> 0"), default="0.5", help="converge: deg")
    add(
        "--estimators",
        type=names_option("estimators", ESTIMATORS),
        default=",".join(ESTIMATORS),
        help="which",
    )
    add("--baselines", type=names_option("baselines", BASELINES), default=",".join(BASELINES), help="which")
    add(
        "--out",
        type=directory_option("out"),
        default=None,
        help="default: outputs/estimator_study/<date>/<time>",
    )
    add("--threads", type=int_option("threads", 1), default=1, help="torch threads")
    return p


def parse_study_args(argv: Sequence[str] | None) -> StudyArgs:
    """This command's own options and the config overrides; a refusal exits in one line (status 2)."""
    ns, overrides = build_parser().parse_with_overrides(argv)
    parts = (
        ("fixed", "converge") if "all" in ns.part else tuple(p for p in ("fixed", "converge") if p in ns.part)
    )
    return StudyArgs(
        parts, ns.repeats, ns.within[0], ns.estimators, ns.baselines, ns.out, ns.threads, overrides
    )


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
        per_learner = err[-max(1, U // 5) :].square().mean(0).sqrt()  # (P,) tail RMS of each learner
        gone = ~(per_learner <= DIVERGED_DEG)  # (P,) diverged (or not finite)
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
                "diverged_learners": int(gone.sum()),
                "tail_rms_deg_of_the_rest": float(per_learner[~gone].square().mean().sqrt())
                if bool((~gone).any())
                else None,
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


def tail_error(row: dict[str, Any], population: int) -> str:
    """The tail RMS error as the table shows it: ``diverged`` for learners that turned away (a tail
    RMS over :data:`DIVERGED_DEG`), whose error is no measure of the estimator's accuracy."""
    gone = row.get("diverged_learners", 0)
    if not gone:
        return f"{row['tail_rms_deg']:.2f}"
    if row.get("tail_rms_deg_of_the_rest") is None:
        return "diverged" if gone == population else f"diverged ({gone} of {population})"
    return f"{row['tail_rms_deg_of_the_rest']:.2f} ({gone} of {population} diverged)"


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
                f" | {r['trials_per_learner']:.0f} | {tail_error(r, cv['population'])} |"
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
    write_atomic(out / "study.md", tables(data).encode())
    save_png(study_figure(data), out / "estimators.png")
    return data


def main(argv: Sequence[str] | None = None) -> int:
    a = parse_study_args(argv)
    try:
        cfg = compose_training(a.overrides)
    except ConfigError as err:
        fail(str(err))
    torch.set_num_threads(a.threads)
    try:  # the run-directory contract (torchcoadapt.records.rundir): claimed, or refused in one line
        with claim_run(
            a.out or default_out("estimator_study"),
            app="estimator_study",
            key="--out",
            outputs=("study.json",),
            unique=a.out is None,
        ) as run:
            run.accept()
            out = run.path
            print(f"estimator study ({', '.join(a.parts)}) -> {out}")
            data = run_study(cfg, a, out)
    except RunDirError as err:
        fail(str(err))
    print(tables(data))
    print(f"{out / 'estimators.png'}\ndone in {data['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("estimator_study", main))
