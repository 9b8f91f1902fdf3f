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

Options (``--option value`` or ``key=value``): ``session`` (required: the file, or the play run's
directory holding it), ``out``, ``block`` (trials per early / late block, default 10),
``heading_steps`` (default 5). Only valid session files are read: a truncated last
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

from torchcoadapt.config.compose import (
    ArgumentParser,
    directory_option,
    fail,
    freeze_imports,
    int_option,
    plural,
)
from torchcoadapt.config.schedule import blocks_of_trials, shade_blocks
from torchcoadapt.model.task import signed_angle
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.records.session import Session, SessionError, SessionWarning, Trial, read_session
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.plotting import pyplot, save_png

DEFAULTS = {"block": 10, "heading_steps": 5}
"""The defaults of the integer options."""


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


def _theta_figure(session: Session, heading: list[float], block: int, heading_steps: int, path: Path) -> None:
    """theta over trials (the optimum, the updates, a schedule's blocks) and the heading error."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    trials = session.trials
    bias = float(session.env["bias_deg"])
    index = [tr.index + 1 for tr in trials]  # 1-based trial numbers
    adapt = bool(session.config.get("play", {}).get("adapt", True))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    # theta during each trial, then after the last update (at the next trial's place)
    ax1.step([*index, index[-1] + 1], [*(tr.theta_deg for tr in trials), final_theta_deg(session)],
             where="post", label="theta (machine)")  # fmt: skip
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
    save_png(fig, path, dpi=110)


def _reach_figure(trials: list[Trial], block: int, path: Path) -> None:
    """Reach time and steps per trial, with their moving means and the targets missed."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    index = [tr.index + 1 for tr in trials]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    missed = [i for i, tr in zip(index, trials, strict=True) if not tr.reached]
    for ax, values, label in (
        (ax1, [tr.reach_s for tr in trials], "reach time (s)"),
        (ax2, [float(tr.steps) for tr in trials], "steps"),
    ):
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
    save_png(fig, path, dpi=110)


def _paths_figure(env: dict[str, Any], early: list[Trial], late: list[Trial], path: Path) -> None:
    """The paths of the first and the last trials, on the screen and normalised."""
    plt = pyplot()
    screen = float(env["screen"])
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
    save_png(fig, path, dpi=110)


def _numbers(session: Session, heading: list[float], block: int, heading_steps: int) -> dict[str, Any]:
    """What ``analysis.json`` holds."""
    trials = session.trials
    early, late = _blocks(trials, block)
    blocks = blocks_of_trials([tr.block for tr in trials], [tr.distortion for tr in trials])
    return {
        "session": str(session.path),
        "trials": len(trials),
        "updates": len(session.updates),
        "adapt": bool(session.config.get("play", {}).get("adapt", True)),
        "ended": session.end["reason"] if session.end else None,
        "optimum_deg": -float(session.env["bias_deg"]),
        "theta_deg_first": trials[0].theta_deg,
        "theta_deg_last": trials[-1].theta_deg,  # during the last trial
        "theta_deg_final": final_theta_deg(session),  # after the last update: the session's final theta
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


def analyze(
    session: Session | Path | str, out: Path | str | None = None, *, block: int = 10, heading_steps: int = 5
) -> dict[str, Any]:
    """Write the figures and ``analysis.json`` of a session into ``out``; return the numbers."""
    if not isinstance(session, Session):
        session = read_session(session)
    trials = session.trials
    if not trials:
        raise SessionError(f"{session.path}: the session holds no completed trial")
    out = Path(out) if out is not None else session.path.parent / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    heading = [heading_error_deg(tr, heading_steps) for tr in trials]
    early, late = _blocks(trials, block)
    _theta_figure(session, heading, block, heading_steps, out / "theta.png")
    _reach_figure(trials, block, out / "reach_times.png")
    _paths_figure(session.env, early, late, out / "paths.png")
    numbers = _numbers(session, heading, block, heading_steps)
    write_json_atomic(out / "analysis.json", numbers)
    return numbers


def build_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="python -m torchcoadapt.analyze",
        description="Draw a recorded session (play's session.jsonl).\n\n"
        + (__doc__ or "").split("\n\n", 1)[1].split("\n\nOptions")[0].replace("``", "").replace("**", ""),
        epilog="The options can be written key=value too (session=PATH out=DIR block=20). Only valid"
        " session files are read: a truncated last line is skipped with a warning; a foreign or"
        " corrupt file is refused in one line (exit 2).",
        examples=[
            "python -m torchcoadapt.analyze session=outputs/play/<date>/<time>/session.jsonl",
            "python -m torchcoadapt.analyze outputs/play/<date>/<time> out=outputs/analysis block=20",
        ],
    )
    p.add_argument("session_arg", nargs="?", metavar="SESSION", help="the same as --session")
    p.add_argument("--session", help="(required) a session.jsonl, or the play run's directory holding one")
    p.add_argument(
        "--out", type=directory_option("out"), help="output directory (default: analysis/ beside it)"
    )
    p.add_argument("--block", type=int_option("block", 1), default=DEFAULTS["block"], help="trials per block")
    p.add_argument(
        "--heading-steps",
        type=int_option("heading_steps", 1),
        default=DEFAULTS["heading_steps"],
        help="steps of a trial's heading error",
    )
    return p


def session_file(given: str) -> Path:
    """The session file ``session=`` names: the file itself, or ``session.jsonl`` in a directory
    (a play run's); a directory without one is refused in one line."""
    path = Path(given)
    if path.is_dir():
        if (path / "session.jsonl").is_file():
            return path / "session.jsonl"
        fail(
            f"session={given} is a directory without a session.jsonl: give a play run's session.jsonl"
            " or the directory that holds it"
        )
    return path


def parse_args(argv: Sequence[str] | None) -> dict[str, Any]:
    """The options as a dict (``session``, ``out``, ``block``, ``heading_steps``); a refusal exits in
    one line (status 2)."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    if ns.session_arg and "=" in ns.session_arg and not Path(ns.session_arg).exists():
        parser.error(f"unrecognized arguments: {ns.session_arg}")  # a mistyped key=value, with the closest
    given = ns.session or ns.session_arg
    if given is None:
        parser.error("session=<path> is required: a session.jsonl, or the play run's directory holding one")
    return {
        "session": session_file(given),
        "out": ns.out,
        "block": ns.block,
        "heading_steps": ns.heading_steps,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SessionWarning)
        try:
            session = read_session(args["session"])
        except SessionError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    out = Path(args.get("out") or session.path.parent / "analysis")
    try:  # the run-directory contract (torchcoadapt.records.rundir): claimed, or refused in one line
        with claim_run(out, app="analyze", key="out") as run:
            if not session.trials:
                raise SessionError(f"{session.path}: the session holds no completed trial")
            run.accept()
            numbers = analyze(
                session,
                run.path,
                block=args.get("block", DEFAULTS["block"]),
                heading_steps=args.get("heading_steps", DEFAULTS["heading_steps"]),
            )
    except (SessionError, RunDirError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # out= under a file, a read-only or full disk
        print(
            f"error: cannot write the analysis ({err.strerror or err}): {err.filename or ''}", file=sys.stderr
        )
        return 2
    print(
        f"{plural(numbers['trials'], 'trial')}, {plural(numbers['updates'], 'update')}; "
        f"theta {numbers['theta_deg_first']:+.2f} -> {numbers['theta_deg_final']:+.2f} deg "
        f"(optimum {numbers['optimum_deg']:+.1f}); figures in {out}"
    )
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("analyze", main))
