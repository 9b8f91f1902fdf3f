"""``engine=native``: the C kernel simulates the trials of the generic loop, and falls back cleanly."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys

import pytest
import torch
from conftest import compose_config

import torchcoadapt.engines.native as native
from torchcoadapt.config.schema import EnvConfig, to_config
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners, make_task
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy

pytestmark = pytest.mark.skipif(
    not native.available(), reason="no C compiler: the native kernel cannot be built"
)

FIELDS = ("psi", "ret", "reward", "steps", "success", "first_error_rad", "path_efficiency")
# Per-field tolerance relative to the field's scale: the C library's log/sin/cos differ from
# torch's by a few units in the last place, the rest rounds alike (no fast-math, no contraction).
RTOL = {torch.float64: 1e-11, torch.float32: 2e-4}


def _rollouts(
    engines, dtype, P=3, N=40, env: EnvConfig | None = None, theta0_deg=-3.0, sigma=(0.1, 0.2), seed=1
):
    out = {}
    for engine in engines:
        task = make_task(env or EnvConfig()).to("cpu", dtype)
        human = IdealHuman(P).to("cpu", dtype)
        policy = RotationPolicy(theta0_deg=theta0_deg, sigma=sigma, population=P).to("cpu", dtype)
        g = torch.Generator().manual_seed(seed)
        out[engine] = rollout(task, human, policy, N, 0.5, g, check_every=4, engine=engine)
    return out


def _assert_same_trials(out: dict, dtype: torch.dtype, ref: str = "generic", got: str = "native") -> None:
    for name in FIELDS:
        a, b = getattr(out[ref], name), getattr(out[got], name)
        if a.dtype.is_floating_point:
            scale = float(a.abs().max().clamp_min(1))
            torch.testing.assert_close(b, a, rtol=0, atol=RTOL[dtype] * scale, msg=name)
        else:
            assert torch.equal(b, a), name


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_native_simulates_the_generic_loops_trials(dtype: torch.dtype) -> None:
    out = _rollouts(("generic", "native"), dtype)
    assert out["generic"].psi.abs().max() > 1 and out["generic"].steps.min() >= 0
    _assert_same_trials(out, dtype)


@pytest.mark.parametrize(
    "case",
    [
        {"env": EnvConfig(bias_deg=-25.0), "theta0_deg": 12.0, "sigma": (0.3, 0.05)},
        {"env": EnvConfig(max_steps=9)},  # trials cut off by the step limit
        {"env": EnvConfig(target_radius=20.0)},  # many trials start inside their target
        {"env": EnvConfig(screen=12.0), "sigma": (1.0, 1.0)},  # walls: clamped moves
    ],
    ids=["bias-25", "max-steps-9", "big-target", "small-screen"],
)
def test_native_matches_the_generic_loop_at_the_edges_of_the_task(case: dict) -> None:
    out = _rollouts(("generic", "native"), torch.float64, N=64, **case)
    steps = out["generic"].steps
    assert steps.numel() == 3 * 64
    if case["env"].max_steps == 9:
        assert int(steps.max()) == 9
    if case["env"].target_radius == 20.0:
        assert int((steps == 0).sum()) > 0
    _assert_same_trials(out, torch.float64)


def test_the_kernel_result_does_not_depend_on_the_number_of_threads() -> None:
    task = make_task(EnvConfig()).to("cpu", torch.float64)
    policy = RotationPolicy(population=2 * native.PARALLEL_MIN // 64).double()
    runs = []
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            human = IdealHuman(policy.population).double()
            out = rollout(task, human, policy, 64, 0.5, torch.Generator().manual_seed(3), engine="native")
            runs.append(out)
    finally:
        torch.set_num_threads(threads)
    for name in FIELDS:
        assert torch.equal(getattr(runs[0], name), getattr(runs[1], name)), name


@pytest.mark.parametrize(
    ("cc", "why"), [("no-such-compiler-anywhere", "no C compiler"), ("false", "exit status 1")]
)
def test_without_a_working_compiler_native_runs_eager_with_one_warning(
    monkeypatch, tmp_path, caplog, cc: str, why: str
) -> None:
    monkeypatch.setenv("CC", cc)
    monkeypatch.setenv("TORCHCOADAPT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.setattr(native, "_LOAD_FAILED", None)
    out = _rollouts(("eager", "native", "native"), torch.float64)
    for engine in ("native",):
        assert out[engine].engine == "eager" and why in out[engine].fallback
        assert "running eager instead" in out[engine].fallback
    _assert_same_trials(out, torch.float64, ref="eager")
    # A run says it once, however many updates fell back.
    learners = make_learners(to_config(compose_config(["debug=smoke", "log.figure_every=0"])))
    with caplog.at_level(logging.WARNING, logger="torchcoadapt.engines"):
        for _ in range(3):
            learning_step(learners)
    assert caplog.text.count("running eager instead") == 1 and why in caplog.text
    assert list(tmp_path.iterdir()) == []  # nothing half-built left behind


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_a_corrupt_cached_kernel_is_rebuilt(tmp_path) -> None:
    """In a fresh process (one that has not loaded the kernel yet), as a later run would meet it."""
    env = {**os.environ, "TORCHCOADAPT_CACHE": str(tmp_path)}
    load = [
        sys.executable,
        "-c",
        "import torchcoadapt.engines.native as n; print(n.load().tca_abi_version())",
    ]
    version = str(native.ABI_VERSION)
    assert subprocess.run(load, env=env, capture_output=True, text=True, check=True).stdout.strip() == version
    (built,) = tmp_path.glob("rollout-*.so")
    built.write_bytes(b"not a shared object")
    assert subprocess.run(load, env=env, capture_output=True, text=True, check=True).stdout.strip() == version
    assert built.read_bytes()[:4] == b"\x7fELF"


def test_the_kernel_records_the_paths_the_step_by_step_loop_records() -> None:
    """The figures' trajectories from the kernel itself: learner 0's first trials, each held at its
    last position after its end, equal to the generic loop's to 1e-12 (the kernel stops at the
    last step a recorded trial took, the loop at the next check of all trials)."""
    out = {}
    for engine in ("generic", "native"):
        task = make_task(EnvConfig(screen=30.0)).double()
        human, policy = IdealHuman(2).double(), RotationPolicy(population=2).double()
        g = torch.Generator().manual_seed(4)
        out[engine] = rollout(task, human, policy, 8, 0.5, g, record=3, engine=engine)
    native_paths, generic_paths = out["native"].paths, out["generic"].paths
    assert out["native"].engine == "native" and out["native"].fallback is None
    assert native_paths is not None and generic_paths is not None
    T = native_paths.shape[0]
    assert T == int(out["native"].steps[0, :3].max()) + 1 <= generic_paths.shape[0]
    torch.testing.assert_close(native_paths, generic_paths[:T], rtol=0, atol=1e-12)
    torch.testing.assert_close(generic_paths[T:], generic_paths[T - 1 : T].expand_as(generic_paths[T:]))
    torch.testing.assert_close(out["native"].path_targets, out["generic"].path_targets)


def test_a_recorded_trial_that_starts_in_its_target_stays_where_it_started() -> None:
    """The kernel holds every recorded trial at its last position (here its first: it takes no
    step), whatever the threads; before, such a trial was drawn at the screen's corner (0, 0)."""
    task = make_task(EnvConfig()).double()
    human, policy = IdealHuman(1).double(), RotationPolicy(population=1).double()
    pos0 = torch.tensor([[20.0, 30.0], [10.0, 10.0], [40.0, 40.0]], dtype=torch.float64)
    target = torch.tensor([[20.5, 30.0], [50.0, 50.0], [40.0, 60.0]], dtype=torch.float64)  # trial 0: inside
    seeds = torch.arange(6, dtype=torch.int64).reshape(2, 3)
    M0 = torch.tensor([[1.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    params = native.kernel_params(task, human, policy, 0.9, torch.float64)
    T = task.params.max_steps
    _, steps, _, paths = native.run_kernel(pos0, target, seeds, M0, params, 3, T, record=3)
    assert paths is not None and paths.shape == (3, T + 1, 2)
    assert int(steps[0]) == 0
    torch.testing.assert_close(paths[0], pos0[0].expand(T + 1, 2), rtol=0, atol=0)
    for k in (1, 2):  # held at the last position each trial reached
        last = int(steps[k])
        assert 0 < last < T
        torch.testing.assert_close(paths[k, last:], paths[k, last].expand(T + 1 - last, 2), rtol=0, atol=0)
        assert (paths[k, 1 : last + 1] != paths[k, :last]).any(-1).all()  # it moved at every step


def test_the_cache_key_changes_with_the_flags(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("TORCHCOADAPT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.setattr(native, "_LOAD_FAILED", None)
    native.load()
    first = {p.name for p in tmp_path.glob("rollout-*.so")}
    monkeypatch.setattr(native, "FLAG_SETS", tuple(replace_flags(f) for f in native.FLAG_SETS))
    monkeypatch.setattr(native, "_LIB", None)
    native.load()
    assert len(first) == 1 and len({p.name for p in tmp_path.glob("rollout-*.so")} - first) == 1


def replace_flags(flags: tuple[str, ...]) -> tuple[str, ...]:
    return tuple("-O2" if f == "-O3" else f for f in flags)


def test_the_first_build_says_so_in_one_log_line_and_a_cached_kernel_says_nothing(
    monkeypatch, tmp_path, caplog
) -> None:
    built = native.load()._name  # this machine's kernel, built or cached already
    monkeypatch.setenv("TORCHCOADAPT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.setattr(native, "_LOAD_FAILED", None)
    monkeypatch.setattr(native, "_build", lambda cc, flags, target: shutil.copyfile(built, target) and None)
    with caplog.at_level(logging.INFO, logger="torchcoadapt.engines.native"):
        native.load()
        assert caplog.text.count("building the native kernel (once") == 1
        caplog.clear()
        monkeypatch.setattr(native, "_LIB", None)
        native.load()  # from the cache: no build, no message
    assert "building" not in caplog.text and len(list(tmp_path.glob("rollout-*.so"))) == 1
