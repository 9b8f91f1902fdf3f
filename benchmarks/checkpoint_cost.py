"""What a checkpoint costs at the paper's scale: ``python benchmarks/checkpoint_cost.py``.

Builds the paper's modules (P = 32 learners) with 100 updates of history and times
:meth:`Checkpointer.save` (atomic write with fsync) and :func:`read_checkpoint` (header, sha256,
``torch.load(weights_only=True)``), medians of 20.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from torchcoadapt import conf_dir
from torchcoadapt.config.schema import register, to_config
from torchcoadapt.learning.factory import make_generator, make_human, make_optimizer, make_policy
from torchcoadapt.records.durable import write_encoded
from torchcoadapt.run.checkpoint import FILENAME, Checkpointer, RunState, read_checkpoint


def main(updates: int = 100, repeats: int = 20) -> None:
    register()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = to_config(compose(config_name="config"))
    P = cfg.train.population
    policy, human = make_policy(cfg.policy, P), make_human(cfg.human, P, cfg.env.v_max)
    optimizer, generator = make_optimizer(cfg.optim, policy), make_generator(cfg)
    g = torch.Generator().manual_seed(0)
    history = {
        k: [torch.randn(P, dtype=torch.float64, generator=g) for _ in range(updates)]
        for k in ("theta_deg", "grad")
    }
    state = RunState(update=updates, history=history)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Checkpointer(Path(tmp), cfg)
        save, read = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            write_encoded(ckpt.path, ckpt.encode(state, policy, human, optimizer, generator))
            save.append(time.perf_counter() - t0)
        for _ in range(repeats):
            t0 = time.perf_counter()
            read_checkpoint(Path(tmp) / FILENAME)
            read.append(time.perf_counter() - t0)
        size = (Path(tmp) / FILENAME).stat().st_size
    print(
        f"P={P}, {updates} updates of history: {size} bytes; save {statistics.median(save) * 1e3:.1f} ms, "
        f"read and verify {statistics.median(read) * 1e3:.1f} ms (medians of {repeats})"
    )


if __name__ == "__main__":
    main()
