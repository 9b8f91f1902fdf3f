// The project's counter-based noise (torchcoadapt/model/noise.py) and the task's step
// (torchcoadapt/serve/trial.py), for the page. Plain script: window.TCA in a browser,
// module.exports in node (tests/serve/test_noise_js.py runs both against the Python ones).
(function (root) {
  "use strict";
  const MUL1 = 0x21f0aaad;
  const MUL2 = 0x735a2d97;
  const TWO_PI = 2 * Math.PI;
  const TINY = 2.2250738585072014e-308;

  // h(x): x ^= x >> 16; x *= MUL1; x ^= x >> 15; x *= MUL2; x ^= x >> 15 (all mod 2^32)
  function hash32(x) {
    x = x >>> 0;
    x = (x ^ (x >>> 16)) >>> 0;
    x = Math.imul(x, MUL1) >>> 0;
    x = (x ^ (x >>> 15)) >>> 0;
    x = Math.imul(x, MUL2) >>> 0;
    return (x ^ (x >>> 15)) >>> 0;
  }

  // (u1, u2) of step t for seeds (sa, sb): multiples of 2^-24, u1 in (0, 1), u2 in [0, 1)
  function uniformPair(sa, sb, t) {
    const c0 = hash32(2 * t + 1);
    const c1 = hash32(2 * t + 2);
    const b0 = hash32((sb ^ hash32((sa ^ c0) >>> 0)) >>> 0);
    const b1 = hash32((sb ^ hash32((sa ^ c1) >>> 0)) >>> 0);
    return [((b0 >>> 9) * 2 + 1) * 5.960464477539063e-8, (b1 >>> 8) * 5.960464477539063e-8];
  }

  // eps_t = sqrt(-2 ln u1) (cos 2 pi u2, sin 2 pi u2): Box-Muller, float64
  function gaussianPair(sa, sb, t) {
    const u = uniformPair(sa, sb, t);
    const radius = Math.sqrt(-2.0 * Math.log(u[0]));
    const angle = TWO_PI * u[1];
    return [radius * Math.cos(angle), radius * Math.sin(angle)];
  }

  // play's command(): 0 in the dead zone, else full speed (or v_max min(|raw|, 1)) along raw
  function command(raw, vMax, deadzone, fullSpeed) {
    const n = Math.hypot(raw[0], raw[1]);
    if (n <= deadzone || n === 0) return [0.0, 0.0];
    const speed = fullSpeed ? vMax : vMax * Math.min(n, 1.0);
    return [(speed * raw[0]) / n, (speed * raw[1]) / n];
  }

  // One trial stepped deflection by deflection, as the server replays it (trial.py: Stepper).
  class Stepper {
    constructor(issued, env, control) {
      this.i = issued;
      this.env = env;
      this.control = control;
      this.lo = env.object_radius;
      this.hi = env.screen - env.object_radius;
      this.pos = [issued.start[0], issued.start[1]];
      this.t = 0;
      this.raw = [];
      this.path = [this.pos];
      this.done = issued.empty;
      this.reached = issued.empty;
    }

    step(raw) {
      const i = this.i, e = this.env, c = this.control;
      if (this.done) throw new Error("the trial has ended");
      const u = c.direct ? [raw[0] * e.v_max, raw[1] * e.v_max] : command(raw, e.v_max, c.deadzone, c.full_speed);
      const D = i.D, M = i.M;
      const x = [u[0] * D[0] + u[1] * D[1], u[0] * D[2] + u[1] * D[3]];
      const eps = gaussianPair(i.seeds[0], i.seeds[1], this.t);
      const a = [M[0] * x[0] + M[1] * x[1] + i.sigma[0] * eps[0], M[2] * x[0] + M[3] * x[1] + i.sigma[1] * eps[1]];
      const px = this.pos[0], py = this.pos[1], tx = i.target[0], ty = i.target[1];
      let shown = a;
      if (i.clamp) {
        const dx = tx - px, dy = ty - py;
        const n = Math.max(Math.sqrt(dx * dx + dy * dy), TINY);
        const speed = Math.sqrt(a[0] * a[0] + a[1] * a[1]);
        shown = [(speed * dx) / n, (speed * dy) / n];
      }
      const nx = Math.min(Math.max(px + shown[0] * e.dt, this.lo), this.hi);
      const ny = Math.min(Math.max(py + shown[1] * e.dt, this.lo), this.hi);
      const dNow = Math.sqrt((tx - nx) ** 2 + (ty - ny) ** 2);
      this.raw.push([raw[0], raw[1]]);
      this.pos = [nx, ny];
      this.path.push(this.pos);
      this.t += 1;
      this.reached = dNow <= e.target_radius;
      this.done = this.reached || this.t >= e.max_steps;
      return { u, x, a, pos: this.pos };
    }
  }

  const api = { hash32, uniformPair, gaussianPair, command, Stepper };
  if (typeof module !== "undefined" && module.exports) module.exports = api;
  else root.TCA = api;
})(typeof window !== "undefined" ? window : globalThis);
