"""The co-adaptation figures: ``python -m torchcoadapt.coadapt_figures [RUNS_DIR] [FIGURES_DIR]``.

Reads the experiment runs (``RUNS_DIR/<experiment>/summary.json``, default ``outputs/coadapt/batch``,
written by ``python -m torchcoadapt.train experiment=<name>``; ``outputs/coadapt/person`` with
``train.timeline=person``) and the maps (``RUNS_DIR/map_*/map.json``, written by
``python -m torchcoadapt.coadapt``) and writes ``FIGURES_DIR/coadapt_*.png`` (default
``outputs/coadapt/figures``; the figures of docs/coadaptation.md: ``docs/figures``), with the suffix
``_person`` for runs on a person's clock. A missing run is skipped with a note.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import freeze_imports, help_page, wants_help
from torchcoadapt.config.schema import register, to_config
from torchcoadapt.studies.coadapt_figures import EXPERIMENTS, make_figures
from torchcoadapt.studies.theory import fixed_point, loop_states


def _compose(overrides: list[str]) -> Any:
    """The config ``python -m torchcoadapt.train <overrides>`` saw (re-composed from its overrides)."""
    from hydra import compose, initialize_config_dir

    keep = [o for o in overrides if not o.startswith(("hydra.", "log."))]
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return compose(config_name="config", overrides=keep)


def report(runs_dir: Path, G: float | None = None) -> str:
    """A markdown table: each experiment's tail (last 10 % of updates, mean over learners) beside
    the noiseless linearised loop's fixed point (:func:`torchcoadapt.coadapt.fixed_point`)."""
    from omegaconf import OmegaConf

    register()
    if G is None:
        maps = sorted(runs_dir.glob("map_*/map.json"))
        G = json.loads(maps[0].read_text())["loop_gain_G"] if maps else 2.0
    lines = [
        "| experiment | updates | human (deg) | machine (deg) | residual (deg) "
        f"| fixed point h / m / e (G = {G:.2f}) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in EXPERIMENTS:
        run = runs_dir / name
        if not (run / "summary.json").is_file():
            continue
        s = json.loads((run / "summary.json").read_text())
        t = s["tail"]
        fp = ""
        overrides = run / ".hydra" / "overrides.yaml"
        if overrides.is_file():
            cfg = to_config(_compose([str(o) for o in OmegaConf.load(overrides)]))
            f = fixed_point(loop_states(cfg, G), cfg.env.bias_deg)
            fp = f"{f['human']:.2f} / {f['machine']:.2f} / {f['residual']:.2f}"
        lines.append(
            f"| {name} | {s['updates']} | {t['human/compensation_deg']:.2f} | "
            f"{t['machine/compensation_deg']:.2f} | {t['task/residual_deg']:.2f} | {fp} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if wants_help(args):
        keys = {"RUNS_DIR": "outputs/coadapt", "FIGURES_DIR": "outputs/coadapt/figures"}
        examples = (
            "python -m torchcoadapt.coadapt_figures",
            "python -m torchcoadapt.coadapt_figures outputs/coadapt docs/figures  # redraws the docs",
        )
        print(help_page(__doc__ or "", keys, examples))
        return 0
    if len(args) > 2 or any(a.startswith("-") for a in args):
        print(
            "error: usage: python -m torchcoadapt.coadapt_figures [RUNS_DIR] [FIGURES_DIR] (see --help)",
            file=sys.stderr,
        )
        return 2
    runs_dir = Path(args[0]) if args else Path("outputs/coadapt/batch")
    figures_dir = Path(args[1]) if len(args) > 1 else Path("outputs/coadapt/figures")
    if not runs_dir.is_dir():
        print(f"error: no runs directory {runs_dir}", file=sys.stderr)
        return 2
    for path in make_figures(runs_dir, figures_dir):
        print(f"wrote {path}")
    print(report(runs_dir))
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(main())
