"""Fit a person: ``python -m torchcoadapt.fit session=<session.jsonl> [out=<dir>] [key=value ...]``.

Reads a recorded person's trials (a play session, one participant of an online study's export,
a train run's trials in the session format, or a folder of such session.jsonl files: one
participant each), fits the learning-rule models by maximum likelihood, picks one by BIC, draws a
parametric bootstrap, and recommends the machine learning rate ``optim.lr`` for that person.

Writes into ``out`` (default: ``fit/`` beside the session file, or inside the folder):
``fit.json`` (models, chosen, recommendation), ``fit.png``, ``residuals.png``,
``recommendation.png`` and ``summary.txt`` (the summary printed at the end). See docs/fit.md.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from torchcoadapt.config.compose import help_page, wants_help
from torchcoadapt.config.schema import did_you_mean
from torchcoadapt.fit import observe, report
from torchcoadapt.fit.bootstrap import bootstrap
from torchcoadapt.fit.fitting import Fit, choose, fit_model
from torchcoadapt.fit.kalman import kalman_predict
from torchcoadapt.fit.models import MODELS, PARAM_KEYS, Model, model
from torchcoadapt.fit.observe import FitInputError
from torchcoadapt.records.rundir import claim_run

DEFAULTS: dict[str, Any] = {
    "models": "one_rate,two_rate",
    "starts": 16,
    "bootstrap": 200,
    "seed": 0,
    "aim_steps": 1,
    "state_noise": False,
    "min_trials": observe.MIN_TRIALS,
    "level_deg": 1.0,
    "stable": 0.95,
    "horizon": 0,
    "recommend": True,
    "figures": True,
}
HELP = {
    "session": "(required) a session.jsonl, or a folder of them (one participant each)",
    "out": "<session dir>/fit (refused: a file, another app's run, a non-empty folder not an earlier fit's)",
    "models": f"comma-separated, of {', '.join(MODELS)} (default {DEFAULTS['models']})",
    "starts": "starts of the maximum-likelihood search per model (16)",
    "bootstrap": "parametric bootstrap draws of the chosen model (200; 0: none)",
    "seed": "seed of the starts and the bootstrap (0)",
    "aim_steps": "steps with a command the hand direction is averaged over (1: the first)",
    "state_noise": "fit Albert & Shadmehr's state noise too (false: execution noise only, = least squares)",
    "min_trials": f"fewest trials with a hand direction per participant ({observe.MIN_TRIALS})",
    "level_deg": "the residual the recommended machine must bring the pair under (1.0)",
    "stable": "the probability of a stable pair the recommendation must keep (0.95)",
    "horizon": "trials the recommendation looks ahead (0: the session's length)",
    "recommend": "recommend the machine's learning rate (true)",
    "figures": "draw the figures (true)",
}
USAGE = "usage: python -m torchcoadapt.fit session=<session.jsonl> [out=<dir>] [key=value ...]"


def _bool(key: str, value: str) -> bool:
    if value.lower() in ("true", "1", "yes"):
        return True
    if value.lower() in ("false", "0", "no"):
        return False
    raise ValueError(f"{key}={value!r} is not allowed: {key} must be true or false")


def _int(key: str, value: str, lo: int, hi: int = 10**9) -> int:
    try:
        v = int(value)
    except ValueError:
        v = lo - 1
    if not lo <= v <= hi:
        raise ValueError(f"{key}={value!r} is not allowed: {key} must be an integer in [{lo}, {hi}]")
    return v


def _float(key: str, value: str, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and lo < v <= hi):
        raise ValueError(f"{key}={value!r} is not allowed: {key} must be a number in ({lo:g}, {hi:g}]")
    return v


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    """``key=value`` arguments; raises ValueError with a one-line reason on anything else."""
    args: dict[str, Any] = dict(DEFAULTS)
    seen: set[str] = set()
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ValueError(f"{arg!r} is not key=value (see --help)")
        if key not in HELP:
            raise ValueError(f"unknown key {key!r}{did_you_mean(key, HELP)}; allowed keys: {', '.join(HELP)}")
        if key in seen:
            raise ValueError(f"{key} is given twice")
        seen.add(key)
        if key in ("session", "out"):
            if not value:
                raise ValueError(f"{key}= needs a path")
            args[key] = value
        elif key == "models":
            names = [n.strip() for n in value.split(",") if n.strip()]
            bad = [n for n in names if n not in MODELS]
            if not names or bad:
                hint = did_you_mean(bad[0], MODELS) if bad else ""
                raise ValueError(
                    f"models={value!r} is not allowed{hint}: a comma-separated list of {', '.join(MODELS)}"
                )
            args[key] = ",".join(dict.fromkeys(names))
        elif key in ("state_noise", "recommend", "figures"):
            args[key] = _bool(key, value)
        elif key == "starts":
            args[key] = _int(key, value, 1, 1024)
        elif key == "bootstrap":
            args[key] = _int(key, value, 0, 100_000)
        elif key == "seed":
            args[key] = _int(key, value, 0, 2**63 - 1)
        elif key == "aim_steps":
            args[key] = _int(key, value, 1, 1000)
        elif key == "min_trials":
            args[key] = _int(key, value, 10, 10**7)
        elif key == "horizon":
            args[key] = _int(key, value, 0, 100_000)
        elif key == "level_deg":
            args[key] = _float(key, value, 0.0, 180.0)
        elif key == "stable":
            args[key] = _float(key, value, 0.0, 1.0)
    if "session" not in args:
        raise ValueError("session=<path> is required (see --help)")
    return args


def help_text() -> str:
    keys = {k: v for k, v in HELP.items()}
    examples = (
        "python -m torchcoadapt.fit session=outputs/play/<date>/<time>/session.jsonl",
        "python -m torchcoadapt.fit session=<session.jsonl> out=outputs/fit/alice bootstrap=500",
        "python -m torchcoadapt.fit session=outputs/serve/study/export state_noise=true",
    )
    return help_page(f"{USAGE}\n\n{__doc__}", keys, examples)


def check_out(out: Path) -> None:
    """Refuse an ``out`` the fit must not write into: a non-empty folder (hidden files aside) that
    is not an earlier fit's."""
    if out.is_dir():
        entries = [p for p in out.iterdir() if not p.name.startswith(".")]
        if entries:
            previous = out / "fit.json"
            ours = False
            if previous.is_file():
                try:
                    import json

                    ours = json.loads(previous.read_text()).get("app") == report.APP
                except (OSError, ValueError, AttributeError):
                    ours = False
            foreign = [p.name for p in entries if p.name not in report.FILES]
            if not ours or foreign:
                what = ", ".join(sorted(foreign or [p.name for p in entries])[:3])
                raise FitInputError(
                    f"out={out} is not empty and is not an earlier fit's folder (it holds {what}): "
                    "choose another out="
                )


def _record(fits: list[Fit]) -> dict[str, Any]:
    """A model's entry in ``fit.json``: one participant's, or the participants' together."""
    if len(fits) == 1:
        return fits[0].record()
    P = len(fits)
    first = fits[0].record()
    params, ci = {}, {}
    for k in PARAM_KEYS:
        v = torch.tensor([f.params[k] for f in fits], dtype=torch.float64)
        mean, se = float(v.mean()), float(v.std()) / math.sqrt(P)
        params[k] = mean
        ci[k] = [mean - 1.959963984540054 * se, mean + 1.959963984540054 * se]
    return {
        **first,
        "params": params,
        "ci95": ci,
        "loglik": sum(f.loglik for f in fits),
        "aic": sum(f.aic for f in fits),
        "bic": sum(f.bic for f in fits),
        "n_trials": sum(f.n_trials for f in fits),
        "warnings": [w for f in fits for w in f.warnings],
        "population": "params: the participants' mean; ci95: its 95 % interval, mean +- 1.96 sd / sqrt P",
    }


def _train_command(fit: Fit, lr: float, cfg: dict[str, Any]) -> str:
    p = fit.params
    rates = "two" if fit.model.rates == 2 else "one"
    keys = [f"human.rates={rates}"]
    if rates == "two":
        keys += [f"human.a_fast={p['a_fast']:.4g}", f"human.b_fast={p['b_fast']:.4g}"]
    keys += [f"human.a_slow={min(p['a_slow'], 1.0):.6g}", f"human.b_slow={p['b_slow']:.4g}"]
    keys += ["human.planning_deg=0", f"human.execution_deg={p['execution_deg']:.3g}"]
    env = cfg.get("env", {})
    tpu = cfg.get("train", {}).get("trials_per_update", 10)
    return (
        f"python -m torchcoadapt.train human=adaptive {' '.join(keys)} "
        f"env.bias_deg={env.get('bias_deg', 10.0):g} train.timeline=person "
        f"train.trials_per_update={tpu} optim.lr={lr:.4g}"
    )


def run(args: dict[str, Any]) -> dict[str, Any]:
    """The fit of ``args`` (parsed); returns the result written to ``fit.json``."""
    t0 = time.perf_counter()
    source = Path(args["session"])
    default_out = (source if source.is_dir() else source.parent) / "fit"
    out = Path(args["out"]) if "out" in args else default_out
    # The run-directory contract (torchcoadapt.records.rundir): claimed and locked before any work;
    # another app's run, a file or a folder held by another process is refused in one line, and a
    # refused or failed fit removes only what it made (the folder, where it created it).
    with claim_run(out, app="fit", key="out"):
        check_out(out)
        people = observe.read(source, args["aim_steps"], args["min_trials"])
        data = observe.data_of(people)
        models: dict[str, Model] = {n: model(n, args["state_noise"]) for n in args["models"].split(",")}
        _check_counts(people, max(m.k for m in models.values()))
        generator = torch.Generator().manual_seed(args["seed"])
        fits = {n: fit_model(m, data, args["starts"], generator) for n, m in models.items()}
        chosen, evidence = choose(fits)
        result = _result(args, source, people, data, fits, chosen, evidence)
        best = fits[chosen]
        population = _population(args, people, best, generator, result)
        rec = _recommendation(args, people, best, population, result)
        result["seconds"] = time.perf_counter() - t0
        observed = _observed(best[0], people[0], data) if args["figures"] else None
        text = _write(out, args, result, observed, rec)
    result["_summary"] = text
    result["_out"] = str(out)
    return result


def _check_counts(people: list[observe.Participant], largest: int) -> None:
    """Refuse a participant with fewer than 5 observed trials per parameter of the largest model."""
    for p in people:
        n_obs = int(torch.isfinite(p.y).sum())
        if n_obs < 5 * largest:
            raise FitInputError(f"{p.path}: {n_obs} trials; {largest} parameters need at least {5 * largest}")


def _result(
    args: dict[str, Any],
    source: Path,
    people: list[observe.Participant],
    data: Any,
    fits: dict[str, Any],
    chosen: str,
    evidence: Any,
) -> dict[str, Any]:
    """``fit.json``'s record of the models fitted, before the bootstrap and the recommendation."""
    result: dict[str, Any] = {
        "app": report.APP,
        "source": str(source),
        "sessions": [str(p.path) for p in people],
        "participants": len(people),
        "n_trials": int(data.n.sum()),
        "observable": (
            f"initial hand direction relative to the target, mean over the first {args['aim_steps']} "
            "step(s) with a command; input: the error of the first screen motion (0 under a clamp)"
        ),
        "options": dict(args),
        "models": {n: _record(fs) for n, fs in fits.items()},
        "chosen": chosen,
        "evidence": evidence,
        "warnings": [w for p in people for w in p.warnings],
    }
    if len(people) > 1:
        result["per_participant"] = [
            {"session": str(p.path), "models": {n: fs[i].record() for n, fs in fits.items()}}
            for i, p in enumerate(people)
        ]
    return result


def _population(
    args: dict[str, Any],
    people: list[observe.Participant],
    best: list[Fit],
    generator: torch.Generator,
    result: dict[str, Any],
) -> dict[str, torch.Tensor]:
    """The fitted humans as a population: the bootstrap's draws (recorded in ``result``), or the
    participants' fits themselves without a bootstrap."""
    if args["bootstrap"] <= 0:
        return {k: torch.tensor([f.params[k] for f in best], dtype=torch.float64) for k in PARAM_KEYS}
    draws, summaries = [], []
    for i, p in enumerate(people):
        d, s = bootstrap(best[i], p, args["bootstrap"], generator)
        draws.append(d)
        summaries.append(s)
    result["bootstrap"] = (
        summaries[0] if len(people) == 1 else {"draws": args["bootstrap"], "per_participant": summaries}
    )
    if len(people) > 1:
        result["bootstrap"]["ci95"] = summaries[0]["ci95"]
        result["bootstrap"]["bias"] = summaries[0]["bias"]
    return {k: torch.cat([d[k] for d in draws]) for k in PARAM_KEYS}


def _recommendation(
    args: dict[str, Any],
    people: list[observe.Participant],
    best: list[Fit],
    population: dict[str, torch.Tensor],
    result: dict[str, Any],
) -> dict[str, Any] | None:
    """The machine's learning rate for the fitted population (recorded in ``result``)."""
    if not args["recommend"]:
        result["recommendation"] = {"optim_lr": None, "by": "not asked (recommend=false)"}
        return None
    from torchcoadapt.fit import recommend

    first = people[0]
    cfg = first.config
    bias = float(cfg.get("env", {}).get("bias_deg", 10.0))
    if abs(bias) < observe.MIN_PERTURBATION_DEG:
        bias = float(first.protocol.bias_deg.abs().max())
    setting = recommend.Setting(
        bias_deg=bias,
        trials_per_update=int(cfg.get("train", {}).get("trials_per_update", 10)),
        gamma=float(cfg.get("estimator", {}).get("gamma", 0.5)),
        sigma=first.protocol.sigma,
        decay=float(cfg.get("optim", {}).get("decay", 0.0)),
        session_lr=float(cfg.get("optim", {}).get("lr", 0.1)),
        theta0_deg=float(cfg.get("policy", {}).get("theta0_deg", 0.0)),
        horizon=args["horizon"] or first.N,
        level_deg=args["level_deg"],
        stable=args["stable"],
    )
    rec = recommend.recommend(population, setting, seed=args["seed"])
    if rec["optim_lr"] is not None:
        rec["train_command"] = _train_command(best[0], rec["optim_lr"], cfg)
    result["recommendation"] = {k: v for k, v in rec.items() if not k.startswith("_")}
    return rec


def _write(
    out: Path,
    args: dict[str, Any],
    result: dict[str, Any],
    observed: dict[str, Any] | None,
    rec: dict[str, Any] | None,
) -> str:
    """Write the figures, ``summary.txt`` and ``fit.json`` (each atomically) into the claimed
    ``out``; the summary's text."""
    result["figures"] = report.figures(out, observed, rec) if observed is not None else []
    text = report.summary(result)
    report.write_atomic(out / "summary.txt", (text + "\n").encode())
    report.write_json(out / "fit.json", result)
    return text


def _observed(fit: Fit, person: observe.Participant, data: Any) -> dict[str, Any]:
    """The chosen model's one-step predictions of participant 0's hand directions."""
    m = fit.model
    p = m.params(fit.z[None])
    a = torch.stack([p["a_fast"], p["a_slow"]], -1).detach()
    b = torch.stack([p["b_fast"], p["b_slow"]], -1).detach()
    w = p["state_deg"].detach() ** 2
    q = torch.stack([w * (m.rates == 2), w], -1)
    r = p["execution_deg"].detach() ** 2
    N = person.N
    _, mean, var = kalman_predict(a, b, q, r, data.y[:1, :N], data.e[:1, :N], data.mask[:1, :N])
    return {
        "trial": torch.arange(1, N + 1),
        "y": person.y,
        "e": person.e,
        "mean": mean[0].detach(),
        "sd": var[0].detach().sqrt(),
        "perturbation": person.perturbation_deg,
        "model": m.name,
    }


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if wants_help(argv):
        print(help_text())
        return 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small tensors: one thread is faster, and fair on a shared machine
    try:
        args = parse_args(argv)
        result = run(args)
    except (ValueError, FitInputError) as err:
        print(f"error: {str(err).splitlines()[0] if str(err) else type(err).__name__}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"error: cannot read or write ({err.strerror or err}): {err.filename or ''}", file=sys.stderr)
        return 2
    except Exception as err:  # a failure of the fit itself: one line, not a traceback
        print(
            f"error: the fit failed ({type(err).__name__}: {str(err).splitlines()[0][:200]})", file=sys.stderr
        )
        return 1
    finally:
        torch.set_num_threads(threads)
    print(result["_summary"])
    print(f"fit.json and figures in {result['_out']} ({result['seconds']:.1f} s)")
    return 0
