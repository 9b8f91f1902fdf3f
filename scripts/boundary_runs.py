"""Print the derived stability boundary against runs (torchcoadapt.coadapt.boundary_runs) as a table.

    python scripts/boundary_runs.py --factors 0.5,0.7,1.4,2 train.trials_per_update=20 \\
        train.updates=30 map.learners=16 'map.human_rate=[1.8]' map.divergence_deg=90

The arguments after the options are the map's overrides (conf/coadapt.yaml); each human rate of
``map.human_rate`` gets ``map.learners`` pairs at every factor times its boundary's machine lr.
A bad value: one line ``error: ...`` on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import torch
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from torchcoadapt import conf_dir
from torchcoadapt.coadapt import boundary_runs, boundary_table
from torchcoadapt.config.schema import CoadaptConfig, ConfigError, to_config


def _factors(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated positive numbers") from None
    if not values or any(not v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated positive numbers")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--factors", type=_factors, default=[0.5, 0.7, 1.4, 2.0], help="x the boundary's lr")
    parser.add_argument("--z", type=float, default=3.0, help="standard errors of the verdicts")
    parser.add_argument("overrides", nargs="*", help="the map's overrides (conf/coadapt.yaml)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = compose(config_name="coadapt", overrides=["map.figures_dir=", *args.overrides])
        config = to_config(cfg, CoadaptConfig)
    except (ConfigError, HydraException, OmegaConfBaseException) as err:
        print(f"error: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    assert isinstance(config, CoadaptConfig)
    try:
        print(boundary_table(boundary_runs(config, args.factors, z=args.z)))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
