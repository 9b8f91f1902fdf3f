"""The experiment runs a study gathers: the latest full run of each experiment, smoke runs set aside.

``python -m torchcoadapt.train experiment=<name>`` writes a run directory holding ``summary.json``
and Hydra's ``.hydra/overrides.yaml``. A study (``protocols``, ``coadapt_figures``) looks for every
``summary.json`` below ``<root>/<name>/`` (``outputs/<name>/<date>/<time>/`` and an older layout
whose run is ``<root>/<name>/`` itself alike), reads each run's overrides to tell a smoke run
(``debug=smoke``) from a full one, and takes the latest full run: the last in the order of the
directory names, which are the run's date and time.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Run:
    """One finished run of an experiment."""

    experiment: str
    path: Path
    """The run's directory (holding ``summary.json``)."""
    overrides: tuple[str, ...]
    """The command line's overrides (``.hydra/overrides.yaml``; empty when not recorded)."""

    @property
    def smoke(self) -> bool:
        """Whether the run was a smoke run (``debug=smoke``): a few updates, no result to report."""
        return any(o.lstrip("+") == "debug=smoke" for o in self.overrides)

    def summary(self, marker: str = "summary.json") -> dict[str, Any]:
        """The run's ``summary.json`` (a map's: ``map.json``)."""
        return dict(json.loads((self.path / marker).read_text()))

    def config_value(self, dotted: str, default: Any = None) -> Any:
        """A value of the run's composed config (``.hydra/config.yaml``), or ``default``."""
        path = self.path / ".hydra" / "config.yaml"
        if not path.is_file():
            return default
        from omegaconf import OmegaConf

        value = OmegaConf.select(OmegaConf.load(path), dotted, default=default)
        return default if value is None else value


def overrides_of(run_dir: Path) -> tuple[str, ...]:
    """The overrides recorded in ``run_dir/.hydra/overrides.yaml`` (empty when there are none)."""
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return ()
    from omegaconf import OmegaConf

    return tuple(str(o) for o in OmegaConf.load(path))


def _experiment_dirs(root: Path, name: str) -> list[Path]:
    """The directories named ``name`` at most three floors below ``root`` (``outputs/<name>``,
    and the older ``outputs/protocols/<name>``, ``outputs/coadapt/<timeline>/<name>``)."""
    return sorted(
        {d for pattern in (name, f"*/{name}", f"*/*/{name}") for d in root.glob(pattern) if d.is_dir()}
    )


def runs_of(root: Path, experiment: str, marker: str = "summary.json") -> list[Run]:
    """Every finished run of ``experiment`` below ``root`` (a directory holding ``marker``), oldest
    first: in the order their ``marker`` was written."""
    found = {
        p.parent
        for d in _experiment_dirs(root, experiment)
        for p in d.rglob(marker)
        if ".hydra" not in p.parts
    }
    ordered = sorted(found, key=lambda d: ((d / marker).stat().st_mtime, str(d)))
    return [Run(experiment, d, overrides_of(d)) for d in ordered]


@dataclass(frozen=True)
class Gathered:
    """What a study found: the run taken per experiment, and the smoke runs it left aside."""

    runs: dict[str, Run]
    smoke_skipped: dict[str, int]
    missing: tuple[str, ...]

    def lines(self) -> list[str]:
        """What a study prints: the runs it used, and what it left aside."""
        out = [f"{name}: {run.path}" for name, run in self.runs.items()]
        for name, n in self.smoke_skipped.items():
            if n:
                out.append(f"{name}: {n} smoke run{'s' if n != 1 else ''} (debug=smoke) left aside")
        return out


def latest_full(
    root: Path,
    experiments: Sequence[str],
    *,
    timeline: str | None = None,
    smoke: bool = False,
    marker: str = "summary.json",
) -> Gathered:
    """The latest full run of each of ``experiments`` under ``root`` (with ``smoke``, the latest
    run of any kind); with ``timeline``, only runs made on that ``train.timeline``."""
    runs: dict[str, Run] = {}
    skipped: dict[str, int] = {}
    missing = []
    for name in experiments:
        candidates = runs_of(root, name, marker)
        if timeline is not None:
            candidates = [r for r in candidates if r.config_value("train.timeline", "batch") == timeline]
        full = candidates if smoke else [r for r in candidates if not r.smoke]
        skipped[name] = len(candidates) - len(full)
        if full:
            runs[name] = full[-1]
        else:
            missing.append(name)
    return Gathered(runs, skipped, tuple(missing))
