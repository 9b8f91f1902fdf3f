"""The page in a real browser: headless Chromium (Debian's), driven by Playwright's Python package.

Scripted mouse moves steer like a person who aims straight at the target (a machine under a 30°
twist must learn θ → -30°). The test plays at least two updates, reloads the page in mid-trial,
cuts the network after a finished trial (the page keeps it in localStorage and sends it again
after a reload), and keeps a second participant open in a second context; then it checks the
server's θ, the export against what the page recorded, and prints the page's timing.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
import time

import httpx
import pytest

from .conftest import CHROMIUM, CHROMIUM_ARGS, chromium_missing

pytestmark = pytest.mark.skipif(chromium_missing() is not None, reason=str(chromium_missing()))

N, TRIALS = 5, 15
OVERRIDES = (
    f"train.trials_per_update={N}", f"serve.trials={TRIALS}", "play.step_hz=5", "env.screen=24",
    "play.inter_trial_s=0.05", "env.bias_deg=30", "optim.lr=0.03", "serve.preview_s=1.0", "seed=1",
    "estimator=reinforce", "estimator.gamma=0.5",
)  # fmt: skip
"""The θ check below (3 updates of 5 trials at a 30 deg twist) is for REINFORCE with gamma 0.5 at
lr 0.03, as it was calibrated; the study's defaults (play's G(PO)MDP, gamma 0.3, lr 0.12) are
chosen for 400 trials, and with 15 their first steps are too noisy for a one-sided check."""

STATE = """() => ({running: tca.running, trial: tca.trial, done: !!tca.done,
  pos: tca.stepper && tca.stepper.pos, target: tca.stepper && tca.stepper.i.target,
  index: tca.stepper && tca.stepper.i.index, t: tca.stepper ? tca.stepper.t : 0,
  stick: tca.stick, R: tca.page ? tca.page.control.radius_px : 80,
  screen: document.querySelector('.screen.active').id})"""


class Hand:
    """A scripted hand: it pushes the virtual stick straight at the target, at full deflection."""

    def __init__(self, page) -> None:
        self.page = page
        box = page.locator("#canvas").bounding_box()
        self.x, self.y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(self.x, self.y)

    def steer(self, s: dict) -> None:
        dx, dy = s["target"][0] - s["pos"][0], s["target"][1] - s["pos"][1]
        n = math.hypot(dx, dy) or 1.0
        want = (s["R"] * dx / n, -s["R"] * dy / n)  # pixels: y grows downwards
        mx, my = round(want[0] - s["stick"][0]), round(want[1] - s["stick"][1])
        if mx or my:
            self.x, self.y = self.x + mx, self.y + my
            self.page.mouse.move(self.x, self.y)


def _state(page) -> dict:
    return page.evaluate(STATE)


def _begin(page, url: str) -> Hand:
    page.goto(url)
    page.wait_for_function("() => (document.querySelector('.screen.active') || {}).id !== 'screen-loading'")
    if _state(page)["screen"] == "screen-consent":
        page.click("#consent-yes")
        page.click("#start")
    page.wait_for_selector("#screen-task.active")
    page.click("#canvas")
    return Hand(page)


def _play_until(page, hand: Hand, stop, limit_s: float = 120) -> dict:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        s = _state(page)
        if stop(s):
            return s
        if s["running"] and s["pos"] is not None and s["target"] is not None:
            hand.steer(s)
        page.wait_for_timeout(15)
    raise AssertionError(f"the page did not get there in {limit_s} s: {s}")


def _log(page) -> dict[int, dict]:
    return {e["body"]["trial"]: e for e in page.evaluate("() => tca.log")}


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_a_participant_plays_the_study_in_chromium(start_server, tmp_path) -> None:
    from playwright.sync_api import sync_playwright

    server = start_server(tmp_path / "study", *OVERRIDES)
    token = server.operator_url.split("token=")[1]
    op = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    recorded: dict[int, dict] = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            one = browser.new_context(viewport={"width": 800, "height": 800})
            two = browser.new_context(viewport={"width": 800, "height": 800})
            page, other = one.new_page(), two.new_page()
            hand = _begin(page, f"{server.url}/?PROLIFIC_PID=alice&STUDY_ID=s1&SESSION_ID=x1")
            hand2 = _begin(other, f"{server.url}/?participant=bob")
            # the second context is its own participant, and cannot take the first's ID
            assert other.evaluate("() => tca.participant") == "bob"
            assert two.request.get(f"{server.url}/?participant=alice").status == 403
            _play_until(other, hand2, lambda s: s["trial"] >= 2)

            # 1. play into trial 7, then reload in mid-trial: trial 7 restarts, nothing is lost
            _play_until(page, hand, lambda s: s["index"] == 7 and s["running"] and s["t"] >= 2)
            recorded |= _log(page)
            page.reload()
            assert _state(page)["screen"] != "screen-consent"
            page.wait_for_selector("#screen-task.active")
            page.click("#canvas")
            hand = Hand(page)

            # 2. the network goes: trial 9 is finished but not acknowledged; reload, it is sent again
            _play_until(page, hand, lambda s: s["index"] == 9 and s["running"])
            page.route("**/api/trial", lambda route: route.abort())
            _play_until(page, hand, lambda s: not s["running"] and s["index"] == 9)
            page.wait_for_timeout(300)
            kept = page.evaluate(
                "() => JSON.parse(localStorage.getItem('tca-pending:/') || '[]').map(b => b.trial)"
            )
            assert kept == [9]
            assert op.get("/api/operator/participants").json()["participants"][0]["trials"] == 9
            recorded |= _log(page)
            page.unroute("**/api/trial")
            page.reload()
            page.wait_for_selector("#screen-task.active")
            page.click("#canvas")
            hand = Hand(page)
            _play_until(page, hand, lambda s: s["screen"] == "screen-done")
            recorded |= _log(page)
            code = page.text_content("#code")
            if os.environ.get("TCA_SCREENSHOT"):
                shot = browser.new_context(viewport={"width": 760, "height": 820}).new_page()
                h = _begin(shot, f"{server.url}/?participant=screenshot")
                _play_until(shot, h, lambda s: s["running"] and s["t"] >= 6)
                shot.screenshot(path=os.environ["TCA_SCREENSHOT"])
        finally:
            browser.close()

    people = {p["id"]: p for p in op.get("/api/operator/participants").json()["participants"]}
    alice = people["alice"]
    assert alice["completed"] and alice["trials"] == TRIALS and alice["updates"] == TRIALS // N >= 2
    assert alice["source"] == {"PROLIFIC_PID": "alice", "STUDY_ID": "s1", "SESSION_ID": "x1"}
    assert people["bob"]["trials"] >= 2 and people["bob"]["number"] != alice["number"]
    assert code == op.get("/api/operator/participants").json()["completion_code"] != ""
    # theta moved toward the optimum (-30 deg) from 0: nearer to it than where it started
    assert abs(alice["theta_deg"] + 30) < 30 - 1.0, alice

    # the export equals what the page recorded: every trial's deflections, bit for bit, and its path
    lines = [json.loads(x) for x in op.get("/api/operator/export/alice").text.splitlines()]
    trials = [x for x in lines if x.get("type") == "trial"]
    assert [t["trial"] for t in trials] == list(range(TRIALS))
    assert set(recorded) == set(range(TRIALS))
    for k in range(TRIALS):
        steps = [x for x in lines if x.get("type") == "step" and x["trial"] == k]
        page_trial = recorded[k]
        assert [s["raw"] for s in steps] == page_trial["body"]["raw"]
        for s, p in zip(steps, page_trial["path"][1:], strict=True):
            assert s["next_pos"] == pytest.approx(p, abs=1e-9)
    assert lines[-1] == {"type": "end", "reason": "completed", "trials": TRIALS}

    # the page's timing: frame intervals and pointer samples per second, as recorded
    intervals, rates = [], []
    for k in range(TRIALS):
        body = recorded[k]["body"]
        f = body["frames"]
        intervals += [b - a for a, b in itertools.pairwise(f)]
        if body["reach_ms"] > 0:
            rates.append(1000 * body["samples"] / body["reach_ms"])
    print(
        f"\nbrowser timing: {len(intervals)} frame intervals, median {statistics.median(intervals):.2f} ms, "
        f"p99 {sorted(intervals)[int(0.99 * len(intervals))]:.2f} ms; pointer samples "
        f"{statistics.median(rates):.0f} per s (median over trials); steps at 5 Hz"
    )
    assert 1 <= statistics.median(intervals) <= 100
