"""Every app's command line: a bad key refused in one line with exit 2, a help page, debug=smoke.

The refusals run in-process: every app checks its command line before Hydra (or its own work)
starts, so nothing runs or is written for them; ``test_clean_checkout.py`` runs the real commands.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest

from torchcoadapt.config import compose as cli
from torchcoadapt.config.schema import CoadaptConfig, to_config, to_play_config

HYDRA_APPS = ("train", "play", "coadapt")
KEY_VALUE_APPS = ("figures", "estimator_study")
RANGE = {"train": "train.updates=0", "play": "play.trials=0", "coadapt": "map.learners=0"}
KINDS = {
    # kind: (argument, what the line must say)
    "unknown key": ("train.updatez=5", ["unknown key train.updatez", "did you mean train.updates?"]),
    "unknown key with +": ("+train.updatez=5", ["unknown key train.updatez", "did you mean train.updates?"]),
    "wrong type": ("train.updates=abc", ["train.updates='abc' is not allowed", "must be an integer"]),
    "out of range": (None, ["=0 is not allowed", "must be an integer >= 1"]),
    "unknown group option": ("human=idael", ["human=idael is not allowed", "one of", "did you mean ideal?"]),
}


def refusal(app: str, arg: str, monkeypatch, capsys, caplog) -> str:
    """Run ``python -m torchcoadapt.<app> <arg>`` in-process; return its one refusal line."""
    module = importlib.import_module(f"torchcoadapt.{app}")
    if app in HYDRA_APPS:
        monkeypatch.setattr(sys, "argv", [app, arg])
        with pytest.raises(SystemExit) as stop:
            module.main()
        code = stop.value.code
    else:  # the shared ArgumentParser: a refusal is SystemExit(2)
        if app == "peers":
            pytest.importorskip("gymnasium")
        with pytest.raises(SystemExit) as stop:
            module.main(["--seeds", "1", arg] if app == "peers" else [arg])
        code = stop.value.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and out == "", (code, out, err)
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("app", [*HYDRA_APPS, *KEY_VALUE_APPS, "peers"])
def test_every_bad_key_is_refused_in_one_line_with_exit_2(app, kind, monkeypatch, capsys, caplog) -> None:
    arg, says = KINDS[kind]
    if kind == "out of range":
        arg = RANGE.get(app, "train.updates=0")
    if kind == "unknown group option" and app == "coadapt":
        arg = "human=idael"  # the map's human group is the same group
    line = refusal(app, arg, monkeypatch, capsys, caplog)
    for words in says:
        assert words in line, line


@pytest.mark.parametrize(
    ("app", "args", "says"),
    [
        ("analyze", ["sesion=x"], "did you mean session?"),
        ("analyze", ["session=x", "block=abc"], "block='abc' is not allowed"),
        ("analyze", ["session=x", "block=0"], "block='0' is not allowed"),
        ("bench", ["--sizez", "16"], "did you mean --sizes?"),
        ("bench", ["--trials", "abc"], "invalid int value: 'abc'"),
        ("bench", ["--repeats", "0"], "--repeats=0 is not allowed"),
        ("plots", ["run", "--outt", "x.png"], "did you mean --out?"),
        ("coadapt_figures", ["-x"], "unrecognized arguments: -x"),
        ("figures", ["figg=6"], "unknown key figg (did you mean fig?)"),
        ("protocols", ["--outt", "x"], "did you mean --out?"),
    ],
)
def test_the_other_apps_refuse_in_one_line_too(app, args, says, capsys) -> None:
    module = importlib.import_module(f"torchcoadapt.{app}")
    try:
        code = module.main(args)
    except SystemExit as stop:
        code = stop.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and says in lines[0], err


def test_a_sweep_is_checked_value_by_value(monkeypatch, capsys) -> None:
    from torchcoadapt import train

    monkeypatch.setattr(sys, "argv", ["train", "-m", "human=ideal,idael", "debug=smoke"])
    with pytest.raises(SystemExit) as stop:
        train.main()
    assert stop.value.code == 2 and "human=idael is not allowed" in capsys.readouterr().err


@pytest.mark.parametrize(("app", "config"), [("train", "config"), ("play", "play"), ("coadapt", "coadapt")])
def test_each_hydra_app_has_its_own_help_page(app, config) -> None:
    """The page ``--help`` prints: Hydra's help template of the app, resolved against the config
    (``test_clean_checkout.py`` runs the real ``--help``)."""
    from hydra import compose, initialize_config_dir

    from torchcoadapt import conf_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config, ["train.trials_per_update=7"], return_hydra_config=True)
    page = cfg.hydra.help.template
    assert page.startswith(f"python -m torchcoadapt.{app}") and "powered by Hydra" not in page
    assert "train.trials_per_update=7" in page  # the main keys with their (composed) values
    assert "$" not in page.replace("$APP", "")  # nothing left for Hydra's template to fill in
    assert page.split("Examples:")[1].count(f"python -m torchcoadapt.{app}") >= 2


@pytest.mark.parametrize(
    "app",
    ["bench", "peers", "plots", "figures", "estimator_study", "analyze", "coadapt_figures", "protocols"],
)
def test_the_argparse_apps_have_help_pages_with_defaults_and_examples(app, capsys) -> None:
    if app == "peers":
        pytest.importorskip("gymnasium")
    module = importlib.import_module(f"torchcoadapt.{app}")
    with pytest.raises(SystemExit) as stop:
        module.main(["--help"])
    out = capsys.readouterr().out
    assert stop.value.code == 0 and "examples:" in out
    assert out.split("examples:")[1].count(f"python -m torchcoadapt.{app}") >= 2
    assert app == "plots" or "(default: " in out


@pytest.mark.parametrize(
    ("config", "check"),
    [("config", to_config), ("play", to_play_config), ("coadapt", lambda c: to_config(c, CoadaptConfig))],
)
def test_debug_smoke_works_without_a_plus_in_every_app(config, check) -> None:
    cfg = cli.compose_checked(config, ["debug=smoke"], check)
    assert cfg.train.trials_per_update == 4 and cfg.log.progress is False


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["a=1", "b=2"], {"overrides": ["a=1", "b=2"], "multirun": False, "help": False}),
        (["-m", "seed=1,2"], {"overrides": ["seed=1,2"], "multirun": True}),
        (["--cfg", "job", "x=1"], {"overrides": ["x=1"], "cfg": "job"}),
        (["--config-name", "play", "-h"], {"config_name": "play", "help": True}),
        (["--hydra-help"], {"hydra_help": True, "overrides": []}),
        (["--info", "searchpath"], {"info": "searchpath"}),
    ],
)
def test_hydras_command_line_is_read_as_hydra_reads_it(argv, expected) -> None:
    """:func:`cli.hydra_arguments` (the package's own reader of Hydra's documented flags, since
    Hydra's parser is private API) splits flags from overrides as ``hydra.main`` does."""
    args = vars(cli.hydra_arguments(argv))
    assert {k: args[k] for k in expected} == expected


def test_no_module_uses_a_dependencys_private_api() -> None:
    """No module of the package imports or patches Hydra's (or any dependency's) ``_internal``."""
    import torchcoadapt

    root = Path(torchcoadapt.__file__).parent
    offenders = [
        str(path.relative_to(root))
        for path in root.rglob("*.py")
        if re.search(r"^\s*(from|import)\s+\w+\._internal", path.read_text(), re.M)
        or "ConfigLoaderImpl" in path.read_text()
    ]
    assert offenders == []


def test_a_refusal_inside_hydras_composition_is_one_line(monkeypatch, capsys) -> None:
    """A bad value, refused in Hydra's own composition (the plain-run path), names the key in one
    line, exit 2, as the pre-check of a sweep does."""
    from torchcoadapt import train

    monkeypatch.setattr(sys, "argv", ["train", "train.updates=abc", "hydra.run.dir=/nowhere"])
    with pytest.raises(SystemExit) as stop:
        train.main()
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: train.updates='abc' is not allowed: train.updates must be an integer"], err
