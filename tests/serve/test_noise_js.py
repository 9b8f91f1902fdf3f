"""The page's noise (static/noise.js) is the project's counter-based generator: checked against
torchcoadapt.model.noise (torch, float64) in node and in Chromium, and the page's task step
against the server's replay.

Equal to float64 rounding: the uniforms (integer hashing, exact multiples of 2^-24) are equal bit
for bit; the Box-Muller values use each runtime's log, cos and sin, which may differ in the last
place, so they are compared to 4 ulp.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import subprocess

import pytest
import torch

from torchcoadapt.model.noise import gaussian, uniforms
from torchcoadapt.serve.app import STATIC
from torchcoadapt.serve.trial import Issued, Stepper, gaussian_pair, hash32, uniform_pair

from .conftest import CHROMIUM, CHROMIUM_ARGS, chromium_missing

NOISE_JS = STATIC / "noise.js"
EPS = 2.0**-52


def _cases(n: int = 400) -> list[tuple[int, int, int]]:
    rng = random.Random(28)
    edges = [(0, 0, 0), (2**32 - 1, 2**32 - 1, 0), (0, 2**32 - 1, 199), (2**31, 1, 5000), (123, 456, 2**20)]
    return edges + [(rng.randrange(2**32), rng.randrange(2**32), rng.randrange(1000)) for _ in range(n)]


def _torch(cases: list[tuple[int, int, int]]) -> tuple[list[list[float]], list[list[float]]]:
    sa = torch.tensor([c[0] for c in cases], dtype=torch.int64)
    sb = torch.tensor([c[1] for c in cases], dtype=torch.int64)
    t = torch.tensor([c[2] for c in cases], dtype=torch.int64)
    u1, u2 = uniforms(sa, sb, t, torch.float64)
    ex, ey = gaussian(sa, sb, t, torch.float64)
    return torch.stack([u1, u2], 1).tolist(), torch.stack([ex, ey], 1).tolist()


def _ulp_close(a: float, b: float, ulps: int = 4) -> bool:
    return abs(a - b) <= ulps * EPS * max(1.0, abs(a), abs(b))


JS_DRIVER = """
const T = %s;
const cases = %s;
const out = {hash: cases.map(c => T.hash32(c[0])), u: cases.map(c => T.uniformPair(c[0], c[1], c[2])),
             g: cases.map(c => T.gaussianPair(c[0], c[1], c[2]))};
%s
"""


def _check(out: dict, cases: list[tuple[int, int, int]]) -> None:
    want_u, want_g = _torch(cases)
    assert out["hash"] == [hash32(c[0]) for c in cases]
    assert out["u"] == want_u  # bit for bit
    bad = [
        (c, g, w) for c, g, w in zip(cases, out["g"], want_g, strict=True) if not all(map(_ulp_close, g, w))
    ]
    assert not bad, bad[:3]


def test_python_port_equals_the_torch_generator() -> None:
    cases = _cases()
    want_u, want_g = _torch(cases)
    assert [list(uniform_pair(*c)) for c in cases] == want_u
    for c, w in zip(cases, want_g, strict=True):
        assert all(map(_ulp_close, gaussian_pair(*c), w)), c


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_noise_js_in_node_equals_the_torch_generator(tmp_path) -> None:
    cases = _cases()
    script = tmp_path / "check.js"
    script.write_text(
        JS_DRIVER
        % (f"require({json.dumps(str(NOISE_JS))})", json.dumps(cases), "console.log(JSON.stringify(out));")
    )
    result = subprocess.run(["node", str(script)], capture_output=True, text=True, timeout=60, check=True)
    _check(json.loads(result.stdout), cases)


@pytest.mark.skipif(chromium_missing() is not None, reason=str(chromium_missing()))
def test_noise_js_in_chromium_equals_the_torch_generator() -> None:
    from playwright.sync_api import sync_playwright

    cases = _cases()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page()
            page.set_content("<!doctype html><title>noise</title>")
            page.add_script_tag(content=NOISE_JS.read_text())
            out = page.evaluate(
                "(cases) => ({hash: cases.map(c => TCA.hash32(c[0])),"
                " u: cases.map(c => TCA.uniformPair(...c)), g: cases.map(c => TCA.gaussianPair(...c))})",
                cases,
            )
        finally:
            browser.close()
    _check(out, cases)


def _issued(rng: random.Random, clamp: bool) -> Issued:
    theta = rng.uniform(-1, 1)
    b = math.radians(rng.uniform(-40, 40))
    return Issued(
        index=0,
        start=(rng.uniform(0.5, 19.5), rng.uniform(0.5, 19.5)),
        target=(rng.uniform(1, 19), rng.uniform(1, 19)),
        seeds=(rng.randrange(2**32), rng.randrange(2**32)),
        M=(math.cos(theta), math.sin(theta), -math.sin(theta), math.cos(theta)),
        D=(math.cos(b), math.sin(b), -math.sin(b), math.cos(b)),
        sigma=(0.1, 0.2),
        clamp=clamp,
        block=0,
        theta_deg=math.degrees(theta),
        env={
            "screen": 20.0,
            "object_radius": 0.5,
            "target_radius": 1.0,
            "v_max": 1.0,
            "dt": 1.0,
            "max_steps": 60,
        },
        control={"deadzone": 0.15, "full_speed": True, "step_hz": 20.0, "direct": False},
    )


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_the_pages_step_is_the_servers_replay(tmp_path) -> None:
    rng = random.Random(5)
    trials = []
    for j in range(40):
        issued = _issued(rng, clamp=j % 4 == 0)
        raws = [(rng.uniform(-1, 1) * 0.8, rng.uniform(-1, 1) * 0.8) for _ in range(60)]
        stepper = Stepper(issued, 0.5)
        used = []
        for r in raws:
            if stepper.sim.done:
                break
            stepper.step(r)
            used.append(r)
        public = {**issued.public(), "env": issued.env, "control": issued.control}
        trials.append({"issued": public, "raws": used, "pos": stepper.sim.pos, "done": stepper.sim.done})
    script = tmp_path / "step.js"
    script.write_text(
        f"const T = require({json.dumps(str(NOISE_JS))});\n"
        f"const trials = {json.dumps(trials)};\n"
        "console.log(JSON.stringify(trials.map(tr => { const s = new T.Stepper(tr.issued, tr.issued.env,"
        " tr.issued.control); for (const r of tr.raws) s.step(r); return {pos: s.path, done: s.done}; })));"
    )
    got = json.loads(
        subprocess.run(["node", str(script)], capture_output=True, text=True, timeout=60, check=True).stdout
    )
    for want, have in zip(trials, got, strict=True):
        assert have["done"] == want["done"]
        assert len(have["pos"]) == len(want["pos"])
        for p, q in zip(have["pos"], want["pos"], strict=True):
            assert p == pytest.approx(q, abs=1e-12)
