"""Hostile input: every refusal is JSON ``{"error": one line, "status": code}`` with the right
status, and no response carries a traceback, a path or an internal detail. Plus a property test
of the trial schema (any JSON value is a valid trial or a 422, never anything else)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from torchcoadapt.serve.app import ApiError, parse_trial
from torchcoadapt.serve.sim import SimParticipant, issued_from

from .conftest import client_of, join

LEAKS = ("Traceback", 'File "', ".py", "/work", "/tmp", "/root", "site-packages", "sqlalchemy", "torch")
STUDY = ("play.input=mouse", "train.trials_per_update=2", "serve.trials=4", "env.screen=20")


def clean(r, status: int) -> dict:
    """The refusal ``r`` is JSON with ``status``, one line, and leaks nothing."""
    assert r.status_code == status, (r.status_code, r.text)
    for leak in LEAKS:
        assert leak not in r.text, (leak, r.text)
    data = r.json()
    assert set(data) == {"error", "status"} and data["status"] == status
    assert "\n" not in data["error"] and 0 < len(data["error"]) < 200
    return data


@pytest.fixture
def study(make_study):
    return make_study(*STUDY, "serve.rate_burst=1000", "serve.rate_per_s=1000")


@pytest.fixture
def client(study):
    c = client_of(study)
    join(c, "h")
    return c


TAB = {"X-Tab": "tab1"}


def body(client, **changes):
    st_ = client.get("/api/state", headers=TAB).json()
    page, nxt = st_["page"], st_["next"]
    cfg_like = issued_from(nxt, page)
    raws = []
    from torchcoadapt.serve.trial import Stepper

    s = Stepper(cfg_like, 0.5)
    while not s.sim.done:
        dx, dy = nxt["target"][0] - s.pos[0], nxt["target"][1] - s.pos[1]
        n = math.hypot(dx, dy)
        s.step((dx / n, dy / n))
        raws.append([dx / n, dy / n])
    b = {
        "trial": nxt["index"],
        "raw": raws,
        "t_ms": [50.0 * i for i in range(len(raws))],
        "t0": 1.7e12,
        "frames": [16.7 * i for i in range(3 * len(raws))],
        "samples": 10,
        "reach_ms": 50.0 * len(raws),
    }
    b.update(changes)
    return {k: v for k, v in b.items() if v is not _DROP}


_DROP = object()


def post(client, payload, headers=TAB, raw: bytes | None = None, ctype="application/json"):
    data = raw if raw is not None else json.dumps(payload).encode()
    return client.post("/api/trial", content=data, headers={**headers, "Content-Type": ctype})


# ---- the trial's schema (each a case)

BAD_BODIES = {
    "a JSON array": [],
    "a JSON string": "trial",
    "JSON null": None,
    "a number": 3,
    "unknown field": {"extra": 1},
    "unknown field __proto__": {"__proto__": {}},
    "trial negative": {"trial": -1},
    "trial a bool": {"trial": True},
    "trial a float": {"trial": 0.5},
    "trial a string": {"trial": "0"},
    "trial huge": {"trial": 10**30},
    "raw not a list": {"raw": "up"},
    "raw entry not a pair": {"raw": [[0.1]]},
    "raw entry a triple": {"raw": [[0.1, 0.2, 0.3]]},
    "raw entry a dict": {"raw": [{"x": 1, "y": 2}]},
    "raw entry with a string": {"raw": [["0.1", 0.2]]},
    "raw entry with null": {"raw": [[None, 0.2]]},
    "raw entry with a bool": {"raw": [[True, 0.2]]},
    "raw too long a deflection": {"raw": [[0.9, 0.9]]},
    "raw huge": {"raw": [[1e308, 0.0]]},
    "raw too many steps": {"raw": [[0.0, 0.1]] * 201},
    "t_ms decreasing": {"t_ms": "DECREASING"},
    "t_ms length mismatch": {"t_ms": [0.0]},
    "t_ms negative": {"t_ms": "NEGATIVE"},
    "t_ms not a list": {"t_ms": 5},
    "frames too many": {"frames": [1.0] * 20001},
    "frames negative": {"frames": [-1.0]},
    "frames with a string": {"frames": ["x"]},
    "frames with a bool": {"frames": [1.0, True]},
    "frames an integer beyond float64": {"frames": [1, 10**400]},
    "raw entry an integer beyond float64": {"raw": [[10**400, 0]]},
    "samples negative": {"samples": -1},
    "samples a bool": {"samples": False},
    "samples a float": {"samples": 1.5},
    "reach_ms a string": {"reach_ms": "1"},
    "reach_ms negative": {"reach_ms": -5.0},
    "t0 huge": {"t0": 1e300},
    "t0 a list": {"t0": [1]},
}
for key in ("trial", "raw", "t_ms", "t0", "frames", "samples", "reach_ms"):
    BAD_BODIES[f"missing {key}"] = {key: _DROP}


@pytest.mark.parametrize("name", sorted(BAD_BODIES))
def test_a_malformed_trial_is_refused(client, name) -> None:
    change = BAD_BODIES[name]
    if not isinstance(change, dict) or "extra" in change or "__proto__" in change:
        payload = change if not isinstance(change, dict) else {**body(client), **change}
    else:
        good = body(client)
        if change.get("t_ms") == "DECREASING":
            change = {"t_ms": list(reversed(good["t_ms"])) if len(good["t_ms"]) > 1 else [5.0, 1.0]}
            if len(good["t_ms"]) < 2:
                change["raw"] = [[0.0, 0.0], [0.0, 0.0]]
        if change.get("t_ms") == "NEGATIVE":
            change = {"t_ms": [-1.0] * len(good["t_ms"])}
        payload = {k: v for k, v in {**good, **change}.items() if v is not _DROP}
    clean(post(client, payload), 422)
    assert client.get("/api/state", headers=TAB).json()["trial"] == 0  # nothing was stored


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_refused(client, literal) -> None:
    text = json.dumps(body(client)).replace('"t0": 1700000000000.0', f'"t0": {literal}')
    assert literal in text
    clean(post(client, None, raw=text.encode()), 400)


@pytest.mark.parametrize(
    "raw, status",
    [(b"{", 400), (b"\xff\xfe", 400), (b"[" * 100000 + b"]" * 100000, 400), (b"", 400), (b"{'a': 1}", 400)],
    ids=["truncated", "not utf-8", "nested 100000 deep", "empty", "python not json"],
)
def test_not_json_is_refused(client, raw, status) -> None:
    clean(post(client, None, raw=raw), status)


def test_a_body_over_the_cap_is_refused(client, study) -> None:
    big = b'{"trial": 0, "raw": [' + b"[0.0, 0.0]," * 40000 + b"[0.0, 0.0]]}"
    assert len(big) > study.cfg.serve.max_body_kb * 1024
    clean(post(client, None, raw=big), 413)


def test_a_chunked_body_over_the_cap_is_refused(client, study) -> None:
    def chunks():
        for _ in range(400):
            yield b" " * 1024

    r = client.post("/api/trial", content=chunks(), headers={**TAB, "Content-Type": "application/json"})
    clean(r, 413)


@pytest.mark.parametrize(
    "ctype", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data", ""]
)
def test_a_body_that_is_not_json_by_its_type_is_refused(client, ctype) -> None:
    clean(post(client, body(client), ctype=ctype), 415)


def test_a_trial_out_of_order_is_refused(client) -> None:
    clean(post(client, body(client, trial=3)), 409)


def test_a_trial_that_does_not_end_is_refused(client) -> None:
    good = body(client)
    if len(good["raw"]) < 2:
        pytest.skip("a one-step trial")
    short = {**good, "raw": good["raw"][:-1], "t_ms": good["t_ms"][:-1]}
    clean(post(client, short), 422)


def test_steps_after_the_end_are_refused(client) -> None:
    good = body(client)
    more = {**good, "raw": [*good["raw"], [0.0, 1.0]], "t_ms": [*good["t_ms"], 1e5]}
    clean(post(client, more), 422)


def test_no_trial_after_the_last(client) -> None:
    for _ in range(4):
        assert post(client, body(client)).status_code == 200
    assert client.get("/api/state", headers=TAB).json()["done"] is True
    clean(post(client, {**_last_body(client), "trial": 4}), 409)


def _last_body(client) -> dict:
    return {"trial": 4, "raw": [], "t_ms": [], "t0": 1.0, "frames": [], "samples": 0, "reach_ms": 0.0}


# ---- who may do what


def test_no_cookie_no_trial(study) -> None:
    c = client_of(study)
    clean(c.get("/api/state", headers=TAB), 401)
    clean(c.post("/api/trial", json={}, headers=TAB), 401)


@pytest.mark.parametrize("token", ["x", "a" * 500, "' OR 1=1 --", "%00"])
def test_a_forged_cookie_is_refused(study, token) -> None:
    c = client_of(study)
    c.cookies.set(f"tca_{study.cfg.serve.study}", token)
    clean(c.get("/api/state", headers=TAB), 401)


def test_one_participant_cannot_touch_anothers_trials(study) -> None:
    a, b = client_of(study), client_of(study)
    join(a, "alice")
    join(b, "bob")
    assert b.get("/?participant=alice").status_code == 403  # the ID is taken: no cookie for it
    assert post(a, body(a)).status_code == 200
    assert b.get("/api/state", headers=TAB).json()["participant"] == "bob"
    assert b.get("/api/state", headers=TAB).json()["trial"] == 0
    third = client_of(study)
    assert third.get("/?participant=alice").status_code == 403
    clean(third.get("/api/state", headers=TAB), 401)


@pytest.mark.parametrize("tab", [None, "", "a/b", "x" * 65, "<script>"])
def test_the_tab_header_is_checked(client, tab) -> None:
    headers = {} if tab is None else {"X-Tab": tab}
    clean(client.get("/api/state", headers=headers), 400)


def test_a_second_tab_takes_over(client) -> None:
    first = body(client)  # the first tab's trial
    assert client.get("/api/state", headers={"X-Tab": "second"}).status_code == 200
    data = clean(post(client, first), 409)  # from the first tab, which lost the study
    assert "another tab" in data["error"]


def test_a_second_tab_is_refused_without_takeover(make_study) -> None:
    study = make_study(*STUDY, "serve.takeover=false")
    c = client_of(study)
    join(c, "t")
    assert c.get("/api/state", headers={"X-Tab": "first"}).status_code == 200
    clean(c.get("/api/state", headers={"X-Tab": "second"}), 409)


def test_cross_origin_posts_are_refused(client) -> None:
    clean(post(client, body(client), headers={**TAB, "Origin": "https://evil.example"}), 403)


def test_cors_stays_closed(client) -> None:
    r = client.options(
        "/api/trial", headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}
    )
    assert "access-control-allow-origin" not in {k.lower() for k in r.headers}
    r = client.get("/api/state", headers={**TAB, "Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in {k.lower() for k in r.headers}
    assert (
        r.headers["x-frame-options"] == "DENY"
        and "default-src 'self'" in r.headers["content-security-policy"]
    )


def test_the_rate_limit(make_study) -> None:
    study = make_study(*STUDY, "serve.rate_per_s=1", "serve.rate_burst=5")
    c = client_of(study)
    join(c, "r")
    codes = [c.get("/api/state", headers=TAB).status_code for _ in range(8)]
    assert codes[:5] == [200] * 5 and 429 in codes[5:]
    clean(c.get("/api/state", headers=TAB), 429)


@pytest.mark.parametrize(
    "query", ["participant=%3Cscript%3E", "participant=" + "a" * 65, "PROLIFIC_PID=a%20b", "STUDY_ID=..%2F.."]
)
def test_a_bad_participant_id_in_the_link(study, query) -> None:
    r = client_of(study).get(f"/?{query}")
    assert r.status_code == 400 and "<script>" not in r.text
    assert all(leak not in r.text for leak in LEAKS)


def test_a_full_study_says_so(make_study) -> None:
    study = make_study(*STUDY, "serve.max_participants=1")
    join(client_of(study), "one")
    r = client_of(study).get("/?participant=two")
    assert r.status_code == 503 and "full" in r.text


# ---- the operator


@pytest.mark.parametrize(
    "path", ["/operator", "/api/operator/participants", "/api/operator/theta", "/api/operator/export/h"]
)
@pytest.mark.parametrize("auth", ["none", "wrong header", "wrong query", "participant cookie"])
def test_the_operator_pages_want_the_token(client, study, path, auth) -> None:
    headers = {"Authorization": "Bearer " + "w" * 32} if auth == "wrong header" else {}
    url = path + ("?token=nope" if auth == "wrong query" else "")
    c = client if auth == "participant cookie" else client_of(study)
    clean(c.get(url, headers=headers), 403)


def test_the_operator_with_the_token(client, study) -> None:
    auth = {"Authorization": f"Bearer {study.operator_token}"}
    assert client.get("/api/operator/participants", headers=auth).status_code == 200
    assert client.get(f"/operator?token={study.operator_token}").status_code == 200
    clean(client.get("/api/operator/export/..%2F..%2Fetc", headers=auth), 404)
    clean(client.get("/api/operator/export/nobody", headers=auth), 404)
    clean(client.post("/api/operator/participants", headers=auth), 405)  # read-only


# ---- everything else


@pytest.mark.parametrize(
    "method, path, status",
    [
        ("GET", "/nothing", 404),
        ("GET", "/api/trial", 405),
        ("POST", "/api/state", 405),
        ("DELETE", "/api/trial", 405),
        ("GET", "/static/..%2F..%2Fapp.py", 404),
        ("GET", "/static/../app.py", 404),
        ("GET", "/static/nothing.js", 404),
    ],
)
def test_unknown_routes_answer_in_json(client, method, path, status) -> None:
    clean(client.request(method, path, headers=TAB), status)


def test_an_internal_error_tells_nothing(client, study, monkeypatch) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("secret detail at /work/main/torchcoadapt/serve/store.py line 1")

    monkeypatch.setattr(study.store, "commit", broken)
    data = clean(post(client, body(client)), 500)
    assert data["error"] == "internal error"
    monkeypatch.undo()
    assert post(client, body(client)).status_code == 200  # the learner was rebuilt from the database


# ---- the schema, as a property

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=6)
    ),
    max_leaves=30,
)
raw_pairs = st.lists(
    st.lists(
        st.floats(allow_nan=True, allow_infinity=True) | st.integers() | st.booleans(), min_size=1, max_size=3
    ),
    max_size=8,
)
trialish = st.fixed_dictionaries(
    {
        "trial": st.integers(-3, 10**7) | st.booleans() | st.floats(),
        "raw": raw_pairs,
        "t_ms": st.lists(st.floats(allow_nan=True) | st.integers(-5, 10**9), max_size=8),
        "t0": st.floats(allow_nan=True, allow_infinity=True) | st.integers(),
        "frames": st.lists(st.floats(-1, 1e9), max_size=5),
        "samples": st.integers(-5, 10**8) | st.booleans(),
        "reach_ms": st.floats(allow_nan=True, allow_infinity=True),
    },
    optional={"extra": json_values},
)


def _valid_or_422(value) -> None:
    try:
        t = parse_trial(value, max_steps=6, max_command=1.0)
    except ApiError as err:
        assert err.status == 422 and "\n" not in err.message and err.message
        return
    assert isinstance(value, dict) and set(value) == {
        "trial",
        "raw",
        "t_ms",
        "t0",
        "frames",
        "samples",
        "reach_ms",
    }
    assert 0 <= t.trial <= 10**6 and len(t.raw) == len(t.t_ms) <= 6
    assert all(math.isfinite(x) and math.isfinite(y) and math.hypot(x, y) <= 1 + 1e-9 for x, y in t.raw)
    assert all(a <= b for a, b in zip(t.t_ms, t.t_ms[1:], strict=False))
    assert all(math.isfinite(v) and v >= 0 for v in [*t.t_ms, *t.frames, t.t0, t.reach_ms])
    assert t.samples >= 0 and not isinstance(t.samples, bool)


@given(json_values | trialish)
def test_the_trial_schema_accepts_exactly_valid_trials(value) -> None:
    _valid_or_422(value)


def test_the_simulated_participants_bodies_are_valid(study) -> None:
    c = client_of(study)
    join(c, "s")
    sim = SimParticipant(study.cfg)
    s = c.get("/api/state", headers={"X-Tab": sim.tab}).json()
    b = sim.play(issued_from(s["next"], s["page"]))
    parse_trial(b, study.cfg.env.max_steps, 1.0)
