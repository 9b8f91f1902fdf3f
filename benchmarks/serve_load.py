"""The study server under load: ``python benchmarks/serve_load.py [--participants 200] [--seconds 60]``.

Starts ``python -m torchcoadapt.serve`` (SQLite, one worker, loopback, TensorBoard events on) in a
temporary folder and drives it with simulated participants as HTTP clients from this process
(each joins with httpx, its own cookie jar, then posts its trials on one keep-alive connection of
its own, a minimal HTTP/1.1 client, :class:`Connection`):

1. **steady**: every participant plays at a person's pace, one trial every 1-2 s (uniform), for
   ``--seconds``; ``N = 20`` trials to an update;
2. **burst**: then every participant at once sends ``--burst`` trials back to back, retrying on
   a refusal (429, 5xx) or a dropped connection as the page does; afterwards every acknowledged
   trial must be in the database, and every trial sent acknowledged.

The participants' hands are a pure-Python ideal aim (straight at the target; no torch here, so
the clients cost the machine little) stepped by the server's own :class:`Stepper`. Prints the
p50 and p99 of a trial's acknowledgement (request to answer, at the client) and of an update
(the trial that completes one of N = 20), the server's CPU per participant (its CPU seconds,
its learner process's included, over the steady phase's wall seconds, per participant) and per
trial, the clients' own CPU, the
database's size per 1000 trials, the server's own timings (a valid trial's replay, learning and
commit: in the steady phase, and with the burst), and the machine's load average before and
after (the wall-clock latencies depend on what else runs). Every row of docs/serve.md's Load
table is one run of this script; ``--repeat K`` runs it K times (a fresh server and study
each) and prints each run's p99s, their median and the latencies pooled over the runs.
``--seconds`` of 40 or more: a participant's 20th trial (its first update) comes after some 30 s.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import random
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from torchcoadapt.serve.sim import issued_from  # noqa: E402
from torchcoadapt.serve.store import Store, sqlite_url  # noqa: E402
from torchcoadapt.serve.trial import Stepper  # noqa: E402

N = 20
WHERE = {"process": "learner processes", "loop": "the event loop", "thread": "worker threads"}


def cpu_seconds(pid: int) -> float:
    """The CPU seconds of ``pid`` and of the processes below it (the server's learner process)."""
    parents: dict[int, tuple[int, int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = (int(fields[1]), int(fields[11]) + int(fields[12]))
    tree, frontier = {pid}, {pid}
    while frontier:
        frontier = {p for p, (parent, _) in parents.items() if parent in frontier} - tree
        tree |= frontier
    total = sum(parents[p][1] for p in tree if p in parents)
    return total / os.sysconf("SC_CLK_TCK")


def ms(x: float | None) -> str:
    return "none" if x is None else f"{x:.1f} ms"


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else math.nan


class Connection:
    """One keep-alive HTTP/1.1 connection that POSTs JSON and reads the answer: the clients'
    own cost per request is a small part of what is measured (httpx's is some 1 ms of CPU, and
    200 clients share one process and its event loop with the server's machine)."""

    def __init__(self, base: str, headers: dict[str, str]) -> None:
        host, port = base.removeprefix("http://").rsplit(":", 1)
        self.host, self.port = host, int(port)
        self.head = "".join(f"{k}: {v}\r\n" for k, v in {"Host": f"{host}:{port}", **headers}.items())
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, path: str, body: dict) -> tuple[int, dict]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        data = json.dumps(body).encode()
        self.writer.write(
            f"POST {path} HTTP/1.1\r\n{self.head}Content-Type: application/json\r\n"
            f"Content-Length: {len(data)}\r\n\r\n".encode()
            + data
        )
        try:
            assert self.reader is not None
            status = int((await self.reader.readuntil(b"\r\n")).split()[1])
            length, close = 0, False
            while (line := await self.reader.readuntil(b"\r\n")) != b"\r\n":
                name, _, value = line.decode("latin-1").partition(":")
                if name.lower() == "content-length":
                    length = int(value)
                elif name.lower() == "connection" and "close" in value.lower():
                    close = True
            answer = json.loads(await self.reader.readexactly(length)) if length else {}
        except (OSError, asyncio.IncompleteReadError, ValueError):
            await self.close()
            raise
        if close:
            await self.close()
        return status, answer

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError):
                await self.writer.wait_closed()
        self.reader = self.writer = None


class Participant:
    def __init__(self, base: str, pid: str) -> None:
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        self.http = httpx.AsyncClient(base_url=base, timeout=60, limits=limits)
        self.base, self.pid, self.tab = base, pid, f"tab{pid}"
        self.state: dict = {}
        self.t0 = 1.7e12
        self.acked: set[int] = set()
        self.conn: Connection | None = None

    async def join(self) -> None:
        r = await self.http.get(f"/?participant={self.pid}")
        assert r.status_code == 200, r.text
        r = await self.http.get("/api/state", headers={"X-Tab": self.tab})
        self.state = r.json()
        cookie = "; ".join(f"{k}={v}" for k, v in self.http.cookies.items())
        self.conn = Connection(self.base, {"Cookie": cookie, "X-Tab": self.tab})

    def body(self) -> dict:
        nxt = self.state["next"]
        issued = issued_from(nxt, self.state["page"])
        s = Stepper(issued, 0.5)
        while not s.sim.done:
            dx, dy = issued.target[0] - s.pos[0], issued.target[1] - s.pos[1]
            n = math.hypot(dx, dy)
            s.step((dx / n, dy / n))
        T = s.sim.steps
        b = {
            "trial": nxt["index"], "raw": [list(r) for r in s.sim.raw], "t_ms": [50.0 * t for t in range(T)],
            "t0": self.t0, "frames": [16.7 * f for f in range(3 * T)], "samples": 4 * T, "reach_ms": 50.0 * T,
        }  # fmt: skip
        self.t0 += 2000
        return b

    async def send(self, body: dict, lat: dict[str, list[float]], retries: int = 50) -> bool:
        assert self.conn is not None
        for attempt in range(retries):
            started = time.perf_counter()
            try:
                status, answer = await self.conn.post("/api/trial", body)
            except (OSError, asyncio.IncompleteReadError, ValueError):
                await asyncio.sleep(0.2 * (attempt + 1))
                continue
            took = (time.perf_counter() - started) * 1000
            if status == 200:
                lat["update" if answer.get("updated") else "ack"].append(took)
                self.acked.add(body["trial"])
                self.state = {**self.state, **answer}
                return True
            if status in (429, 500, 502, 503):
                lat["refused"].append(status)
                await asyncio.sleep(0.2 * (attempt + 1))
                continue
            raise RuntimeError(f"{self.pid}: {status} {answer}")
        return False


async def drive(
    base: str, participants: int, seconds: float, burst: int, server_pid: int, token: str
) -> dict:
    people = [Participant(base, f"p{i:04d}") for i in range(participants)]
    for i in range(0, participants, 20):  # join in groups: the server takes 20 new participants a second
        await asyncio.gather(*(p.join() for p in people[i : i + 20]))
        await asyncio.sleep(1.0)
    steady: dict[str, list[float]] = {"ack": [], "update": [], "refused": []}
    rng = random.Random(0)
    end = time.monotonic() + seconds
    cpu0, wall0, own0 = cpu_seconds(server_pid), time.monotonic(), time.process_time()

    async def pace(p: Participant) -> None:
        await asyncio.sleep(rng.uniform(0, 2))
        while time.monotonic() < end and p.state["next"] is not None:
            await p.send(p.body(), steady)
            await asyncio.sleep(rng.uniform(1, 2))

    await asyncio.gather(*(pace(p) for p in people))
    cpu1, wall1, own1 = cpu_seconds(server_pid), time.monotonic(), time.process_time()
    steady_trials = len(steady["ack"]) + len(steady["update"])
    async with httpx.AsyncClient(base_url=base, timeout=60) as op:  # the steady phase's, before the burst
        inside = (await op.get("/api/operator/timings", headers={"Authorization": f"Bearer {token}"})).json()

    bursty: dict[str, list[float]] = {"ack": [], "update": [], "refused": []}
    sent = ok = 0

    async def rush(p: Participant) -> tuple[int, int]:
        s = a = 0
        for _ in range(burst):
            if p.state["next"] is None:
                break
            s += 1
            a += await p.send(p.body(), bursty)
        return s, a

    t_burst = time.monotonic()
    for s, a in await asyncio.gather(*(rush(p) for p in people)):
        sent, ok = sent + s, ok + a
    burst_s = time.monotonic() - t_burst
    for p in people:
        await p.http.aclose()
        if p.conn is not None:
            await p.conn.close()
    return {
        "people": people, "steady": steady, "bursty": bursty, "steady_trials": steady_trials,
        "cpu_s": cpu1 - cpu0, "wall_s": wall1 - wall0, "sent": sent, "ok": ok, "burst_s": burst_s,
        "client_cpu_s": own1 - own0, "inside_steady": inside,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--burst", type=int, default=5, help="trials each participant sends back to back")
    ap.add_argument(
        "--learn-on",
        choices=("process", "loop", "thread"),
        default="process",
        help="serve.learn_on: where updates run",
    )
    ap.add_argument(
        "--learner-processes", type=int, default=2, help="serve.learner_processes (with --learn-on process)"
    )
    ap.add_argument("--repeat", type=int, default=1, help="runs, each with a fresh server and study")
    args = ap.parse_args()
    acks: list[float] = []
    updates: list[float] = []
    runs: list[tuple[float, float]] = []
    for k in range(args.repeat):
        if args.repeat > 1:
            print(f"run {k + 1} of {args.repeat}:", flush=True)
        ack, update = run_once(args)
        acks, updates = acks + ack, updates + update
        runs.append((pct(ack, 0.99), pct(update, 0.99)))
    if args.repeat > 1:
        a99, u99 = [a for a, _ in runs], [u for _, u in runs]
        print(
            f"over {args.repeat} runs: p99 acknowledgement per run {', '.join(f'{a:.0f}' for a in a99)} ms "
            f"(median {statistics.median(a99):.1f}); p99 update per run "
            f"{', '.join(f'{u:.0f}' for u in u99)} ms (median {statistics.median(u99):.1f})"
        )
        print(
            f"  pooled: acknowledgement p50 {pct(acks, 0.5):.1f} / p99 {pct(acks, 0.99):.1f} ms "
            f"over {len(acks)}; update p50 {pct(updates, 0.5):.1f} / p99 {pct(updates, 0.99):.1f} ms "
            f"over {len(updates)}"
        )


def run_once(args: argparse.Namespace) -> tuple[list[float], list[float]]:
    """One run: a server, the participants' steady phase and burst; its figures printed; the steady
    phase's acknowledgement and update latencies (ms)."""
    folder = Path(tempfile.mkdtemp(prefix="serve-load-")) / "study"
    load0 = os.getloadavg()[0]
    cmd = [
        sys.executable, "-m", "torchcoadapt.serve", f"hydra.run.dir={folder}", "serve.port=0",
        "play.input=auto", f"train.trials_per_update={N}", "serve.trials=100000",
        f"serve.max_participants={args.participants + 10}", "serve.rate_per_s=50", "serve.rate_burst=100",
        f"serve.learn_on={args.learn_on}", f"serve.learner_processes={args.learner_processes}",
        "log.progress=false",
        "hydra/job_logging=disabled", "hydra/hydra_logging=disabled",
    ]  # fmt: skip
    server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = None
    for line in server.stdout:  # type: ignore[union-attr]
        m = re.match(r"participant URL: (\S+)/$", line.strip())
        if m:
            base = m.group(1)
        if line.startswith("operator URL"):
            break
    if base is None:
        server.kill()
        sys.exit("the server did not start")
    token = line.strip().split("token=", 1)[1]
    try:
        r = asyncio.run(drive(base, args.participants, args.seconds, args.burst, server.pid, token))
        inside = httpx.get(
            f"{base}/api/operator/timings", headers={"Authorization": f"Bearer {token}"}
        ).json()
    finally:
        server.terminate()
        server.communicate(timeout=60)
    store = Store(sqlite_url(folder / "study.sqlite"))
    stored = {p: {t.trial for t in store.trials_of(p)} for p in store.iter_ids()}
    lost = sum(len(p.acked - stored.get(p.pid, set())) for p in r["people"])
    total = sum(len(v) for v in stored.values())
    size = store.size_bytes() or 0
    store.close()
    s, b = r["steady"], r["bursty"]
    cores = r["cpu_s"] / r["wall_s"]
    print(
        f"machine: {os.cpu_count()} CPU cores, load average {load0:.1f} before and {os.getloadavg()[0]:.1f} "
        f"after (other work on the machine included); server: one process, SQLite WAL (sync FULL), N = {N}, "
        f"learning steps on {WHERE[args.learn_on]}"
        + (f" ({args.learner_processes})" if args.learn_on == "process" else "")
    )
    print(
        f"steady: {args.participants} participants, a trial every 1-2 s each, {r['wall_s']:.0f} s: "
        f"{r['steady_trials']} trials ({r['steady_trials'] / r['wall_s']:.0f} per s), "
        f"{len(s['update'])} updates, {len(s['refused'])} refusals retried"
    )
    print(f"  acknowledgement: p50 {pct(s['ack'], 0.5):.1f} ms, p99 {pct(s['ack'], 0.99):.1f} ms")
    print(f"  update (N = {N}): p50 {pct(s['update'], 0.5):.1f} ms, p99 {pct(s['update'], 0.99):.1f} ms")
    print(
        f"  server CPU: {cores:.2f} cores in all, {1000 * cores / args.participants:.2f} ms of CPU "
        f"per second per participant ({100 * cores / args.participants:.2f} % of a core), "
        f"{1000 * r['cpu_s'] / max(r['steady_trials'], 1):.2f} ms per trial (HTTP included); "
        f"the clients: {r['client_cpu_s'] / r['wall_s']:.2f} cores"
    )
    print(
        f"burst: {args.participants} participants x {args.burst} trials back to back: {r['sent']} sent, "
        f"{r['ok']} acknowledged in {r['burst_s']:.1f} s, {len(b['refused'])} refusals retried; "
        f"ack p50 {pct(b['ack'] + b['update'], 0.5):.0f} ms, p99 {pct(b['ack'] + b['update'], 0.99):.0f} ms"
    )
    print(
        f"  lost: {lost} acknowledged trials missing from the database; "
        f"{r['sent'] - r['ok']} never acknowledged"
    )
    print(
        f"database: {total} trials in {size / 1e6:.1f} MB (study.sqlite + WAL): "
        f"{size / max(total, 1) * 1000 / 1e6:.2f} MB per 1000 trials"
    )
    print(f"(over {len(s['ack'])} acknowledgements; mean {statistics.mean(s['ack']):.1f} ms)")
    for phase, t in (("steady", r["inside_steady"]), ("steady and burst together", inside)):
        print(
            f"inside the server (a valid trial's replay, learning and commit; {phase}): "
            f"trial p50 {ms(t['ack_ms']['p50'])}, p99 {ms(t['ack_ms']['p99'])}; "
            f"update p50 {ms(t['update_ms']['p50'])}, p99 {ms(t['update_ms']['p99'])}"
        )
    return s["ack"], s["update"]


if __name__ == "__main__":
    main()
