"""Storage: a trial is committed before it is acknowledged, once; the learner's state with its
update; a reopened study resumes bit for bit; the export reads as play's session.jsonl.

Each test runs on SQLite (WAL, the default) and on PostgreSQL where one is reachable at
``$TCA_TEST_POSTGRES_URL`` (``scripts/postgres-local.sh start`` prints it); there it skips with
the reason otherwise.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys

import pytest
from sqlalchemy import create_engine, text

from torchcoadapt.records.session import read_session
from torchcoadapt.serve.sim import SimParticipant, issued_from
from torchcoadapt.serve.store import Store

from .conftest import PG_URL_ENV, ROOT, client_of, join, play_all

N, TRIALS = 4, 12
STUDY = (
    "play.input=auto",
    "human=adaptive",
    f"train.trials_per_update={N}",
    f"serve.trials={TRIALS}",
    "seed=2",
)


def _postgres_skip() -> str | None:
    url = os.environ.get(PG_URL_ENV)
    if not url:
        return f"no PostgreSQL: set {PG_URL_ENV} (scripts/postgres-local.sh start prints it)"
    try:
        engine = create_engine(url)
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as err:  # not reachable
        return f"PostgreSQL at {PG_URL_ENV} is not reachable ({type(err).__name__})"
    return None


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request, tmp_path):
    """A fresh database URL: a SQLite file, or a PostgreSQL schema of the test's own."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'db.sqlite'}"
        return
    why = _postgres_skip()
    if why:
        pytest.skip(why)
    base = os.environ[PG_URL_ENV]
    schema = "t_" + secrets.token_hex(6)
    engine = create_engine(base)
    with engine.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    sep = "&" if "?" in base else "?"
    yield f"{base}{sep}options=-csearch_path%3D{schema}"
    with engine.begin() as conn:
        conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
    engine.dispose()


def test_a_trial_is_committed_before_it_is_acknowledged_and_only_once(make_study, database) -> None:
    study = make_study(*STUDY, database=database)
    client = client_of(study)
    join(client, "c")
    sim = SimParticipant(study.cfg)
    s = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    body = sim.play(issued_from(s["next"], s["page"]))
    assert client.post("/api/trial", json=body, headers={"X-Tab": sim.tab}).json()["ack"] == 0
    other = Store(database)  # another connection sees it as soon as the page heard back
    try:
        rows = other.trials_of("c")
        assert [r.trial for r in rows] == [0] and rows[0].raw == body["raw"]
        row = {
            "participant": "c", "trial": 0, "issued": "{}", "raw": "[]", "t_ms": "[]", "frames": "[]",
            "samples": 0, "t0": 0.0, "steps": 0, "reached": False, "ret": 0.0, "reach_s": 0.0,
            "theta_deg": 0.0, "block": 0, "received": 0.0,
        }  # fmt: skip
        assert other.commit_trial(row, {"next_trial": 99}, None) is False  # the key (participant, trial)
        assert other.trials_of("c")[0].raw == body["raw"] and other.participant("c").next_trial == 1
    finally:
        other.close()


def test_the_learners_state_comes_with_its_update_and_a_reopened_study_resumes(
    make_study, database, tmp_path
) -> None:
    first = make_study(*STUDY, database=database, folder=tmp_path / "a")
    client = client_of(first)
    join(client, "r")
    sim = SimParticipant(first.cfg)
    play_all(client, sim, limit=N + 2)  # one update, and two trials of the next batch
    store = first.store
    assert [u["update"] for u in store.updates_of("r")] == [0]
    assert store.last_update("r").after_trial == N - 1 and len(store.last_update("r").state) > 0
    issued = first.learner("r").issued.public()
    cookies = dict(client.cookies)
    first.close()

    again = make_study(*STUDY, database=database, folder=tmp_path / "a")  # the server started again
    client = client_of(again)
    assert client.get("/?participant=r").status_code == 403  # without the participant's cookie: refused
    client.cookies.update(cookies)
    join(client, "r")  # with it: the same participant, resumed
    assert again.learner("r").next == N + 2
    assert again.learner("r").issued.public() == issued  # the same trial, the same seeds and theta
    play_all(client, sim)
    resumed = again.store.updates_of("r")

    ref = make_study(*STUDY, folder=tmp_path / "ref")  # uninterrupted, SQLite
    c = client_of(ref)
    join(c, "r")
    play_all(c, SimParticipant(ref.cfg))
    assert resumed == ref.store.updates_of("r")  # bit for bit


def test_the_completion_code_only_after_the_last_trial_is_committed(
    make_study, database, monkeypatch
) -> None:
    study = make_study(*STUDY, database=database)
    client = client_of(study)
    join(client, "z")
    sim = SimParticipant(study.cfg)
    last = play_all(client, sim, limit=TRIALS - 1)
    assert "completion" not in last and not last["done"]
    s = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    body = sim.play(issued_from(s["next"], s["page"]))
    real = study.store.commit

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(study.store, "commit", fail)
    r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
    assert r.status_code == 500 and "completion" not in r.text and study.completion_code not in r.text
    s = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    assert not s["done"] and "completion" not in s
    monkeypatch.setattr(study.store, "commit", real)
    r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab}).json()
    assert r["done"] and r["completion"]["code"] == study.completion_code


def test_sqlite_is_in_wal_mode(make_study, tmp_path) -> None:
    study = make_study(*STUDY, folder=tmp_path / "w")
    with study.store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    assert (tmp_path / "w" / "study.sqlite").exists()


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_export_writes_plays_session_format(make_study, database, tmp_path) -> None:
    study = make_study(*STUDY, "log.tensorboard=true", database=database, folder=tmp_path / "s")
    client = client_of(study)
    join(client, "e")
    play_all(client, SimParticipant(study.cfg))
    out = tmp_path / "out"
    args = [sys.executable, "-m", "torchcoadapt.serve", "export", f"dir={tmp_path / 's'}", f"out={out}"]
    args.append(f"database={database}")
    result = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    path = out / "e" / "session.jsonl"
    session = read_session(path)  # the reader of analyze, human=replay and the fit
    assert not session.warnings
    assert [t.index for t in session.trials] == list(range(TRIALS))
    assert len(session.updates) == TRIALS // N and session.end["reason"] == "completed"
    assert session.updates[-1]["theta_deg"] == pytest.approx(study.learner("e").theta_deg, abs=0)
    rows = study.store.trials_of("e")
    for t, row in zip(session.trials, rows, strict=True):
        assert t.steps == row.steps and t.raw.tolist() == row.raw and t.ret == pytest.approx(row.ret, abs=0)
    assert session.header["meta"]["participant"] == "e"
    # TensorBoard events of the participant, under the study's folder
    assert list((tmp_path / "s" / "participants" / "e").glob("events.out.tfevents.*"))
    # exporting again refuses to overwrite, in one line
    again = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and again.stderr.startswith("error: ") and again.stderr.count("\n") == 1
    # analyze draws it, and human=replay reads it
    drawn = subprocess.run(
        [sys.executable, "-m", "torchcoadapt.analyze", f"session={path}", f"out={tmp_path / 'analysis'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert drawn.returncode == 0, drawn.stderr
    analysis = json.loads((tmp_path / "analysis" / "analysis.json").read_text())
    assert analysis["theta_deg_final"] == pytest.approx(study.learner("e").theta_deg, abs=1e-9)
    from torchcoadapt.learning.factory import make_human
    from torchcoadapt.model.replay import ReplayHuman

    from .conftest import study_cfg

    cfg = study_cfg("human=replay", f"human.path={path}")  # the config's check reads the session
    assert isinstance(make_human(cfg.human, 1, cfg.env.v_max), ReplayHuman)
