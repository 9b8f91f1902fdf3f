"""Rerun the cheap commands behind the numbers of docs/ and README.md and compare.

    python scripts/check_doc_numbers.py           # rerun every command (about 40 s on 2 cores)
    python scripts/check_doc_numbers.py --list    # the numbers, their docs and commands; no runs

Each entry of :data:`NUMBERS` names a doc, a snippet of it that holds the number (checked to be
there, so that a doc edit that moves the number fails loudly), the command the doc shows beside it
(checked to be in the doc too), how to take the value from the command's output, and a tolerance.
The tolerances are half a unit of the last digit the doc gives (the commands are deterministic:
fixed seeds, one thread), unless an entry says otherwise. Exit 1 with one line per number that
differs (the doc, the number, the rerun's value), exit 0 when all agree.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Command:
    """A command a doc shows (``shown``, a substring of the doc) and what this check runs for it:
    ``argv`` after ``python``, with ``{run}`` replaced by a fresh directory (the run's
    ``hydra.run.dir``, which changes where it writes and nothing it computes)."""

    name: str
    shown: str
    argv: tuple[str, ...]


@dataclass
class Output:
    """What a command left: its stdout and its run directory."""

    stdout: str
    run: Path
    _summary: dict[str, Any] | None = field(default=None, repr=False)

    def summary(self) -> dict[str, Any]:
        if self._summary is None:
            self._summary = json.loads((self.run / "summary.json").read_text())
        return self._summary

    def line(self, pattern: str, group: int = 1) -> float:
        """The number of the first stdout line that matches ``pattern`` (a regex)."""
        found = re.search(pattern, self.stdout, re.MULTILINE)
        if found is None:
            raise LookupError(f"no line matches {pattern!r}")
        return float(found.group(group))


@dataclass(frozen=True)
class Number:
    doc: str  # the doc's path, from the repository's root
    snippet: str  # where the doc gives the number (must occur in it, holding `quoted`)
    quoted: str  # the number as the doc writes it
    what: str
    command: Command
    value: Callable[[Output], float]
    tol: float | None = None  # None: half a unit of the quoted number's last digit

    @property
    def tolerance(self) -> float:
        if self.tol is not None:
            return self.tol
        digits = self.quoted.split(".")[1] if "." in self.quoted else ""
        return 0.5 * 10.0 ** -len(digits)

    @property
    def number(self) -> float:
        return float(self.quoted.replace("−", "-").lstrip("+"))


def _protocol(name: str) -> Callable[[Output], dict[str, Any]]:
    """What ``python -m torchcoadapt.protocols`` prints for a run of protocol ``name``."""

    def numbers(out: Output) -> dict[str, Any]:
        from torchcoadapt import protocols

        return getattr(protocols, f"{name}_numbers")(out.summary())

    return numbers


def _train(experiment: str, *extra: str) -> Command:
    return Command(
        experiment,
        "python -m torchcoadapt.train experiment=$e",
        ("-m", "torchcoadapt.train", f"experiment={experiment}", *extra, "hydra.run.dir={run}"),
    )


ABC = _train("abc_human")
WASHOUT = _train("washout_human")
DRIFT = _train("drift_human")
MACHINE_ALONE = Command(
    "machine_alone",
    "python -m torchcoadapt.train experiment=machine_alone",
    ("-m", "torchcoadapt.train", "experiment=machine_alone", "hydra.run.dir={run}"),
)
SLIP = Command(
    "slip",
    "`python -m torchcoadapt.train human=ideal optim.lr=0.6 train.trials_per_update=20\n"
    "train.population=8 train.updates=30`",
    (
        "-m",
        "torchcoadapt.train",
        "human=ideal",
        "optim.lr=0.6",
        "train.trials_per_update=20",
        "train.population=8",
        "train.updates=30",
        "hydra.run.dir={run}",
    ),
)
PAPER_RUN = Command(
    "paper_run",
    "`python -m torchcoadapt.train human=ideal` trains 32 independent learners",
    ("-m", "torchcoadapt.train", "human=ideal", "hydra.run.dir={run}"),
)
GAIN_SHOWN = (
    'python -c "from torchcoadapt.studies.theory import loop_gain; '
    '[print(N, loop_gain(N=N)) for N in (None, 20, 100)]"'
)
GAIN = Command("loop_gain", GAIN_SHOWN, ("-c", GAIN_SHOWN.split('"')[1]))
BOUNDARY_CODE = """
import torch
from torchcoadapt.studies.theory import boundary_machine_lr, loop_gain, person_boundary_machine_lr
B = torch.tensor([0.01, 0.03, 0.1, 0.3, 0.6, 1.2, 1.8], dtype=torch.float64)
for N in (20, 100):
    G = loop_gain(N=N)[0]
    print(N, 'batch', boundary_machine_lr(B, 'adaptive', G).numpy().round(2))
    print(N, 'person', person_boundary_machine_lr(B, G, N).numpy().round(2))
"""
BOUNDARY = Command("boundary", BOUNDARY_CODE.strip(), ("-c", BOUNDARY_CODE))
TASK_CODE = """
import torch
from torchcoadapt.model.task import ReachTask, TaskParams
s = ReachTask(TaskParams()).reset(1, 100000, torch.Generator().manual_seed(0))
lo, hi = s.pos.aminmax(), s.target.aminmax()
print(TaskParams().max_steps, lo.min.item(), lo.max.item(), hi.min.item(), hi.max.item())
"""
TASK = Command("task", "\n".join("  " + line for line in TASK_CODE.strip().splitlines()), ("-c", TASK_CODE))


def _field(i: int) -> Callable[[Output], float]:
    return lambda out: float(out.stdout.split()[i])


def _row(N: int, clock: str, k: int) -> Callable[[Output], float]:
    """The k-th value of the boundary command's row ``N clock [...]``."""

    def value(out: Output) -> float:
        found = re.search(rf"^{N} {clock} \[([^\]]*)\]", out.stdout, re.MULTILINE)
        if found is None:
            raise LookupError(f"no row {N} {clock}")
        return float(found.group(1).split()[k])

    return value


PROTOCOLS, COADAPT, PAPER, README = "docs/protocols.md", "docs/coadaptation.md", "docs/paper.md", "README.md"
ABC_ROW = "| person | human alone | 24.49 | 11.23 | **+6.47** (7) | 2.32 | 2.32 → 21.86 | 2 / 2 |"
WASHOUT_ROW = "| person | human alone | 24.68 (24.68 / 0) | −24.68° | 8.97° | 3 |"
DRIFT_ROW = "| person | human alone | 3.15° | 0.80 | 1 |"
NUMBERS: tuple[Number, ...] = (
    # docs/protocols.md: the person's-clock protocols, human alone (what `protocols` prints)
    Number(
        PROTOCOLS, ABC_ROW, "24.49", "abc_human: end of A", ABC, lambda o: _protocol("abc")(o)["end_A_deg"]
    ),
    Number(
        PROTOCOLS, ABC_ROW, "11.23", "abc_human: end of B", ABC, lambda o: _protocol("abc")(o)["end_B_deg"]
    ),
    Number(
        PROTOCOLS,
        ABC_ROW,
        "+6.47",
        "abc_human: clamp peak",
        ABC,
        lambda o: _protocol("abc")(o)["clamp_peak_deg"],
    ),
    Number(
        PROTOCOLS,
        ABC_ROW,
        "7",
        "abc_human: clamp peak's update",
        ABC,
        lambda o: _protocol("abc")(o)["clamp_peak_update"],
    ),
    Number(
        PROTOCOLS,
        ABC_ROW,
        "2.32",
        "abc_human: clamp end",
        ABC,
        lambda o: _protocol("abc")(o)["clamp_end_deg"],
    ),
    Number(
        PROTOCOLS,
        ABC_ROW,
        "21.86",
        "abc_human: A again after 5",
        ABC,
        lambda o: _protocol("abc")(o)["A2_after_5_deg"],
    ),
    Number(
        PROTOCOLS,
        WASHOUT_ROW,
        "−24.68",
        "washout_human: after-effect",
        WASHOUT,
        lambda o: _protocol("washout")(o)["after_effect_deg"],
    ),
    Number(
        PROTOCOLS,
        WASHOUT_ROW,
        "8.97",
        "washout_human: direction error, 1st washout update",
        WASHOUT,
        lambda o: o.summary()["curves"]["task/direction_error_deg"][_block_start(o, 2)],
    ),
    Number(
        PROTOCOLS,
        WASHOUT_ROW,
        "3",
        "washout_human: updates until < 10 %",
        WASHOUT,
        lambda o: _protocol("washout")(o)["washout_updates_to_10pct"],
    ),
    Number(
        PROTOCOLS,
        DRIFT_ROW,
        "3.15",
        "drift_human: mean abs. direction error",
        DRIFT,
        lambda o: _protocol("drift")(o)["mean_abs_error_deg"],
    ),
    Number(PROTOCOLS, DRIFT_ROW, "0.80", "drift_human: gain", DRIFT, lambda o: _protocol("drift")(o)["gain"]),
    Number(
        PROTOCOLS, DRIFT_ROW, "1", "drift_human: lag", DRIFT, lambda o: _protocol("drift")(o)["lag_updates"]
    ),
    Number(
        PROTOCOLS,
        "its last `machine/compensation_deg` is 10.88° on the circle",
        "10.88",
        "the slipping run: the machine's compensation on the circle",
        SLIP,
        lambda o: o.summary()["final"]["machine/compensation_deg"],
    ),
    Number(
        PROTOCOLS,
        "(θ = 341.5° as its last update met it)",
        "341.5",
        "the slipping run: the learner a turn off",
        SLIP,
        lambda o: max(o.summary()["theta_deg_per_learner"]),
    ),
    Number(
        PROTOCOLS,
        "are on the circle too (−10.88° and a\nspread of 5.70° at the last update",
        "−10.88",
        "the slipping run: summary.json's theta_deg",
        SLIP,
        lambda o: o.summary()["theta_deg"],
    ),
    Number(
        PROTOCOLS,
        "are on the circle too (−10.88° and a\nspread of 5.70° at the last update",
        "5.70",
        "the slipping run: the spread of theta at the last update",
        SLIP,
        lambda o: o.summary()["curves"]["theta_deg_std"][-1],
    ),
    Number(
        PROTOCOLS,
        "where a linear\nmean over the learners is off by 45°",
        "45",
        "the slipping run: the linear mean's distance from the circular one",
        SLIP,
        lambda o: (
            sum(o.summary()["theta_deg_per_learner"]) / o.summary()["population"] - o.summary()["theta_deg"]
        ),
    ),
    # docs/coadaptation.md: the loop gain at N, the boundaries, the machine alone
    Number(
        COADAPT, "| 20 | 1.806 ± 0.056 |", "1.806", "G at N = 20", GAIN, lambda o: o.line(r"^20 \(([-\d.]+),")
    ),
    Number(
        COADAPT,
        "| 20 | 1.806 ± 0.056 |",
        "0.056",
        "G's SE at N = 20",
        GAIN,
        lambda o: o.line(r"^20 \([-\d.]+, ([\d.]+)"),
    ),
    Number(
        COADAPT,
        "| 100 | 1.972 ± 0.058 |",
        "1.972",
        "G at N = 100",
        GAIN,
        lambda o: o.line(r"^100 \(([-\d.]+),"),
    ),
    Number(
        COADAPT,
        "| one estimate over 16384 (the maps' G before they took their own N's) | 2.062 ± 0.059 |",
        "2.062",
        "G of one estimate over 16384 trials",
        GAIN,
        lambda o: o.line(r"^None \(([-\d.]+),"),
    ),
    Number(
        COADAPT,
        "| batch clock, N = 20 | 1.10 | 1.09 | 1.05 | 0.94 | 0.77 | 0.44 | 0.11 |",
        "1.10",
        "batch boundary, N = 20, B = 0.01",
        BOUNDARY,
        _row(20, "batch", 0),
    ),
    Number(
        COADAPT,
        "| batch clock, N = 100 | 1.01 | 1.00 | 0.96 | 0.86 | 0.71 | 0.40 | 0.10 |",
        "0.86",
        "batch boundary, N = 100, B = 0.3",
        BOUNDARY,
        _row(100, "batch", 3),
    ),
    Number(
        COADAPT,
        "| person's clock, N = 20 | 1.11 | 1.13 | 1.44 | 3.22 | 6.23 | 12.27 | 18.81 |",
        "12.27",
        "person boundary, N = 20, B = 1.2",
        BOUNDARY,
        _row(20, "person", 5),
    ),
    Number(
        COADAPT,
        "| person's clock, N = 100 | 1.15 | 1.66 | 3.96 | 10.71 | 20.85 | 41.13 | 61.41 |",
        "61.41",
        "person boundary, N = 100, B = 1.8",
        BOUNDARY,
        _row(100, "person", 6),
    ),
    Number(
        COADAPT,
        "| machine_alone | 0.00 / 10.00 / 0.00 | 0.00 / 10.10 / -0.10 |",
        "10.10",
        "machine_alone (batch clock): the machine's tail",
        MACHINE_ALONE,
        lambda o: o.summary()["tail"]["machine/compensation_deg"],
    ),
    # README.md: the paper's run
    Number(
        README,
        "trains 32 independent learners for 100 updates of 100\ntrials each",
        "32",
        "learners",
        PAPER_RUN,
        lambda o: o.summary()["population"],
    ),
    Number(
        README,
        "trains 32 independent learners for 100 updates of 100\ntrials each",
        "100",
        "updates",
        PAPER_RUN,
        lambda o: o.summary()["updates"],
    ),
    Number(
        README,
        "for 100 updates of 100\ntrials each",
        "100",
        "trials per update",
        PAPER_RUN,
        lambda o: o.summary()["trials_per_update"],
        0.5,
    ),
    Number(
        README,
        "last line gives the final θ (optimum −10°)",
        "−10",
        "the optimum its last line names",
        PAPER_RUN,
        lambda o: o.line(r"optimum (-?[\d.]+)\)"),
    ),
    # docs/paper.md: the task's constants, as the task draws them
    Number(PAPER, "after `env.max_steps = 200` steps", "200", "max steps", TASK, _field(0)),
    Number(
        PAPER,
        "The object starts uniformly in `[0.5, 69.5]²`",
        "0.5",
        "starts' low end",
        TASK,
        _field(1),
        0.01,
    ),
    Number(
        PAPER,
        "The object starts uniformly in `[0.5, 69.5]²`",
        "69.5",
        "starts' high end",
        TASK,
        _field(2),
        0.01,
    ),
    Number(PAPER, "the target in `[1, 69]²`", "1", "targets' low end", TASK, _field(3), 0.01),
    Number(PAPER, "the target in `[1, 69]²`", "69", "targets' high end", TASK, _field(4), 0.01),
)
"""The numbers checked: at least one in each of docs/protocols.md, docs/coadaptation.md,
docs/paper.md and README.md."""


def _block_start(out: Output, k: int) -> int:
    """The first update of the run's block ``k`` (summary.json's ``blocks``)."""
    return int(out.summary()["blocks"][k]["start"])


def where_missing(number: Number) -> str | None:
    """Why ``number`` is not where its entry says (None: its snippet, number and command are in its doc)."""
    text = (ROOT / number.doc).read_text()
    if number.snippet not in text:
        return f"{number.doc}: the snippet {number.snippet!r} is no longer in the doc"
    if number.quoted not in number.snippet:
        return f"{number.doc}: {number.quoted!r} is not in its snippet {number.snippet!r}"
    if number.command.shown not in text:
        return f"{number.doc}: the command {number.command.shown!r} is no longer shown in the doc"
    return None


@functools.cache
def _run(command: Command, workdir: str) -> Output:
    run = Path(workdir) / command.name
    argv = [sys.executable, *(a.replace("{run}", str(run)) for a in command.argv)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"{command.name} exited {done.returncode}: {tail[0]}")
    return Output(done.stdout + done.stderr, run)


def check(numbers: Sequence[Number], workdir: str, log: Callable[[str], None] = print) -> list[str]:
    """Rerun each number's command (once per command) and compare; the lines of those that differ."""
    bad = []
    for n in numbers:
        missing = where_missing(n)
        if missing:
            bad.append(missing)
            continue
        try:
            got = float(n.value(_run(n.command, workdir)))
        except (RuntimeError, LookupError, KeyError, IndexError, ValueError, OSError) as err:
            bad.append(f"{n.doc}: {n.quoted} ({n.what}): the command failed: {err}")
            continue
        ok = abs(got - n.number) <= n.tolerance
        log(f"{'ok  ' if ok else 'DIFF'} {n.doc}: {n.quoted} ({n.what}) rerun {got:.6g} ± {n.tolerance:g}")
        if not ok:
            bad.append(f"{n.doc}: {n.quoted} ({n.what}): the rerun gives {got:.6g}, beyond ±{n.tolerance:g}")
    return bad


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--list", action="store_true", help="list the numbers and their commands; run nothing"
    )
    parser.add_argument("--doc", action="append", help="only this doc's numbers (may be repeated)")
    args = parser.parse_args(argv)
    numbers = [n for n in NUMBERS if not args.doc or n.doc in args.doc]
    if args.doc and not numbers:
        docs = sorted({n.doc for n in NUMBERS})
        print(
            f"error: --doc {' '.join(args.doc)}: no numbers checked there; the docs are {', '.join(docs)}",
            file=sys.stderr,
        )
        return 2
    if args.list:
        for n in numbers:
            print(f"{n.doc}: {n.quoted} ({n.what}) ± {n.tolerance:g} <- {n.command.name}")
        return 0
    with tempfile.TemporaryDirectory(prefix="doc-numbers-") as workdir:
        bad = check(numbers, workdir)
    for line in bad:
        print(f"error: {line}", file=sys.stderr)
    print(f"{len(numbers) - len(bad)} of {len(numbers)} numbers agree")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
