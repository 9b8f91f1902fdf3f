"""Faults: the server SIGKILLed mid-study and started again, SIGTERM, a page sending again.

The server runs as ``python -m torchcoadapt.serve`` (a child process on a loopback port); the
participants are simulated (the project's humans as HTTP clients, :mod:`torchcoadapt.serve.sim`).
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading

import httpx
import pytest

from torchcoadapt.serve.sim import SimParticipant, issued_from
from torchcoadapt.serve.store import Store, sqlite_url

from .conftest import client_of, descendants, join, play_all, wait_gone

N, TRIALS = 5, 30
STUDY = (
    "play.input=auto",
    "human=adaptive",
    f"train.trials_per_update={N}",
    f"serve.trials={TRIALS}",
    "seed=4",
)


class Remote:
    """One simulated participant over HTTP (its own cookie jar)."""

    def __init__(self, url: str, pid: str, sim: SimParticipant) -> None:
        self.http = httpx.Client(base_url=url, timeout=30)
        self.pid, self.sim = pid, sim
        assert self.http.get(f"/?participant={pid}").status_code == 200

    def rebase(self, url: str) -> None:
        cookies = self.http.cookies
        self.http = httpx.Client(base_url=url, timeout=30, cookies=cookies)

    def state(self) -> dict:
        r = self.http.get("/api/state", headers={"X-Tab": self.sim.tab})
        assert r.status_code == 200, r.text
        return r.json()

    def post(self, body: dict) -> httpx.Response:
        return self.http.post("/api/trial", json=body, headers={"X-Tab": self.sim.tab})


def _updates(folder, pid: str) -> list[dict]:
    store = Store(sqlite_url(folder / "study.sqlite"))
    try:
        return store.updates_of(pid)
    finally:
        store.close()


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_sigkill_loses_no_acknowledged_trial_and_the_learner_continues_bit_for_bit(
    start_server, make_study, tmp_path
) -> None:
    folder = tmp_path / "study"
    server = start_server(folder, *STUDY)
    sim = SimParticipant(make_study(*STUDY).cfg)
    p = Remote(server.url, "k", sim)
    st = p.state()
    page, bodies = st["page"], {}
    for _ in range(12):  # into the third batch: the restart replays trials 10, 11 from the database
        body = sim.play(issued_from(st["next"], page))
        bodies[body["trial"]] = body
        r = p.post(body)
        assert r.status_code == 200
        st = {**st, **r.json()}
    # trial 12 is in flight when the server is killed
    body = sim.play(issued_from(st["next"], page))
    bodies[12] = body

    def send() -> None:
        with contextlib.suppress(httpx.HTTPError):  # killed before it answered: the page sends it again
            p.post(body)

    sent = threading.Thread(target=send)
    sent.start()
    below = descendants(server.proc.pid)  # the learner process
    assert below, "no learner process"
    server.proc.send_signal(signal.SIGKILL)
    server.proc.wait(timeout=30)
    sent.join(timeout=30)
    assert not wait_gone(below)  # a SIGKILLed server leaves no process behind

    again = start_server(folder, *STUDY)
    p.rebase(again.url)
    st = p.state()
    assert st["trial"] in (12, 13)  # 0-11 were acknowledged: all there; 12 if it was committed
    if st["trial"] == 12:
        assert p.post(bodies[12]).status_code == 200  # the page sends it again
    assert p.post(bodies[5]).json()["duplicate"] is True  # an old one again: ignored
    st = p.state()
    while st["next"] is not None:
        body = sim.play(issued_from(st["next"], page))
        r = p.post(body)
        assert r.status_code == 200, r.text
        st = {**st, **r.json()}
    assert st["done"] and st["completion"]["code"]
    code, out = again.stop(signal.SIGTERM)
    assert code == 0, out
    killed = _updates(folder, "k")

    # the same participant, uninterrupted (in-process), given the same trials
    study = make_study(*STUDY)
    client = client_of(study)
    join(client, "k")
    play_all(client, SimParticipant(study.cfg))
    uninterrupted = study.store.updates_of("k")
    assert len(killed) == TRIALS // N
    assert killed == uninterrupted  # every update's gradient and theta, bit for bit


def test_sigterm_finishes_what_is_in_flight_and_exits(start_server, make_study, tmp_path) -> None:
    folder = tmp_path / "study"
    server = start_server(folder, *STUDY)
    cfg = make_study(*STUDY).cfg
    people = [Remote(server.url, f"p{i}", SimParticipant(cfg)) for i in range(6)]
    bodies = []
    for p in people:
        st = p.state()
        for _ in range(N - 1):  # the next trial of each completes an update: the slowest request
            p.post(p.sim.play(issued_from(st["next"], st["page"])))
            st = p.state()
        bodies.append(p.sim.play(issued_from(st["next"], st["page"])))
    answers: dict[str, int] = {}

    def send(p: Remote, body: dict) -> None:
        try:
            answers[p.pid] = p.post(body).status_code
        except httpx.HTTPError:
            answers[p.pid] = -1  # not accepted: the server had stopped listening

    threads = [threading.Thread(target=send, args=(p, b)) for p, b in zip(people, bodies, strict=True)]
    for t in threads:
        t.start()
    below = descendants(server.proc.pid)
    assert below, "no learner process"
    code, out = server.stop(signal.SIGTERM)
    for t in threads:
        t.join(timeout=30)
    assert code == 0, out
    assert not wait_gone(below)
    assert "stopped: every acknowledged trial is in the database" in out
    assert "Traceback" not in out
    store = Store(sqlite_url(folder / "study.sqlite"))
    try:
        for p in people:
            have = {t.trial for t in store.trials_of(p.pid)}
            if answers[p.pid] == 200:
                assert N - 1 in have  # acknowledged: committed, with its update
                assert len(store.updates_of(p.pid)) == 1
            assert have >= set(range(N - 1))
    finally:
        store.close()
    assert any(v == 200 for v in answers.values()), answers


def test_a_resent_trial_is_acknowledged_and_ignored(make_study) -> None:
    study = make_study(*STUDY)
    client = client_of(study)
    join(client, "r")
    sim = SimParticipant(study.cfg)
    st = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    body = sim.play(issued_from(st["next"], st["page"]))
    first = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab}).json()
    for _ in range(3):  # a reload resends everything unacknowledged; the first copy stays
        again = client.post(
            "/api/trial", json={**body, "t0": body["t0"] + 1}, headers={"X-Tab": sim.tab}
        ).json()
        assert again["duplicate"] is True and again["trial"] == first["trial"] == 1
    rows = study.store.trials_of("r")
    assert [r.trial for r in rows] == [0] and rows[0].t0 == body["t0"]
    assert json.loads(json.dumps(rows[0].raw)) == body["raw"]
