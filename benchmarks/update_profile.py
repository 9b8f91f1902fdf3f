"""Where one full update of the native engine spends its time: ``python benchmarks/update_profile.py``.

The benchmark's update (``torchcoadapt.bench.torch_updater``: trials, scores, estimate, step) at
``--batch`` trials (default 65 536 = 1 024 learners x 64), with its parts timed by wrapping them:
the starts and targets (``ReachTask.draw``, ``ReachTask.points``), the noise seeds, the kernel,
the scores (the mean's matrix and the coefficients ``K`` by one autograd call, then ``K sex``),
and the rest. Medians over
``--updates`` updates after three warm-up updates.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torchcoadapt.engines.chooser as chooser
import torchcoadapt.engines.native as native
import torchcoadapt.model.task as task
from torchcoadapt.bench import torch_updater

PARTS: dict[str, list[float]] = {}


def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        PARTS.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    return wrapper


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=65536)
    parser.add_argument("--trials", type=int, default=64)
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--updates", type=int, default=20)
    args = parser.parse_args()
    if not native.available():
        raise SystemExit("the native kernel cannot be built here (no C compiler)")
    task.ReachTask.draw = timed("starts and targets", task.ReachTask.draw)
    task.ReachTask.points = timed("starts and targets ", task.ReachTask.points)
    native.trial_seeds = timed("noise seeds", native.trial_seeds)
    native.run_kernel = timed("kernel", native.run_kernel)
    native.mean_and_coefficients = timed("scores", native.mean_and_coefficients)
    native.coefficient_scores = timed("scores ", native.coefficient_scores)
    chooser.native_rollout = timed("rollout", chooser.native_rollout)
    P = args.batch // args.trials
    update = timed("update", torch_updater(P, args.trials, args.dtype, "native", "cpu"))
    for _ in range(3):
        update()
    PARTS.clear()
    steps = sum(update() for _ in range(args.updates)) / args.updates
    med = {name: statistics.median(ts) * 1e3 for name, ts in PARTS.items()}
    med["scores"] += med.pop("scores ")  # the coefficients, then their product with the sums
    med["starts and targets"] += med.pop("starts and targets ")  # the draws, then their placement
    parts = ("starts and targets", "noise seeds", "kernel", "scores")
    med["rest"] = med["update"] - sum(med[p] for p in parts)
    print(f"batch {args.batch} {args.dtype}: {steps:.0f} live trial-steps per update")
    for name in (*parts, "rest", "update"):
        print(f"  {name:20s} {med[name]:7.2f} ms")
    print(f"  {steps / med['update'] * 1e3:.3g} trial-steps/s")


if __name__ == "__main__":
    main()
