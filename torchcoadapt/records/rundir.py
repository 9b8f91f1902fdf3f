"""One run, one directory: claim it before Hydra writes, lock it for the run's life, and undo only
what this command made.

:class:`ClaimRunDir` is a Hydra callback (``hydra.callbacks`` in ``conf/config.yaml`` and
``conf/play.yaml``). Before Hydra creates the run directory or writes a record it

- checks ``resume=<dir>``: it must be an existing directory (a mistyped path, a file or a symlink
  loop is refused in one line, exit 2, and nothing is created);
- for a new run under the default name ``outputs/<date>/<time>``, creates the directory with an
  exclusive ``mkdir``: a second run started in the same second gets ``<time>-1``, then ``-2``...;
- takes an exclusive ``flock`` on the directory, held until the process ends: a second process
  writing to a live run directory (two resumes of one run, a new run pointed at it) is refused.

Hydra writes its records (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``) into
``.hydra/.pending-<time>-<pid>/`` (the ``tca.hydra_subdir`` resolver). :func:`commit_records`
moves them to ``.hydra/`` (a new run) or ``.hydra/resume-<time>/`` (a resumption) once the run
was accepted; :func:`undo` removes them, and the directory itself only where this command created
it, when a run is refused (in a directory no app had written, the job log Hydra started for the
refused command too; in a run's own directory that log stays, telling why). A directory, record
or log that was there before the command is never removed.

**The contract every app that writes follows** (:func:`claim_run`; the Hydra apps get the first
three steps from :class:`ClaimRunDir` before Hydra writes, and :func:`claim_run` then reuses that
claim):

1. claim the directory exclusively or refuse it: create it (``mkdir``; its missing parents too) or
   take an existing one, and hold an exclusive ``flock`` on it; a directory held by another
   process, a path that is a file, or one that cannot be made is refused in one line;
2. refuse a directory that holds another app's run, naming that app: the first app to claim a
   directory writes :data:`MARKER` (one line, the app's name) into it; a directory without one is
   recognised by the files its app leaves (:data:`SIGNATURES`);
3. refuse a new run (not a resumption) where the app's own outputs already are (``outputs=``);
4. commit Hydra's records only once the command is accepted (:meth:`Run.accept`);
5. never delete what the command did not create: a refused command removes the directory only
   where it created it (and then each parent it created, only while empty), else only its
   pending records and the marker it wrote.

The lock is released when the command ends. A run whose files are written by another process
(the training's writer, :mod:`torchcoadapt.run.writer`) waits for that process inside the
``with`` block, before the lock is released; a writer left behind by a killed run takes the lock
itself before it writes again, and gives up what it holds when another process has the run.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

try:
    import fcntl
except ImportError:  # pragma: no cover (no flock: runs are not locked)
    fcntl = None  # type: ignore[assignment]

RECORDS = ".hydra"
PENDING = ".pending-"
"""Prefix of the folder under ``.hydra/`` that Hydra writes a command's records into."""


MARKER = ".torchcoadapt-app"
"""The file that names the app whose run a directory holds (one line, e.g. ``train``)."""
SIGNATURES = {"checkpoint.pt": "train", "session.jsonl": "play", "map.json": "coadapt"}
"""The files that name the app of a directory written before :data:`MARKER` existed."""
APP_OF_CONFIG = {"config": "train"}
"""A Hydra app's name where its primary config is not named after it."""
MAX_MARKER = 64
"""Bytes read from a marker (an app's name is a few)."""


class RunDirError(ValueError):
    """A run directory that cannot be used; the message names it and says what to do."""


@dataclass
class Claim:
    """A run directory this process holds."""

    path: Path
    created: bool
    """This command created the directory: :func:`undo` may remove it whole."""
    records_existed: bool
    """``.hydra/`` was there before this command."""
    fd: int | None
    """The open descriptor that holds the lock (closed when the process ends)."""
    app: str | None = None
    """The app that claimed it."""
    marked: bool = False
    """This command wrote :data:`MARKER`: :func:`undo` removes it."""
    parents: tuple[Path, ...] = ()
    """The parents this command created, innermost first: :func:`undo` removes each while empty."""
    logs: frozenset[str] = frozenset()
    """The ``*.log`` files in the directory when it was claimed (Hydra's job log comes after)."""


_CLAIMS: dict[Path, Claim] = {}


RESUME_AUTO = "auto"
"""``resume=auto``: continue from the run directory's own checkpoint if there is one."""
CHECKPOINT_FILE = "checkpoint.pt"
"""The checkpoint's name in a run directory (:mod:`torchcoadapt.run.checkpoint`)."""


def resume_dir(resume: str | None, run_dir: Path | str) -> Path | None:
    """The directory a run continues from: ``resume``, or for ``resume=auto`` ``run_dir`` when it
    holds a checkpoint; ``None`` for a new run. (A directory named ``auto`` is ``resume=./auto``.)"""
    if resume is None:
        return None
    if resume == RESUME_AUTO:
        return Path(run_dir) if (Path(run_dir) / CHECKPOINT_FILE).exists() else None
    return Path(resume)


def resumes(resume: str | None, run_dir: str | None) -> bool:
    """Whether a run continues; before Hydra knows the run directory (``--cfg``), only ``resume=<dir>``."""
    return resume_dir(resume, run_dir) is not None if run_dir else resume not in (None, RESUME_AUTO)


def pending_subdir(resume: Any, stamp: str, run_dir: Any = None) -> str:
    """Where Hydra writes this command's records, relative to the run directory (the
    ``tca.hydra_subdir`` resolver): ``.hydra/.pending-[resume-]<stamp>-<pid>``, ``resume-`` for a
    run that continues (``resume=<dir>``, or ``resume=auto`` where the directory holds a checkpoint)."""
    again = resumes(None if resume is None else str(resume), None if run_dir is None else str(run_dir))
    return f"{RECORDS}/{PENDING}{'resume-' if again else ''}{stamp}-{os.getpid()}"


def _is_ours(subdir: Any) -> bool:
    """Whether ``hydra.output_subdir`` is this process's pending folder (not a user's path)."""
    return (
        isinstance(subdir, str)
        and re.fullmatch(rf"{re.escape(RECORDS)}/{re.escape(PENDING)}[0-9A-Za-z_:.-]+-{os.getpid()}", subdir)
        is not None
    )


def check_resume(resume: str) -> Path:
    """The directory of ``resume=<dir>``; :class:`RunDirError` for a missing path, a file, a loop."""
    path = Path(resume)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise RunDirError(
            f"resume={resume}: no such run directory (nothing was created; pass the directory of "
            "an earlier run, e.g. resume=outputs/<date>/<time>)"
        ) from None
    except (OSError, RuntimeError) as err:  # a symlink loop, a name too long, no permission
        why = getattr(err, "strerror", None) or str(err)
        raise RunDirError(f"resume={resume}: cannot be opened as a run directory ({why})") from None
    if not stat.S_ISDIR(st.st_mode):
        hint = f"; pass resume={path.parent}" if path.name.endswith(".pt") else ""
        raise RunDirError(f"resume={resume} is a file, not a run directory{hint}")
    return path


def owner(run_dir: Path | str) -> str | None:
    """The app whose run ``run_dir`` holds: its :data:`MARKER`, else the app of a file of
    :data:`SIGNATURES` found there; ``None`` for a directory no app has written."""
    run_dir = Path(run_dir)
    try:
        with open(run_dir / MARKER, "rb") as f:
            name = f.read(MAX_MARKER).decode("utf-8", "replace").strip()
        return name if re.fullmatch(r"[a-z_][a-z0-9_]{0,31}", name) else "unknown"
    except FileNotFoundError:
        pass
    except OSError:
        return "unknown"
    for file, app in SIGNATURES.items():
        if (run_dir / file).exists():
            return app
    return None


def _refuse_foreign(run_dir: Path, app: str, holder: str) -> RunDirError:
    return RunDirError(
        f"{run_dir} holds a {holder} run ({MARKER if (run_dir / MARKER).exists() else 'its files'}); "
        f"{app} does not write into another app's run directory: choose another directory"
    )


def _mark(claim: Claim, run_dir: Path, app: str, mark: bool = True) -> None:
    """Refuse another app's directory; name ``app`` in one that no app has written yet (``mark``)."""
    holder = owner(claim.path)
    if holder is not None and holder != app:
        raise _refuse_foreign(run_dir, app, holder)
    claim.app = app
    if holder is None and mark:
        from torchcoadapt.records.durable import write_atomic

        try:
            write_atomic(claim.path / MARKER, f"{app}\n".encode())
        except OSError as err:
            raise RunDirError(f"cannot write in the run directory {run_dir} ({err.strerror})") from None
        claim.marked = True


def lock(run_dir: Path, created: bool = False, app: str | None = None, mark: bool = True) -> Claim:
    """Hold ``run_dir`` for this process: :class:`RunDirError` if another process holds it, or
    (``app`` given) if it holds another app's run; a directory no app has written gets
    :data:`MARKER` naming ``app`` (unless not ``mark``)."""
    key = Path(os.path.abspath(run_dir))
    if key in _CLAIMS:
        held = _CLAIMS[key]
        if app is not None and held.app != app:
            _mark(held, Path(run_dir), app, mark)
        return held
    records_existed = (key / RECORDS).exists()
    fd = None
    if fcntl is not None:
        try:
            fd = os.open(key, os.O_RDONLY)
        except OSError as err:
            raise RunDirError(f"{run_dir}: cannot be opened as a run directory ({err.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunDirError(
                f"{run_dir} is in use by another running process (a run or a resume of it); wait "
                "for it to end, or choose another directory"
            ) from None
    claim = Claim(key, created, records_existed, fd, logs=frozenset(p.name for p in key.glob("*.log")))
    if app is not None:
        try:
            _mark(claim, Path(run_dir), app, mark)
        except RunDirError:
            if fd is not None:
                os.close(fd)
            raise
    _CLAIMS[key] = claim
    return claim


def _missing_parents(path: Path) -> tuple[Path, ...]:
    """The ancestors of ``path`` that do not exist, innermost first."""
    out: list[Path] = []
    for parent in Path(os.path.abspath(path)).parents:
        if parent.exists() or parent.is_symlink():
            break
        out.append(parent)
    return tuple(out)


def claim(
    run_dir: Path,
    *,
    resume: bool,
    unique: bool,
    app: str | None = None,
    key: str = "hydra.run.dir",
    mark: bool = True,
) -> Path:
    """Create (``unique``: under a fresh name) and lock the run directory; return its path.
    ``app``: refuse another app's run, and (``mark``) mark the directory as this app's
    (:func:`lock`); ``key``: the setting that named the directory, for messages."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{key}={run_dir} is a file, not a directory; choose another directory")
    created = False
    parents: tuple[Path, ...] = ()
    if not resume:
        parents = _missing_parents(run_dir)
        try:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create the run directory {run_dir} ({err.strerror})") from None
        base, n = run_dir, 0
        while True:
            try:
                run_dir.mkdir()
                created = True
                break
            except FileExistsError:
                if not unique:
                    break
                n += 1
                run_dir = base.with_name(f"{base.name}-{n}")
            except OSError as err:
                raise RunDirError(f"cannot create the run directory {run_dir} ({err.strerror})") from None
    try:
        held = lock(run_dir, created, app, mark)
    except RunDirError:
        if created:
            run_dir.rmdir()
            _remove_empty(parents)
        raise
    if created and not held.parents:
        held.parents = parents
    return run_dir


def _remove_empty(parents: Sequence[Path]) -> None:
    for parent in parents:
        try:
            parent.rmdir()
        except OSError:  # not empty (another command's files), or gone: it stays
            return


def commit_records(run_dir: Path, subdir: Any) -> None:
    """Move this command's pending records to ``.hydra/`` (new run) or ``.hydra/resume-<stamp>/``."""
    if not _is_ours(subdir):
        return  # hydra.output_subdir was set by the user (or null): Hydra wrote where asked
    pending = run_dir / subdir
    if not pending.is_dir():
        return
    records = run_dir / RECORDS
    if subdir.startswith(f"{RECORDS}/{PENDING}resume-"):
        name = subdir.split(PENDING, 1)[1].rsplit("-", 1)[0]  # resume-<stamp>
        target, n = records / name, 0
        while target.exists():
            n += 1
            target = records / f"{name}-{n}"
        os.replace(pending, target)
        return
    for f in pending.iterdir():
        os.replace(f, records / f.name)
    pending.rmdir()


def undo(run_dir: Path, subdir: Any) -> None:
    """Remove what this command made in ``run_dir``: its pending records, and the directory
    itself where this command created it. Nothing that existed before is touched."""
    c = _CLAIMS.get(Path(os.path.abspath(run_dir)))
    if c is not None and c.created:
        release(run_dir)
        shutil.rmtree(c.path, ignore_errors=True)
        _remove_empty(c.parents)
        return
    if c is not None and c.marked:  # a directory no app had written: it is left as it was found
        (c.path / MARKER).unlink(missing_ok=True)
        c.marked = False
        for log in c.path.glob("*.log"):  # the job log Hydra started for this command
            if log.name not in c.logs and log.is_file():
                log.unlink(missing_ok=True)
    if _is_ours(subdir):
        shutil.rmtree(run_dir / subdir, ignore_errors=True)
        records = run_dir / RECORDS
        if c is not None and not c.records_existed and records.is_dir() and not any(records.iterdir()):
            records.rmdir()


def release(run_dir: Path) -> None:
    """Give up this process's hold on ``run_dir`` (when the command ends)."""
    c = _CLAIMS.pop(Path(os.path.abspath(run_dir)), None)
    if c is not None and c.fd is not None:
        os.close(c.fd)


@dataclass
class Run:
    """A run directory claimed by :func:`claim_run`."""

    path: Path
    """The directory (its unique name, where one was made from the time)."""
    app: str
    records: Any = None
    """Hydra's ``output_subdir`` of this command (its pending records), or None."""
    created: bool = False
    """This command created the directory."""
    accepted: bool = False
    """The command was accepted: its records are committed, nothing is removed any more."""

    def accept(self) -> None:
        """The command was accepted: commit Hydra's records (:func:`commit_records`); from now on
        the directory's files are the user's, and a failure removes nothing."""
        if not self.accepted:
            self.accepted = True
            if self.records is not None:
                commit_records(self.path, self.records)


@contextlib.contextmanager
def claim_run(
    run_dir: Path | str,
    *,
    app: str,
    resume: bool = False,
    outputs: Sequence[str] = (),
    records: Any = None,
    unique: bool = False,
    key: str = "hydra.run.dir",
    mark: bool = True,
) -> Iterator[Run]:
    """Claim ``run_dir`` for one command of ``app``, under the contract of this module's docstring::

        with claim_run(out, app="figures", outputs=("figure1.png",), key="out") as run:
            check_everything()       # a failure here undoes what this command made
            run.accept()             # the command is accepted: records committed, nothing removed
            write_the_outputs(run.path)

    Raises :class:`RunDirError` (one line) before anything is written for: a path that is a file
    or cannot be created, a directory another process holds, a directory holding another app's
    run (named), and, unless ``resume``, a directory that already holds one of ``outputs``.
    ``records``: Hydra's ``output_subdir`` (``HydraConfig.get().output_subdir``), committed at
    :meth:`Run.accept`. ``mark=False`` for a directory that is shared by nature (a figures folder
    such as ``docs/figures``): no :data:`MARKER` is written there, another app's run is still refused.
    An exception (Ctrl-C included) before :meth:`Run.accept` removes what this
    command made (:func:`undo`) and propagates; a block that ends normally is accepted. The lock is
    released when the block ends: wait for any process that writes the run's files inside it.
    """
    path = Path(run_dir)
    chosen = claim(path, resume=resume, unique=unique, app=app, key=key, mark=mark)
    held = _CLAIMS[Path(os.path.abspath(chosen))]
    run = Run(chosen, app, records, held.created)
    try:
        if not resume:
            there = [name for name in outputs if (chosen / name).exists()]
            if there:
                raise RunDirError(
                    f"{key}={chosen} already holds {there[0]} of an earlier {app} run; choose another "
                    "directory (nothing was overwritten)"
                )
        yield run
        run.accept()
    except BaseException:
        if not run.accepted:
            undo(chosen, records)
        raise
    finally:
        release(chosen)


def _refuse(err: Exception) -> None:
    print(f"[torchcoadapt][ERROR] - {err}", file=sys.stderr)
    sys.exit(2)


class ClaimRunDir(Callback):
    """Hydra callback: check ``resume=``, claim and lock the run directory before Hydra writes."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            resume = OmegaConf.select(config, "resume", default=None)
            run_dir = Path(str(config.hydra.run.dir))
            if resume == RESUME_AUTO:  # continue where the directory holds a checkpoint, else a new run
                resume = str(run_dir) if resume_dir(RESUME_AUTO, run_dir) is not None else None
            if resume:
                check_resume(str(resume))
            # Only a name made from the time (the default) is made unique; a directory named on
            # the command line or by an experiment is used as named (a checkpoint there is refused).
            default = str(OmegaConf.to_container(config.hydra.run, resolve=False)["dir"])  # type: ignore[index]
            name = str(OmegaConf.select(config, "hydra.job.config_name", default="") or "")
            app = APP_OF_CONFIG.get(name, name) or None
            chosen = claim(run_dir, resume=bool(resume), unique="${now:" in default and not resume, app=app)
        except RunDirError as err:
            _refuse(err)
            return
        if chosen != run_dir:
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(chosen)
