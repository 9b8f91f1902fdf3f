"""``python -m torchcoadapt.serve [key=value ...]``: run an online study (docs/serve.md).

``python -m torchcoadapt.serve export dir=outputs/serve/<study> [out=<folder>] [database=<url>]``
writes each participant's ``session.jsonl`` (play's format) under ``out`` (default ``<dir>/export``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import checked, fail
from torchcoadapt.config.schema import ConfigError, did_you_mean
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, lock, release
from torchcoadapt.serve.config import register_serve, to_study_config

log = logging.getLogger("torchcoadapt.serve")

register_serve()


@checked("serve", to_study_config)
@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="serve")
def hydra_main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        lock(run_dir, app="serve")  # claimed by ClaimRunDir before Hydra wrote: this is that claim
        config = to_study_config(cfg)
        run(config, run_dir)
    except (ConfigError, RunDirError) as err:
        fail(str(err))
    finally:
        release(run_dir)


def run(cfg: object, run_dir: Path) -> None:
    """Serve the study in ``run_dir`` until SIGINT or SIGTERM, or ``serve.max_seconds`` (in-flight
    requests finish first)."""
    import gc

    import torch
    import uvicorn

    from torchcoadapt.serve.app import Study, build_app
    from torchcoadapt.serve.worker import shutdown

    torch.set_num_threads(1)  # each learner's tensors are tiny: one thread, no pool to wake
    # A learning step (on a worker thread) and the commits (the committer thread) give up the
    # interpreter's lock in every tensor operation and database call, and then wait for the event
    # loop to hand it back: every 0.2 ms instead of every 5 ms (an update's latency under load:
    # benchmarks/serve_load.py, docs/serve.md "Load").
    sys.setswitchinterval(0.0002)
    try:
        study = Study(cfg, run_dir)  # type: ignore[arg-type]
    except Exception as err:  # a database that cannot be opened: one line, not a traceback
        fail(f"cannot open the study's database ({type(err).__name__}: {str(err).splitlines()[0][:200]})")
    # The imports and the study's own objects are frozen out of the cycle collector, and a young
    # collection comes every 50 000 allocations instead of 700: collections of torch's and the
    # database's many long-lived objects were the server's longest pauses (p99 acknowledgement
    # 130-270 ms without, 31-39 ms with, back to back: benchmarks/serve_load.py, docs/serve.md).
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 1000)
    s = cfg.serve  # type: ignore[attr-defined]
    _Server = _server_class()
    app = build_app(study)
    config = uvicorn.Config(
        app, host=s.host, port=s.port, workers=1, log_level="warning", access_log=False,
        timeout_graceful_shutdown=30, server_header=False, date_header=False,
    )  # fmt: skip
    server = _Server(config)

    async def serve() -> None:
        task = asyncio.create_task(server.serve())
        if s.max_seconds is not None:  # serve.max_seconds: stop as SIGTERM stops
            asyncio.get_running_loop().call_later(s.max_seconds, setattr, server, "should_exit", True)
        while not server.started and not task.done():
            await asyncio.sleep(0.02)
        if server.started:
            port = server.servers[0].sockets[0].getsockname()[1]
            host = s.host if ":" not in s.host else f"[{s.host}]"
            base = f"http://{host}:{port}"
            print(f"participant URL: {base}/", flush=True)
            print(f"operator URL: {base}/operator?token={study.operator_token}", flush=True)
            print(f"study folder: {run_dir}", flush=True)
        await task

    try:
        asyncio.run(serve())
    finally:
        study.close()
        shutdown()  # the learner process
    if not server.started:
        fail(f"cannot listen on {s.host}:{s.port} (in use, or not an address of this machine)")
    print("stopped: every acknowledged trial is in the database", flush=True)


def _server_class() -> type:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server, which after a graceful stop on SIGTERM or SIGINT exits with status 0
        (uvicorn raises the signal again once it stopped, so that the process dies by it)."""

        def handle_exit(self, sig: int, frame: object) -> None:
            super().handle_exit(sig, frame)  # type: ignore[arg-type]
            self._captured_signals.clear()

    return Server


EXPORT_KEYS = ("dir", "out", "database")


def export_main(args: list[str]) -> None:
    """``export dir=... [out=...] [database=...]``: every participant's session.jsonl."""
    values: dict[str, str] = {}
    for arg in args:
        key, eq, value = arg.partition("=")
        if not eq:
            fail(f"{arg!r} is not key=value; export takes {', '.join(EXPORT_KEYS)}")
        if key not in EXPORT_KEYS:
            fail(f"unknown key {key}{did_you_mean(key, EXPORT_KEYS)}; export takes {', '.join(EXPORT_KEYS)}")
        values[key] = value
    if "dir" not in values:
        fail("export needs dir=<the study's folder>, e.g. dir=outputs/serve/study")
    from torchcoadapt.serve.export import write_session
    from torchcoadapt.serve.store import Store, sqlite_url

    folder = Path(values["dir"])
    url = values.get("database") or sqlite_url(folder / "study.sqlite")
    if "database" not in values and not (folder / "study.sqlite").is_file():
        fail(f"dir={folder} holds no study (no study.sqlite); give the study's folder or database=<url>")
    try:
        store = Store(url)
        config = json.loads(store.study_value("config", "{}"))
    except Exception as err:
        fail(f"cannot read the study's database ({type(err).__name__})")
    if not config:
        fail(f"{url} holds no study's config")
    out = Path(values.get("out") or folder / "export")
    n = 0
    for pid in store.iter_ids():
        path = out / pid / "session.jsonl"
        if path.exists():
            fail(f"{path} exists: remove it, or choose another out=")
        row = store.participant(pid)
        meta = {
            "participant": pid,
            "study": config.get("serve", {}).get("study"),
            "source": json.loads(row.source),
        }
        trials = write_session(store, pid, path, config, meta)
        print(f"{path}: {trials} trials", flush=True)
        n += 1
    print(f"{n} participants exported to {out}", flush=True)


def main() -> None:
    if sys.argv[1:2] == ["export"]:
        export_main(sys.argv[2:])
        return
    hydra_main()


if __name__ == "__main__":
    sys.exit(run_app("serve", main))
