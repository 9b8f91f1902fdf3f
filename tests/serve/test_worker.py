"""The learner process (``serve.learn_on=process``, :mod:`torchcoadapt.serve.worker`): its
updates equal the loop's, a failing job is one line, a killed process costs one resend."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
from dataclasses import replace

import pytest

from torchcoadapt.serve import worker
from torchcoadapt.serve.learner import ParticipantLearner, human_draws_noise
from torchcoadapt.serve.sim import SimParticipant, issued_from
from torchcoadapt.serve.worker import LearnerGoneError, LearnerProcess, shutdown

from .conftest import client_of, join, play_all, study_cfg, wait_gone

N, UPDATES = 5, 3
STUDY = ("play.input=auto", "human=adaptive", f"train.trials_per_update={N}", f"serve.trials={N * UPDATES}")


def test_the_process_runs_the_update_the_learner_would_run() -> None:
    """A participant's trials fed to two learners: one steps itself (``accept``, the loop's
    way), the other hands its updates to the process (``keep``, ``job``, ``restore``, the study's
    way): the same records, state bytes and next trials. A corrupt job's failure is one line,
    and the process goes on."""
    cfg = study_cfg(*STUDY)
    trials, noise = N * UPDATES, human_draws_noise(cfg)
    here, there = (ParticipantLearner(cfg, 3, trials, noise) for _ in range(2))
    sim = SimParticipant(cfg)
    process = LearnerProcess(cfg, trials, noise)
    try:
        for _ in range(N * UPDATES):
            assert here.issued == there.issued
            raws = [tuple(r) for r in sim.play(here.issued)["raw"]]
            expected = here.accept(here.replay(raws))  # type: ignore[arg-type]
            if not there.completes_update:
                assert there.accept(there.replay(raws)) == expected == (None, None)  # type: ignore[arg-type]
                continue
            assert there.keep(there.replay(raws))  # type: ignore[arg-type]
            job = there.job()
            record, state, snapshot = asyncio.run(process.update(job))
            there.restore(state, snapshot)
            got = record, state
            assert got == expected and expected[0] is not None
        assert here.updates == there.updates == UPDATES and here.done and there.done
        with pytest.raises(RuntimeError, match=r"^the update failed in the learner process: \w+") as err:
            asyncio.run(process.update(replace(job, base=b"not a state")))
        assert "\n" not in str(err.value)
        assert asyncio.run(process.update(job))[:2] == got  # the same process, still serving
    finally:
        process.close()
    assert process.jobs == UPDATES + 2
    shutdown()
    assert process.pids == [None]


class _Dies:
    """A job whose unpickling ends the process that receives it (a learner killed mid-job)."""

    number = 0

    def __reduce__(self):
        return os._exit, (9,)


def test_a_process_that_dies_with_a_job_is_replaced() -> None:
    cfg = study_cfg(*STUDY)
    process = LearnerProcess(cfg, N * UPDATES, human_draws_noise(cfg))
    try:
        process.start()
        with pytest.raises(LearnerGoneError, match=r"^the learner process ended during an update$"):
            asyncio.run(process.update(_Dies()))  # type: ignore[arg-type]  # twice: the job is run again once
        dead = worker._channel(0).proc
        assert dead is not None and dead.wait(timeout=30) == 9  # the second process, ended by the job
        learner = ParticipantLearner(cfg, 0, N * UPDATES, human_draws_noise(cfg))
        sim = SimParticipant(cfg)
        while not learner.completes_update:
            learner.accept(learner.replay([tuple(r) for r in sim.play(learner.issued)["raw"]]))  # type: ignore[arg-type]
        assert learner.keep(learner.replay([tuple(r) for r in sim.play(learner.issued)["raw"]]))  # type: ignore[arg-type]
        record, _, _ = asyncio.run(process.update(learner.job()))  # a new process takes the next job
        assert record["update"] == 0 and process.pid_of(0) not in (None, dead.pid)
    finally:
        process.close()


def test_a_killed_learner_process_loses_nothing(make_study, tmp_path, monkeypatch) -> None:
    """The learner process SIGKILLed between updates: the next update starts a new one; one that
    dies with an update in hand makes that trial a 503 (one line) that the page sends again.
    The study ends as an uninterrupted one, update for update."""
    study = make_study(*STUDY, folder=tmp_path / "killed")
    client = client_of(study)
    join(client, "a")
    sim = SimParticipant(study.cfg)
    st = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    page, nxt, pids = st["page"], st["next"], []
    gone = study.process.update

    async def dies(job):
        monkeypatch.setattr(study.process, "update", gone)  # once
        raise LearnerGoneError("the learner process ended during an update")

    while nxt is not None:
        body = sim.play(issued_from(nxt, page))
        if nxt["index"] == 2 * N - 1:  # the second update's trial: the process has run one update
            pids.append(study.process.pid_of(0))
            os.kill(pids[0], signal.SIGKILL)
            assert not wait_gone({pids[0]})
        if nxt["index"] == 3 * N - 1:
            monkeypatch.setattr(study.process, "update", dies)
            r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
            assert r.status_code == 503, r.text
            assert r.json() == {"error": "the server is busy: send the trial again", "status": 503}
        r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
        assert r.status_code == 200, (nxt["index"], r.text)
        nxt = r.json()["next"]
    assert study.process.pid_of(0) not in (None, pids[0])
    killed = study.store.updates_of("a")

    calm = make_study(*STUDY, "serve.learn_on=loop", folder=tmp_path / "calm")
    client = client_of(calm)
    join(client, "a")
    play_all(client, SimParticipant(calm.cfg))
    assert len(killed) == UPDATES
    assert killed == calm.store.updates_of("a")


def test_until_converged_runs_on_the_loop(make_study) -> None:
    """estimator.until_converged keeps its chunks in the learner between updates: not a job."""
    study = make_study(*STUDY, "estimator.until_converged=true")
    client = client_of(study)
    join(client, "a")
    play_all(client, SimParticipant(study.cfg))
    assert not study.learner("a").delegable
    assert study.process is not None and study.process.jobs == 0


def test_a_process_that_cannot_start_leaves_the_updates_to_the_loop(
    make_study, tmp_path, monkeypatch, caplog
) -> None:
    """An interpreter that exits at once: one warning, and the study's updates on the event loop
    (the same as a loop study's)."""
    monkeypatch.setattr(worker, "_CHANNELS", [])
    monkeypatch.setattr(worker, "_SAID", [])
    monkeypatch.setattr(worker.sys, "executable", "/bin/false")
    study = make_study(*STUDY, folder=tmp_path / "broken")
    client = client_of(study)
    join(client, "a")
    sim = SimParticipant(study.cfg)
    st = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    page, nxt, refused = st["page"], st["next"], 0
    with caplog.at_level("WARNING", logger="torchcoadapt.serve.worker"):
        while nxt is not None:
            body = sim.play(issued_from(nxt, page))
            r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
            if r.status_code == 503:
                refused += 1
                r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
            assert r.status_code == 200, r.text
            nxt = r.json()["next"]
    # it was started (in the background) at the first trial, so no update was ever handed to it
    assert refused == 0 and not study.process.usable and study.process.jobs == 0
    said = [r.getMessage() for r in caplog.records if r.name == "torchcoadapt.serve.worker"]
    assert said == [
        "the learner process could not start (it ended as it started): updates run on the event loop"
    ]
    calm = make_study(*STUDY, "serve.learn_on=loop", folder=tmp_path / "calm")
    client = client_of(calm)
    join(client, "a")
    play_all(client, SimParticipant(calm.cfg))
    assert study.store.updates_of("a") == calm.store.updates_of("a")


def test_participants_share_the_learner_processes(make_study, tmp_path) -> None:
    """serve.learner_processes=2: participant numbers 0 and 1 update in two processes, each as
    the loop would."""
    updates = {}
    for where in ("process", "loop"):
        study = make_study(
            *STUDY, f"serve.learn_on={where}", "serve.learner_processes=2", folder=tmp_path / where
        )
        client = client_of(study)
        for pid in ("a", "b"):
            join(client, pid)
            play_all(client, SimParticipant(study.cfg))
        updates[where] = [study.store.updates_of(pid) for pid in ("a", "b")]
        if where == "process":
            assert study.process.jobs == 2 * UPDATES
            assert None not in study.process.pids and study.process.pid_of(0) != study.process.pid_of(1)
    assert updates["process"] == updates["loop"]
    assert all(len(u) == UPDATES for u in updates["loop"])


def test_the_process_run_by_hand_says_what_it_is() -> None:
    """``python -m torchcoadapt.serve.worker`` without the server's socket: one line, exit 2."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "torchcoadapt.serve.worker", "77"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2
    assert done.stderr == "error: descriptor 77 is not a socket of the study server\n"


def test_a_cancelled_update_leaves_the_process_serving() -> None:
    """An update whose request gave up (its task cancelled) before the answer came: the answer is
    dropped, and the next job is answered (the replies' reader goes on)."""
    cfg = study_cfg(*STUDY)
    learner = ParticipantLearner(cfg, 0, N * UPDATES, human_draws_noise(cfg))
    sim = SimParticipant(cfg)
    while not learner.completes_update:
        learner.accept(learner.replay([tuple(r) for r in sim.play(learner.issued)["raw"]]))  # type: ignore[arg-type]
    assert learner.keep(learner.replay([tuple(r) for r in sim.play(learner.issued)["raw"]]))  # type: ignore[arg-type]
    job = learner.job()
    process = LearnerProcess(cfg, N * UPDATES, human_draws_noise(cfg))

    async def go():
        first = asyncio.ensure_future(process.update(job))
        await asyncio.sleep(0)
        first.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await first
        return await asyncio.wait_for(process.update(job), 60)

    try:
        record, _, _ = asyncio.run(go())
        assert record["update"] == 0
    finally:
        process.close()
