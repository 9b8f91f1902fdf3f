"""The study's ASGI app (Starlette): the participant's page and API, the operator's page.

Participant
    ``GET /`` (``?PROLIFIC_PID=&STUDY_ID=&SESSION_ID=`` or ``?participant=``, else an ID is made)
    sets the participant's secret token, an HttpOnly SameSite=Strict cookie, and serves the page.
    ``GET /api/state`` (the page's tab in ``X-Tab``) says where the participant is: the trial to
    play (:class:`~torchcoadapt.serve.trial.Issued`), or the completion. ``POST /api/trial``
    submits one trial: validated (:func:`parse_trial`), replayed, learnt from (an update's step
    in the learner process, :mod:`torchcoadapt.serve.worker`), committed, then acknowledged with
    the next trial. A trial sent again is acknowledged
    and ignored.
Operator
    ``GET /operator?token=...`` (the token printed at start): read-only; ``/api/operator/*``
    want the token as ``Authorization: Bearer`` or ``?token=``.

Every error is JSON ``{"error": one line, "status": code}``: no traceback, path or internal
detail. There is no CORS: a cross-origin POST is refused, and nothing is shared with other origins.
"""

from __future__ import annotations

import asyncio
import hmac
import itertools
import json
import logging
import math
import secrets
import tempfile
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from torchcoadapt.config.schedule import schedule_of
from torchcoadapt.records.session import MAX_COMMAND, plain
from torchcoadapt.run.events import EventFile
from torchcoadapt.serve.config import SAFE, StudyConfig
from torchcoadapt.serve.export import write_session
from torchcoadapt.serve.learner import ParticipantLearner, human_draws_noise, study_trials
from torchcoadapt.serve.store import Store, sqlite_url, token_hash
from torchcoadapt.serve.trial import Issued, Simulated
from torchcoadapt.serve.worker import LearnerGoneError, LearnerProcess

log = logging.getLogger("torchcoadapt.serve")

STATIC = Path(str(resources.files("torchcoadapt.serve") / "static"))
TRIAL_KEYS = {"trial", "raw", "t_ms", "t0", "frames", "samples", "reach_ms"}
MAX_FRAMES = 20000
"""Frame times a trial may carry (a 200-step trial at 20 Hz on a 240 Hz display: 2400)."""
MAX_TIME_MS = 6 * 3600 * 1000.0
"""The longest a trial may last on the page's clock (6 hours: a break left open)."""


class ApiError(Exception):
    """A refusal: its status and one line."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message, "status": status}, status_code=status, headers=NO_STORE)


NO_STORE = {"Cache-Control": "no-store"}
SECURITY = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
}


@dataclass
class TrialIn:
    """A validated trial from the page."""

    trial: int
    raw: list[tuple[float, float]]
    t_ms: list[float]
    t0: float
    frames: list[float]
    samples: int
    reach_ms: float


def _int(v: Any, key: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ApiError(422, f"{key} must be an integer")
    if not lo <= v <= hi:
        raise ApiError(422, f"{key} must be in [{lo}, {hi}]")
    return v


def _num(v: Any, key: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ApiError(422, f"{key} must be a number")
    try:
        v = float(v)
    except OverflowError:  # an integer beyond float64
        v = math.inf
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ApiError(422, f"{key} must be a finite number in [{lo:g}, {hi:g}]")
    return v


def _list(v: Any, key: str, most: int) -> list[Any]:
    if not isinstance(v, list):
        raise ApiError(422, f"{key} must be a list")
    if len(v) > most:
        raise ApiError(422, f"{key} has {len(v)} entries, at most {most} allowed")
    return v


_NUMBER = (int, float)


def _nums(values: list[Any], key: str, lo: float, hi: float) -> list[float]:
    """Every entry of ``values`` by :func:`_num` (the refusal names the first bad one); a list of
    plain numbers all in range is checked at once on an array."""
    if all(type(v) in _NUMBER for v in values):  # (not bool: its type is not int)
        try:
            arr = np.array(values, dtype=np.float64)
        except OverflowError:  # an integer beyond float64: refused below
            arr = None
        if arr is not None and (
            arr.size == 0 or (np.isfinite(arr).all() and arr.min() >= lo and arr.max() <= hi)
        ):
            return arr.tolist()
    return [_num(v, f"{key}[{j}]", lo, hi) for j, v in enumerate(values)]


def _pairs_fast(raws: list[Any], max_command: float) -> list[tuple[float, float]] | None:
    """``raw`` checked at once where it is a list of pairs of plain numbers, all in range; None
    where any is not (the pairs are then checked one by one, the refusal naming the first)."""
    if not all(
        type(p) is list and len(p) == 2 and type(p[0]) in _NUMBER and type(p[1]) in _NUMBER for p in raws
    ):
        return None
    try:
        arr = np.array(raws, dtype=np.float64).reshape(len(raws), 2)
    except OverflowError:
        return None
    if arr.size and not (
        np.isfinite(arr).all()
        and np.abs(arr).max() <= max_command
        and np.hypot(arr[:, 0], arr[:, 1]).max() <= max_command * (1 + 1e-9)
    ):
        return None
    return [(x, y) for x, y in arr.tolist()]


def parse_trial(body: Any, max_steps: int, max_command: float) -> TrialIn:
    """The page's trial, or :class:`ApiError` (422) naming what is wrong: exactly the keys of
    :data:`TRIAL_KEYS`, ``raw`` up to ``max_steps`` pairs of finite numbers with ``|raw| <=
    max_command``, a non-decreasing ``t_ms`` for each step, frame times, counts in range."""
    if not isinstance(body, dict):
        raise ApiError(422, "the body must be a JSON object")
    unknown = sorted(set(body) - TRIAL_KEYS)
    if unknown:
        raise ApiError(422, f"unknown field {unknown[0][:40]!r}")
    missing = sorted(TRIAL_KEYS - set(body))
    if missing:
        raise ApiError(422, f"missing field {missing[0]!r}")
    trial = _int(body["trial"], "trial", 0, 10**6)
    raws = _list(body["raw"], "raw", max_steps)
    raw = _pairs_fast(raws, max_command)
    for j, pair in enumerate(raws if raw is None else ()):
        if not isinstance(pair, list) or len(pair) != 2:
            raise ApiError(422, f"raw[{j}] must be a pair of numbers")
        x, y = (
            _num(pair[0], f"raw[{j}][0]", -max_command, max_command),
            _num(pair[1], f"raw[{j}][1]", -max_command, max_command),
        )
        if math.hypot(x, y) > max_command * (1 + 1e-9):
            raise ApiError(422, f"raw[{j}] is longer than {max_command:g}")
    if raw is None:  # no refusal above: every pair is valid
        raw = [(float(x), float(y)) for x, y in raws]
    t_ms = _nums(_list(body["t_ms"], "t_ms", max_steps), "t_ms", 0.0, MAX_TIME_MS)
    if len(t_ms) != len(raw):
        raise ApiError(422, f"t_ms has {len(t_ms)} entries for {len(raw)} steps")
    if any(b < a for a, b in itertools.pairwise(t_ms)):
        raise ApiError(422, "t_ms must not decrease")
    frames = _nums(_list(body["frames"], "frames", MAX_FRAMES), "frames", 0.0, MAX_TIME_MS)
    return TrialIn(
        trial=trial,
        raw=raw,
        t_ms=t_ms,
        t0=_num(body["t0"], "t0", 0.0, 1e14),
        frames=frames,
        samples=_int(body["samples"], "samples", 0, 10**7),
        reach_ms=_num(body["reach_ms"], "reach_ms", 0.0, MAX_TIME_MS),
    )


class Bucket:
    """A token bucket: ``rate`` per second, ``burst`` at most."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst, self.tokens, self.at = rate, float(burst), float(burst), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens >= 1:
            self.tokens -= 1
            return True
        return False


class Study:
    """A running study: its config, database, learners and timing (the app's state)."""

    def __init__(self, cfg: StudyConfig, directory: Path, database: str | None = None) -> None:
        self.cfg, self.dir = cfg, Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        url = database or cfg.serve.database or sqlite_url(self.dir / "study.sqlite")
        self.store = Store(url)
        self.trials = study_trials(cfg)
        self.schedule = schedule_of(cfg)
        self.human_noise = human_draws_noise(cfg)
        self.config = plain(cfg)
        self.operator_token = self.store.study_value(
            "operator_token", cfg.serve.operator_token or secrets.token_urlsafe(24)
        )
        code = cfg.serve.completion_code or secrets.token_hex(4).upper()
        self.completion_code = self.store.study_value("completion_code", code)
        self.store.study_value("config", json.dumps(self.config))
        self.learners: dict[str, ParticipantLearner] = {}
        self.locks: dict[str, asyncio.Lock] = {}
        self.buckets: dict[str, Bucket] = {}
        self.events: dict[str, EventFile] = {}
        self.pool = ThreadPoolExecutor(max_workers=cfg.serve.workers, thread_name_prefix="learner")
        self.process = (
            LearnerProcess(cfg, self.trials, self.human_noise, cfg.serve.learner_processes)
            if cfg.serve.learn_on == "process"
            else None
        )
        self.guard = threading.Lock()  # the learners' cache, between worker threads
        self.new_ids = Bucket(20.0, 100)  # participants made per second, all clients together
        self.timings: dict[str, deque[float]] = {  # the latest trials' (the operator's timings)
            "ack_ms": deque(maxlen=100_000),
            "update_ms": deque(maxlen=100_000),
        }
        self.max_command = MAX_COMMAND if cfg.play.input.value == "auto" else 1.0
        self.in_flight = 0
        self.tokens: dict[str, str] = {}  # a token's hash -> its participant (the rows' lookups, once)
        self.tabs: dict[str, str] = {}  # participant -> the tab that has the study

    def close(self) -> None:
        if self.process is not None:
            self.process.close()
        self.pool.shutdown(wait=True)
        for ev in self.events.values():
            ev.close()
        self.store.close()

    # -- the learner of a participant (worker threads)

    def learner(self, pid: str) -> ParticipantLearner:
        """The participant's learner: cached, or rebuilt from its last update and the trials since."""
        with self.guard:
            if pid in self.learners:
                return self.learners[pid]
        row = self.store.participant(pid)
        if row is None:
            raise ApiError(404, "no such participant")
        learner = ParticipantLearner(self.cfg, row.number, self.trials, self.human_noise)
        last = self.store.last_update(pid)
        if last is not None:
            learner.restore(last.state)
        from torchcoadapt.serve.export import issued_of

        for t in self.store.trials_of(pid, learner.next):
            issued = issued_of(t.issued)
            if (
                learner.issued is None
                or learner.issued.seeds != issued.seeds
                or learner.issued.start != issued.start
            ):
                raise RuntimeError(f"participant {pid}: trial {t.trial} does not replay as it was issued")
            learner.accept(learner.replay(t.raw))  # type: ignore[arg-type]
        with self.guard:
            return self.learners.setdefault(pid, learner)

    def forget(self, pid: str) -> None:
        with self.guard:
            self.learners.pop(pid, None)

    async def work(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` on a worker thread, off the event loop."""
        self.in_flight += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)
        finally:
            self.in_flight -= 1

    async def learner_of(self, pid: str) -> ParticipantLearner:
        """The participant's learner: cached, else rebuilt from the database on a worker thread."""
        learner = self.learners.get(pid)
        return learner if learner is not None else await self.work(self.learner, pid)

    async def submit(self, pid: str, data: TrialIn) -> dict[str, Any]:
        """Replay, learn and commit one trial; the page's acknowledgement (the caller holds the
        participant's lock).

        On the event loop: the replay (a fraction of a millisecond) and the learner's bookkeeping.
        A trial that completes an update hands the update to the learner process
        (``serve.learn_on=process``, :mod:`torchcoadapt.serve.worker`) and waits for it without
        holding the loop; with ``loop`` its learning step runs here (some 5 ms), with ``thread`` on
        a worker thread. The commit is the committer thread's (:meth:`Store.commit`, a group
        commit); the answer waits for it."""
        started = time.perf_counter()
        if self.process is not None and not self.process.started:  # in the background, by the N-th trial
            self.process.start()
        learner = await self.learner_of(pid)
        if data.trial < learner.next:  # sent again (a reload, a lost acknowledgement): the first copy stays
            return self.progress(learner, ack=data.trial, duplicate=True)
        if learner.done:
            raise ApiError(409, "the study is complete")
        if data.trial > learner.next:
            raise ApiError(409, f"trial {data.trial} is not the next trial ({learner.next})")
        issued = learner.issued
        assert issued is not None
        try:
            sim = learner.replay(data.raw)
        except ValueError as err:
            raise ApiError(422, str(err)) from None
        try:
            if learner.completes_update and self.process is not None and self.process.delegates(learner):
                record, state = await self._in_process(learner, sim)
            elif learner.completes_update and self.cfg.serve.learn_on == "thread":
                record, state = await self.work(learner.accept, sim)
            else:
                record, state = learner.accept(sim)
            row, participant, update_row = self.rows(pid, issued, data, sim, learner, record, state)
            if not await asyncio.wrap_future(self.store.commit(row, participant, update_row)):
                raise RuntimeError("the trial was committed by another request")
        except BaseException:
            self.forget(pid)  # the learner ran ahead of the database: rebuilt on the next request
            raise
        self.log_events(pid, issued.index, sim, record)
        took = (time.perf_counter() - started) * 1000
        self.timings["update_ms" if record is not None else "ack_ms"].append(took)
        return self.progress(learner, ack=issued.index, updated=record is not None)

    async def _in_process(self, learner: ParticipantLearner, sim: Simulated) -> tuple[dict[str, Any], bytes]:
        """The update ``sim`` completes, run by a learner process; the learner takes its state."""
        learner.keep(sim)
        try:
            record, state, snapshot = await self.process.update(learner.job())  # type: ignore[union-attr]
        except LearnerGoneError:
            raise ApiError(503, "the server is busy: send the trial again") from None
        learner.restore(state, snapshot)
        return record, state

    def rows(
        self,
        pid: str,
        issued: Issued,
        data: TrialIn,
        sim: Simulated,
        learner: ParticipantLearner,
        record: dict[str, Any] | None,
        state: bytes | None,
    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None]:
        """The trial's row, the participant's new values and the update's row (or None)."""
        now = time.time()
        row = {
            "participant": pid,
            "trial": issued.index,
            "issued": json.dumps({**issued.public(), "env": issued.env, "control": issued.control}),
            "raw": json.dumps([list(r) for r in data.raw]),
            "t_ms": json.dumps(data.t_ms),
            "frames": json.dumps(data.frames),
            "samples": data.samples,
            "t0": data.t0,
            "steps": sim.steps,
            "reached": sim.reached,
            "ret": sim.ret,
            "reach_s": data.reach_ms / 1000.0,
            "theta_deg": issued.theta_deg,
            "block": issued.block,
            "received": now,
        }
        participant = {
            "next_trial": learner.next,
            "updates": learner.updates,
            "theta_deg": learner.theta_deg,
            "completed": learner.done,
            "last_contact": now,
        }
        update_row = None
        if record is not None and state is not None:
            update_row = {
                "participant": pid,
                "update": record["update"],
                "after_trial": record["after_trial"],
                "record": json.dumps(record),
                "state": state,
            }
        return row, participant, update_row

    def log_events(self, pid: str, k: int, sim: Simulated, record: dict[str, Any] | None) -> None:
        if not self.cfg.log.tensorboard:
            return
        ev = self.events.get(pid)
        if ev is None:
            ev = self.events[pid] = EventFile(self.dir / "participants" / pid, purge_step=k)
        values = {
            "trial/steps": float(sim.steps),
            "trial/return": float(sim.ret),
            "trial/reached": float(sim.reached),
        }
        if record is not None:
            values |= {
                "machine/theta_deg": record["theta_deg"],
                "machine/grad": float(torch.tensor(record["grad"]).norm()),
            }
        ev.scalars(values, k)
        ev.flush()

    def progress(self, learner: ParticipantLearner, **extra: Any) -> dict[str, Any]:
        out: dict[str, Any] = {
            "trial": learner.next,
            "trials": self.trials,
            "updates": learner.updates,
            "done": learner.done,
            "next": None if learner.issued is None else learner.issued.public(),
            **extra,
        }
        if learner.done:
            out["completion"] = self.completion()
        return out

    def completion(self) -> dict[str, str]:
        url = self.cfg.serve.completion_url.replace("{code}", self.completion_code)
        return {"code": self.completion_code, "url": url}

    def page_config(self) -> dict[str, Any]:
        cfg, e = self.cfg, self.cfg.env
        return {
            "consent": cfg.serve.consent,
            "instructions": cfg.serve.instructions,
            "trials": self.trials,
            "break_every": cfg.serve.break_every,
            "inter_trial_s": cfg.play.inter_trial_s,
            "preview_s": cfg.serve.preview_s,
            "env": {
                "screen": e.screen,
                "object_radius": e.object_radius,
                "target_radius": e.target_radius,
                "v_max": e.v_max,
                "dt": e.dt,
                "max_steps": e.max_steps,
            },
            "control": {
                "deadzone": cfg.play.deadzone,
                "full_speed": cfg.play.full_speed,
                "step_hz": cfg.play.step_hz,
                "direct": cfg.play.input.value == "auto",
                "radius_px": cfg.play.mouse_radius_px,
            },
        }


# ------------------------------------------------------------------------------------ the app


def build_app(study: Study) -> Starlette:
    """The Starlette app of ``study``."""
    cookie = f"tca_{study.cfg.serve.study}"
    max_body = study.cfg.serve.max_body_kb * 1024

    async def body_json(request: Request) -> Any:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > max_body):
            raise ApiError(413, f"the body is larger than {study.cfg.serve.max_body_kb} kB")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise ApiError(415, "the body must be application/json")
        data = bytearray()
        async for chunk in request.stream():
            data += chunk
            if len(data) > max_body:
                raise ApiError(413, f"the body is larger than {study.cfg.serve.max_body_kb} kB")
        try:
            return json.loads(bytes(data), parse_constant=_no_constant)
        except (ValueError, RecursionError):
            raise ApiError(400, "the body is not valid JSON") from None

    async def participant_of(request: Request) -> str:
        token = request.cookies.get(cookie, "")
        if not token or len(token) > 100:
            raise ApiError(401, "no participant: open the study's link")
        key = token_hash(token)
        pid = study.tokens.get(key)
        if pid is None:
            row = await asyncio.to_thread(study.store.participant_by_token, token)
            if row is None:
                raise ApiError(401, "no participant: open the study's link")
            pid = study.tokens[key] = row.id
            study.tabs.setdefault(pid, row.tab)
        rate = study.cfg.serve
        if not study.buckets.setdefault(pid, Bucket(rate.rate_per_s, rate.rate_burst)).take():
            raise ApiError(429, "too many requests: slow down")
        return pid

    def tab_of(request: Request) -> str:
        tab = request.headers.get("x-tab", "")
        if not SAFE.match(tab):
            raise ApiError(400, "the page's tab is missing (X-Tab)")
        return tab

    def check_origin(request: Request) -> None:
        origin = request.headers.get("origin")
        if origin is not None and origin != f"{request.url.scheme}://{request.headers.get('host', '')}":
            raise ApiError(403, "cross-origin requests are refused")

    async def page(request: Request) -> Response:
        q = request.query_params
        source = {k: q[k] for k in ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID") if k in q}
        wanted = q.get("PROLIFIC_PID") or q.get("participant")
        for value in [wanted, *source.values()]:
            if value is not None and not SAFE.match(value):
                return _html_error(
                    400, "The link's participant ID is not valid (letters, digits, _ and - only)."
                )
        token = request.cookies.get(cookie, "")
        row = study.store.participant_by_token(token) if token and len(token) <= 100 else None
        if row is not None and (wanted is None or wanted == row.id):
            return _page_response("index.html")
        if wanted is not None and study.store.participant(wanted) is not None:
            return _html_error(
                403,
                "This participant ID has already started the study in another browser. Please go back to "
                "that browser, or contact the researcher.",
            )
        if not study.new_ids.take():
            return _html_error(429, "Too many new participants at once: please try again in a minute.")
        pid = wanted or secrets.token_hex(8)
        token = secrets.token_urlsafe(32)
        theta0 = study.cfg.policy.theta0_deg
        n = await asyncio.to_thread(
            study.store.add_participant, pid, token, source, theta0, study.cfg.serve.max_participants
        )
        if n is None:
            if study.store.participant(pid) is not None:
                return _html_error(
                    403, "This participant ID has already started the study in another browser."
                )
            return _html_error(503, "The study is full. Thank you for your interest.")
        response = _page_response("index.html")
        response.set_cookie(
            cookie,
            token,
            max_age=30 * 86400,
            httponly=True,
            samesite="strict",
            secure=study.cfg.serve.secure_cookie,
            path="/",
        )
        return response

    async def state(request: Request) -> Response:
        pid = await participant_of(request)
        tab = tab_of(request)
        if not study.cfg.serve.takeover:
            row = await asyncio.to_thread(study.store.participant, pid)
            if row.tab and row.tab != tab and time.time() - row.last_contact < 30:
                raise ApiError(409, "the study is open in another tab: close this one")
        study.tabs[pid] = tab  # a second tab takes over: the first one's trials are refused
        await asyncio.to_thread(study.store.touch, pid, tab)
        async with study.locks.setdefault(pid, asyncio.Lock()):
            learner = await study.learner_of(pid)
        return _json({"participant": pid, "page": study.page_config(), **study.progress(learner)})

    async def submit(request: Request) -> Response:
        check_origin(request)
        pid = await participant_of(request)
        tab = tab_of(request)
        body = await body_json(request)
        data = parse_trial(body, study.cfg.env.max_steps, study.max_command)
        async with study.locks.setdefault(pid, asyncio.Lock()):
            if study.tabs.get(pid) and study.tabs[pid] != tab:
                raise ApiError(409, "this study continues in another tab")
            return _json(await study.submit(pid, data))

    def operator_ok(request: Request) -> None:
        header = request.headers.get("authorization", "")
        token = header[7:] if header.lower().startswith("bearer ") else request.query_params.get("token", "")
        if not token or not hmac.compare_digest(token.encode(), study.operator_token.encode()):
            raise ApiError(403, "the operator's token is missing or wrong")

    async def operator_page(request: Request) -> Response:
        operator_ok(request)
        return _page_response("operator.html")

    async def operator_participants(request: Request) -> Response:
        operator_ok(request)
        rows = await asyncio.to_thread(study.store.all_participants)
        out = [
            {
                "id": r.id,
                "number": r.number,
                "trials": r.next_trial,
                "updates": r.updates,
                "theta_deg": r.theta_deg,
                "block": study.schedule.block_at(min(r.next_trial, study.trials - 1)).index,
                "completed": bool(r.completed),
                "last_contact": r.last_contact,
                "source": json.loads(r.source),
            }
            for r in rows
        ]
        return _json(
            {
                "participants": out,
                "trials": study.trials,
                "optimum_deg": -study.cfg.env.bias_deg,
                "completion_code": study.completion_code,
            }
        )

    async def operator_theta(request: Request) -> Response:
        operator_ok(request)
        return _json({"theta": await asyncio.to_thread(study.store.theta_curves)})

    async def operator_timings(request: Request) -> Response:
        """The server's own time per trial (receipt of a valid trial to its commit), milliseconds."""
        operator_ok(request)
        out = {}
        for key, values in study.timings.items():
            xs = sorted(values)
            out[key] = {
                "n": len(xs),
                "p50": xs[len(xs) // 2] if xs else None,
                "p99": xs[min(len(xs) - 1, int(0.99 * len(xs)))] if xs else None,
            }
        return _json(out)

    async def operator_export(request: Request) -> Response:
        operator_ok(request)
        pid = request.path_params["pid"]
        if not SAFE.match(pid) or study.store.participant(pid) is None:
            raise ApiError(404, "no such participant")
        text = await asyncio.to_thread(_session_text, study, pid)
        return Response(
            text,
            media_type="application/x-ndjson",
            headers={**NO_STORE, "Content-Disposition": f'attachment; filename="{pid}-session.jsonl"'},
        )

    async def health(request: Request) -> Response:
        return _json({"ok": True})

    async def on_error(request: Request, exc: Exception) -> Response:
        if isinstance(exc, ApiError):
            return error(exc.status, exc.message)
        if isinstance(exc, HTTPException):
            return error(
                exc.status_code, {404: "not found", 405: "method not allowed"}.get(exc.status_code, "refused")
            )
        log.exception("internal error on %s", request.url.path)
        return error(500, "internal error")

    routes = [
        Route("/", page, methods=["GET"]),
        Route("/api/state", state, methods=["GET"]),
        Route("/api/trial", submit, methods=["POST"]),
        Route("/operator", operator_page, methods=["GET"]),
        Route("/api/operator/participants", operator_participants, methods=["GET"]),
        Route("/api/operator/theta", operator_theta, methods=["GET"]),
        Route("/api/operator/export/{pid}", operator_export, methods=["GET"]),
        Route("/api/operator/timings", operator_timings, methods=["GET"]),
        Route("/healthz", health, methods=["GET"]),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(
        routes=routes,
        middleware=[Middleware(SecurityHeaders)],
        exception_handlers={Exception: on_error, HTTPException: on_error, ApiError: on_error},
    )
    app.state.study = study

    return app


class SecurityHeaders:
    """Pure ASGI middleware: the security headers (:data:`SECURITY`) on every response."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Any) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                have = {k.lower() for k, _ in headers}
                headers += [
                    (k.lower().encode(), v.encode())
                    for k, v in SECURITY.items()
                    if k.lower().encode() not in have
                ]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _json(data: Any) -> JSONResponse:
    return JSONResponse(data, headers=NO_STORE)


def _page_response(name: str) -> Response:
    return FileResponse(STATIC / name, media_type="text/html", headers=NO_STORE)


def _html_error(status: int, text: str) -> Response:
    body = (
        "<!doctype html><html lang=en><meta charset=utf-8><title>Study</title>"
        '<link rel=stylesheet href="/static/style.css"><main class=screen><h1>Sorry</h1>'
        f"<p>{text}</p></main></html>"
    )
    return HTMLResponse(body, status_code=status, headers=NO_STORE)


def _session_text(study: Study, pid: str) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "session.jsonl"
        row = study.store.participant(pid)
        meta = {
            "participant": pid,
            "study": study.cfg.serve.study,
            "source": json.loads(row.source) if row else {},
        }
        write_session(study.store, pid, path, study.config, meta)
        return path.read_text(encoding="utf-8")
