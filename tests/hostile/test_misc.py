"""The hostile cases of the remaining modules: the native kernel's cache (engines/native.py), the
replay human's position (model/replay.py), analyze's output folder (analyze.py)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from torchcoadapt import analyze as analyze_app
from torchcoadapt.config.compose import compose_training
from torchcoadapt.engines import native

from .conftest import TINY

Cli = Callable[..., tuple[int, str]]


def test_a_kernel_cache_others_can_write_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    monkeypatch.setenv("TORCHCOADAPT_CACHE", str(cache))
    assert native.kernel_dir() == cache
    os.chmod(cache, 0o777)  # a shared, world-writable cache
    private = native.kernel_dir()
    assert private != cache and native.trusted(private) and (os.stat(private).st_mode & 0o077) == 0
    so = tmp_path / "k.so"
    so.write_bytes(b"")
    os.chmod(so, 0o664)
    assert not native.trusted(so)
    os.chmod(so, 0o755)
    assert native.trusted(so)
    (tmp_path / "link.so").symlink_to(so)
    assert not native.trusted(tmp_path / "link.so")


def test_replay_position_is_in_the_state_dict(session: Path) -> None:
    from torchcoadapt.learning.factory import make_learners

    cfg = compose_training((*TINY, "human=replay", f"human.path={session}"))
    human = make_learners(cfg).human
    g = torch.Generator().manual_seed(0)
    human.begin(4, g)
    human.begin(4, g)
    state = human.state_dict()
    fresh = make_learners(cfg).human
    fresh.load_state_dict(state)
    assert fresh.replayed == 8 and torch.equal(fresh._index, human._index)
    bad = {**state, "replayed": torch.tensor(-1)}
    with pytest.raises(RuntimeError, match="impossible"):
        fresh.load_state_dict(bad)


def test_analyze_into_a_file_is_refused(session: Path, cli: Cli, one_line: Any) -> None:
    out = session.parent / "not-a-dir"
    out.write_text("the user's")
    code, text = cli(analyze_app, f"session={session}", f"out={out}")
    one_line(code, text)
    assert "is a file" in text and out.read_text() == "the user's"
