"""The study's config: ``play``'s config (policy, estimator, N, distortion, blocks, experiment=)
plus ``serve``, the study's own keys (conf/serve.yaml)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from torchcoadapt.config.schema import (
    ConfigError,
    InputName,
    PlaySessionConfig,
    _check_known_keys,
    _require,
    register,
    require_one_of,
)

SAFE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""The alphabet of a participant's ID and of a study's name."""


@dataclass
class ServeConfig:
    """An online study (``python -m torchcoadapt.serve``): docs/serve.md."""

    study: str = "study"
    """The study's name: its folder outputs/serve/<study> (database, TensorBoard, exports)."""
    trials: int | None = None
    """Trials per participant; null: train.updates x train.trials_per_update (the blocks' total with
    schedule.blocks)."""
    consent: str = (
        "This is a research study on how people and machines learn to work together. You will move a "
        "dot to targets with your mouse for about ten minutes. We record your mouse movements, their "
        "timing and the study's ID for you; nothing else. You may stop at any time."
    )
    """The consent text shown first (plain text; blank lines make paragraphs)."""
    instructions: str = (
        "Move the white dot into the red target as quickly as you can. Click to lock the pointer, then "
        "move the mouse: it works like a joystick; the dot goes the way you push. A new target appears "
        "each time you reach one. Press Esc to release the pointer."
    )
    """The instructions shown after consent."""
    completion_code: str = ""
    """The code shown at the end (Prolific's completion code); empty: one is made for the study."""
    completion_url: str = ""
    """Where the completion page sends the participant (Prolific: its completion link; {code} is
    replaced by the code); empty: the code is shown."""
    max_participants: int = 300
    """The study refuses new participants past this many."""
    database: str = ""
    """An SQLAlchemy URL (postgresql+psycopg://user@host/db); empty: SQLite in the study folder."""
    host: str = "127.0.0.1"
    """The address to bind: 127.0.0.1 (this machine only; a reverse proxy in front) by default."""
    port: int = 8000
    """The port to bind; 0: any free port (printed)."""
    operator_token: str = ""
    """The operator page's token; empty: one is made when the study is created (kept in the database)."""
    rate_per_s: float = 20.0
    """Requests per second a participant may make on average ..."""
    rate_burst: int = 60
    """... and in a burst."""
    max_body_kb: int = 256
    """The largest request body accepted, kilobytes."""
    preview_s: float = 0.4
    """The target shows this long before the trial's first step (the stick is live: one aims)."""
    break_every: int = 0
    """A break screen every this many trials (0: only between schedule blocks)."""
    takeover: bool = True
    """A second tab takes the study over (the first one says so); false: the second is refused."""
    secure_cookie: bool = False
    """Mark the cookie Secure (behind a TLS reverse proxy)."""
    max_seconds: float | None = None
    """Stop serving this many seconds after the start, as on SIGTERM (what is in flight finishes,
    exit 0); null: until a signal. ``debug=smoke serve.max_seconds=5``: a study that ends."""
    workers: int = 8
    """Threads that rebuild a participant's learner from the database (and, with
    ``learn_on=thread``, run the learning steps)."""
    learn_on: str = "process"
    """Where an update's learning step runs: ``process``, in the study's learner process
    (:mod:`torchcoadapt.serve.worker`: off the event loop and its interpreter, on another core;
    with ``estimator.until_converged``, whose chunks live in the learner between updates, on the
    loop), ``loop``, on the event loop (some 5 ms of an update of 20 trials), or ``thread``, on a
    worker thread. torch hands back the interpreter's lock in every operation, so a worker
    thread's few hundred small operations each wait for the event loop to give it back: under 200
    participants that made the updates slower and every participant's acknowledgement too
    (benchmarks/serve_load.py --learn-on; docs/serve.md, "Load")."""

    learner_processes: int = 2
    """With ``learn_on=process``: the learner processes (a participant's updates always in the same
    one), so that updates that come together run side by side."""

    def __post_init__(self) -> None:
        _require(bool(SAFE.match(self.study)), "serve.study", "1-64 of A-Z a-z 0-9 _ -", self.study)
        _require(
            self.trials is None or self.trials >= 1, "serve.trials", "null or an integer >= 1", self.trials
        )
        _require(
            self.max_participants >= 1, "serve.max_participants", "an integer >= 1", self.max_participants
        )
        _require(0 <= self.port < 65536, "serve.port", "an integer in [0, 65535]", self.port)
        _require(self.rate_per_s > 0, "serve.rate_per_s", "> 0", self.rate_per_s)
        _require(self.rate_burst >= 1, "serve.rate_burst", "an integer >= 1", self.rate_burst)
        _require(1 <= self.max_body_kb <= 16384, "serve.max_body_kb", "in [1, 16384]", self.max_body_kb)
        _require(0 <= self.preview_s <= 10, "serve.preview_s", "in [0, 10]", self.preview_s)
        _require(self.break_every >= 0, "serve.break_every", "an integer >= 0", self.break_every)
        _require(1 <= self.workers <= 64, "serve.workers", "in [1, 64]", self.workers)
        require_one_of("serve.learn_on", self.learn_on, ("process", "loop", "thread"))
        _require(
            1 <= self.learner_processes <= 16, "serve.learner_processes", "in [1, 16]", self.learner_processes
        )
        _require(
            self.max_seconds is None or 0 < self.max_seconds < float("inf"),
            "serve.max_seconds",
            "null (until a signal) or a number of seconds > 0",
            self.max_seconds,
        )
        _require(
            self.operator_token == "" or len(self.operator_token) >= 16,
            "serve.operator_token",
            "empty (one is made) or at least 16 characters",
            "<hidden>",
        )
        _require(
            self.completion_code == "" or bool(re.match(r"^[A-Za-z0-9_-]{1,64}$", self.completion_code)),
            "serve.completion_code",
            "empty or 1-64 of A-Z a-z 0-9 _ -",
            self.completion_code,
        )
        _require(
            self.completion_url == "" or self.completion_url.startswith(("https://", "http://")),
            "serve.completion_url",
            "empty or an http(s) URL",
            self.completion_url,
        )


@dataclass
class StudyConfig(PlaySessionConfig):
    """Everything ``python -m torchcoadapt.serve`` needs: play's config plus ``serve``."""

    serve: ServeConfig = field(default_factory=ServeConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(
            self.play.input in (InputName.mouse, InputName.auto),
            "play.input",
            "mouse (a person's browser) or auto (simulated participants send a model's commands)",
            self.play.input.value,
        )
        _require(
            self.play.step_hz > 0, "play.step_hz", "> 0 (the page steps at this rate)", self.play.step_hz
        )


def register_serve() -> None:
    """The schemas of every app and ``serve_config`` (conf/serve.yaml's defaults)."""
    register()
    ConfigStore.instance().store(name="serve_config", node=StudyConfig)


def to_study_config(cfg: DictConfig | StudyConfig) -> StudyConfig:
    """The validated :class:`StudyConfig` of a composed ``serve`` config (raises ConfigError)."""
    if isinstance(cfg, StudyConfig):
        return cfg
    _check_known_keys(cfg, StudyConfig)
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, StudyConfig):
        raise ConfigError(f"the config does not follow the schema StudyConfig (got {type(obj).__name__})")
    return obj
