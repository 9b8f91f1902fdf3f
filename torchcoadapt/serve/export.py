"""A participant's trials as play's ``session.jsonl`` (:mod:`torchcoadapt.records.session`), so that
``analyze``, ``human=replay`` and the fit read an online study as they read a session of ``play``.

Every step line is recomputed from what was stored (the issued trial and the page's deflections)
by the server's own replay (:func:`~torchcoadapt.serve.trial.simulate`): it is what the learner
learnt from. ``time`` is seconds since the participant's first trial began, on the page's clock.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from torchcoadapt.records.session import SessionWriter
from torchcoadapt.serve.store import Store, TrialRow
from torchcoadapt.serve.trial import Issued, Simulated, simulate


def issued_of(record: dict[str, Any]) -> Issued:
    """The :class:`Issued` trial of its stored record."""
    fields = {f.name for f in dataclasses.fields(Issued)}
    values = {k: v for k, v in record.items() if k in fields}
    for key in ("start", "target", "seeds", "M", "D", "sigma"):
        values[key] = tuple(values[key])
    if values.get("human_seeds") is not None:
        values["human_seeds"] = tuple(values["human_seeds"])
    return Issued(**values)


def replayed(row: TrialRow, gamma: float) -> tuple[Issued, Simulated]:
    issued = issued_of(row.issued)
    return issued, simulate(issued, [tuple(r) for r in row.raw], gamma)  # type: ignore[misc]


def write_session(store: Store, pid: str, path: Path, config: dict[str, Any], meta: dict[str, Any]) -> int:
    """Write participant ``pid``'s session to ``path`` (a new file); return its trial count."""
    gamma = float(config["estimator"]["gamma"])
    rows = store.trials_of(pid)
    updates = store.updates_of(pid)
    writer = SessionWriter(path, config=config, meta=meta)
    first = rows[0].t0 if rows else 0.0
    by_trial = {u["after_trial"]: u for u in updates}
    try:
        for row in rows:
            issued, sim = replayed(row, gamma)
            base = (row.t0 - first) / 1000.0
            for t in range(sim.steps):
                writer.step(
                    trial=row.trial,
                    t=t,
                    time=base + row.t_ms[t] / 1000.0,
                    raw=sim.raw[t],
                    u=sim.u[t],
                    x=sim.x[t],
                    a=sim.a[t],
                    pos=sim.pos[t],
                    next_pos=sim.pos[t + 1],
                    target=issued.target,
                    reward=sim.reward[t],
                )
            writer.end_trial(
                row.trial,
                steps=sim.steps,
                reached=sim.reached,
                reach_s=round(row.reach_s, 6),
                theta_deg=row.theta_deg,
                start=list(issued.start),
                target=list(issued.target),
                block=row.block,
                distortion=issued.env["distortion"],
                **{"return": sim.ret},
            )
            if row.trial in by_trial:
                writer.update(**by_trial[row.trial])
    finally:
        done = store.participant(pid)
        writer.close("completed" if done is not None and done.completed else "closed")
    return len(rows)
