"""The block protocols of motor-adaptation studies, measured: ``python -m torchcoadapt.protocols``.

Reads the ``summary.json`` of the latest full run of each protocol experiment
(``conf/experiment/``: ``abc_*``, ``drift_*``, ``mirror_*``, ``washout_*``, each run by
``python -m torchcoadapt.train experiment=<name>`` into a directory of its own below
``outputs/<name>/``), says which runs it used, prints the numbers of docs/protocols.md as a table,
writes them to ``<out>/protocols.json`` and draws one figure per protocol into ``<out>`` (default
``outputs/protocols/figures``; ``--out docs/figures`` redraws the docs' figures). Smoke runs
(``debug=smoke``) are left aside unless ``--smoke`` asks for them; an experiment without a full
run is refused in one line.

Every angle is the population mean of the run's per-update curves: the human's compensation, the
machine's (``-theta``), their sum (the pair's), and ``task/direction_error_deg``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchcoadapt.config.compose import ArgumentParser, fail, freeze_imports
from torchcoadapt.config.schedule import shade_blocks
from torchcoadapt.records.documents import DocumentError, read_summary
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.plotting import pyplot, save_png
from torchcoadapt.studies.runs import latest_full

RUNS = {
    "abc": ("abc_human", "abc_both"),
    "drift": ("drift_machine", "drift_human", "drift_both"),
    "mirror": ("mirror_rotation", "mirror_linear"),
    "washout": ("washout_human", "washout_both"),
}
"""protocol -> the experiments (conf/experiment/) it compares."""


CURVES = ("human/compensation_deg", "machine/compensation_deg", "task/direction_error_deg")
"""The curves every protocol's summary must hold (read with :func:`read_summary`)."""


def curve(summary: dict[str, Any], tag: str) -> list[float]:
    return [float(v) for v in summary["curves"][tag]]


def total_deg(summary: dict[str, Any]) -> list[float]:
    """The pair's compensation per update: the human's plus the machine's (``-theta``)."""
    h, m = curve(summary, "human/compensation_deg"), curve(summary, "machine/compensation_deg")
    return [a + b for a, b in zip(h, m, strict=True)]


def blocks(summary: dict[str, Any]) -> list[dict[str, Any]]:
    return list(summary.get("blocks", []))


def _at(values: list[float], k: int, block: dict[str, Any]) -> float | None:
    """``values[k]`` when update ``k`` lies in ``block`` (a block cut short has no such update)."""
    return values[k] if block["start"] <= k < block["end"] else None


def first_reaching(values: list[float], start: int, end: int, level: float) -> int | None:
    """Updates after ``start`` until ``values`` first reach ``level`` (in ``[start, end)``), or None."""
    for k in range(start, end):
        if values[k] >= level:
            return k - start + 1
    return None


def abc_numbers(s: dict[str, Any]) -> dict[str, Any]:
    """A-B-clamp-A: the compensation at the end of A and of B, the clamp's peak (spontaneous
    recovery), and savings: updates to reach half of A's level in the first and the second A."""
    b = blocks(s)
    total, human = total_deg(s), curve(s, "human/compensation_deg")
    a1, bb, clamp, a2 = b[1], b[2], b[3], b[4]
    c = total[clamp["start"] : clamp["end"]]
    peak = max(range(len(c)), key=c.__getitem__)
    half = 0.5 * float(a1["bias_deg"])
    return {
        "end_A_deg": total[a1["end"] - 1],
        "end_A_human_deg": human[a1["end"] - 1],
        "end_B_deg": total[bb["end"] - 1],
        "clamp_peak_deg": c[peak],
        "clamp_peak_update": peak + 1,
        "clamp_end_deg": c[-1],
        "clamp_human_peak_deg": max(human[clamp["start"] : clamp["end"]]),
        "A1_updates_to_half": first_reaching(total, a1["start"], a1["end"], half),
        "A2_updates_to_half": first_reaching(total, a2["start"], a2["end"], half),
        "A1_start_deg": total[a1["start"] - 1],
        "A2_start_deg": total[a2["start"] - 1],
        "A1_after_5_deg": _at(total, a1["start"] + 4, a1),
        "A2_after_5_deg": _at(total, a2["start"] + 4, a2),
    }


def drift_numbers(s: dict[str, Any]) -> dict[str, Any]:
    """Tracking a drift over its second period: the mean absolute direction error, the gain (the
    compensation's amplitude over the twist's) and the lag (updates) that best aligns them."""
    bias = curve(s, "schedule/bias_deg")
    total, err = total_deg(s), curve(s, "task/direction_error_deg")
    U = len(bias)
    lo = U // 2  # the second period: past the start-up transient

    def amp(x: list[float]) -> float:
        m = sum(x) / len(x)
        return math.sqrt(sum((v - m) ** 2 for v in x) / len(x))

    def mismatch(lag: int) -> float:
        return sum((total[k] - bias[k - lag]) ** 2 for k in range(lo, U))

    swing = amp(bias[lo:])  # 0 when the run is too short to see the drift (a smoke run)
    return {
        "mean_abs_error_deg": sum(err[lo:]) / (U - lo),
        "gain": amp(total[lo:]) / swing if swing > 0 else None,
        "lag_updates": min(range(0, lo), key=mismatch) if lo > 0 and swing > 0 else None,
    }


def mirror_numbers(s: dict[str, Any]) -> dict[str, Any]:
    err = curve(s, "task/direction_error_deg")
    out = {
        "direction_error_final_deg": s["final"]["task/direction_error_deg"],
        "direction_error_tail_deg": s["tail"]["task/direction_error_deg"],
        "updates_to_10_deg": next((k + 1 for k, v in enumerate(err) if v <= 10), None),
    }
    if "matrix" in s:
        out["matrix"] = s["matrix"]
    return out


def washout_numbers(s: dict[str, Any]) -> dict[str, Any]:
    """After-effects: the compensation carried into the washout (what its first trials show as
    an error of the opposite sign) and the updates until it has decayed below 10 % of that."""
    b = blocks(s)
    total, human = total_deg(s), curve(s, "human/compensation_deg")
    rot, wash = b[1], b[2]
    after = total[rot["end"] - 1]
    decayed = next(
        (
            k - wash["start"] + 1
            for k in range(wash["start"], wash["end"])
            if abs(total[k]) < 0.1 * abs(after)
        ),
        None,
    )
    return {
        "end_rotation_deg": after,
        "end_rotation_human_deg": human[rot["end"] - 1],
        "end_rotation_machine_deg": curve(s, "machine/compensation_deg")[rot["end"] - 1],
        "after_effect_deg": -after,
        "washout_updates_to_10pct": decayed,
        "end_washout_deg": total[wash["end"] - 1],
    }


NUMBERS = {"abc": abc_numbers, "drift": drift_numbers, "mirror": mirror_numbers, "washout": washout_numbers}


def draw(protocol: str, summaries: dict[str, dict[str, Any]], out: Path) -> Path:
    """The figure of one protocol: its runs' curves over updates, the blocks shaded."""
    plt = pyplot()
    names = list(summaries)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.4 * len(names)), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        s = summaries[name]
        u = list(range(1, s["updates"] + 1))
        shade_blocks(ax, blocks(s))
        if protocol == "mirror":
            ax.plot(u, curve(s, "task/direction_error_deg"), label="direction error")
            ax.set(ylabel="deg", ylim=(0, 100))
        else:
            if "schedule/bias_deg" in s["curves"]:
                bias = curve(s, "schedule/bias_deg")
                clamped = {k for b in blocks(s) if b.get("clamp") for k in range(b["start"], b["end"])}
                ax.plot(u, [math.nan if k in clamped else v for k, v in enumerate(bias)], "k--", lw=1,
                        label="twist")  # fmt: skip
            human, machine = curve(s, "human/compensation_deg"), curve(s, "machine/compensation_deg")
            if any(abs(v) > 1e-9 for v in human):
                ax.plot(u, human, label="human")
            if any(abs(v) > 1e-9 for v in machine):
                ax.plot(u, machine, label="machine")
            ax.plot(u, total_deg(s), lw=2, color="C3", label="human + machine")
            ax.set(ylabel="compensation (deg)")
        ax.set_title(name, fontsize=9, loc="left")
        ax.legend(loc="lower right", fontsize=7)
    axes[-1, 0].set(xlabel="update")
    fig.tight_layout()
    path = out / f"protocols_{protocol}.png"
    save_png(fig, path, dpi=100)
    return path


def parse(argv: Sequence[str] | None) -> Any:
    parser = ArgumentParser(
        prog="python -m torchcoadapt.protocols",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
        examples=[
            "python -m torchcoadapt.protocols",
            "python -m torchcoadapt.protocols --out docs/figures  # redraws the docs' figures",
            "python -m torchcoadapt.protocols --smoke  # after the experiments' debug=smoke runs",
        ],
    )
    parser.add_argument("--runs", type=Path, default=Path("outputs"), help="where the experiments' runs are")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs/protocols/figures"), help="figures and protocols.json"
    )
    parser.add_argument("--smoke", action="store_true", help="take smoke runs (debug=smoke) too")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    names = [name for protocol in RUNS.values() for name in protocol]
    found = latest_full(args.runs, names, smoke=args.smoke)
    if found.missing:
        name = found.missing[0]
        smoke = found.smoke_skipped.get(name, 0)
        aside = (
            f" ({smoke} smoke run{'s' if smoke != 1 else ''} left aside: --smoke takes them)" if smoke else ""
        )
        fail(
            f"no {'' if args.smoke else 'full '}run of experiment {name} under {args.runs}{aside}:"
            f" run python -m torchcoadapt.train experiment={name} first"
            + (
                f" (and {len(found.missing) - 1} more: {', '.join(found.missing[1:])})"
                if found.missing[1:]
                else ""
            )
        )
    print("runs used:", *found.lines(), sep="\n  ")
    results: dict[str, Any] = {}
    try:  # the run-directory contract (torchcoadapt.records.rundir); every summary read and checked first
        with claim_run(args.out, app="protocols", key="--out", mark=False) as run:
            read = {
                name: read_summary(
                    found.runs[name].path / "summary.json", require=("updates",), curves=CURVES, finals=CURVES
                )
                for names in RUNS.values()
                for name in names
            }
            run.accept()
            for protocol, names in RUNS.items():
                summaries = {name: read[name] for name in names}
                results[protocol] = {name: NUMBERS[protocol](s) for name, s in summaries.items()}
                print(draw(protocol, summaries, run.path))
            results["runs"] = {name: str(r.path) for name, r in found.runs.items()}
            write_json_atomic(run.path / "protocols.json", results)
    except (RunDirError, DocumentError) as err:
        fail(str(err))
    for protocol in RUNS:
        print(f"\n{protocol}")
        for name, numbers in results[protocol].items():
            shown = ", ".join(
                f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in numbers.items()
            )
            print(f"  {name}: {shown}")
    return 0


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("protocols", main))
