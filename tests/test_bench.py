"""The benchmark runs end to end in a reduced size; its references compute the same update."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_cli

from torchcoadapt.bench import Paper, naive_update, numpy_update, torch_updater

ROW_KEYS = {
    "batch", "dtype", "device", "method", "trials_timed", "trial_steps_per_s", "rates", "vs_numpy",
    "vs_naive", "first_update_s", "rss_peak_mb", "rss_delta_mb", "cuda_peak_mb",
}  # fmt: skip


def test_quick_benchmark_prints_a_table_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = run_cli("torchcoadapt.bench", "--quick", "--engines", "eager", "generic", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "trial-steps/s" in proc.stdout and "startup" in proc.stdout
    doc = json.loads(out.read_text())
    rows = doc["results"]
    cells = {(r["batch"], r["dtype"], r["method"]) for r in rows}
    for batch in (16, 64):
        for dtype in ("float32", "float64"):
            assert {(batch, dtype, m) for m in ("torch-eager", "torch-generic", "numpy")} <= cells
        assert (batch, "float64", "naive") in cells
    for r in rows:
        assert set(r) == ROW_KEYS
        assert r["trial_steps_per_s"] > 0 and len(r["rates"]) == 1
        assert math.isclose(r["vs_numpy"], r["trial_steps_per_s"] / _rate(rows, r, "numpy"))
        assert r["rss_peak_mb"] > 0
    (train,) = doc["train"]
    assert train["command"].startswith("python -m torchcoadapt.train human=ideal")
    assert math.isclose(train["startup_s"] + train["train_s"], train["wall_s"])
    assert doc["environment"]["torch"] == torch.__version__


def _rate(rows: list[dict], row: dict, method: str) -> float:
    (ref,) = [
        r for r in rows if (r["batch"], r["dtype"], r["method"]) == (row["batch"], row["dtype"], method)
    ]
    return ref["trial_steps_per_s"]


def test_bad_arguments_are_refused_and_nothing_is_written(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = run_cli("torchcoadapt.bench", "--sizes", "1", "--out", str(out), "--train")
    assert proc.returncode == 2
    assert "--sizes=[1] is not allowed" in proc.stderr
    assert not out.exists()


def test_the_references_estimate_the_packages_gradient() -> None:
    """One update from theta = 0 of 32 learners x 64 trials: the mean step of theta agrees.

    Each estimate is a mean over learners; they must agree within 4 standard errors of the difference.
    """
    P, N, c = 32, 64, Paper()
    steps = {}
    theta, _ = numpy_update(np.zeros(P), N, np.random.default_rng(1), c)
    steps["numpy"] = torch.tensor(theta)
    theta_naive, _ = naive_update([0.0] * 8, N, random.Random(1), c)
    steps["naive"] = torch.tensor(theta_naive)
    update = torch_updater(P, N, "float64", "eager", "cpu", seed=1)
    update()
    steps["torch"] = update.policy.theta.detach()
    ref = steps["torch"]
    assert ref.mean() < 0  # towards the optimum -10 deg
    for name in ("numpy", "naive"):
        x = steps[name]
        se = math.sqrt(ref.var() / len(ref) + x.var() / len(x))
        assert abs(float(x.mean() - ref.mean())) < 4 * se, name


def test_alternating_runs_take_each_command_in_turn_and_the_reference_after_each_round(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The headline's ratios compare figures taken in the same stretch of time: the commands' runs
    alternate, the reference is measured after each round, and every figure is a median."""
    import torchcoadapt.bench as bench

    calls: list[str] = []
    times = iter([0.030, 0.020, 0.050, 0.010, 0.040, 0.030])  # a, b, a, b, a, b

    def fake_time_train(overrides: list[str], timeout: float, env: object = None) -> dict[str, object]:
        calls.append(overrides[0])
        train_s = next(times)
        return {"command": overrides[0], "wall_s": 1 + train_s, "train_s": train_s,
                "startup_s": 1.0, "trial_steps": 600, "trial_steps_per_s": 600 / train_s}  # fmt: skip

    refs = iter([1.0, 3.0, 2.0])

    def reference() -> float:
        calls.append("ref")
        return next(refs)

    monkeypatch.setattr(bench, "time_train", fake_time_train)
    a, b = bench.time_train_alternating([["a"], ["b"]], 60, 3, reference=reference)
    assert calls == ["a", "b", "ref"] * 3
    assert a["train_s"] == 0.040 and b["train_s"] == 0.020 and a["reference"] == b["reference"] == 2.0
    assert a["trial_steps_per_s"] == pytest.approx(600 / 0.040) and a["runs"] == 3
    assert a["train_s_runs"] == [0.030, 0.050, 0.040] and b["train_s_runs"] == [0.020, 0.010, 0.030]
    # each run's rate over the reference taken after its round: a 20000/1, 12000/3, 15000/2
    assert a["ratio"] == pytest.approx(7500.0) and b["ratio"] == pytest.approx(20000.0)
    # logging's share, round by round: 1 - 0.020/0.030, 1 - 0.010/0.050, 1 - 0.030/0.040
    assert bench.paired_share(a, b) == pytest.approx(1 - 0.020 / 0.030)  # the median of 1/3, 4/5, 1/4
    assert bench.paired_share(b, a) == 0.0  # never below nothing
