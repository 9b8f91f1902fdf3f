"""What a fit writes: ``fit.json``, the figures and the one-screen summary, each atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from torchcoadapt.records.durable import write_atomic
from torchcoadapt.studies.plotting import pyplot, save_png

APP = "torchcoadapt.fit"
"""``fit.json``'s ``app``: how a later fit knows a folder as an earlier fit's."""
FILES = ("fit.json", "summary.txt", "fit.png", "residuals.png", "recommendation.png")
"""Everything a fit writes into its folder (a later fit replaces these and nothing else)."""


def _clean(obj: Any) -> Any:
    """JSON-ready: non-finite floats as null (JSON has no NaN or Infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def write_json(path: Path, data: dict[str, Any]) -> None:
    write_atomic(path, (json.dumps(_clean(data), indent=2, allow_nan=False) + "\n").encode())


def save_figure(fig: Any, path: Path) -> None:
    """Save ``fig`` as a PNG atomically (:func:`~torchcoadapt.studies.plotting.save_png`), then close it."""
    save_png(fig, path, dpi=110)


def figures(out: Path, observed: dict[str, Any], rec: dict[str, Any] | None) -> list[str]:
    """``fit.png`` (observed hand directions against the chosen model's one-step predictions with
    their 95 % band), ``residuals.png`` and ``recommendation.png`` (the predicted co-adaptation
    curves beside the person's observed one)."""
    plt = pyplot()
    written = [_fit_figure(plt, out, observed), _residuals_figure(plt, out, observed)]
    if rec is not None:
        written.append(_recommendation_figure(plt, out, observed, rec))
    return written


def _fit_figure(plt: Any, out: Path, observed: dict[str, Any]) -> str:
    n = observed["trial"]
    y, mean, sd = observed["y"], observed["mean"], observed["sd"]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.fill_between(n, mean - 1.96 * sd, mean + 1.96 * sd, color="C0", alpha=0.2, label="95 % band")
    ax.plot(n, y, ".", ms=3, color="0.4", label="hand direction (observed)")
    ax.plot(n, mean, color="C0", lw=1.2, label=f"{observed['model']}: one-step prediction")
    ax.plot(n, observed["perturbation"], color="C3", lw=0.8, ls="--", label="rotation shown (bias + theta)")
    ax.set(xlabel="trial", ylabel="degrees", title="hand direction relative to the target")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    save_figure(fig, out / "fit.png")
    return "fit.png"


def _residuals_figure(plt: Any, out: Path, observed: dict[str, Any]) -> str:
    n, y, mean, sd = observed["trial"], observed["y"], observed["mean"], observed["sd"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
    z = (y - mean) / sd
    a1.plot(n, z, ".", ms=3)
    a1.axhline(0, color="k", lw=0.8)
    a1.set(xlabel="trial", ylabel="standardised innovation", title="residuals")
    finite = z[torch.isfinite(z)]
    a2.hist(finite.numpy(), bins=30, density=True, color="0.6")
    grid = torch.linspace(-4, 4, 200)
    a2.plot(grid, torch.exp(-0.5 * grid**2) / math.sqrt(2 * math.pi), color="C0", label="N(0, 1)")
    a2.set(xlabel="standardised innovation", title="their distribution")
    a2.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "residuals.png")
    return "residuals.png"


def _recommendation_figure(plt: Any, out: Path, observed: dict[str, Any], rec: dict[str, Any]) -> str:
    n = observed["trial"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    a1.plot(n, observed["e"], ".", ms=3, color="0.5", label="seen error (observed)")
    k = 10
    smooth = torch.tensor([float(observed["e"][max(0, i - k + 1) : i + 1].mean()) for i in range(len(n))])
    a1.plot(n, smooth, color="k", lw=1.2, label=f"its moving mean of {k}")
    a1.axhline(rec["level_deg"], color="C2", ls=":", lw=1)
    a1.axhline(-rec["level_deg"], color="C2", ls=":", lw=1)
    a1.set(xlabel="trial", ylabel="residual (degrees)", title=f"the person, lr {rec['session_lr']:g}")
    a1.legend(fontsize=7)
    grid = rec["_grid"]
    for key, style in (("_simulation_residual", "-"), ("_theory_residual", "--")):
        res = rec[key]  # (L, D, T)
        every = rec["trials_per_update"] if key == "_simulation_residual" else 1
        t = torch.arange(1, res.shape[-1] + 1) * every
        rates = [(rec["session_lr"], "C0", "session's")]
        if rec["optim_lr"] != rec["session_lr"]:
            rates.append((rec["optim_lr"], "C1", "recommended"))
        for lr, colour, who in rates:
            if lr is None or lr <= 0:
                continue
            i = min(range(len(grid)), key=lambda j: abs(math.log(grid[j] / lr)))
            r = res[i].clamp(-1e3, 1e3)
            med = r.mean(0)
            name = "simulated" if key == "_simulation_residual" else "theory"
            a2.plot(t, med, style, color=colour, lw=1.2, label=f"{name}, {who} lr {grid[i]:.3g}")
            if key == "_simulation_residual":
                lo, hi = r.quantile(0.1, 0), r.quantile(0.9, 0)
                a2.fill_between(t, lo, hi, color=colour, alpha=0.15)
    a2.axhline(rec["level_deg"], color="C2", ls=":", lw=1)
    a2.axhline(-rec["level_deg"], color="C2", ls=":", lw=1)
    a2.set(xlabel="trial", title="predicted for the fitted population (mean, 10-90 %)")
    a2.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "recommendation.png")
    return "recommendation.png"


def summary(result: dict[str, Any]) -> str:
    """The one-screen text summary."""
    lines = [
        f"fit of {result['source']}: {result['participants']} participant(s), {result['n_trials']} trials"
    ]
    lines.append(f"observable: {result['observable']}")
    lines.append("")
    lines.append(f"{'model':<18}{'k':>3}{'loglik':>11}{'AIC':>10}{'BIC':>10}  params (95 % Wald CI)")
    for name, m in result["models"].items():
        mark = "*" if name == result["chosen"] else " "
        lines.append(f"{mark}{name:<17}{m['k']:>3}{m['loglik']:>11.2f}{m['aic']:>10.2f}{m['bic']:>10.2f}")
        for key in m["free"]:
            lo, hi = m["ci95"][key]
            ci = "[   n/a   ]" if lo is None else f"[{lo:.4g}, {hi:.4g}]"
            lines.append(f"{'':<22}{key:<14}{m['params'][key]:>10.4g}  {ci}")
        for w in m.get("warnings", []):
            lines.append(f"{'':<22}warning: {w}")
    ev = result["evidence"]
    lines.append("")
    lines.append(
        f"chosen: {result['chosen']} (lowest BIC; BIC weight {ev['bic_weight'][result['chosen']]:.3f}; "
        + ", ".join(f"dBIC {k} {v:+.1f}" for k, v in ev["delta_bic"].items() if k != result["chosen"])
        + ")"
    )
    boot = result.get("bootstrap")
    if boot:
        lines.append(f"bootstrap: {boot['draws']} draws; percentile 95 % intervals:")
        m = result["models"][result["chosen"]]
        for key in m["free"]:
            lo, hi = boot["ci95"][key]
            lines.append(f"{'':<22}{key:<14}[{lo:.4g}, {hi:.4g}]  bias {boot['bias'][key]:+.3g}")
    rec = result.get("recommendation")
    if rec and "level_deg" not in rec:  # recommend=false: nothing was simulated
        lines += ["", f"recommendation: {rec['by']}"]
    elif rec:
        lines.append("")
        lr = rec["optim_lr"]
        lines.append(
            f"recommendation: optim.lr={lr:.4g} (by simulation; the linear theory says "
            f"{_num(rec['theory_optim_lr'])}): "
            + (
                f"brings the mean residual under {rec['level_deg']:g} deg in the fewest trials"
                if rec.get("reached_level")
                else f"no rate brings the mean residual under {rec['level_deg']:g} deg; this one ends closest"
            )
            + f", pairs stable with probability >= {rec['stable']:g}"
            if lr is not None
            else "recommendation: no rate on the grid met the level and the stability asked for"
        )
        if rec.get("train_command"):
            lines.append(f"  {rec['train_command']}")
    for w in result.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def _num(v: float | None) -> str:
    return "none" if v is None else f"{v:.4g}"
