// The participant's page: consent, instructions, the task at a fixed step rate, breaks, progress,
// completion. The server issues each trial (start, target, noise seeds, the machine's matrix);
// the page steps it with the person's deflections and sends them back. A finished trial is kept
// in localStorage until the server acknowledges it, and sent again after a reload.
(function () {
  "use strict";
  const $ = (id) => document.getElementById(id);
  const TAB_KEY = "tca-tab";
  const PENDING_KEY = "tca-pending:" + location.pathname;
  const CONSENT_KEY = "tca-consent:" + location.pathname;
  let tab = sessionStorage.getItem(TAB_KEY);
  if (!tab) {
    const bytes = new Uint8Array(8);
    crypto.getRandomValues(bytes);
    tab = Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
    sessionStorage.setItem(TAB_KEY, tab);
  }

  const st = {
    page: null, next: null, trials: 0, trial: 0, participant: "", stepper: null, running: false,
    stick: [0, 0], samples: 0, frames: [], tMs: [], trialStart: 0, lastStep: 0, locked: false,
    fallback: false, lastBlock: 0, log: [], gen: 0,
  };
  window.tca = st; // what the page does, for the experimenter's checks (and the browser test)

  function show(name) {
    for (const s of document.querySelectorAll(".screen")) s.classList.toggle("active", s.id === "screen-" + name);
  }
  function message(title, text) {
    $("message-title").textContent = title;
    $("message-text").textContent = text;
    if (document.pointerLockElement) document.exitPointerLock();
    st.running = false;
    show("message");
  }
  function paragraphs(el, text) {
    el.textContent = "";
    for (const part of String(text).split(/\n\s*\n/)) {
      const p = document.createElement("p");
      p.textContent = part;
      el.appendChild(p);
    }
  }

  // ---- the server

  function pending() {
    try { return JSON.parse(localStorage.getItem(PENDING_KEY) || "[]"); } catch (e) { return []; }
  }
  function setPending(list) { localStorage.setItem(PENDING_KEY, JSON.stringify(list)); }

  async function api(method, path, body) {
    const opts = { method, headers: { "X-Tab": tab }, credentials: "same-origin", cache: "no-store" };
    if (body !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    const r = await fetch(path, opts);
    let data = null;
    try { data = await r.json(); } catch (e) { data = { error: "the server's answer is not JSON" }; }
    return { status: r.status, data };
  }

  function refused(r) {
    if (r.status === 409 && /another tab/.test(r.data.error || "")) {
      message("Open in another tab", "This study continues in another tab or window. Please close this one.");
      return true;
    }
    if (r.status === 401) {
      message("Sorry", "This page lost its link to the study: please open the study's link again.");
      return true;
    }
    return false;
  }

  // Send every unacknowledged trial, oldest first; the server ignores one it has already.
  let sending = null;
  function flush() {
    if (!sending) sending = drain().finally(() => { sending = null; });
    return sending;
  }
  async function drain() {
    {
      let delay = 250;
      for (;;) {
        const list = pending();
        if (list.length === 0) break;
        let r;
        try {
          r = await api("POST", "/api/trial", list[0]);
        } catch (e) {
          $("net").textContent = "Connection lost: your trials are kept and will be sent again…";
          await new Promise((res) => setTimeout(res, delay));
          delay = Math.min(delay * 2, 5000);
          continue;
        }
        if (refused(r)) break;
        if (r.status === 200 || r.status === 409 || r.status === 422) {
          // 409: not the next trial (already past it) / 422: refused for good; neither is sent again
          setPending(pending().filter((b) => b.trial !== list[0].trial));
          $("net").textContent = "";
          if (r.status === 200) progressed(r.data);
          else {
            const again = await api("GET", "/api/state").catch(() => null);
            if (again && again.status === 200) progressed(again.data);
          }
          delay = 250;
          continue;
        }
        $("net").textContent = "The server is busy: trying again…";
        await new Promise((res) => setTimeout(res, delay));
        delay = Math.min(delay * 2, 5000);
      }
    }
  }

  let waiter = null;
  function progressed(data) {
    if (data.trial < st.trial) return;
    st.trial = data.trial;
    st.next = data.next;
    st.done = data.done;
    st.completion = data.completion || null;
    if (waiter) { const w = waiter; waiter = null; w(); }
  }
  function acknowledged(k) {
    return new Promise((resolve) => {
      const check = () => (st.trial > k ? resolve() : (waiter = check));
      check();
    });
  }

  // ---- input: a virtual joystick moved by the pointer's (unaccelerated) movement

  const canvas = $("canvas");
  async function lock() {
    if (!canvas.requestPointerLock) { st.fallback = true; return; }
    try {
      await canvas.requestPointerLock({ unadjustedMovement: true });
    } catch (e) {
      try { await canvas.requestPointerLock(); } catch (e2) { st.fallback = true; }
    }
  }
  canvas.addEventListener("click", () => { if (!st.locked) lock(); });
  document.addEventListener("pointerlockchange", () => {
    st.locked = document.pointerLockElement === canvas;
    $("task-hint").hidden = st.locked;
  });
  document.addEventListener("pointerlockerror", () => { st.fallback = true; });
  canvas.addEventListener("pointermove", onMove);
  document.addEventListener("pointermove", (e) => { if (st.locked && e.target !== canvas) onMove(e); });
  function onMove(e) {
    if (!st.running || !(st.locked || st.fallback)) return;
    const events = e.getCoalescedEvents ? e.getCoalescedEvents() : [];
    const list = events.length ? events : [e];
    const R = st.page.control.radius_px;
    for (const ev of list) {
      st.stick[0] += ev.movementX || 0;
      st.stick[1] += ev.movementY || 0;
      st.samples += 1;
    }
    const n = Math.hypot(st.stick[0], st.stick[1]);
    if (n > R) { st.stick[0] *= R / n; st.stick[1] *= R / n; }
  }
  function deflection() {
    const R = st.page.control.radius_px;
    return [st.stick[0] / R, -st.stick[1] / R]; // y up, full deflection 1
  }

  // ---- drawing

  function fit() {
    const side = Math.max(200, Math.min(window.innerWidth - 48, window.innerHeight - 140, 900));
    const dpr = window.devicePixelRatio || 1;
    canvas.style.width = side + "px";
    canvas.style.height = side + "px";
    canvas.width = Math.round(side * dpr);
    canvas.height = Math.round(side * dpr);
  }
  window.addEventListener("resize", fit);

  function draw(showTarget) {
    const ctx = canvas.getContext("2d");
    const e = st.page.env, s = canvas.width / e.screen;
    ctx.fillStyle = "#0c0c12";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const sp = st.stepper;
    if (!sp) return;
    const px = (p) => [p[0] * s, canvas.height - p[1] * s];
    if (showTarget) {
      const t = px(sp.i.target);
      ctx.fillStyle = "#e1463c";
      ctx.beginPath();
      ctx.arc(t[0], t[1], Math.max(3, e.target_radius * s), 0, 2 * Math.PI);
      ctx.fill();
    }
    const o = px(sp.pos);
    ctx.fillStyle = "#ebebeb";
    ctx.beginPath();
    ctx.arc(o[0], o[1], Math.max(3, e.object_radius * s), 0, 2 * Math.PI);
    ctx.fill();
    // the stick, bottom left
    const r = 28 * (window.devicePixelRatio || 1), cx = r + 10, cy = canvas.height - r - 10, d = deflection();
    ctx.strokeStyle = "#5a5a6e";
    ctx.beginPath();
    ctx.arc(cx, cy, r, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(cx, cy);
    ctx.lineTo(cx + d[0] * r, cy - d[1] * r);
    ctx.stroke();
  }

  function setProgress() {
    const frac = st.trials ? st.trial / st.trials : 0;
    $("progress-bar").style.width = (100 * frac).toFixed(1) + "%";
    $("progress-text").textContent = "Target " + Math.min(st.trial + 1, st.trials) + " of " + st.trials;
  }

  // ---- a trial, stepped at control.step_hz by requestAnimationFrame

  function playTrial(issued) {
    return new Promise((resolve) => {
      const gen = ++st.gen;
      st.stepper = new TCA.Stepper(issued, st.page.env, st.page.control);
      st.stick = [0, 0];
      st.samples = 0;
      st.frames = [];
      st.tMs = [];
      st.running = true;
      const stepMs = 1000 / st.page.control.step_hz;
      let first = null;
      const finish = () => {
        st.running = false;
        const t0 = performance.timeOrigin + (first === null ? performance.now() : first);
        const last = st.tMs.length ? st.tMs[st.tMs.length - 1] + stepMs : 0;
        resolve({
          trial: issued.index,
          raw: st.stepper.raw,
          t_ms: st.tMs,
          t0: t0,
          frames: st.frames.slice(0, 20000),
          samples: st.samples,
          reach_ms: last,
        });
      };
      if (st.stepper.done) { finish(); return; } // it starts inside its target: nothing to play
      let shown = null;
      const preview = 1000 * (st.page.preview_s || 0);
      st.preview = true;
      const frame = (ts) => {
        if (gen !== st.gen) return;
        if (shown === null) shown = ts;
        if (ts - shown < preview) { draw(true); requestAnimationFrame(frame); return; } // aim first
        st.preview = false;
        if (first === null) { first = ts; st.lastStep = ts - stepMs; }
        st.frames.push(ts - first);
        let n = 0;
        while (ts - st.lastStep >= stepMs && !st.stepper.done) {
          if (n >= 5) { st.lastStep = ts; break; } // a stalled tab: no burst of catch-up steps
          st.tMs.push(Math.max(0, st.lastStep + stepMs - first));
          st.stepper.step(deflection());
          st.lastStep += stepMs;
          n += 1;
        }
        draw(true);
        if (st.stepper.done) { finish(); return; }
        requestAnimationFrame(frame);
      };
      requestAnimationFrame(frame);
    });
  }

  function sleep(ms) { return new Promise((res) => setTimeout(res, ms)); }

  function waitClick(button) {
    return new Promise((resolve) => button.addEventListener("click", resolve, { once: true }));
  }

  async function run() {
    show("task");
    fit();
    while (!st.done && st.next) {
      setProgress();
      const issued = st.next;
      const k = issued.index;
      const body = await playTrial(issued);
      st.log.push({ body, path: st.stepper.path });
      setPending([...pending().filter((b) => b.trial !== k), body]);
      flush();
      draw(false);
      await sleep(1000 * st.page.inter_trial_s);
      await acknowledged(k);
      if (st.done || !st.next) break;
      const every = st.page.break_every;
      if ((every > 0 && st.trial % every === 0) || st.next.block !== issued.block) {
        if (document.pointerLockElement) document.exitPointerLock();
        show("break");
        await waitClick($("continue"));
        show("task");
      }
    }
    finish();
  }

  function finish() {
    if (document.pointerLockElement) document.exitPointerLock();
    st.trial = st.trials;
    setProgress();
    const c = st.completion || {};
    $("code").textContent = c.code || "";
    if (c.url) {
      const a = $("redirect");
      a.href = c.url;
      a.hidden = false;
      setTimeout(() => { location.href = c.url; }, 5000);
    }
    localStorage.removeItem(PENDING_KEY);
    show("done");
  }

  async function start() {
    let r;
    try {
      r = await api("GET", "/api/state");
    } catch (e) {
      message("Cannot reach the study", "Please check your connection and reload the page.");
      return;
    }
    if (refused(r)) return;
    if (r.status !== 200) { message("Sorry", r.data.error || "The study cannot start."); return; }
    const s = r.data;
    st.page = s.page;
    st.participant = s.participant;
    st.trials = s.trials;
    progressed(s);
    await flush(); // trials finished before a reload, sent again (duplicates are ignored)
    if (st.done) { finish(); return; }
    if (st.trial === 0 && !localStorage.getItem(CONSENT_KEY)) {
      paragraphs($("consent-text"), st.page.consent);
      show("consent");
      const agreed = await new Promise((resolve) => {
        $("consent-yes").addEventListener("click", () => resolve(true), { once: true });
        $("consent-no").addEventListener("click", () => resolve(false), { once: true });
      });
      if (!agreed) { message("Thank you", "You chose not to take part. You may close this page."); return; }
      localStorage.setItem(CONSENT_KEY, "1");
      paragraphs($("instructions-text"), st.page.instructions);
      show("instructions");
      await waitClick($("start"));
    }
    run();
  }

  window.addEventListener("DOMContentLoaded", start);
})();
