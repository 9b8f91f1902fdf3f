"""Draw a recorded session: ``python -m torchcoadapt.analyze session=<session.jsonl>``.

Writes into ``out`` (default: ``analysis/`` beside the session file):

- ``theta.png``: the machine's ``theta`` over trials (with the optimum ``-bias_deg``; a schedule's
  blocks shaded, error-clamp blocks hatched) and the
  **heading error** of each trial: the mean signed angle from the direction to the target to the
  object's motion over its first ``heading_steps`` steps (0 when the twist is undone);
- ``reach_times.png``: wall-clock reach time and steps per trial, with a moving mean over ``block``;
- ``paths.png``: the paths of the first and the last ``block`` trials, on the screen and
  normalised (start at 0, target at (1, 0));
- ``analysis.json``: the numbers behind the figures; ``theta_deg_final`` is the session's final
  ``theta``, after the update that followed the last trial (the value ``play`` reports).

Options (``key=value``): ``session`` (required), ``out``, ``block`` (trials per early / late block,
default 10), ``heading_steps`` (default 5). Only valid session files are read: a truncated last
line is skipped with a warning; a foreign or corrupt file is refused with a message and exit 2.
"""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.config.compose import freeze_imports, help_page, plural, wants_help
from torchcoadapt.config.schedule import blocks_of_trials, shade_blocks
from torchcoadapt.config.schema import did_you_mean
from torchcoadapt.model.task import signed_angle
from torchcoadapt.records.session import Session, SessionError, SessionWarning, Trial, read_session
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.plotting import save_png

DEFAULTS = {"block": 10, "heading_steps": 5}
"""The defaults of the integer options."""
USAGE = (
    "usage: python -m torchcoadapt.analyze session=<session.jsonl> [out=<dir>] [block=10] [heading_steps=5]"
)


def heading_error_deg(trial: Trial, steps: int = 5) -> float:
    """The mean, over the first ``min(steps, T)`` steps that moved, of the signed angle (degrees)
    from the direction to the target, as seen before the step, to the object's motion in that step.

    0 when the screen motion goes straight at the target; about ``-(bias_deg + theta)`` for a person
    who aims straight at it. nan for a trial without motion.
    """
    n = min(steps, trial.steps)
    moved = trial.pos[1 : n + 1] - trial.pos[:n]  # (n, 2)
    seen = trial.target[None] - trial.pos[:n]  # (n, 2)
    moving = torch.linalg.vector_norm(moved, dim=-1) > 0  # (n,)
    if not bool(moving.any()):
        return math.nan
    return math.degrees(float(signed_angle(moved[moving], seen[moving]).mean()))


def final_theta_deg(session: Session) -> float:
    """The machine's theta at the end of the session: after the update that followed the last
    trial, when one did (what ``play`` reports), else during the last trial."""
    last = session.trials[-1]
    after = [u for u in session.updates if u["after_trial"] >= last.index]
    return float(after[-1]["theta_deg"]) if after else last.theta_deg


def normalised_path(trial: Trial) -> Tensor:
    """The path (T + 1, 2) moved to start at 0, turned and scaled so that the target is at (1, 0)."""
    d = trial.target - trial.start  # (2,)
    length = float(torch.linalg.vector_norm(d))
    c, s = float(d[0]) / length, float(d[1]) / length
    q = trial.pos - trial.start  # (T + 1, 2)
    return torch.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1]], -1) / length


def _blocks(trials: list[Trial], block: int) -> tuple[list[Trial], list[Trial]]:
    """The first and the last ``block`` trials (each half of them when there are fewer than 2 blocks)."""
    k = min(block, max(1, len(trials) // 2))
    return trials[:k], trials[-k:]


def _mean(values: Sequence[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def _moving_mean(values: Sequence[float], window: int) -> list[float]:
    out = []
    for i in range(len(values)):
        part = [v for v in values[max(0, i - window + 1) : i + 1] if math.isfinite(v)]
        out.append(sum(part) / len(part) if part else math.nan)
    return out


def analyze(
    session: Session | Path | str, out: Path | str | None = None, *, block: int = 10, heading_steps: int = 5
) -> dict[str, Any]:
    """Write the figures and ``analysis.json`` of a session into ``out``; return the numbers."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.ticker import MaxNLocator

    if not isinstance(session, Session):
        session = read_session(session)
    trials = session.trials
    if not trials:
        raise SessionError(f"{session.path}: the session holds no completed trial")
    out = Path(out) if out is not None else session.path.parent / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    env = session.env
    bias, screen = float(env["bias_deg"]), float(env["screen"])
    index = [tr.index + 1 for tr in trials]  # 1-based trial numbers
    theta = [tr.theta_deg for tr in trials]
    heading = [heading_error_deg(tr, heading_steps) for tr in trials]
    reach = [tr.reach_s for tr in trials]
    steps = [float(tr.steps) for tr in trials]
    adapt = bool(session.config.get("play", {}).get("adapt", True))
    early, late = _blocks(trials, block)

    # theta and heading error over trials
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    final = final_theta_deg(session)
    # theta during each trial, then after the last update (at the next trial's place)
    ax1.step([*index, index[-1] + 1], [*theta, final], where="post", label="theta (machine)")
    ax1.axhline(-bias, color="k", ls="--", lw=1, label=f"optimum {-bias:+.1f} deg")
    for u in session.updates:
        ax1.axvline(u["after_trial"] + 1.5, color="0.85", lw=0.8, zorder=0)
    blocks = blocks_of_trials([tr.block for tr in trials], [tr.distortion for tr in trials])
    if len(blocks) > 1:  # a schedule: its blocks shaded (clamps hatched), in trials
        shade_blocks(ax1, blocks)
        shade_blocks(ax2, blocks, labels=False)
    ax1.set(ylabel="theta (deg)", title=f"machine {'adapting' if adapt else 'frozen'}: theta over trials")
    ax1.legend(loc="best", fontsize=8)
    ax2.plot(index, heading, ".", ms=4, color="0.5", label=f"first {heading_steps} steps")
    ax2.plot(index, _moving_mean(heading, block), lw=1.5, label=f"moving mean of {block}")
    ax2.axhline(0, color="k", ls="--", lw=1)
    ax2.set(
        xlabel="trial",
        ylabel="heading error (deg)",
        title="screen motion minus target direction (first steps)",
    )
    ax2.legend(loc="best", fontsize=8)
    ax2.xaxis.set_major_locator(MaxNLocator(integer=True))  # trials are whole numbers
    fig.tight_layout()
    save_png(fig, out / "theta.png", dpi=110)

    # reach times
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    missed = [i for i, tr in zip(index, trials, strict=True) if not tr.reached]
    for ax, values, label in ((ax1, reach, "reach time (s)"), (ax2, steps, "steps")):
        ax.plot(index, values, ".", ms=4, color="0.5")
        ax.plot(index, _moving_mean(values, block), lw=1.5, label=f"moving mean of {block}")
        if missed:
            ax.plot(missed, [values[index.index(i)] for i in missed], "x", color="r", label="target missed")
        ax.set(ylabel=label)
        ax.legend(loc="best", fontsize=8)
    ax1.set(title="reach time per trial")
    ax2.set(xlabel="trial")
    ax2.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    save_png(fig, out / "reach_times.png", dpi=110)

    # paths early vs late
    fig, axes = plt.subplots(2, 2, figsize=(8, 8))
    for col, (name, group) in enumerate((("first", early), ("last", late))):
        ax = axes[0, col]
        for tr in group:
            line = ax.plot(tr.pos[:, 0], tr.pos[:, 1], lw=1)[0]
            ax.plot(*tr.start.tolist(), "o", ms=3, color=line.get_color())
            ax.add_patch(
                plt.Circle(
                    tuple(tr.target.tolist()), float(env["target_radius"]), fill=False, color=line.get_color()
                )
            )
        ax.set(
            xlim=(0, screen),
            ylim=(0, screen),
            aspect="equal",
            title=f"{name} {len(group)} trials ({group[0].index + 1}-{group[-1].index + 1})",
        )
        ax = axes[1, col]
        for tr in group:
            q = normalised_path(tr)
            ax.plot(q[:, 0], q[:, 1], lw=1)
        ax.plot([0, 1], [0, 0], "k--", lw=0.8)
        ax.plot([1], [0], "o", mfc="none", mec="r", ms=10)
        ax.set(
            xlim=(-0.1, 1.2),
            ylim=(-0.45, 0.45),
            aspect="equal",
            xlabel="along start -> target",
            title=f"{name}: normalised (target at (1, 0))",
        )
    fig.tight_layout()
    save_png(fig, out / "paths.png", dpi=110)

    numbers: dict[str, Any] = {
        "session": str(session.path),
        "trials": len(trials),
        "updates": len(session.updates),
        "adapt": adapt,
        "ended": session.end["reason"] if session.end else None,
        "optimum_deg": -bias,
        "theta_deg_first": theta[0],
        "theta_deg_last": theta[-1],  # during the last trial
        "theta_deg_final": final,  # after the last update: the session's final theta
        "block": len(early),
        "reach_s_first": _mean([tr.reach_s for tr in early]),
        "reach_s_last": _mean([tr.reach_s for tr in late]),
        "steps_first": _mean([float(tr.steps) for tr in early]),
        "steps_last": _mean([float(tr.steps) for tr in late]),
        "heading_error_deg_first": _mean([heading_error_deg(tr, heading_steps) for tr in early]),
        "heading_error_deg_last": _mean([heading_error_deg(tr, heading_steps) for tr in late]),
        "blocks": [
            {**b, "heading_error_deg": _mean(heading[b["start"] : b["end"]])} for b in blocks
        ],  # a schedule's blocks (start, end in trials) with their mean heading error
        "success_rate": sum(tr.reached for tr in trials) / len(trials),
        "warnings": session.warnings,
        "figures": ["theta.png", "reach_times.png", "paths.png"],
    }
    write_json_atomic(out / "analysis.json", numbers)
    return numbers


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    """``key=value`` arguments; raises ValueError with the usage on anything else."""
    allowed = {"session": str, "out": str, "block": int, "heading_steps": int}
    args: dict[str, Any] = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in allowed:
            hint = did_you_mean(key, allowed)
            raise ValueError(f"unknown argument {arg!r}{hint}; allowed keys: {', '.join(allowed)}")
        try:
            args[key] = allowed[key](value)
        except ValueError:
            raise ValueError(f"{key}={value!r} is not allowed: {key} must be an integer >= 1") from None
        if allowed[key] is int and args[key] < 1:
            raise ValueError(f"{key}={value!r} is not allowed: {key} must be an integer >= 1")
    if "session" not in args:
        raise ValueError("session=<path> is required (see --help)")
    return args


def help_text() -> str:
    """``python -m torchcoadapt.analyze --help``."""
    keys = {"session": "(required) a session.jsonl", "out": "<session dir>/analysis", **DEFAULTS}
    examples = (
        "python -m torchcoadapt.analyze session=outputs/play/<date>/<time>/session.jsonl",
        "python -m torchcoadapt.analyze session=<session.jsonl> out=outputs/analysis block=20",
    )
    return help_page(f"{USAGE}\n\n{__doc__}", keys, examples)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if wants_help(argv):
        print(help_text())
        return 0
    try:
        args = parse_args(argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SessionWarning)
        try:
            session = read_session(args["session"])
        except SessionError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    if (given := args.get("out")) and Path(given).exists() and not Path(given).is_dir():
        print(
            f"error: out={given} is a file; out must be a directory (it is created if missing)",
            file=sys.stderr,
        )
        return 2
    try:
        numbers = analyze(
            session,
            args.get("out"),
            block=args.get("block", DEFAULTS["block"]),
            heading_steps=args.get("heading_steps", DEFAULTS["heading_steps"]),
        )
    except SessionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # out= under a file, a read-only or full disk
        print(
            f"error: cannot write the analysis ({err.strerror or err}): {err.filename or ''}", file=sys.stderr
        )
        return 2
    out = Path(args.get("out") or session.path.parent / "analysis")
    print(
        f"{plural(numbers['trials'], 'trial')}, {plural(numbers['updates'], 'update')}; "
        f"theta {numbers['theta_deg_first']:+.2f} -> {numbers['theta_deg_final']:+.2f} deg "
        f"(optimum {numbers['optimum_deg']:+.1f}); figures in {out}"
    )
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(main())
