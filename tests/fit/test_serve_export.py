"""fit on an online study's export: a small study of simulated participants (the project's adaptive
human at the page's controls, through the study's HTTP API), exported with
``python -m torchcoadapt.serve export``, fitted with ``python -m torchcoadapt.fit`` on the folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.serve.conftest import ROOT, client_of, join, make_study, play_all  # noqa: F401 (make_study: a fixture)
from torchcoadapt.serve.sim import SimParticipant

TRIALS = 60
STUDY = (
    "play.input=auto",
    "human=adaptive",
    "env.bias_deg=30",
    "train.trials_per_update=10",
    f"serve.trials={TRIALS}",
    "seed=5",
)


@pytest.mark.slow  # an end-to-end study, export and fit: over 10 s on 2 cores
def test_fit_reads_a_serve_export(make_study, tmp_path: Path) -> None:  # noqa: F811
    study = make_study(*STUDY, folder=tmp_path / "study")
    for pid in ("ann", "bob"):
        client = client_of(study)
        join(client, pid)
        last = play_all(client, SimParticipant(study.cfg))
        assert last["done"], last
    study.close()
    out = tmp_path / "export"
    export = [sys.executable, "-m", "torchcoadapt.serve", "export", f"dir={tmp_path / 'study'}", f"out={out}"]
    done = subprocess.run(export, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert sorted(p.parent.name for p in out.rglob("session.jsonl")) == ["ann", "bob"]
    fit = [sys.executable, "-m", "torchcoadapt.fit", f"session={out}", f"out={tmp_path / 'fit'}",
           "models=one_rate,two_rate", "bootstrap=0", "recommend=false", "figures=false"]  # fmt: skip
    done = subprocess.run(fit, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert result["chosen"] in ("one_rate", "two_rate")
    entry = result["models"][result["chosen"]]
    assert entry["n_trials"] == 2 * TRIALS  # both participants' trials, none dropped
    assert 0 < entry["params"]["a_slow"] <= 1 and entry["params"]["b_slow"] > 0
