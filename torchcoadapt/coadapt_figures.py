"""The co-adaptation figures: ``python -m torchcoadapt.coadapt_figures [--runs DIR] [--out DIR]``.

Takes the latest full run of each co-adaptation experiment (``human_alone``, ``machine_alone``,
``both_adaptive``, ``both_pg``, ``forgetting_machine``: ``python -m torchcoadapt.train
experiment=<name>``, each into a directory of its own below ``outputs/<name>/``) made on each
``train.timeline`` (batch, person; ``--timeline`` picks one), and the latest full map of each human
(``map_<human>/``: ``python -m torchcoadapt.coadapt``), says which runs it used, writes
``coadapt_*.png`` into ``--out`` (default ``outputs/coadapt/figures``; the figures of
docs/coadaptation.md: ``--out docs/figures``), with the suffix ``_person`` for runs on a person's
clock, and prints the experiments' tails beside the theory's fixed points. Smoke runs
(``debug=smoke``) are left aside unless ``--smoke`` asks for them; with no full run at all, it
refuses in one line. A missing experiment is skipped with a note.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import ArgumentParser, fail, freeze_imports, plural
from torchcoadapt.config.schema import register, to_config
from torchcoadapt.records.entry import run_app
from torchcoadapt.studies.coadapt_figures import EXPERIMENTS, make_figures
from torchcoadapt.studies.runs import Gathered, Run, latest_full
from torchcoadapt.studies.theory import fixed_point, loop_gain_of, loop_states


def _compose(overrides: list[str]) -> Any:
    """The config ``python -m torchcoadapt.train <overrides>`` saw (re-composed from its overrides)."""
    from hydra import compose, initialize_config_dir

    keep = [o for o in overrides if not o.startswith(("hydra.", "log."))]
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=keep)


def _row(run: Run, G: float | None) -> str:
    """One experiment's row: its tail beside the noiseless linearised loop's fixed point, with the
    loop gain ``G`` given, else the one the run's estimator and baseline have at its own N
    (:func:`~torchcoadapt.studies.theory.loop_gain_of`)."""
    s = run.summary()
    t = s["tail"]
    fp = ""
    if run.overrides or (run.path / ".hydra" / "overrides.yaml").is_file():
        cfg = to_config(_compose(list(run.overrides)))
        g = loop_gain_of(cfg)[0] if G is None else G
        f = fixed_point(loop_states(cfg, g), cfg.env.bias_deg)
        fp = f"{f['human']:.2f} / {f['machine']:.2f} / {f['residual']:.2f} (G = {g:.2f})"
    smoke = " (smoke)" if run.smoke else ""
    return (
        f"| {run.experiment}{smoke} | {s['updates']} | {t['human/compensation_deg']:.2f} | "
        f"{t['machine/compensation_deg']:.2f} | {t['task/residual_deg']:.2f} | {fp} |"
    )


def report(runs: dict[str, Run], G: float | None = None) -> str:
    """A markdown table: each experiment's tail (last 10 % of updates, mean over learners) beside
    the noiseless linearised loop's fixed point (:func:`torchcoadapt.studies.theory.fixed_point`),
    with ``G``, or by default the loop gain each run has at its own N."""
    register()
    which = "G at each run's N" if G is None else f"G = {G:.2f}"
    lines = [
        "| experiment | updates | human (deg) | machine (deg) | residual (deg) "
        f"| fixed point h / m / e ({which}) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    lines += [_row(runs[name], G) for name in EXPERIMENTS if name in runs]
    return "\n".join(lines)


def map_names(root: Path) -> list[str]:
    """The maps' directory names (``map_<human>``) at most three floors below ``root``."""
    return sorted({d.name for pattern in ("map_*", "*/map_*", "*/*/map_*") for d in root.glob(pattern)})


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = ArgumentParser(
        prog="python -m torchcoadapt.coadapt_figures",
        description=(__doc__ or "").split("\n\n")[0],
        examples=[
            "python -m torchcoadapt.coadapt_figures",
            "python -m torchcoadapt.coadapt_figures --out docs/figures  # redraws the docs' figures",
            "python -m torchcoadapt.coadapt_figures --timeline person",
            "python -m torchcoadapt.coadapt_figures --smoke  # after the debug=smoke runs",
        ],
    )
    parser.add_argument("runs_dir", nargs="?", type=Path, help="the same as --runs", metavar="RUNS_DIR")
    parser.add_argument("figures_dir", nargs="?", type=Path, help="the same as --out", metavar="FIGURES_DIR")
    parser.add_argument("--runs", type=Path, default=Path("outputs"), help="where the runs and maps are")
    parser.add_argument("--out", type=Path, default=Path("outputs/coadapt/figures"), help="the figures")
    parser.add_argument(
        "--timeline",
        choices=["batch", "person"],
        default=None,
        help="train.timeline of the runs (default: each that has runs; RUNS_DIR's name when it is one)",
    )
    parser.add_argument("--smoke", action="store_true", help="take smoke runs (debug=smoke) too")
    args = parser.parse_args(argv)
    args.runs = args.runs_dir or args.runs
    args.out = args.figures_dir or args.out
    if args.timeline is None and args.runs.name in ("batch", "person"):  # an older layout's RUNS_DIR
        args.timeline = args.runs.name
    if not args.runs.is_dir():
        fail(f"--runs {args.runs} is not a directory: give the directory the runs are under")
    return args


def _said(what: str, found: Gathered, smoke: bool) -> None:
    for line in found.lines():
        print(f"  {what} {line}")
    for name in found.missing:
        aside = found.smoke_skipped.get(name, 0)
        note = (
            f"; {aside} smoke run{'s' if aside != 1 else ''} left aside (--smoke takes them)" if aside else ""
        )
        print(f"  {what} {name}: none{'' if smoke else ' full'}{note}")


def _draw(args: argparse.Namespace, timeline: str, runs: Gathered, maps: Gathered) -> None:
    """One timeline's figures and table, after the runs it used."""
    print(f"runs used (train.timeline={timeline}{', smoke runs included' if args.smoke else ''}):")
    _said("experiment", runs, args.smoke)
    _said("map", maps, args.smoke)
    map_files = [run.path / "map.json" for run in maps.runs.values()]
    paths = {name: run.path for name, run in runs.runs.items()}
    for path in make_figures(paths, args.out, map_files, timeline=timeline):
        print(f"wrote {path}")
    if runs.runs:
        print(report(runs.runs))  # each fixed point with the G of its run's own N


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    found = {}
    for timeline in [args.timeline] if args.timeline else ["batch", "person"]:
        runs = latest_full(args.runs, EXPERIMENTS, timeline=timeline, smoke=args.smoke)
        maps = latest_full(
            args.runs, map_names(args.runs), timeline=timeline, smoke=args.smoke, marker="map.json"
        )
        found[timeline] = (runs, maps)
    drawn = {t: rm for t, rm in found.items() if rm[0].runs or rm[1].runs}
    if not drawn:
        aside = sum(sum(g.smoke_skipped.values()) for rm in found.values() for g in rm)
        on = " or ".join(found)
        fail(
            f"no full run of the co-adaptation experiments or maps on train.timeline={on} under {args.runs}"
            + (f" ({plural(aside, 'smoke run')} left aside: --smoke takes them)" if aside else "")
            + ": run python -m torchcoadapt.train experiment=<name> or python -m torchcoadapt.coadapt"
        )
    for timeline, (runs, maps) in drawn.items():
        _draw(args, timeline, runs, maps)
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("coadapt_figures", main))
