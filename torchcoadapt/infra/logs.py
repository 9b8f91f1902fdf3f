"""What a run writes: TensorBoard scalars and figures, the HParams entry, ``summary.json``.

Tags are grouped by who they describe: ``machine/...`` (the policy and its estimator),
``human/...``, ``task/...`` (what the trials did). With a population, a tag is the mean over
learners and ``<tag>_std`` the spread across them; for the tags of :data:`BANDS` also
``<tag>_lo`` and ``<tag>_hi`` (mean -+ one spread), the band of the custom-scalars chart
(:data:`LAYOUT`). The run's final metrics go to ``summary/<name>`` (the names of
``summary.json``), which the HParams table shows beside the hyperparameters and which sorts
after ``human/`` and ``machine/`` in the scalars tab.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time
from enum import Enum
from pathlib import Path
from typing import Any

from torch import Tensor

from torchcoadapt.infra.config import SCHEMAS

METRICS = "summary/"
"""The prefix of the final metrics of the HParams entry (``summary/theta_deg``, ...)."""
BANDS = ("machine/theta_deg",)
"""Tags also written as a band ``<tag>_lo``, ``<tag>_hi`` (mean -+ the spread across learners)."""
LAYOUT: dict[str, dict[str, list[Any]]] = {
    "theta": {
        "theta (deg): mean over learners, band of one s.d.": [
            "Margin",
            ["machine/theta_deg", "machine/theta_deg_lo", "machine/theta_deg_hi"],
        ],
    },
    "co-adaptation": {
        "compensation (deg): human vs machine (= -theta)": [
            "Multiline",
            [r"^human/compensation_deg$", r"^machine/compensation_deg$"],
        ],
        "residual twist (deg) = bias - human - machine": ["Multiline", [r"^task/residual_deg$"]],
        "return of a trial": ["Multiline", [r"^task/return$"]],
    },
}
"""TensorBoard's custom-scalars tab: theta with its band, who compensates, the residual, the return
(TensorBoard draws a category's line charts before its margin charts, hence theta's own category)."""
LEADING = ("optim.lr", "seed", "train.trials_per_update", "train.population", "estimator.name", "human.name")
"""The HParams table's first columns: the keys a user varies between runs."""


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``: never half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a summary is for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def trajectory_figure(paths: Tensor, targets: Tensor, screen: float, title: str) -> Any:
    """A matplotlib figure of a few trials: ``paths`` (T + 1, K, 2), ``targets`` (K, 2)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(4, 4))
    paths, targets = paths.detach().cpu().double(), targets.detach().cpu().double()
    for k in range(paths.shape[1]):
        line = ax.plot(paths[:, k, 0], paths[:, k, 1], lw=1)[0]
        ax.plot(*paths[0, k], "o", color=line.get_color(), ms=3)
        ax.add_patch(plt.Circle(tuple(targets[k].tolist()), 1.0, fill=False, color=line.get_color()))
    legend = [
        Line2D([], [], color="0.3", marker="o", ms=3, ls="", label="start"),
        Line2D([], [], color="0.3", lw=1, label="path"),
        Line2D([], [], color="0.3", marker="o", mfc="none", ms=8, ls="", label="target"),
    ]
    ax.legend(handles=legend, loc="upper right", fontsize=7, framealpha=0.8)
    ax.set(xlim=(0, screen), ylim=(0, screen), aspect="equal", title=title)
    fig.tight_layout()
    return fig


class RunLogger:
    """TensorBoard in the run directory (or nothing, when disabled)."""

    def __init__(self, run_dir: Path, enabled: bool = True, purge_step: int | None = None) -> None:
        """``purge_step``: on resume, TensorBoard hides the older events at steps >= it."""
        self.run_dir = run_dir
        self.started = time.time()
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir), purge_step=purge_step)
            self.writer.add_custom_scalars(LAYOUT)

    def scalars(self, values: dict[str, float], step: int) -> None:
        """Write ``values`` (tag -> value) at ``step``, and the bands of :data:`BANDS`."""
        if self.writer is None:
            return
        values = dict(values)
        for tag in BANDS:
            if tag in values and f"{tag}_std" in values:
                values[f"{tag}_lo"] = values[tag] - values[f"{tag}_std"]
                values[f"{tag}_hi"] = values[tag] + values[f"{tag}_std"]
        for tag, value in values.items():
            if math.isfinite(value):  # a non-finite value is reported by the guards, never logged
                self.writer.add_scalar(tag, value, step)

    def figure(self, tag: str, fig: Any, step: int) -> None:
        from matplotlib import pyplot as plt

        if self.writer is not None:
            self.writer.add_figure(tag, fig, step)
        plt.close(fig)

    def hparams(self, hparams: dict[str, Any], metrics: dict[str, float], step: int = 0) -> None:
        """The run's HParams entry: its hyperparameters and its final metrics as ``summary/<name>``.

        Written into the run's own event file as one session (start info, the metrics as scalars
        at ``step``, end info) and an experiment summary that declares the table's columns.
        TensorBoard shows one run's experiment for all runs under ``--logdir`` and orders the
        columns by "differs" first, then by name: so every run declares the same columns (its
        own keys and those of every human option, so that a sweep over ``human=`` shows all of
        them), with :data:`LEADING` marked as differing, and the metrics ``summary/<name>``.
        Booleans stay booleans (``add_hparams`` turns them into numbers), enums are written by
        their value, anything else that is not a number or a string by ``str``.
        """
        if self.writer is None:
            return
        from tensorboard.plugins.hparams import api_pb2, metadata, plugin_data_pb2

        start = plugin_data_pb2.SessionStartInfo(start_time_secs=self.started)
        for key, value in hparams.items():
            if isinstance(value, Enum):
                value = value.value
            if isinstance(value, bool):
                start.hparams[key].bool_value = value
            elif isinstance(value, int | float):
                start.hparams[key].number_value = value
            elif value is not None:
                start.hparams[key].string_value = value if isinstance(value, str) else str(value)
        end = plugin_data_pb2.SessionEndInfo(status=api_pb2.STATUS_SUCCESS, end_time_secs=time.time())
        types = {**_schema_types(), **{k: _data_type(v) for k, v in hparams.items()}}  # name -> DataType
        experiment = api_pb2.Experiment(
            hparam_infos=[
                api_pb2.HParamInfo(name=k, type=t, differs=k in LEADING) for k, t in sorted(types.items())
            ],
            metric_infos=[api_pb2.MetricInfo(name=api_pb2.MetricName(tag=f"{METRICS}{k}")) for k in metrics],
            time_created_secs=self.started,
        )
        for tag, data in [
            (metadata.EXPERIMENT_TAG, plugin_data_pb2.HParamsPluginData(experiment=experiment)),
            (metadata.SESSION_START_INFO_TAG, plugin_data_pb2.HParamsPluginData(session_start_info=start)),
            (metadata.SESSION_END_INFO_TAG, plugin_data_pb2.HParamsPluginData(session_end_info=end)),
        ]:
            value = metadata.summary_pb2.Summary.Value(
                tag=tag, metadata=metadata.create_summary_metadata(data), tensor=metadata.NULL_TENSOR
            )
            self.writer.file_writer.add_summary(metadata.summary_pb2.Summary(value=[value]), step)
        self.scalars({f"{METRICS}{k}": v for k, v in metrics.items()}, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()


def _data_type(value: Any) -> int:
    """The HParams data type of a value as :meth:`RunLogger.hparams` writes it."""
    from tensorboard.plugins.hparams import api_pb2

    if isinstance(value, bool):
        return api_pb2.DATA_TYPE_BOOL
    if isinstance(value, int | float) and not isinstance(value, Enum):
        return api_pb2.DATA_TYPE_FLOAT64
    return api_pb2.DATA_TYPE_STRING


def _schema_types() -> dict[str, int]:
    """``human.<key>`` of every human option's schema -> its HParams data type (from its default)."""
    out = {}
    for group, _, schema in SCHEMAS:
        if group == "human":
            for f in dataclasses.fields(schema):
                default = f.default if f.default is not dataclasses.MISSING else None
                out[f"human.{f.name}"] = _data_type(0.0 if default is None else default)
    return out


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def mean_std(x: Tensor) -> tuple[float, float]:
    """Mean and standard deviation (0 for one value) of a tensor, as floats."""
    x = x.detach().double()
    return float(x.mean()), float(x.std()) if x.numel() > 1 else 0.0
