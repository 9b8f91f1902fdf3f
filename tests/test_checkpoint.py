"""Checkpoint files: atomic writes, safe loads, and refusal of every damaged or foreign file."""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import pytest
import torch
from conftest import run_cli

from torchcoadapt.config.schema import to_config
from torchcoadapt.run import checkpoint as ck
from torchcoadapt.run.checkpoint import CheckpointError, read_checkpoint, write_checkpoint
from torchcoadapt.run.metrics import circular_mean_deg
from torchcoadapt.train import train

# A run of a few cheap updates: short trials, no figures, no TensorBoard unless asked.
FAST = ("train.updates=4", "train.checkpoint_every=2", "env.max_steps=15", "log.figure_every=0")


def snapshot(run_dir: Path) -> dict[str, bytes]:
    """Every file under ``run_dir`` and its bytes."""
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


@pytest.fixture
def finished_run(make_cfg, tmp_path: Path) -> Path:
    """A finished run directory (checkpoint after 4 updates, summary.json, TensorBoard)."""
    run_dir = tmp_path / "run"
    train(make_cfg(*FAST), run_dir)
    return run_dir


def with_header(body: bytes, update: int = 0) -> bytes:
    digest = hashlib.sha256(body).hexdigest()
    return f"{ck.FORMAT} {ck.VERSION} update={update} size={len(body)} sha256={digest}\n".encode() + body


def test_checkpoint_holds_the_run_and_reads_back(finished_run: Path) -> None:
    payload = read_checkpoint(finished_run / ck.FILENAME)
    assert payload["update"] == 4
    assert payload["policy"]["theta"].dtype == torch.float64
    assert payload["history"]["theta_deg"].shape == (4, 2)  # (U, P)
    assert payload["generator"].dtype == torch.uint8
    header = (finished_run / ck.FILENAME).read_bytes().split(b"\n", 1)[0].decode()
    assert header.startswith("torchcoadapt-checkpoint 1 update=4 size=")


def test_a_failed_write_leaves_the_previous_checkpoint_intact(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / ck.FILENAME
    write_checkpoint(path, {"update": 1, "x": torch.ones(3)})
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    kept = r"cannot write .*\(disk full\); the previous checkpoint is kept"
    with pytest.raises(CheckpointError, match=kept):
        write_checkpoint(path, {"update": 2, "x": torch.zeros(3)})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [ck.FILENAME]  # no temporary file left behind


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda b: b[: len(b) // 2], "is truncated"),
        (lambda b: b[:-1], "is truncated"),
        (lambda b: b[:-40] + bytes([b[-40] ^ 0xFF]) + b[-39:], "is corrupt"),
        (lambda b: b + b"extra", "is corrupt"),
        (lambda b: b"", "is not a torchcoadapt checkpoint"),
        (lambda b: os.urandom(4096), "is not a torchcoadapt checkpoint"),
        (lambda b: b.split(b"\n", 1)[1], "is not a torchcoadapt checkpoint"),  # a bare torch.save archive
        (lambda b: b.replace(b"checkpoint 1 ", b"checkpoint 9 ", 1), "format version 9"),
        (lambda b: b.replace(b"sha256=", b"sha=", 1), "is not a torchcoadapt checkpoint"),
    ],
    ids=[
        "half",
        "last-byte",
        "flipped-byte",
        "appended",
        "empty",
        "random",
        "headerless",
        "version",
        "header",
    ],
)
def test_damaged_checkpoints_are_refused(finished_run: Path, damage, message: str) -> None:
    path = finished_run / ck.FILENAME
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(CheckpointError, match=message):
        read_checkpoint(path)


class Evil:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_a_checkpoint_cannot_run_code(tmp_path: Path) -> None:
    buf = io.BytesIO()
    torch.save({"format": ck.FORMAT, "update": 0, "evil": Evil()}, buf)
    path = tmp_path / ck.FILENAME
    path.write_bytes(with_header(buf.getvalue()))
    with pytest.raises(CheckpointError, match="safe load refuses"):
        read_checkpoint(path)
    assert not Path("pwned").exists() and not (tmp_path / "pwned").exists()


def test_a_foreign_torch_file_with_a_header_is_refused(tmp_path: Path) -> None:
    buf = io.BytesIO()
    torch.save({"weights": torch.ones(2)}, buf)  # some other program's state_dict
    path = tmp_path / ck.FILENAME
    path.write_bytes(with_header(buf.getvalue()))
    with pytest.raises(CheckpointError, match="missing: config"):
        read_checkpoint(path)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("policy.sigma=[0.2,0.1]", "policy.sigma"),
        ("seed=1", "seed"),
        ("train.population=3", "train.population"),
        ("estimator.gamma=0.9", "estimator.gamma"),
        ("dtype=float32", "dtype"),
    ],
)
def test_a_config_mismatch_is_refused_and_nothing_is_overwritten(
    finished_run: Path, make_cfg, override: str, key: str
) -> None:
    before = snapshot(finished_run)
    cfg = make_cfg(*FAST, "train.updates=6", f"resume={finished_run}", override)
    with pytest.raises(CheckpointError, match=rf"another config \({key}: .* in the checkpoint, .* now"):
        train(cfg, finished_run)
    assert snapshot(finished_run) == before


def test_resume_refuses_a_checkpoint_past_train_updates(finished_run: Path, make_cfg) -> None:
    cfg = make_cfg(*FAST, "train.updates=3", f"resume={finished_run}")
    with pytest.raises(CheckpointError, match=r"after 4 updates, past train.updates=3"):
        train(cfg, finished_run)


def test_resume_refuses_a_directory_without_checkpoint(tmp_path: Path, make_cfg) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"holds no checkpoint\.pt"):
        train(make_cfg(*FAST, f"resume={tmp_path / 'empty'}"), tmp_path / "empty")
    with pytest.raises(CheckpointError, match="no such run directory"):
        train(make_cfg(*FAST, f"resume={tmp_path / 'nowhere'}"), tmp_path / "nowhere")


def test_a_new_run_never_overwrites_a_checkpoint(finished_run: Path, make_cfg) -> None:
    before = snapshot(finished_run)
    with pytest.raises(CheckpointError, match=f"pass resume={finished_run}"):
        train(make_cfg(*FAST), finished_run)
    assert snapshot(finished_run) == before


def test_resuming_a_finished_run_changes_nothing_it_computed(finished_run: Path, make_cfg) -> None:
    payload = read_checkpoint(finished_run / ck.FILENAME)
    summary = train(to_config(make_cfg(*FAST, f"resume={finished_run}")), finished_run)
    assert summary["updates"] == 4
    # the machine the last update's trials met, and the circular mean of its state after that step
    assert summary["theta_deg_per_learner"] == payload["history"]["theta_deg"][-1].tolist()
    after = torch.rad2deg(payload["policy"]["theta"])
    assert summary["theta_deg_after"] == pytest.approx(float(circular_mean_deg(after)), abs=1e-12)


def test_cli_refuses_a_corrupt_checkpoint_and_leaves_the_run_as_it_was(finished_run: Path) -> None:
    path = finished_run / ck.FILENAME
    path.write_bytes(path.read_bytes()[:-100])
    before = snapshot(finished_run)

    res = run_cli("torchcoadapt.train", f"resume={finished_run}")
    assert res.returncode == 2
    assert f"{path} is truncated" in res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    after = snapshot(finished_run)
    assert b"is truncated" in after.pop("train.log")  # the attempt's own log stays, telling why
    assert after == before  # its .hydra/resume-* records are gone too
