"""Draw theta over updates from a run's ``summary.json``.

``python -m torchcoadapt.plots <run dir> [--out theta.png]``: the mean over learners and a band of
one standard deviation across them from update 0 (the start ``theta0``), with the optimum
``-bias`` as a dashed line (per update under a schedule, whose blocks are shaded).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from torchcoadapt.config.compose import ArgumentParser, fail, freeze_imports
from torchcoadapt.config.schedule import shade_blocks
from torchcoadapt.records.documents import DocumentError, read_summary
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import owner


def theta_figure(summary: dict[str, Any]) -> Any:
    """The theta-over-updates figure of ``summary``: from update 0 (``theta0``) when it is recorded."""
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np
    from matplotlib import pyplot as plt
    from matplotlib.ticker import MaxNLocator

    mean = np.asarray(summary["curves"]["theta_deg_mean"])  # (U,) after updates 1..U
    std = np.asarray(summary["curves"]["theta_deg_std"])
    u = np.arange(1, len(mean) + 1)
    if "theta0_deg" in summary:  # every learner starts at theta0: update 0, no spread
        u, mean, std = np.r_[0, u], np.r_[summary["theta0_deg"], mean], np.r_[0.0, std]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.fill_between(u, mean - std, mean + std, alpha=0.3, label="± 1 s.d. across learners")
    ax.plot(u, mean, label=f"mean of {summary['population']} learners")
    if "schedule/bias_deg" in summary["curves"]:  # a schedule: the optimum of each update's twist
        shade_blocks(ax, summary.get("blocks", []))
        optimum = -np.asarray(summary["curves"]["schedule/bias_deg"])  # (U,) during updates 1..U
        ax.plot(np.arange(1, len(optimum) + 1), optimum, ls="--", color="k", lw=1, label="optimum -bias")
    else:
        ax.axhline(summary["optimum_deg"], ls="--", color="k", lw=1, label="optimum -bias")
    ax.set(xlabel="update", ylabel="theta (deg)", title="theta converges to undo the twist")
    ax.legend(loc="upper right", fontsize=8)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # updates are whole numbers
    fig.tight_layout()
    return fig


def checked(summary: dict[str, Any], path: Path | str = "summary.json") -> dict[str, Any]:
    """``summary`` if it holds what :func:`theta_figure` draws besides its curves (the optimum, a
    start that is a number), else :class:`DocumentError`."""
    if "schedule/bias_deg" not in summary["curves"] and "optimum_deg" not in summary:
        raise DocumentError(
            f"{path}: the summary has no 'optimum_deg' (a training run's summary was expected)"
        )
    start = summary.get("theta0_deg", 0.0)
    if isinstance(start, bool) or not isinstance(start, int | float) or not math.isfinite(start):
        raise DocumentError(f"{path}: theta0_deg should be a finite number, got {str(start)[:40]!r}")
    return summary


def plot_theta(summary: dict[str, Any], out: Path) -> Path:
    """Write the theta-over-updates figure of ``summary`` to ``out`` (PNG)."""
    from matplotlib import pyplot as plt

    fig = theta_figure(summary)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m torchcoadapt.plots",
        description=__doc__,
        examples=[
            "python -m torchcoadapt.plots outputs/<date>/<time>",
            "python -m torchcoadapt.plots outputs/<date>/<time> --out docs/theta.png   # redraw the README's",
        ],
    )
    parser.add_argument("run_dir", type=Path, help="a run directory holding summary.json")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="the PNG file to write (default: <run dir>/theta.png); a directory is refused",
    )
    args = parser.parse_args(argv)
    path = args.run_dir / "summary.json"
    out = args.out or args.run_dir / "theta.png"
    if out.is_dir() or out.suffix.lower() != ".png":  # checked before any work
        fail(f"--out {out} is not allowed: --out must name a .png file (not a directory)")
    if out.parent.exists() and not out.parent.is_dir():
        fail(f"--out {out} is not allowed: {out.parent} is a file, not a directory")
    holder = owner(out.parent) if out.parent.is_dir() else None
    if holder not in (None, "train"):  # beside a training run's summary (the default), or among figures
        fail(
            f"--out {out} is not allowed: {out.parent} holds a {holder} run; plots writes into no "
            "other app's run"
        )
    try:
        summary = read_summary(path, require=("population",), curves=("theta_deg_mean", "theta_deg_std"))
        summary = checked(summary, path)
        out = plot_theta(summary, out)
    except DocumentError as err:
        fail(str(err))
    except OSError as err:
        fail(f"cannot write {out} ({err.strerror or err})")
    print(out)
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("plots", main))
