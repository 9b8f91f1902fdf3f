"""How fast ``python -m torchcoadapt.fit`` is: ``python benchmarks/fit_speed.py [--quick]``.

Targets (on a 2-core machine): a 500-trial session fitted with the two-rate model from
16 starts in <= 2 s, and a 200-draw parametric bootstrap in <= 20 s. Printed: each stage's
wall-clock seconds (best of ``--repeat`` runs) for the two-rate model with execution noise only
(``state_noise=false``, the default) and with Albert & Shadmehr's state noise too
(``state_noise=true``), and the command a user runs, end to end (a subprocess: imports included).
One torch thread, as the command uses. The state-noise model's filter is the C kernel where a
compiler is here (torchcoadapt/fit/ckalman.py); ``TORCHCOADAPT_FIT_TORCH=1`` measures the torch
filter instead. The load average is printed beside the figures: the machine may be shared.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchcoadapt.fit import ckalman
from torchcoadapt.fit.bootstrap import bootstrap
from torchcoadapt.fit.fitting import fit_model
from torchcoadapt.fit.models import model
from torchcoadapt.fit.observe import Participant
from torchcoadapt.fit.simulate import TWO_RATE, made_up, replay, write_session

BLOCKS = [(50, 0.0, False), (300, 30.0, False), (30, -30.0, False), (120, 0.0, True)]
"""A 500-trial A-B-clamp session."""


def best_of(repeat: int, fn) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="one repeat, no state-noise bootstrap")
    args = parser.parse_args()
    repeat = 1 if args.quick else args.repeat
    torch.set_num_threads(1)
    protocol = made_up(BLOCKS, seed=0)
    truth = {k: torch.tensor([v], dtype=torch.float64) for k, v in TWO_RATE.items()}
    data = replay(protocol, truth, torch.Generator().manual_seed(0))
    person = Participant(path=Path("bench"), y=data.y[0], e=data.e[0], protocol=protocol, config={})
    print(f"500-trial A-B-clamp session of the two-rate human; torch {torch.__version__}, 1 thread")
    why = ckalman.unavailable_reason()
    where = "C kernel" if why is None else f"torch loop ({why})"
    print(f"  Kalman filter: {where}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for state_noise in (False, True):
        m = model("two_rate", state_noise)
        label = "state_noise=" + str(state_noise).lower()
        t, fits = best_of(repeat, lambda m=m: fit_model(m, data, 16, torch.Generator().manual_seed(0)))
        print(f"  fit, 16 starts, with Wald intervals, {label}: {t:.2f} s (target <= 2 s)")
        if state_noise and args.quick:
            continue
        fit = fits[0]  # type: ignore[index]
        t, _ = best_of(1, lambda fit=fit: bootstrap(fit, person, 200, torch.Generator().manual_seed(1)))
        print(f"  bootstrap, 200 draws (simulate + refit), {label}: {t:.2f} s (target <= 20 s)")
    with tempfile.TemporaryDirectory() as tmp:
        session = write_session(Path(tmp) / "session.jsonl", protocol, data.y[0], data.e[0])
        for extra in (["bootstrap=0", "recommend=false", "figures=false"], []):
            cmd = [sys.executable, "-m", "torchcoadapt.fit", f"session={session}", f"out={tmp}/fit", *extra]
            t = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            wall = time.perf_counter() - t
            assert done.returncode == 0, done.stderr
            print(f"  the command: python -m torchcoadapt.fit session=... {' '.join(extra)}: {wall:.1f} s")
    print(f"  load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
