"""The parameter-recovery study: ``python -m torchcoadapt.fit.recovery [reps=100] [seed=0]``
(and the model-choice study: ``... study=choice``).

The project's adaptive human (:class:`~torchcoadapt.model.human_models.AdaptiveHuman`) is simulated
``reps`` times at each of a grid of known parameters (McDougle et al. 2015's two rates, the
project's defaults; Smith et al. 2006's fitted two rates; a one-rate learner) on each protocol
(A-B-clamp, adaptation and washout, co-adaptation with a learning machine), all repetitions in
one batch; each simulated session is fitted with the model it came from (16 starts, execution
noise only, as the simulated human has). Printed per cell and parameter: the mean bias, the
relative bias, and the coverage of the 95 % Wald intervals (the share of repetitions whose
interval holds the true value; the target is 90-98 %, and with ``reps`` repetitions the share's
standard error is ``sqrt(0.95 x 0.05 / reps)``).

The table in docs/fit.md is this command's output.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from typing import Any

import torch

from torchcoadapt.fit.fitting import Data, fit_model
from torchcoadapt.fit.models import model
from torchcoadapt.fit.simulate import coadapt, made_up, replay

TRUTHS: dict[str, tuple[str, dict[str, float]]] = {
    "mcdougle": ("two_rate", {"a_fast": 0.92, "b_fast": 0.10, "a_slow": 0.99, "b_slow": 0.035}),
    "smith": ("two_rate", {"a_fast": 0.59, "b_fast": 0.21, "a_slow": 0.992, "b_slow": 0.02}),
    "one_rate": ("one_rate", {"a_fast": 0.0, "b_fast": 0.0, "a_slow": 0.97, "b_slow": 0.08}),
}
"""Parameter sets: name -> (model, parameters); execution noise 2 degrees, no state noise."""
EXECUTION_DEG = 2.0
PROTOCOLS: dict[str, list[tuple[int, float, bool]]] = {
    "abc": [(40, 0.0, False), (200, 30.0, False), (20, -30.0, False), (60, 0.0, True)],
    "washout": [(40, 0.0, False), (160, 30.0, False), (120, 0.0, False)],
}
"""Fixed protocols as (trials, bias_deg, clamp) blocks; ``coadapt`` (320 trials, a 30-degree twist,
the machine learning with ``optim.lr`` 0.05 every 10 trials) is simulated in closed loop."""
COADAPT = {"trials": 320, "bias_deg": 30.0, "lr": 0.05}


def simulate_cell(protocol: str, truth: dict[str, float], reps: int, seed: int) -> Data:
    """``reps`` simulated sessions of one cell, one batch."""
    params = {k: torch.full((reps,), v, dtype=torch.float64) for k, v in truth.items()}
    params["execution_deg"] = torch.full((reps,), EXECUTION_DEG, dtype=torch.float64)
    params["state_deg"] = torch.zeros(reps, dtype=torch.float64)
    if protocol == "coadapt":
        data, _ = coadapt(
            params,
            P=reps,
            trials=COADAPT["trials"],
            bias_deg=COADAPT["bias_deg"],
            lr=COADAPT["lr"],
            seed=seed,
        )
        return data
    return replay(made_up(PROTOCOLS[protocol], seed=seed), params, torch.Generator().manual_seed(seed))


def cell(protocol: str, name: str, reps: int, seed: int, starts: int = 16) -> dict[str, Any]:
    """Bias and Wald coverage of one (protocol, parameter set) cell."""
    which, truth = TRUTHS[name]
    data = simulate_cell(protocol, truth, reps, seed)
    m = model(which, state_noise=False)
    fits = fit_model(m, data, starts, torch.Generator().manual_seed(seed + 1))
    true = {**truth, "execution_deg": EXECUTION_DEG}
    rows = {}
    for key in m.free:
        est = torch.tensor([f.params[key] for f in fits], dtype=torch.float64)
        lo = torch.tensor([f.ci95[key][0] if f.ci95[key][0] is not None else math.nan for f in fits])
        hi = torch.tensor([f.ci95[key][1] if f.ci95[key][1] is not None else math.nan for f in fits])
        covered = (lo <= true[key]) & (true[key] <= hi)
        rows[key] = {
            "true": true[key],
            "mean": float(est.mean()),
            "bias": float(est.mean()) - true[key],
            "rel_bias": (float(est.mean()) - true[key]) / true[key],
            "median_rel_bias": (float(est.median()) - true[key]) / true[key],
            "coverage": float(covered.to(torch.float64).mean()),
            "no_interval": int(torch.isnan(lo).sum()),
        }
    return {"protocol": protocol, "truth": name, "model": which, "reps": reps, "params": rows,
            "flat_warnings": sum(bool(f.warnings) for f in fits)}  # fmt: skip


def model_choice(
    blocks: list[tuple[int, float, bool]], name: str, reps: int, seed: int, starts: int = 8
) -> dict[str, float]:
    """The share of ``reps`` sessions of the ``name`` human on ``blocks`` for which BIC (and AIC)
    picks the model the human came from, between ``one_rate`` and ``two_rate``."""
    which, truth = TRUTHS[name]
    params = {k: torch.full((reps,), v, dtype=torch.float64) for k, v in truth.items()}
    params["execution_deg"] = torch.full((reps,), EXECUTION_DEG, dtype=torch.float64)
    params["state_deg"] = torch.zeros(reps, dtype=torch.float64)
    data = replay(made_up(blocks, seed=seed), params, torch.Generator().manual_seed(seed))
    g = torch.Generator().manual_seed(seed + 1)
    one = fit_model(model("one_rate", False), data, starts, g, intervals=False)
    two = fit_model(model("two_rate", False), data, starts, g, intervals=False)
    picks_two_bic = torch.tensor([t.bic < o.bic for o, t in zip(one, two, strict=True)])
    picks_two_aic = torch.tensor([t.aic < o.aic for o, t in zip(one, two, strict=True)])
    want_two = which == "two_rate"
    return {
        "bic_correct": float((picks_two_bic == want_two).to(torch.float64).mean()),
        "aic_correct": float((picks_two_aic == want_two).to(torch.float64).mean()),
    }


CHOICE_PROTOCOLS: dict[str, list[tuple[int, float, bool]]] = {
    "abc (320 trials)": PROTOCOLS["abc"],
    "washout (320 trials)": PROTOCOLS["washout"],
    "adaptation only, 30 deg (100 trials)": [(20, 0.0, False), (80, 30.0, False)],
    "adaptation only, 10 deg (60 trials)": [(10, 0.0, False), (50, 10.0, False)],
}


def choice_table(reps: int, seed: int) -> str:
    """How often BIC and AIC pick the generating model (docs/fit.md's model-choice table)."""
    lines = ["| protocol | truth | BIC picks it | AIC picks it |", "|---|---|---|---|"]
    for label, blocks in CHOICE_PROTOCOLS.items():
        for name in TRUTHS:
            r = model_choice(blocks, name, reps, seed)
            lines.append(
                f"| {label} | {name} | {100 * r['bic_correct']:.0f} % | {100 * r['aic_correct']:.0f} % |"
            )
    return "\n".join(lines)


def table(cells: list[dict[str, Any]]) -> str:
    """The markdown table of docs/fit.md."""
    lines = [
        "| protocol | truth | parameter | true | mean estimate | bias | relative bias | 95 % CI coverage |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        for key, r in c["params"].items():
            lines.append(
                f"| {c['protocol']} | {c['truth']} | {key} | {r['true']:g} | {r['mean']:.4g} | "
                f"{r['bias']:+.3g} | {100 * r['rel_bias']:+.1f} % | {100 * r['coverage']:.0f} % |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    opts = {
        "reps": 100,
        "seed": 0,
        "protocols": "abc,washout,coadapt",
        "truths": ",".join(TRUTHS),
        "study": "recovery",
    }
    for arg in argv:
        key, _, value = arg.partition("=")
        if key not in opts:
            print(f"error: unknown key {key!r}; allowed: {', '.join(opts)}", file=sys.stderr)
            return 2
        opts[key] = value if key in ("protocols", "truths", "study") else int(value)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if opts["study"] == "choice":
        print(choice_table(int(opts["reps"]), int(opts["seed"])))
        print(f"\n{opts['reps']} sessions per row, seed {opts['seed']}, {time.perf_counter() - t0:.0f} s")
        return 0
    cells = []
    for protocol in str(opts["protocols"]).split(","):
        for name in str(opts["truths"]).split(","):
            cells.append(cell(protocol, name, int(opts["reps"]), int(opts["seed"])))
            print(f"# {protocol} {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    se = math.sqrt(0.95 * 0.05 / int(opts["reps"]))
    print(table(cells))
    print(f"\n{opts['reps']} repetitions per cell (coverage standard error {100 * se:.1f} points), "
          f"seed {opts['seed']}, {time.perf_counter() - t0:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
