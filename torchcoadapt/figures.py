"""Reproduce the paper's Figs. 4-7 with bands over many learners: ``python -m torchcoadapt.figures fig=all``.

- Fig. 4: the reward factor gamma swept over --gammas: theta and the residual twist.
- Fig. 5: the policy's sigma1 = sigma2 swept over --sigmas: the same.
- Fig. 6: theta over updates at the composed config (the paper's gamma 0.5, lr 0.1, sigma 0.1).
- Fig. 7: the gradient estimate g over updates at the same config.

Each value of a sweep is one population of train.population learners trained together. Writes
fig<k>.png and figures.json (the plotted curves) in the output directory; a bad argument is
refused in one line (exit 2) before anything is run or written.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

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
from torchcoadapt.config.schema import MAX_MAGNITUDE, MIN_SIGMA, Config, ConfigError
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.curves import Curves, learning_curves
from torchcoadapt.studies.plotting import pyplot, save_png

GAMMAS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 0.9, 0.99)
"""Fig. 4's reward factors."""
SIGMAS: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.5)
"""Fig. 5's policy standard deviations (sigma1 = sigma2)."""
FIGS = ("4", "5", "6", "7")


@dataclass
class Args:
    figs: tuple[str, ...]
    out: Path | None
    gammas: tuple[float, ...]
    sigmas: tuple[float, ...]
    threads: int
    overrides: list[str]


def build_parser() -> ArgumentParser:
    keys = ("train.population", "train.updates", "train.trials_per_update", "estimator.gamma", "optim.lr")
    p = ArgumentParser(
        prog="python -m torchcoadapt.figures",
        description="The paper's Figs. 4-7 with bands over many learners.\n\n"
        + (__doc__ or "").split("\n\n", 1)[1].strip().rstrip('"'),
        epilog="Every other key=value argument is a config override as for python -m torchcoadapt.train"
        " (train.population=40, estimator=gpomdp, debug=smoke, ...); its main keys now: "
        + ", ".join(f"{k}={v}" for k, v in config_defaults(compose_training([]), keys).items())
        + ".\nThe options can be written key=value too (fig=6, out=DIR).",
        examples=[
            "python -m torchcoadapt.figures fig=all",
            "python -m torchcoadapt.figures fig=6 debug=smoke",
        ],
    )
    p.add_argument(
        "--fig",
        type=names_option("fig", (*FIGS, "all")),
        default="all",
        help="figures: 4, 5, 6, 7 or all, or a comma list",
    )
    p.add_argument(
        "--out",
        type=directory_option("out"),
        default=None,
        help="output directory (default: outputs/figures/<date>/<time>)",
    )
    p.add_argument(
        "--gammas",
        type=floats_option("gammas", lambda v: 0 <= v <= 1, "in [0, 1]"),
        default=",".join(f"{g:g}" for g in GAMMAS),
        help="Fig. 4's gammas",
    )
    p.add_argument(
        "--sigmas",
        type=floats_option(
            "sigmas", lambda v: MIN_SIGMA <= v <= MAX_MAGNITUDE, f"in [{MIN_SIGMA:g}, {MAX_MAGNITUDE:g}]"
        ),
        default=",".join(f"{g:g}" for g in SIGMAS),
        help="Fig. 5's sigmas",
    )
    p.add_argument("--threads", type=int_option("threads", 1), default=1, help="torch threads")
    return p


def parse_args(argv: Sequence[str] | None) -> Args:
    """This command's own options and the config overrides; a refusal exits in one line (status 2)."""
    ns, overrides = build_parser().parse_with_overrides(argv)
    figs = FIGS if "all" in ns.fig else tuple(f for f in FIGS if f in ns.fig)
    return Args(figs, ns.out, tuple(ns.gammas), tuple(ns.sigmas), ns.threads, overrides)


# ---------------------------------------------------------------- statistics of a population


def band(x: Tensor) -> dict[str, list[float]]:
    """Per row of ``x`` (U, P): the mean, the 95 % interval of the mean (+- 1.96 standard errors)
    and the central 95 % of the learners (2.5 and 97.5 percentiles)."""
    x = x.double()
    P = x.shape[1]
    mean = x.mean(1)  # (U,)
    se = x.std(1) / P**0.5 if P > 1 else torch.zeros_like(mean)  # (U,)
    q = torch.quantile(x, torch.tensor([0.025, 0.975], dtype=x.dtype), dim=1)  # (2, U)
    return {
        "mean": mean.tolist(),
        "mean_lo": (mean - 1.96 * se).tolist(),
        "mean_hi": (mean + 1.96 * se).tolist(),
        "p025": q[0].tolist(),
        "p975": q[1].tolist(),
    }


def wrap_deg(x: Tensor) -> Tensor:
    """An angle in degrees wrapped into [-180, 180): a rotation by 360 deg is the same rotation."""
    return torch.remainder(x + 180.0, 360.0) - 180.0


def curve_record(c: Curves, optimum_deg: float) -> dict[str, Any]:
    """What a figure draws of one population, and the numbers docs/reproduction.md quotes.

    theta and the residual are wrapped into [-180, 180) deg (a learner that diverged has turned
    many times round); the tail figures are over the last 20 % of the updates.
    """
    U = c.grad.shape[0]
    theta = wrap_deg(c.theta_deg.double())  # (U + 1, P)
    tail = theta[-max(1, U // 5) :]  # the last 20 % of updates
    rms = wrap_deg(c.residual_deg.double()).square().mean(1).sqrt()  # (U + 1,)
    return {
        "theta_deg": band(theta),
        "residual_rms_deg": rms.tolist(),
        "grad": band(c.grad),
        "final_theta_deg_mean": float(c.theta_deg[-1].double().mean()),
        "tail_theta_deg_mean": float(tail.double().mean()),
        "tail_theta_deg_spread": float(tail.double().std(1).mean()) if tail.shape[1] > 1 else 0.0,
        "tail_residual_rms_deg": float(rms[-max(1, U // 5) :].mean()),
        "updates_to_within_1deg": _updates_to(theta.mean(1), optimum_deg, 1.0),
    }


def _updates_to(mean: Tensor, optimum: float, tol: float) -> int | None:
    """The first update from which the population mean stays within ``tol`` of the optimum."""
    outside = ((mean - optimum).abs() > tol).nonzero()
    last = int(outside.max()) if outside.numel() else -1
    return last + 1 if last + 1 < mean.shape[0] else None


# ---------------------------------------------------------------- drawing


def sweep_figure(records: dict[str, dict[str, Any]], label: str, title: str, optimum: float) -> Any:
    """theta with the learners' 95 % band per value (left), the residual's RMS (right, log)."""
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
    colors = plt.cm.viridis(torch.linspace(0, 0.9, len(records)).tolist())
    for color, (value, rec) in zip(colors, records.items(), strict=True):
        b = rec["theta_deg"]
        u = range(len(b["mean"]))
        ax.plot(u, b["mean"], color=color, lw=1.5, label=f"{label} = {value}")
        ax.fill_between(u, b["p025"], b["p975"], color=color, alpha=0.15, lw=0)
        ax2.plot(u, [max(v, 1e-3) for v in rec["residual_rms_deg"]], color=color, lw=1.5)
    ax.axhline(optimum, color="k", ls=":", lw=1)
    # the axes show the neighbourhood of the optimum; a diverging value leaves it (see the right)
    ax.set_ylim(min(optimum, 0) - 20, max(optimum, 0) + 20)
    ax.set(xlabel="update", ylabel="theta (deg)", title="theta: mean, 95 % of learners")
    ax2.set(xlabel="update", ylabel="RMS residual twist (deg)", yscale="log", title="residual over learners")
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def single_figure(rec: dict[str, Any], key: str, ylabel: str, title: str, ref: float, samples: Tensor) -> Any:
    """One population: the mean, its 95 % interval, the learners' 95 % band, a few learners."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    b = rec[key]
    u = list(range(len(b["mean"])))
    ax.fill_between(u, b["p025"], b["p975"], color="C0", alpha=0.15, lw=0, label="95 % of learners")
    ax.fill_between(
        u, b["mean_lo"], b["mean_hi"], color="C0", alpha=0.45, lw=0, label="95 % interval of the mean"
    )
    for k in range(samples.shape[1]):
        ax.plot(
            u,
            samples[:, k].tolist(),
            color="0.5",
            lw=0.5,
            alpha=0.7,
            label="a few learners" if k == 0 else None,
        )
    ax.plot(u, b["mean"], color="C0", lw=1.5, label="mean")
    ax.axhline(ref, color="k", ls=":", lw=1)
    ax.set(xlabel="update", ylabel=ylabel, title=title)
    ax.title.set_fontsize(10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------- the figures


def _describe(cfg: Config) -> str:
    return (
        f"{cfg.estimator.name.value}/{cfg.estimator.baseline.value}, P = {cfg.train.population} learners,"
        f" N = {cfg.train.trials_per_update} trials/update, lr = {cfg.optim.lr}"
    )


def sweeps(cfg: Config, args: Args) -> dict[str, tuple[str, dict[str, Config]]]:
    """Fig. 4's and Fig. 5's configs, by figure: ``(label, {value: config})``, every one validated
    (a :class:`ConfigError` in one line) before anything is run."""
    vary = {
        "4": ("gamma", args.gammas, lambda v: replace(cfg, estimator=replace(cfg.estimator, gamma=v))),
        "5": ("sigma", args.sigmas, lambda v: replace(cfg, policy=replace(cfg.policy, sigma=[v, v]))),
    }
    return {
        fig: (label, {f"{v:g}": make(v) for v in values})
        for fig, (label, values, make) in vary.items()
        if fig in args.figs
    }


def make_figures(cfg: Config, args: Args, out: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run what ``args.figs`` need, write the PNGs and ``figures.json`` in ``out``; return the data."""
    optimum = -cfg.env.bias_deg
    data: dict[str, Any] = {"config": _describe(cfg), "optimum_deg": optimum}
    t0 = time.perf_counter()

    def run(c: Config, what: str) -> Curves:
        t = time.perf_counter()
        curves = learning_curves(c)
        log(f"{what}: {time.perf_counter() - t:.1f} s")
        return curves

    for fig, (label, configs) in sweeps(cfg, args).items():
        records = {
            value: curve_record(run(c, f"fig {fig}, {label} = {value}"), optimum)
            for value, c in configs.items()
        }
        title = f"Fig. {fig}: effect of {label} ({_describe(cfg)})"
        save_png(sweep_figure(records, label, title, optimum), out / f"fig{fig}.png")
        data[f"fig{fig}"] = records
    if "6" in args.figs or "7" in args.figs:
        c = run(cfg, "figs 6-7, the paper's parameters")
        rec = curve_record(c, optimum)
        k = min(5, c.theta_deg.shape[1])
        params = f"gamma {cfg.estimator.gamma}, lr {cfg.optim.lr}, sigma {cfg.policy.sigma[0]}"
        if "6" in args.figs:
            title = f"Fig. 6: theta converges to {optimum:g} deg ({params})"
            save_png(
                single_figure(rec, "theta_deg", "theta (deg)", title, optimum, c.theta_deg[:, :k]),
                out / "fig6.png",
            )
        if "7" in args.figs:
            title = f"Fig. 7: the gradient estimate g ({params})"
            save_png(single_figure(rec, "grad", "g (1/rad)", title, 0.0, c.grad[:, :k]), out / "fig7.png")
        data["fig6_7"] = rec
    data["wall_s"] = time.perf_counter() - t0
    write_json_atomic(out / "figures.json", data)
    return data


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cfg = compose_training(args.overrides)
        sweeps(cfg, args)  # every swept value checked before the directory is claimed
    except ConfigError as err:
        fail(str(err))
    torch.set_num_threads(args.threads)
    try:  # the run-directory contract (torchcoadapt.records.rundir); a figures folder is shared: no marker
        with claim_run(
            args.out or default_out("figures"),
            app="figures",
            key="--out",
            mark=False,
            unique=args.out is None,
        ) as run:
            run.accept()
            out = run.path
            print(f"figures {', '.join(args.figs)} -> {out} ({_describe(cfg)})")
            data = make_figures(cfg, args, out)
    except RunDirError as err:
        fail(str(err))
    for name in sorted(p.name for p in out.glob("fig*.png")):
        print(out / name)
    print(f"done in {data['wall_s']:.1f} s")
    if "fig6_7" in data:
        print(json.dumps({k: v for k, v in data["fig6_7"].items() if not isinstance(v, dict | list)}))
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("figures", main))
