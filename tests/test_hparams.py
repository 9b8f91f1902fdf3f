"""The HParams entry of a run, read back from its event files as TensorBoard reads them."""

from __future__ import annotations

from pathlib import Path

import pytest
from tensorboard.backend.event_processing import event_accumulator
from tensorboard.plugins.custom_scalar import layout_pb2
from tensorboard.plugins.hparams import api_pb2, metadata

from torchcoadapt.run.logs import LEADING
from torchcoadapt.train import train


def read_run(run_dir: Path) -> event_accumulator.EventAccumulator:
    acc = event_accumulator.EventAccumulator(str(run_dir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from tests.conftest import compose_config

    run_dir = tmp_path_factory.mktemp("run")
    cfg = compose_config(["debug=smoke", "human=ideal", "seed=3", "optim.lr=0.05", "log.figure_every=0"])
    return run_dir, train(cfg, run_dir)


def test_hyperparameters_are_read_back_with_their_types(run: tuple[Path, dict]) -> None:
    run_dir, _ = run
    content = read_run(run_dir).PluginTagToContent(metadata.PLUGIN_NAME)
    start = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
    hp = {k: v for k, v in start.hparams.items()}
    assert hp["seed"].string_value == "3"  # an integer as its digits (a number shows as 3.0000)
    assert hp["optim.lr"].number_value == pytest.approx(0.05)
    assert hp["train.trials_per_update"].string_value == "4"
    assert hp["train.population"].string_value == "2"
    assert hp["human.name"].string_value == "ideal"
    assert hp["estimator.baseline"].string_value == "optimal"  # an enum, by its value
    assert hp["dtype"].string_value == "float64"
    assert hp["log.tensorboard"].WhichOneof("kind") == "bool_value" and hp["log.tensorboard"].bool_value
    assert hp["policy.sigma"].string_value == "[0.1, 0.1]"
    assert start.start_time_secs > 0
    end = metadata.parse_session_end_info_plugin_data(content[metadata.SESSION_END_INFO_TAG])
    assert end.status == api_pb2.STATUS_SUCCESS


def test_the_experiment_leads_with_the_keys_a_user_varies_and_holds_every_humans_keys(
    run: tuple[Path, dict],
) -> None:
    run_dir, _ = run
    content = read_run(run_dir).PluginTagToContent(metadata.PLUGIN_NAME)
    experiment = metadata.parse_experiment_plugin_data(content[metadata.EXPERIMENT_TAG])
    infos = {h.name: h for h in experiment.hparam_infos}
    # TensorBoard orders the columns by "differs", then by name: the leading keys come first
    first = sorted(infos.values(), key=lambda h: (not h.differs, h.name))[: len(LEADING)]
    assert {h.name for h in first} == set(LEADING)
    assert {"optim.lr", "seed", "train.population", "human.name"} <= set(LEADING)
    # a sweep over human= shows every human's keys, whichever run's experiment TensorBoard reads
    assert {"human.b_slow", "human.sigma_deg", "human.path"} <= set(infos)
    assert infos["seed"].type == infos["train.population"].type == api_pb2.DATA_TYPE_STRING
    assert infos["optim.lr"].type == api_pb2.DATA_TYPE_FLOAT64
    assert infos["human.name"].type == api_pb2.DATA_TYPE_STRING
    assert infos["log.tensorboard"].type == api_pb2.DATA_TYPE_BOOL
    assert [m.name.tag for m in experiment.metric_infos] == [
        f"summary/{k}" for k in ("theta_deg", "theta_deg_tail", "error_deg", "success", "return", "train_s")
    ]
    # and no stray timestamped sub-run: the entry belongs to the run directory itself
    assert [p for p in run_dir.iterdir() if p.is_dir()] == []


def test_theta_and_its_band_sort_first_the_final_metrics_after_the_machine_and_the_layout_opens_on_theta(
    run: tuple[Path, dict],
) -> None:
    run_dir, _ = run
    acc = read_run(run_dir)
    tags = sorted(acc.Tags()["scalars"])  # TensorBoard's order: by name, upper case first
    assert tags[:3] == ["Theta/mean_deg", "Theta/mean_minus_sd_deg", "Theta/mean_plus_sd_deg"]
    groups = sorted({tag.split("/")[0] for tag in tags})
    assert groups[0] == "Theta" and groups.index("summary") > groups.index("machine") > groups.index("human")
    layout = layout_pb2.Layout()
    layout.ParseFromString(acc.Tensors("custom_scalars__config__")[0].tensor_proto.string_val[0])
    first = layout.category[0].chart[0]
    assert first.margin.series[0].value == "Theta/mean_deg"
    lo, hi = first.margin.series[0].lower, first.margin.series[0].upper
    theta, lo_v, hi_v = (acc.Scalars(t)[-1].value for t in ("machine/theta_deg", lo, hi))
    assert [e.value for e in acc.Scalars("Theta/mean_deg")] == [
        e.value for e in acc.Scalars("machine/theta_deg")
    ]
    std = acc.Scalars("machine/theta_deg_std")[-1].value
    assert lo_v == pytest.approx(theta - std) and hi_v == pytest.approx(theta + std)
    charts = [c.title for cat in layout.category for c in cat.chart]
    assert any("compensation" in t for t in charts) and any("residual" in t for t in charts)


def test_final_metrics_are_the_summarys(run: tuple[Path, dict]) -> None:
    run_dir, summary = run
    acc = read_run(run_dir)
    last = {tag: acc.Scalars(tag)[-1] for tag in acc.Tags()["scalars"] if tag.startswith("summary/")}
    assert set(last) == {
        f"summary/{k}" for k in ("theta_deg", "theta_deg_tail", "error_deg", "success", "return", "train_s")
    }
    assert last["summary/theta_deg"].value == pytest.approx(summary["theta_deg"], rel=1e-6)
    assert last["summary/error_deg"].value == pytest.approx(abs(summary["theta_deg_tail"] + 10.0), rel=1e-6)
    assert 0 <= last["summary/success"].value <= 1
    assert last["summary/theta_deg"].step == summary["updates"]


def test_trajectory_pictures_draw_each_path_and_a_legend_for_start_path_and_target() -> None:
    """The picture: each trial's path in its own colour, and under the frame a legend strip (the
    start's dot, the target's ring, the path's line and their words in dark grey and black)."""
    import numpy as np
    import torch

    from torchcoadapt.run.pictures import COLOURS, LEGEND_PX, trajectory_picture

    x = torch.linspace(5, 60, 11, dtype=torch.float64)  # (T + 1,)
    paths = torch.stack([torch.stack([x, x], -1), torch.stack([x, 65 - x], -1)], 1)  # (T + 1, K = 2, 2)
    picture = trajectory_picture(paths, torch.tensor([[60.0, 60.0], [60.0, 5.0]]), 70.0, "update 0", size=300)
    img = np.asarray(picture.convert("RGB"))
    assert img.shape == (300 + LEGEND_PX, 300, 3) and img.dtype.name == "uint8"
    frame, legend = img[:300], img[300:]
    for colour in COLOURS[:2]:  # both paths drawn, each in its colour
        assert (frame == torch.tensor(colour).numpy()).all(-1).sum() > 50, colour
    dark = (legend.max(-1) < 100).sum()  # the legend's marks and words
    assert dark > 100 and (legend.min(-1) == 255).any()
    rows = np.nonzero((img[:25].max(-1) < 100).any(1))[0]  # the title's rows
    assert rows.max() - rows.min() + 1 >= 11  # readable at 100 % zoom (the bitmap font was 8 px tall)


def test_the_pictures_png_decodes_to_the_picture_itself() -> None:
    """:func:`png_bytes` (written without Pillow's PNG plugin) decodes, by Pillow, to the very
    pixels drawn: the palette picture of a run and an RGB one."""
    import io

    import numpy as np
    import torch
    from PIL import Image

    from torchcoadapt.run.pictures import png_bytes, trajectory_picture

    x = torch.linspace(5, 60, 11, dtype=torch.float64)
    paths = torch.stack([torch.stack([x, x], -1), torch.stack([x, 65 - x], -1)], 1)
    picture = trajectory_picture(paths, torch.tensor([[60.0, 60.0], [60.0, 5.0]]), 70.0, "update 0")
    for image in (picture, picture.convert("RGB")):
        back = Image.open(io.BytesIO(png_bytes(image)))
        assert back.format == "PNG" and back.size == image.size and back.mode == image.mode
        assert (np.asarray(back.convert("RGB")) == np.asarray(image.convert("RGB"))).all()


@pytest.mark.parametrize("step", [0, 1, 127, 128, 300, 10**9])
def test_a_steps_scalars_are_the_bytes_protobuf_writes(tmp_path, step: int) -> None:
    """:meth:`EventFile.scalars` encodes the event by hand: byte for byte what protobuf serialises
    (a step of 0 omitted, -0.0 and a long or non-ASCII tag kept), and TensorBoard reads it back."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary

    from torchcoadapt.run.events import EventFile

    values = {"machine/theta_deg": -3.25, "task/success": 0.0, "x" * 200: -0.0, "é/y": 1e30}
    ref = Event(
        wall_time=1234.5,
        step=step,
        summary=Summary(value=[Summary.Value(tag=t, simple_value=v) for t, v in values.items()]),
    )
    events = EventFile(tmp_path)
    got: list[bytes] = []
    record, events._record = events._record, got.append
    events.scalars(values, step, wall_time=1234.5)
    assert got == [ref.SerializeToString()]
    record(got[0])
    events.close()
    read = [Event.FromString(r) for r in RawEventFileLoader(str(events.path)).Load()]  # the TFRecord frames
    read = [e for e in read if e.HasField("summary")]
    assert len(read) == 1 and read[0].step == step
    assert {v.tag: v.simple_value for v in read[0].summary.value} == pytest.approx(values)


def test_the_hparams_records_are_the_bytes_of_tensorboards_own_metadata() -> None:
    """The run writes its HParams records without ``tensorboard.plugins.hparams.metadata`` (50 ms of
    imports): each summary value is, byte for byte, what that module makes of the same record."""
    from tensorboard.plugins.hparams import metadata, plugin_data_pb2

    from torchcoadapt.run.logs import _hparams_value

    start = plugin_data_pb2.SessionStartInfo(start_time_secs=12.5)
    start.hparams["human.kind"].string_value = "ideal"
    start.hparams["train.population"].number_value = 32
    for tag, data in [
        (metadata.SESSION_START_INFO_TAG, plugin_data_pb2.HParamsPluginData(session_start_info=start)),
        (metadata.SESSION_END_INFO_TAG, plugin_data_pb2.HParamsPluginData(
            session_end_info=plugin_data_pb2.SessionEndInfo(end_time_secs=99.0))),
    ]:  # fmt: skip
        ref = metadata.summary_pb2.Summary.Value(
            tag=tag, metadata=metadata.create_summary_metadata(data), tensor=metadata.NULL_TENSOR
        )
        assert _hparams_value(tag, data).SerializeToString() == ref.SerializeToString()
