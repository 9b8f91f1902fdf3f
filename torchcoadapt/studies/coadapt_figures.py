"""The co-adaptation figures: the split of the experiment runs and the maps, drawn from their
``summary.json`` and ``map.json`` (``python -m torchcoadapt.coadapt_figures`` and the map's own
``python -m torchcoadapt.coadapt`` both draw them)."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torchcoadapt.studies.plotting import pyplot, save_png

EXPERIMENTS = ("human_alone", "machine_alone", "both_adaptive", "both_pg", "forgetting_machine")
"""The experiment configs of conf/experiment/, in the order the split figure shows them."""


def _plt() -> Any:
    return pyplot()


def steady_state_deg(run_dir: Path) -> float | None:
    """The adaptive human's analytic fixed point ``r S / (1 + S)`` for a run, from its Hydra config."""
    cfg_path = run_dir / ".hydra" / "config.yaml"
    if not cfg_path.is_file():
        return None
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(cfg_path)
    h = cfg.human
    if h.get("name") != "adaptive" or float(cfg.optim.lr) != 0.0:
        return None
    S = 0.0
    pairs = [(h.a_slow, h.b_slow)] + ([] if h.rates == "one" else [(h.a_fast, h.b_fast)])
    for a, b in pairs:
        if b > 0:
            S += math.inf if a >= 1 else b / (1 - a)
    r = float(cfg.env.bias_deg)
    return r if math.isinf(S) else r * S / (1 + S)


def timeline_of(run_dir: Path) -> str:
    """The ``train.timeline`` a run was made on, from its Hydra config (``batch`` when not recorded)."""
    cfg_path = run_dir / ".hydra" / "config.yaml"
    if not cfg_path.is_file():
        return "batch"
    from omegaconf import OmegaConf

    return str(OmegaConf.load(cfg_path).train.get("timeline", "batch"))


def _suffix(timeline: str) -> str:
    return "" if timeline == "batch" else f"_{timeline}"


def split_figure(runs: dict[str, tuple[dict[str, Any], Path]], path: Path) -> Path:
    """Human, machine and residual compensation per update, one panel per experiment."""
    plt = _plt()
    cols = min(3, len(runs))
    rows = math.ceil(len(runs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.4 * rows), sharey=True, squeeze=False)
    for ax in axes.flat[len(runs) :]:
        ax.axis("off")
    for ax, (name, (s, run_dir)) in zip(axes.flat, runs.items(), strict=False):
        c = s["curves"]
        x = range(1, len(c["task/residual_deg"]) + 1)
        ax.plot(x, c["human/compensation_deg"], label="human", color="tab:orange")
        ax.plot(x, c["machine/compensation_deg"], label="machine (-theta)", color="tab:blue")
        ax.plot(x, c["task/residual_deg"], label="residual", color="tab:gray", lw=0.8)
        ax.axhline(s.get("optimum_deg", -10.0) * -1, color="k", lw=0.5, ls=":")
        ss = steady_state_deg(run_dir)
        if ss is not None:
            ax.axhline(ss, color="tab:orange", lw=0.8, ls="--", label=f"fixed point {ss:.2f}")
        t = s["tail"]
        ax.set_title(
            f"{name}\ntail: human {t['human/compensation_deg']:.2f}, machine "
            f"{t['machine/compensation_deg']:.2f}, res. {t['task/residual_deg']:.2f}",
            fontsize=8,
        )
        ax.set_xlabel("update")
        ax.legend(fontsize=7, loc="center right")
        if max(abs(v) for v in c["task/residual_deg"]) > 3 * abs(s.get("optimum_deg", -10.0)):
            ax.text(0.5, 0.05, "diverged: off the scale", transform=ax.transAxes, ha="center", fontsize=8)
    bias = abs(next(iter(runs.values()))[0].get("optimum_deg", -10.0))
    axes.flat[0].set_ylim(-0.6 * bias, 1.4 * bias)  # shared: a diverged run leaves the frame
    for row in axes:
        row[0].set_ylabel("degrees (mean over learners)")
    first = next(iter(runs.values()))[1]
    fig.suptitle(f"train.timeline={timeline_of(first)}", fontsize=9)
    fig.tight_layout()
    save_png(fig, path, dpi=110)
    return path


def _edges(values: Sequence[float]) -> list[float]:
    """Cell edges on a log axis: geometric midpoints, extended by half a step at both ends."""
    v = [max(x, 1e-6) for x in values]
    if len(v) == 1:
        return [v[0] / 1.5, v[0] * 1.5]
    mids = [math.sqrt(a * b) for a, b in itertools.pairwise(v)]
    return [v[0] ** 2 / mids[0], *mids, v[-1] ** 2 / mids[-1]]


def map_figure(m: dict[str, Any], path: Path) -> Path:
    """Three heatmaps over (human rate, machine lr) with the derived stability boundary drawn over them."""
    import numpy as np

    plt = _plt()
    lrs, rates = m["machine_lr"], m["human_rate"]
    cells = m["cells"]

    def grid(key: str) -> Any:
        return np.array([[np.nan if c[key] is None else c[key] for c in row] for row in cells], dtype=float)

    panels = [
        ("abs_residual_deg", "tail |residual|, deg", "viridis", None),
        ("time_to_compensated", f"updates to {m['compensated']:.0%} compensation", "magma", None),
        ("human_share", "human's final share of the twist", "coolwarm", (0.0, 1.0)),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    xe, ye = _edges(rates), _edges(lrs)
    div = np.array([[c["diverged"] for c in row] for row in cells])
    bx = np.geomspace(xe[0], xe[-1], 200)
    for ax, (key, title, cmap, lim) in zip(axes, panels, strict=True):
        z = grid(key)
        kw = {"vmin": lim[0], "vmax": lim[1]} if lim else {}
        mesh = ax.pcolormesh(xe, ye, z, cmap=cmap, shading="flat", **kw)
        fig.colorbar(mesh, ax=ax)
        for i, lr in enumerate(lrs):
            for j, rate in enumerate(rates):
                if div[i, j]:
                    ax.text(rate, lr, "x", ha="center", va="center", color="red", fontsize=12, weight="bold")
                elif not math.isnan(z[i, j]):
                    fmt = "{:.0f}" if key == "time_to_compensated" else "{:.2f}"
                    ax.text(rate, lr, fmt.format(z[i, j]), ha="center", va="center", fontsize=6, color="w")
        G = m["loop_gain_G"]
        if "boundary_curve" in m:  # the map's own timeline's boundary (coadapt_theory)
            bx = np.array(m["boundary_curve"]["human_rate"], dtype=float)
            values = m["boundary_curve"]["machine_lr"]
            alpha = np.array([np.nan if v is None else v for v in values], dtype=float)
        else:
            if m["human"] == "pg":
                h = bx * G / (2 - (1 - m["human_retention_A"]))
            else:
                h = bx / (1 + m["human_retention_A"])
            d = m["machine_decay"]
            alpha = (1 - h) * (2 - d) / (G * (1 - d))
        ok = np.isfinite(alpha) & (alpha > 0)
        ax.plot(bx[ok], alpha[ok], color="red", lw=1.5, label="derived boundary")
        ax.set(xscale="log", yscale="log", xlim=(xe[0], xe[-1]), ylim=(ye[0], ye[-1]), title=title)
        ax.set_xlabel(f"human rate ({m['human_rate_means']})")
        ax.set_ylabel("machine learning rate alpha")
        ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(
        f"human={m['human']}, timeline={m.get('timeline', 'batch')}: {m['learners_per_cell']} pairs "
        f"per cell, {m['updates']} updates of "
        f"{m['trials_per_update']} trials; x: diverged (|residual| > {m['divergence_deg']:g} deg); "
        f"G = {G:.2f}" + (f" at N = {m['loop_gain_of']['N']}" if "loop_gain_of" in m else ""),
        fontsize=9,
    )
    fig.tight_layout()
    save_png(fig, path, dpi=110)
    return path


def make_figures(
    runs: Mapping[str, Path], figures_dir: Path, maps: Sequence[Path] = (), *, timeline: str = "batch"
) -> list[Path]:
    """Write the split figure of the experiment ``runs`` (name -> run directory, in
    :data:`EXPERIMENTS`' order) and one figure per map (``map.json`` paths); the paths written."""
    figures_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    loaded = {
        name: (json.loads((runs[name] / "summary.json").read_text()), runs[name])
        for name in EXPERIMENTS
        if name in runs
    }
    if loaded:
        written.append(split_figure(loaded, figures_dir / f"coadapt_split{_suffix(timeline)}.png"))
    for path in maps:
        m = json.loads(Path(path).read_text())
        name = f"coadapt_{map_name(Path(path))}{_suffix(m.get('timeline', 'batch'))}.png"
        written.append(map_figure(m, figures_dir / name))
    return written


def map_name(map_json: Path) -> str:
    """``map_<human>``: the directory a map's run lives in (``.../map_<human>/<date>/<time>/map.json``,
    or ``.../map_<human>/map.json``)."""
    return next((p.name for p in map_json.parents if p.name.startswith("map_")), map_json.parent.name)
