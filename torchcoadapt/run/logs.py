"""What a run writes: TensorBoard scalars and figures, the HParams entry, ``summary.json``.

Tags are grouped by who they describe: ``machine/...`` (the policy and its estimator),
``human/...``, ``task/...`` (what the trials did). With a population, a tag is the mean over
learners and ``<tag>_std`` the spread across them. theta is also written with its band (mean -+
one spread) into the group ``Theta/`` (:data:`BANDS`), which TensorBoard shows first, and which
the custom-scalars chart draws (:data:`LAYOUT`). The run's final metrics go to
``summary/<name>`` (the names of ``summary.json``), which the HParams table shows beside the
hyperparameters and which sorts after ``human/`` and ``machine/`` in the scalars tab.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from enum import Enum
from pathlib import Path
from typing import Any

from PIL import Image
from tensorboard.compat.proto.summary_pb2 import Summary
from torch import Tensor

from torchcoadapt.config.schema import SCHEMAS
from torchcoadapt.records.durable import write_atomic
from torchcoadapt.run.events import EventFile
from torchcoadapt.run.pictures import png_bytes
from torchcoadapt.run.writer import RunWriter, WriterEvents

METRICS = "summary/"
"""The prefix of the final metrics of the HParams entry (``summary/theta_deg``, ...)."""
BANDS = {"machine/theta_deg": "Theta/"}
"""Tags also written, with their band, into a group of their own that TensorBoard shows first:
``Theta/mean_deg`` (the tag again), ``Theta/mean_minus_sd_deg`` and ``Theta/mean_plus_sd_deg``
(mean -+ the spread across learners). TensorBoard sorts the groups of its Time Series and Scalars
tabs by name, upper case before lower case, so ``Theta`` comes before ``human``, ``machine``,
``summary`` and ``task``, and its three cards fill the first row."""
LAYOUT: dict[str, dict[str, list[Any]]] = {
    "theta": {
        "theta (deg): mean over learners, band of one s.d.": [
            "Margin",
            ["Theta/mean_deg", "Theta/mean_minus_sd_deg", "Theta/mean_plus_sd_deg"],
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
    """Write ``data`` as indented JSON to ``path`` atomically (:func:`.durable.write_atomic`)."""
    write_atomic(path, (json.dumps(data, indent=2, allow_nan=False) + "\n").encode())


def custom_scalars(layout: dict[str, dict[str, list[Any]]]) -> Summary:
    """The custom-scalars layout summary (what ``SummaryWriter.add_custom_scalars`` writes; built
    here from tensorboard's protos, without importing ``torch.utils.tensorboard``, 0.4 s)."""
    from tensorboard.compat.proto.summary_pb2 import SummaryMetadata
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
    from tensorboard.plugins.custom_scalar import layout_pb2

    categories = []
    for title, charts in layout.items():
        made = []
        for name, (kind, tags) in charts.items():
            if kind == "Margin":
                series = layout_pb2.MarginChartContent.Series(value=tags[0], lower=tags[1], upper=tags[2])
                margin = layout_pb2.MarginChartContent(series=[series])
                made.append(layout_pb2.Chart(title=name, margin=margin))
            else:
                multiline = layout_pb2.MultilineChartContent(tag=tags)
                made.append(layout_pb2.Chart(title=name, multiline=multiline))
        categories.append(layout_pb2.Category(title=title, chart=made))
    tensor = TensorProto(
        dtype="DT_STRING",
        string_val=[layout_pb2.Layout(category=categories).SerializeToString()],
        tensor_shape=TensorShapeProto(),
    )
    meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name="custom_scalars"))
    return Summary(value=[Summary.Value(tag="custom_scalars__config__", tensor=tensor, metadata=meta)])


class RunLogger:
    """TensorBoard in the run directory (or nothing, when disabled)."""

    def __init__(
        self,
        run_dir: Path,
        enabled: bool = True,
        purge_step: int | None = None,
        writer: RunWriter | None = None,
    ) -> None:
        """``purge_step``: on resume, TensorBoard hides the older events at steps >= it.
        ``writer``: the run's writer process, which then writes the event file
        (:mod:`torchcoadapt.run.writer`); without it, this process does."""
        self.run_dir = run_dir
        self.started = time.time()
        self.writer: EventFile | WriterEvents | None = None
        if enabled and writer is not None:
            self.writer = writer.events(run_dir, purge_step)
        elif enabled:
            self.writer = EventFile(run_dir, purge_step)
        if self.writer is not None:
            self.writer.summary(custom_scalars(LAYOUT), 0)

    def scalars(self, values: dict[str, float], step: int) -> None:
        """Every value of one step in **one** event (TensorBoard reads each as its own scalar tag):
        one protobuf and one write per update instead of one per tag; and the bands of :data:`BANDS`."""
        if self.writer is None:
            return
        values = dict(values)
        for tag, group in BANDS.items():
            if tag in values:
                values[f"{group}mean_deg"] = values[tag]
            if tag in values and f"{tag}_std" in values:
                values[f"{group}mean_minus_sd_deg"] = values[tag] - values[f"{tag}_std"]
                values[f"{group}mean_plus_sd_deg"] = values[tag] + values[f"{tag}_std"]
        # a non-finite value is reported by the guards, never logged
        self.writer.scalars({tag: float(v) for tag, v in values.items() if math.isfinite(v)}, step)

    def trajectories(
        self, tag: str, paths: Tensor, targets: Tensor, screen: float, title: str, step: int
    ) -> None:
        """The picture of a few trials (:func:`~torchcoadapt.run.pictures.trajectory_picture`):
        ``paths`` (T + 1, K, 2), ``targets`` (K, 2), drawn by the writer process where the run has
        one (a few ms it does not spend), else here."""
        if self.writer is None:
            return
        self.writer.trajectories(tag, paths.tolist(), targets.tolist(), screen, title, step)

    def image(self, tag: str, image: Any, step: int) -> None:
        """A picture as a PNG (:func:`~torchcoadapt.run.pictures.png_bytes`): a Pillow image or
        an (H, W, 3) uint8 array."""
        if self.writer is None:
            return
        picture = image if isinstance(image, Image.Image) else Image.fromarray(image)
        self.writer.image(tag, png_bytes(picture), picture.height, picture.width, step)

    def hparams(self, hparams: dict[str, Any], metrics: dict[str, float], step: int = 0) -> None:
        """The run's HParams entry: its hyperparameters and its final metrics as ``summary/<name>``.

        Written into the run's own event file as one session (start info, the metrics as scalars
        at ``step``, end info) and an experiment summary that declares the table's columns.
        TensorBoard shows one run's experiment for all runs under ``--logdir`` and orders the
        columns by "differs" first, then by name: so every run declares the same columns (its
        own keys and those of every human option, so that a sweep over ``human=`` shows all of
        them), with :data:`LEADING` marked as differing, and the metrics ``summary/<name>``.
        Booleans stay booleans (``add_hparams`` turns them into numbers), integers are written
        as their digits (HParams shows a number with five digits: ``seed`` 0.0000, a population
        of 32.000), enums by their value, anything else that is not a number or a string by ``str``.
        """
        if self.writer is None:
            return
        from tensorboard.plugins.hparams import api_pb2, plugin_data_pb2

        start = plugin_data_pb2.SessionStartInfo(start_time_secs=self.started)
        for key, value in hparams.items():
            if isinstance(value, Enum):
                value = value.value
            if isinstance(value, bool):
                start.hparams[key].bool_value = value
            elif isinstance(value, int):  # HParams shows a number with 5 digits (32.000): an integer as such
                start.hparams[key].string_value = str(value)
            elif isinstance(value, float):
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
            ("_hparams_/experiment", plugin_data_pb2.HParamsPluginData(experiment=experiment)),
            ("_hparams_/session_start_info", plugin_data_pb2.HParamsPluginData(session_start_info=start)),
            ("_hparams_/session_end_info", plugin_data_pb2.HParamsPluginData(session_end_info=end)),
        ]:
            self.writer.summary(Summary(value=[_hparams_value(tag, data)]), step)
        self.scalars({f"{METRICS}{k}": v for k, v in metrics.items()}, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _hparams_value(tag: str, data: Any) -> Summary.Value:
    """The summary value of one HParams record ``data`` (a ``HParamsPluginData``, version 0): what
    ``tensorboard.plugins.hparams.metadata`` makes of it (its tags, its metadata, its empty float
    tensor), without importing that module, which costs a run 50 ms for its tensor utilities."""
    from tensorboard.compat.proto.summary_pb2 import SummaryMetadata
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
    from tensorboard.compat.proto.types_pb2 import DT_FLOAT

    data.version = 0
    meta = SummaryMetadata(
        plugin_data=SummaryMetadata.PluginData(plugin_name="hparams", content=data.SerializeToString())
    )
    empty = TensorProto(dtype=DT_FLOAT, tensor_shape=TensorShapeProto(dim=[TensorShapeProto.Dim(size=0)]))
    return Summary.Value(tag=tag, metadata=meta, tensor=empty)


def _data_type(value: Any) -> int:
    """The HParams data type of a value as :meth:`RunLogger.hparams` writes it."""
    from tensorboard.plugins.hparams import api_pb2

    if isinstance(value, bool):
        return api_pb2.DATA_TYPE_BOOL
    if isinstance(value, float) and not isinstance(value, Enum):
        return api_pb2.DATA_TYPE_FLOAT64
    return api_pb2.DATA_TYPE_STRING  # an integer too: written as its digits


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
