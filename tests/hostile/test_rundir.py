"""torchcoadapt/records/rundir.py: one run, one directory. Every app that writes claims its
directory or refuses it, refuses another app's run naming it, commits Hydra's records only once
the command is accepted, and never deletes what the command did not create."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from torchcoadapt.records import rundir
from torchcoadapt.run import checkpoint as ck

from .conftest import TINY

Cli = Callable[..., tuple[int, str]]


# --- the data-loss cases of the adversarial pass: regression tests --------------------------------


def test_play_into_a_train_run_is_refused_naming_train(
    finished: Path, tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``play ... hydra.run.dir=<a train run>`` exited 0 and replaced the run's summary.json and
    .hydra records, after which resume= refused the run."""
    pytest.importorskip("pygame")
    from torchcoadapt.play import cli as play_app

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    before = snapshot(tmp_path)
    code, text = cli(play_app, "play.input=auto", "play.trials=2", f"hydra.run.dir={finished}")
    assert code == 2 and "holds a train run" in text and "play does not write" in text, text
    assert snapshot(tmp_path) == before
    code, text = cli(train_app, f"resume={finished}", "train.updates=4")
    assert code == 0, text  # the run is still its own, and resumes
    assert ck.read_checkpoint(finished / ck.FILENAME)["update"] == 4


def test_train_into_a_play_session_is_refused_naming_play(
    tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any
) -> None:
    from session_files import write_session

    run_dir = tmp_path / "play"
    write_session(run_dir / "session.jsonl", [[1.0, 2.0]])
    (run_dir / "summary.json").write_text('{"trials": 1}\n')
    before = snapshot(tmp_path)
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}")
    assert code == 2 and "holds a play run" in text, text
    assert snapshot(tmp_path) == before


def test_a_refused_play_leaves_the_directorys_records(
    tmp_path: Path, cli: Cli, snapshot: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A refused play (``play.overlay_key=notakey``) rewrote .hydra: records were committed before
    the command was accepted."""
    pytest.importorskip("pygame")
    from torchcoadapt.play import cli as play_app

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    run_dir = tmp_path / "mine"
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "notes.txt").write_text("the user's")
    before = snapshot(tmp_path)
    code, text = cli(play_app, "play.input=auto", "play.overlay_key=notakey", f"hydra.run.dir={run_dir}")
    assert code == 2, text
    assert snapshot(tmp_path) == before


def test_the_marker_names_the_app_and_a_refused_command_removes_only_its_own(tmp_path: Path) -> None:
    user = tmp_path / "u"
    (user / ".hydra").mkdir(parents=True)
    (user / ".hydra" / "notes.txt").write_text("notes")
    with pytest.raises(ValueError, match="refused"), rundir.claim_run(user, app="coadapt"):
        assert (user / rundir.MARKER).read_text() == "coadapt\n"
        raise ValueError("refused")
    assert sorted(str(p.relative_to(user)) for p in user.rglob("*")) == [".hydra", ".hydra/notes.txt"]
    fresh = tmp_path / "a" / "b" / "c"
    with pytest.raises(KeyboardInterrupt), rundir.claim_run(fresh, app="coadapt"):
        raise KeyboardInterrupt
    assert not (tmp_path / "a").exists()  # the parents it made go too, while empty


def test_claim_run_refuses_another_apps_run_a_file_and_its_own_outputs(tmp_path: Path) -> None:
    run = tmp_path / "r"
    with rundir.claim_run(run, app="coadapt", outputs=("map.json",)) as claimed:
        assert claimed.created
        (claimed.path / "map.json").write_text("{}")
    with (
        pytest.raises(rundir.RunDirError, match=r"holds a coadapt run \(\.torchcoadapt-app\); figures"),
        rundir.claim_run(run, app="figures"),
    ):
        pass
    with (
        pytest.raises(rundir.RunDirError, match=r"already holds map.json of an earlier coadapt run"),
        rundir.claim_run(run, app="coadapt", outputs=("map.json",)),
    ):
        pass
    (tmp_path / "f").write_text("a file")
    with (
        pytest.raises(rundir.RunDirError, match=r"out=.* is a file, not a directory"),
        rundir.claim_run(tmp_path / "f", app="figures", key="out"),
    ):
        pass
    legacy = tmp_path / "legacy"  # written before markers: known by its files
    legacy.mkdir()
    (legacy / "checkpoint.pt").write_bytes(b"x")
    with (
        pytest.raises(rundir.RunDirError, match=r"holds a train run .its files."),
        rundir.claim_run(legacy, app="play"),
    ):
        pass
    assert sorted(p.name for p in legacy.iterdir()) == ["checkpoint.pt"]


def test_a_shared_figures_folder_gets_no_marker(tmp_path: Path) -> None:
    docs = tmp_path / "docs" / "figures"
    docs.mkdir(parents=True)
    with rundir.claim_run(docs, app="protocols", mark=False) as run:
        (run.path / "fig.png").write_bytes(b"png")
    assert sorted(p.name for p in docs.iterdir()) == ["fig.png"]


def test_the_lock_is_held_inside_the_block_and_released_after(tmp_path: Path) -> None:
    run = tmp_path / "r"
    probe = [sys.executable, "-c", "import fcntl,os,sys; fd=os.open(sys.argv[1],os.O_RDONLY); "
             "fcntl.flock(fd,fcntl.LOCK_EX|fcntl.LOCK_NB)", str(run)]  # fmt: skip
    with rundir.claim_run(run, app="train"):
        assert subprocess.run(probe, capture_output=True).returncode != 0  # held
    assert subprocess.run(probe, capture_output=True).returncode == 0  # released


# --- a refused resume deletes nothing ---------------------------------------------------------------


@pytest.mark.parametrize("subdir", ["outside", ".", ".."])
def test_a_refused_resume_removes_no_directory(
    finished: Path, tmp_path: Path, subdir: str, train_app: Any, cli: Cli, snapshot: Any, assert_kept: Any
) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("the user's")
    before = snapshot(tmp_path)
    target = str(outside) if subdir == "outside" else subdir
    code, text = cli(train_app, f"resume={finished}", f"hydra.output_subdir={target}", "train.updates=2")
    assert code == 2 and "past train.updates=2" in text
    assert_kept(before, snapshot(tmp_path))


# --- runs started together, second writers -----------------------------------------------------------


def _cli_child(train_app: Any, args: list[str], start: float) -> None:
    torch.set_num_threads(1)
    code = 1
    try:
        time.sleep(max(0.0, start - time.time()))  # both children start together
        sys.argv = [train_app.__name__, *args]
        train_app.main()
        code = 0
    except SystemExit as err:
        code = err.code if isinstance(err.code, int) else 1
    finally:
        os._exit(code)


def test_runs_started_in_the_same_second_get_their_own_directories(
    tmp_path: Path, train_app: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    ctx = multiprocessing.get_context("fork")
    start = time.time() + 0.3
    args = [*TINY, "hydra.run.dir=outputs/same/${now:%Y}"]
    children = [ctx.Process(target=_cli_child, args=(train_app, [*args, f"seed={s}"], start)) for s in (1, 2)]
    for c in children:
        c.start()
    for c in children:
        c.join(120)
        if c.exitcode is None:
            c.kill()
    assert [c.exitcode for c in children] == [0, 0]
    dirs = sorted((tmp_path / "outputs" / "same").iterdir())
    assert len(dirs) == 2
    seeds = sorted(json.loads((d / "summary.json").read_text())["seed"] for d in dirs)
    assert seeds == [1, 2]
    for d in dirs:  # each directory's records name its own run
        seed = json.loads((d / "summary.json").read_text())["seed"]
        assert f"seed={seed}" in (d / ".hydra" / "overrides.yaml").read_text()
        assert (d / rundir.MARKER).read_text() == "train\n"


def test_claim_makes_a_default_name_unique(tmp_path: Path) -> None:
    a = rundir.claim(tmp_path / "t", resume=False, unique=True)
    b = rundir.claim(tmp_path / "t", resume=False, unique=True)
    try:
        assert a != b and a.is_dir() and b.is_dir()
    finally:
        rundir.release(a)
        rundir.release(b)


def test_a_second_writer_to_a_live_run_is_refused(
    finished: Path, tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any
) -> None:
    holder = subprocess.Popen(  # another process holding the run, as a live run does
        [sys.executable, "-c", "import fcntl,os,sys,time; fd=os.open(sys.argv[1],os.O_RDONLY); "
         "fcntl.flock(fd,fcntl.LOCK_EX); print('held',flush=True); time.sleep(60)", str(finished)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        before = snapshot(tmp_path)
        code, text = cli(train_app, f"resume={finished}", "train.updates=5")
        assert code == 2 and "in use by another running process" in text
        assert snapshot(tmp_path) == before
    finally:
        holder.kill()
        holder.wait()


# --- a refused new run leaves .hydra as it was ---------------------------------------------------------


def test_a_refused_new_run_keeps_the_runs_records(
    finished: Path, tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any, assert_kept: Any
) -> None:
    before = snapshot(tmp_path)
    code, text = cli(train_app, *TINY, "seed=5", f"hydra.run.dir={finished}")
    assert code == 2 and f"pass resume={finished}" in text
    assert_kept(before, snapshot(tmp_path))
    assert not list((finished / ".hydra").glob(".pending-*"))
    code, text = cli(train_app, f"resume={finished}", "train.updates=4")
    assert code == 0, text
    assert len(list((finished / ".hydra").glob("resume-*"))) == 1


def test_resume_of_a_file_a_loop_or_a_mistyped_path_creates_nothing(
    finished: Path, tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any
) -> None:
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    before = snapshot(tmp_path)
    for resume, says in [
        (finished / ck.FILENAME, f"is a file, not a run directory; pass resume={finished}"),
        (tmp_path / "loop1", "cannot be opened as a run directory"),
        (tmp_path / "a" / "b" / "c", "no such run directory (nothing was created"),
    ]:
        code, text = cli(train_app, f"resume={resume}")
        assert code == 2 and says in text, text
        assert len([ln for ln in text.splitlines() if ln.strip()]) == 1
    assert snapshot(tmp_path) == before and not (tmp_path / "a").exists()


def test_output_subdir_null_runs(
    tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any, assert_kept: Any
) -> None:
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, "hydra.output_subdir=null", f"hydra.run.dir={run_dir}")
    assert code == 0, text
    assert (run_dir / "summary.json").is_file() and not (run_dir / ".hydra").exists()
    code, text = cli(train_app, *TINY, f"resume={run_dir}", "train.updates=4", "hydra.output_subdir=null")
    assert code == 0, text
    before = snapshot(tmp_path)
    code, text = cli(train_app, *TINY, f"resume={run_dir}", "train.updates=2", "hydra.output_subdir=null")
    assert code == 2 and "past train.updates=2" in text  # refused in one line, nothing removed
    assert_kept(before, snapshot(tmp_path))


def test_bad_yaml_in_the_runs_overrides_is_refused(
    finished: Path, tmp_path: Path, train_app: Any, cli: Cli, snapshot: Any, assert_kept: Any
) -> None:
    for bad in ["- [unclosed\n", "{a: 1}\n", "- 3\n"]:
        (finished / ".hydra" / "overrides.yaml").write_text(bad)
        before = snapshot(tmp_path)
        code, text = cli(train_app, f"resume={finished}", "train.updates=5")
        assert code == 2 and "is not a YAML list of overrides" in text
        assert_kept(before, snapshot(tmp_path))


def test_play_into_a_directory_that_holds_a_session(
    tmp_path: Path, cli: Cli, snapshot: Any, assert_kept: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("pygame")
    from session_files import write_session

    from torchcoadapt.play import cli as play_app

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    run_dir = tmp_path / "play"
    write_session(run_dir / "session.jsonl", [[1.0, 2.0]])
    (run_dir / ".hydra").mkdir()
    (run_dir / ".hydra" / "overrides.yaml").write_text("- play.trials=4\n")
    before = snapshot(tmp_path)
    code, text = cli(play_app, "play.input=auto", f"hydra.run.dir={run_dir}")
    assert code == 2 and "already holds session.jsonl" in text, text
    assert_kept(before, snapshot(tmp_path))
    assert not list((run_dir / ".hydra").glob(".pending-*"))


# --- the contract, once for every app that writes (tests/hostile/conftest.py's writing_app) ----------


def test_every_app_refuses_another_apps_run_naming_it(
    writing_app: Any, tmp_path: Path, cli: Cli, snapshot: Any
) -> None:
    other = "play" if writing_app.name == "train" else "train"
    run_dir = tmp_path / "theirs"
    run_dir.mkdir()
    (run_dir / rundir.MARKER).write_text(f"{other}\n")
    (run_dir / "summary.json").write_text('{"theirs": true}\n')
    before = snapshot(tmp_path)
    code, text = cli(writing_app.module(), *writing_app.args(tmp_path, run_dir))
    assert code == 2 and f"holds a {other} run" in text, text
    assert snapshot(tmp_path) == before


def test_every_app_refused_leaves_a_users_directory_as_it_was(
    writing_app: Any, tmp_path: Path, cli: Cli, snapshot: Any
) -> None:
    mine = tmp_path / "mine"
    (mine / ".hydra").mkdir(parents=True)
    (mine / ".hydra" / "notes.txt").write_text("notes")
    fresh = tmp_path / "fresh" / "run"
    for out in (mine, fresh):
        before = snapshot(tmp_path)
        code, text = cli(writing_app.module(), *writing_app.args(tmp_path, out), *writing_app.bad)
        assert code == 2, text
        assert snapshot(tmp_path) == before, f"{writing_app.name} changed {out}"


def test_a_refused_gather_leaves_a_users_directory_and_a_second_map_overwrites_nothing(
    tmp_path: Path, cli: Cli, snapshot: Any
) -> None:
    """The two coadapt cases of the adversarial pass: ``map.gather=/nonexistent hydra.run.dir=u``
    deleted u/ and the notes in it; a second map into the same directory replaced map.json."""
    from torchcoadapt import coadapt

    user = tmp_path / "u"
    (user / ".hydra").mkdir(parents=True)
    (user / ".hydra" / "notes.txt").write_text("notes\n")
    before = snapshot(tmp_path)
    code, text = cli(coadapt, f"map.gather={tmp_path / 'nonexistent'}", f"hydra.run.dir={user}")
    assert code == 2 and "map.gather" in text, text
    assert snapshot(tmp_path) == before
    run = tmp_path / "map"
    code, text = cli(coadapt, "debug=smoke", f"hydra.run.dir={run}")
    assert code == 0, text
    first = (run / "map.json").read_bytes()
    code, text = cli(coadapt, "debug=smoke", f"hydra.run.dir={run}")
    assert code == 2 and "map.json" in text, text
    assert (run / "map.json").read_bytes() == first
