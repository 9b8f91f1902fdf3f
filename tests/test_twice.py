"""Every documented command of the apps beside train and play, run twice as a user runs it, smoke
before full: the second run works as the first did, and a command that gathers runs takes the
latest full one, leaves smoke runs aside (or refuses in one line), and says which runs it used."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchcoadapt import protocols
from torchcoadapt.studies.runs import latest_full

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "SDL_VIDEODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}


def run(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m torchcoadapt.<args>`` in ``cwd``, as a user in a fresh directory runs it."""
    env = {k: v for k, v in ENV.items() if k != "PYTHONPATH"}
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def ok(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def refused(proc: subprocess.CompletedProcess[str]) -> str:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


SMALL_MAP = (
    "map.machine_lr=[0.1]",
    "map.human_rate=[0.1]",
    "map.learners=2",
    "map.gain_trials=256",
    "train.updates=3",
    "train.trials_per_update=4",
)


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_coadapt_twice_smoke_before_full_and_coadapt_figures_takes_the_latest_full_map(tmp_path) -> None:
    first = ok(run(tmp_path, "torchcoadapt.coadapt", "debug=smoke"))
    ok(run(tmp_path, "torchcoadapt.coadapt", "debug=smoke"))
    smoke_maps = sorted(tmp_path.glob("outputs/coadapt/batch/map_adaptive/*/*/map.json"))
    assert len(smoke_maps) == 2  # each run a directory of its own, nothing overwritten
    warnings = [line for line in first.splitlines() if "[torchcoadapt.coadapt][WARNING]" in line]
    assert len(warnings) <= 1 and all(" pairs diverged " in w and " of 392 pairs" in w for w in warnings)
    assert not (tmp_path / "outputs/coadapt/figures").exists()  # a smoke map's figure replaces no other
    line = refused(run(tmp_path, "torchcoadapt.coadapt_figures"))
    assert "no full run" in line and "2 smoke runs left aside" in line
    out = ok(run(tmp_path, "torchcoadapt.coadapt_figures", "--smoke"))
    assert f"map map_adaptive: {smoke_maps[-1].parent.relative_to(tmp_path)}" in out
    ok(run(tmp_path, "torchcoadapt.coadapt", *SMALL_MAP))  # a full map (a tiny one), after the smoke maps
    every = sorted(
        tmp_path.glob("outputs/coadapt/batch/map_adaptive/*/*/map.json"), key=lambda p: p.stat().st_mtime
    )
    assert len(every) == 3
    for _ in range(2):
        out = ok(run(tmp_path, "torchcoadapt.coadapt_figures"))
        assert f"map map_adaptive: {every[-1].parent.relative_to(tmp_path)}" in out
        assert "2 smoke runs (debug=smoke) left aside" in out
        assert "(smoke)" not in out
    assert (tmp_path / "outputs/coadapt/figures/coadapt_map_adaptive.png").is_file()
    again = run(tmp_path, "torchcoadapt.coadapt", *SMALL_MAP, f"hydra.run.dir={every[-1].parent}")
    assert "already holds map.json" in refused(again)
    assert json.loads(every[-1].read_text())["updates"] == 3  # the map there is kept


@pytest.mark.parametrize(
    "command",
    [
        ("torchcoadapt.figures", "fig=6", "debug=smoke"),
        ("torchcoadapt.estimator_study", "part=fixed", "repeats=16", "debug=smoke"),
        pytest.param(("torchcoadapt.peers", "debug=smoke"), marks=pytest.mark.slow),  # over 5 s
        ("torchcoadapt.gym", "--episodes", "1"),
    ],
    ids=lambda c: c[0].split(".")[1],
)
def test_a_smoke_form_runs_twice_each_run_its_own_directory(tmp_path, command) -> None:
    if command[0] == "torchcoadapt.peers" and importlib.util.find_spec("stable_baselines3") is None:
        pytest.skip("peers compares with Stable-Baselines3: pip install -e '.[peers]'")
    outputs = [ok(run(tmp_path, *command)) for _ in range(2)]
    assert outputs[0].count("\n") == outputs[1].count("\n")  # the second run says what the first said
    if command[0] != "torchcoadapt.gym":
        kind = command[0].split(".")[1]
        assert len([p for p in (tmp_path / "outputs" / kind).rglob("*") if p.is_dir() and not any(
            q.is_dir() for q in p.iterdir())]) == 2  # fmt: skip


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_plots_and_analyze_twice_on_one_run(tmp_path) -> None:
    ok(run(tmp_path, "torchcoadapt.train", "debug=smoke"))
    (run_dir,) = tmp_path.glob("outputs/20*/*")
    for _ in range(2):
        assert "theta.png" in ok(run(tmp_path, "torchcoadapt.plots", str(run_dir)))
    if importlib.util.find_spec("pygame") is None:
        return
    play = (
        "play.input=auto",
        "play.step_hz=0",
        "play.trials=4",
        "play.instructions=false",
        "play.summary_s=0",
    )
    ok(run(tmp_path, "torchcoadapt.play", "debug=smoke", *play))
    (session_dir,) = tmp_path.glob("outputs/play/*/*")
    for _ in range(2):  # the play run's directory, as a user copies it from play's last line
        assert "4 trials, 1 update" in ok(run(tmp_path, "torchcoadapt.analyze", f"session={session_dir}"))


# ---------------------------------------------------------------- protocols: the runs it gathers


def _summary(updates: int, level: float) -> dict:
    """A protocol experiment's summary.json: five blocks, every curve protocols reads."""
    n = updates // 5
    blocks = [
        {"block": b, "start": b * n, "end": (b + 1) * n, "bias_deg": [0, 30, -30, 0, 30][b], "clamp": b == 3}
        for b in range(5)
    ]
    ramp = [level * k / updates for k in range(updates)]
    curves = {
        "human/compensation_deg": ramp,
        "machine/compensation_deg": [0.0] * updates,
        "task/direction_error_deg": [abs(30 - v) for v in ramp],
        "schedule/bias_deg": [30.0 * (k % 10 < 5) for k in range(updates)],
    }
    tail = {tag: values[-1] for tag, values in curves.items()}
    return {"updates": updates, "curves": curves, "blocks": blocks, "final": tail, "tail": tail}


def _run(root: Path, name: str, stamp: str, *, smoke: bool, mtime: float) -> Path:
    run_dir = root / name / "2026-01-01" / stamp
    (run_dir / ".hydra").mkdir(parents=True)
    overrides = [f"experiment={name}", *(["debug=smoke"] if smoke else [])]
    (run_dir / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (run_dir / "summary.json").write_text(json.dumps(_summary(10 if smoke else 50, 5.0 if smoke else 25.0)))
    os.utime(run_dir / "summary.json", (mtime, mtime))
    return run_dir


def test_protocols_takes_the_latest_full_run_of_each_and_leaves_smoke_runs_aside(tmp_path, capsys) -> None:
    names = [n for ns in protocols.RUNS.values() for n in ns]
    for name in names:
        _run(tmp_path, name, "10-00-00", smoke=True, mtime=1000)
    line = None
    with pytest.raises(SystemExit) as stop:
        protocols.main(["--runs", str(tmp_path), "--out", str(tmp_path / "figs")])
    line = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and "no full run of experiment abc_human" in line and "--smoke" in line
    assert not (tmp_path / "figs").exists()
    assert protocols.main(["--runs", str(tmp_path), "--out", str(tmp_path / "smoke"), "--smoke"]) == 0
    capsys.readouterr()  # a smoke run's short blocks give no number where the block has none
    full = {name: _run(tmp_path, name, "11-00-00", smoke=False, mtime=2000) for name in names}
    old = _run(tmp_path, "abc_human", "09-00-00", smoke=False, mtime=500)  # an older full run
    for name in names:
        _run(tmp_path, name, "12-00-00", smoke=True, mtime=3000)  # smoke after full
    for _ in range(2):
        assert protocols.main(["--runs", str(tmp_path), "--out", str(tmp_path / "figs")]) == 0
        out = capsys.readouterr().out
        assert all(f"  {name}: {full[name]}" in out for name in names) and str(old) not in out
        assert "abc_human: 2 smoke runs (debug=smoke) left aside" in out
    numbers = json.loads((tmp_path / "figs" / "protocols.json").read_text())
    assert numbers["runs"] == {name: str(path) for name, path in full.items()}
    assert numbers["abc"]["abc_human"]["end_A_deg"] == pytest.approx(25.0 * 19 / 50)  # the full run's curve


def test_latest_full_reads_the_older_layouts_too(tmp_path) -> None:
    """``outputs/protocols/<name>`` and ``outputs/coadapt/<timeline>/<name>``: the run is the directory."""
    for where in ("protocols/abc_human", "coadapt/batch/both_pg"):
        (tmp_path / where).mkdir(parents=True)
        (tmp_path / where / "summary.json").write_text("{}")
    found = latest_full(tmp_path, ["abc_human", "both_pg", "drift_human"])
    assert {n: r.path for n, r in found.runs.items()} == {
        "abc_human": tmp_path / "protocols/abc_human",
        "both_pg": tmp_path / "coadapt/batch/both_pg",
    }
    assert found.missing == ("drift_human",)


def test_latest_full_takes_the_runs_of_one_timeline(tmp_path) -> None:
    made = {}
    for stamp, timeline in (("10-00-00", "person"), ("11-00-00", "batch")):
        run_dir = tmp_path / "both_pg" / "2026-01-01" / stamp
        (run_dir / ".hydra").mkdir(parents=True)
        (run_dir / ".hydra" / "config.yaml").write_text(f"train:\n  timeline: {timeline}\n")
        (run_dir / "summary.json").write_text("{}")
        os.utime(run_dir / "summary.json", (1000 + len(made), 1000 + len(made)))
        made[timeline] = run_dir
    for timeline, run_dir in made.items():
        assert latest_full(tmp_path, ["both_pg"], timeline=timeline).runs["both_pg"].path == run_dir
    assert latest_full(tmp_path, ["both_pg"]).runs["both_pg"].path == made["batch"]  # the latest of any
