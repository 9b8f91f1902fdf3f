"""Matplotlib for the apps that draw figures: the headless backend, and saving a figure atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torchcoadapt.records.durable import write_atomic


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def save_png(fig: Any, path: Path | str, dpi: int = 90) -> None:
    """Save ``fig`` to ``path`` as a PNG atomically (never half a PNG), then close it."""
    try:
        write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    finally:
        pyplot().close(fig)
