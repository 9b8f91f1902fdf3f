"""``train.engine=native``: the fused rollout as a C kernel (torchcoadapt/engines/native_src/), CPU only.

What it changes against ``engine=compiled`` (:mod:`torchcoadapt.engines.fused`): each trial is simulated
from its first step to its last before its lane takes the next trial (``W = 16`` lanes stepped
together in SIMD), so no step is spent on an ended trial, nothing is compacted and the host
checks nothing; the noise is the counter-based noise of :mod:`torchcoadapt.model.noise`, made inside
the loop. The batch is split into chunks of trials that :func:`kernel_threads` threads take in
turn (OpenMP's dynamic schedule; without OpenMP, one range per Python thread: ctypes releases
the GIL). The kernel returns the sums of
:data:`torchcoadapt.engines.fused.CARRY`; the scores follow from them as in the fused engines
(:func:`torchcoadapt.model.scores.coefficient_scores`, coefficients by autograd).

Same trials as every other engine: the same seeds, the same integer noise; its ``log``, ``sin``
and ``cos`` come from the C library (glibc's vector variants where present), within a few units
in the last place of torch's, which is why the engines agree to a stated tolerance
(tests/test_native.py).

The kernel is compiled on first use with the machine's C compiler (``$CC``, else ``cc``, ``gcc``,
``clang``) into a cache keyed by the source and the flags (``$TORCHCOADAPT_CACHE``, else
``~/.cache/torchcoadapt``), written atomically so that concurrent runs can share it, and keyed by
the CPU too (``-march=native``). A cached kernel is loaded only from a directory and a file that
are the user's own and not group- or world-writable (:func:`kernel_dir`); otherwise it is rebuilt
in a private directory. Without a compiler the run uses ``engine=eager`` instead, with
one warning; see :func:`native_or_fallback` for recorded paths and other devices.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import itertools
import logging
import os
import platform
import shutil
import stat
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from torchcoadapt.engines.fused import step_constants
from torchcoadapt.engines.result import Rollout, assemble
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.human_models import kernel_fields
from torchcoadapt.model.humans import Human
from torchcoadapt.model.noise import trial_seeds
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.scores import coefficient_scores, mean_and_coefficients
from torchcoadapt.model.task import ReachTask

log = logging.getLogger("torchcoadapt.engines.native")

SOURCE_DIR = Path(__file__).with_name("native_src")
SOURCES = ("rollout.c", "kernel.h", "person.h")
ABI_VERSION = 8
OUTPUTS = (
    "ret", "reward_sum", "path_length", "see_x", "see_y", "sex_xx", "sex_xy", "sex_yx",
    "sex_yy", "sxx_xx", "sxx_xy", "sxx_yx", "sxx_yy", "a0x", "a0y", "d0", "dist",
)  # fmt: skip
"""The kernel's per-trial results, the rows of its ``(len(OUTPUTS), B)`` output: the sums of
:data:`torchcoadapt.engines.fused.CARRY` (``sxx`` written out in full, so that the statistics are views
of the rows), the first action, and the distance to the target at the start and the end."""

HUMAN_FIELDS = kernel_fields()
"""A pair's human in the person's-clock kernel (native_src/person.h): the columns of its
``(P, len(HUMAN_FIELDS))`` table, the parameters and then the state it updates, derived from the
humans' parameter dataclasses (:func:`~torchcoadapt.model.human_models.kernel_fields`)."""

PARALLEL_MIN = 4096
"""Batches smaller than this run in the calling thread: below it, starting threads costs more
than it saves."""

_VECTOR_MATH = [
    "-DTCA_VECTOR_MATH",
    *(f"-fno-builtin-{f}" for f in ("log", "logf", "sin", "sinf", "cos", "cosf")),
]
FLAG_SETS: tuple[tuple[str, ...], ...] = (
    # OpenMP threads, vectorised lanes with glibc's SIMD log/sin/cos (x86-64 Linux)
    ("-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp", *_VECTOR_MATH, "-lmvec", "-lm"),
    # OpenMP threads, vectorised lanes, scalar math (other C libraries)
    ("-O3", "-march=native", "-fopenmp", "-lm"),
    # no OpenMP (threads from Python instead), no -march=native
    ("-O3", "-lm"),
)
"""Compiler flags, tried in order; every set keeps IEEE arithmetic (no -ffast-math: the kernel
rounds as torch does) and never contracts ``a * b + c`` into one rounding."""
COMMON_FLAGS = ("-shared", "-fPIC", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off")

_LIB: ctypes.CDLL | None = None
_LOAD_FAILED: str | None = None
_POOL: ThreadPoolExecutor | None = None


class NativeUnavailableError(RuntimeError):
    """The kernel could not be built or loaded here; the message says why."""


def cache_dir() -> Path:
    """Where built kernels are kept: ``$TORCHCOADAPT_CACHE``, else ``$XDG_CACHE_HOME/torchcoadapt``."""
    if env := os.environ.get("TORCHCOADAPT_CACHE"):
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchcoadapt"


def trusted(path: Path) -> bool:
    """Whether ``path`` is this user's own and no one else can write it: owned by the user, not a
    symlink, not group- or world-writable. A kernel is only loaded from such a file in such a
    directory, since loading a shared library runs its code."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    owner_ok = not hasattr(os, "getuid") or st.st_uid == os.getuid()
    return owner_ok and not stat.S_ISLNK(st.st_mode) and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


_PRIVATE: Path | None = None


def _private_dir() -> Path:
    """A directory of this process alone (mode 0700), for kernels when the cache is not trusted."""
    global _PRIVATE
    if _PRIVATE is None:
        _PRIVATE = Path(tempfile.mkdtemp(prefix="torchcoadapt-kernel-"))
    return _PRIVATE


def kernel_dir() -> Path:
    """:func:`cache_dir` when it is the user's own and not writable by others, else a private
    directory (the kernel is then rebuilt for this process, with a warning)."""
    base = cache_dir()
    with contextlib.suppress(OSError):  # an uncreatable cache is not trusted below
        base.mkdir(parents=True, exist_ok=True, mode=0o700)
    if trusted(base):
        return base
    log.warning(
        "the kernel cache %s is not this user's own or is writable by others; building the "
        "kernel in a private directory instead",
        base,
    )
    return _private_dir()


def compilers() -> list[str]:
    """The C compilers to try: ``$CC``, else cc, gcc and clang where found."""
    names = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    return [path for name in names if (path := shutil.which(name))]


def compile_library(compiler: str, cmd: list[str], target: Path) -> str | None:
    """Run ``compiler`` with ``cmd`` (its arguments, writing ``-o`` to a temporary file named by
    ``{out}``) and move the library into ``target`` atomically, readable and not group-writable;
    None on success, else the compiler's last line. The native engine's kernel and the fit's
    filter are built by it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        done = subprocess.run(
            [compiler, *(tmp if a == "{out}" else a for a in cmd)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if done.returncode != 0:
            said = (done.stderr or done.stdout).strip().splitlines()
            return said[-1] if said else f"exit status {done.returncode}"
        os.chmod(tmp, 0o755)  # whatever the umask: a group-writable kernel would not be trusted
        os.replace(tmp, target)
        return None
    except (OSError, subprocess.SubprocessError) as err:
        return f"{type(err).__name__}: {err}"
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _build(compiler: str, flags: tuple[str, ...], target: Path) -> str | None:
    """Compile the kernel into ``target`` (atomically); None on success, else the compiler's complaint."""
    links = [f for f in flags if f.startswith("-l")]
    cmd = [*COMMON_FLAGS, *(f for f in flags if not f.startswith("-l"))]
    return compile_library(compiler, [*cmd, str(SOURCE_DIR / "rollout.c"), "-o", "{out}", *links], target)


def _open(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    if lib.tca_abi_version() != ABI_VERSION or lib.tca_outputs() != len(OUTPUTS):
        raise NativeUnavailableError(f"{path} is a kernel of another version")
    tail = (
        [ctypes.c_void_p] * 5
        + [ctypes.c_int64]
        + [ctypes.c_void_p] * 2
        + [ctypes.c_int64]
        + [ctypes.c_void_p] * 2
        + [ctypes.c_int64, ctypes.c_void_p]
    )
    if lib.tca_human_fields() != len(HUMAN_FIELDS):
        raise NativeUnavailableError(f"{path} is a kernel of another version")
    person = (
        [ctypes.c_void_p] * 6
        + [ctypes.c_int64] * 3
        + [ctypes.c_void_p] * 3
        + [ctypes.c_int64]
        + [ctypes.c_void_p] * 2
        + [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
    )
    for dtype in ("f64", "f32"):
        fn = getattr(lib, f"tca_person_{dtype}")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int64] * 4 + person
        fn = getattr(lib, f"tca_person_all_{dtype}")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, *person]
        fn = getattr(lib, f"tca_rollout_{dtype}")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int64] * 4 + tail
        fn = getattr(lib, f"tca_rollout_all_{dtype}")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, *tail]
    return lib


def load() -> ctypes.CDLL:
    """The kernel, built on first use (then cached); :class:`NativeUnavailableError` if it cannot be."""
    global _LIB, _LOAD_FAILED
    if _LIB is not None:
        return _LIB
    if _LOAD_FAILED is not None:
        raise NativeUnavailableError(_LOAD_FAILED)
    source = b"".join((SOURCE_DIR / name).read_bytes() for name in SOURCES)
    complaints: list[str] = []
    announced = False
    found = compilers()
    directory = kernel_dir() if found else cache_dir()
    for compiler in found:
        for flags in FLAG_SETS:
            ident = repr((compiler, COMMON_FLAGS, flags, _cpu_signature())).encode()
            target = directory / f"rollout-{hashlib.sha256(source + ident).hexdigest()[:16]}.so"
            if target.exists() and not trusted(target):  # someone else's file: never loaded
                log.warning("%s is not this user's own or is writable by others; rebuilding", target)
                target = _private_dir() / target.name
            for attempt in range(2):  # a cached file that does not load is rebuilt once
                if not target.exists() and not announced:  # a first run would otherwise wait silently
                    log.info("building the native kernel (once, cached in %s) ...", cache_dir())
                    announced = True
                if not target.exists() and (why := _build(compiler, flags, target)) is not None:
                    complaints.append(f"{Path(compiler).name} {' '.join(flags[:3])}: {why}")
                    break
                try:
                    _LIB = _open(target)
                    log.debug("native kernel %s (%s %s)", target, compiler, " ".join(flags))
                    return _LIB
                except (OSError, AttributeError, NativeUnavailableError) as err:
                    complaints.append(f"{target}: {err}")
                    if attempt == 0:
                        target.unlink(missing_ok=True)
    _LOAD_FAILED = "no C compiler found (set CC)" if not found else "; ".join(complaints[-3:])
    raise NativeUnavailableError(_LOAD_FAILED)


def _cpu_signature() -> str:
    """What ``-march=native`` depends on: the machine and its CPU's feature flags (Linux), so that a
    cache shared between different machines never hands one a kernel built for another."""
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line
                break
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()} {hashlib.sha256(flags.encode()).hexdigest()[:16]}"


def available() -> bool:
    """Whether the kernel builds and loads on this machine."""
    try:
        load()
        return True
    except NativeUnavailableError:
        return False


def native_or_fallback(device: torch.device) -> tuple[str, str | None]:
    """The engine a ``native`` rollout runs as, and why when it is not ``native``.

    A device other than the CPU runs ``compiled`` (the fused loop, in kernels for that device).
    Without a kernel (no C compiler) every rollout runs ``eager``. All of them simulate the same
    trials.
    """
    if device.type != "cpu":
        return "compiled", f"train.engine=native runs on the CPU only; running compiled on {device}"
    try:
        load()
    except NativeUnavailableError as err:
        return "eager", f"the native kernel is not available ({err}); running eager instead"
    return "native", None


def kernel_threads() -> int:
    """Threads for the kernel: ``$TORCHCOADAPT_THREADS``, else one per core this process may use
    (its CPU affinity). They take chunks of trials dynamically, so a core that another process
    keeps busy holds nobody up (torch itself runs on one thread: torchcoadapt/run/threads.py)."""
    env = os.environ.get("TORCHCOADAPT_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _pool(threads: int) -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None or _POOL._max_workers < threads:  # grown, never shrunk
        _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="torchcoadapt-native")
    return _POOL


def _cpu(t: Tensor, dtype: torch.dtype) -> Tensor:
    """``t`` as the kernels read it: a contiguous CPU tensor of ``dtype``, without a gradient (``t``
    itself when it is one already: a tensor call costs microseconds, and an update makes dozens)."""
    if t.device.type == "cpu" and t.dtype == dtype and not t.requires_grad and t.is_contiguous():
        return t
    return t.detach().to("cpu", dtype).contiguous()


@functools.cache
def _no_coefficients(dtype: torch.dtype) -> Tensor:
    """What the kernels read as the coefficients when no step sums are kept (never written)."""
    return torch.zeros(1, dtype=dtype)


def kernel_params(
    task: ReachTask, human: Human, policy: torch.nn.Module, gamma: float, dtype: torch.dtype
) -> Tensor:
    """The kernels' ``params`` (14,) in ``dtype``: the twist (4), the policy's sigma (2), the step's
    constants (v_max, dt, lo, hi, target_radius, gamma), the dtype's smallest normal number, and
    the error clamp (1 or 0; read by the person's kernel only: the chooser never sends a clamped
    task to the batch kernel, :data:`~torchcoadapt.engines.chooser.HONOURS`)."""
    return torch.tensor(
        [
            *task.twist.reshape(4).tolist(),
            *policy.get_buffer("sigma").tolist(),
            *step_constants(task, human, gamma),  # v_max, dt, lo, hi, target_radius, gamma
            torch.finfo(dtype).tiny,
            float(bool(task.params.clamp)),
        ],
        dtype=dtype,
    )


@dataclass
class _Buffers:
    """What both kernels write: ``out``, ``steps``, and optionally G(PO)MDP's step table and the
    recorded paths, with the coefficients they read (see :func:`run_kernel`)."""

    out: Tensor
    steps: Tensor
    D: int
    coef: Tensor
    table: Tensor | None
    paths: Tensor | None

    @classmethod
    def make(
        cls,
        lib: ctypes.CDLL,
        B: int,
        P: int,
        dtype: torch.dtype,
        max_steps: int,
        coef: Tensor | None,
        record: int,
    ) -> _Buffers:
        D = 0 if coef is None else coef.shape[1]
        if lib.tca_max_params() < D:
            raise NativeUnavailableError(
                f"the kernel keeps step sums for at most {lib.tca_max_params()} parameters"
            )
        return cls(
            out=torch.empty(len(OUTPUTS), B, dtype=dtype),
            steps=torch.empty(B, dtype=torch.int64),
            D=D,
            coef=_cpu(coef, dtype) if coef is not None else _no_coefficients(dtype),
            table=torch.zeros(P, max_steps, 1 + 6 * D, dtype=dtype) if D else None,
            paths=torch.empty(record, max_steps + 1, 2, dtype=dtype) if record else None,  # all written
        )

    def pointers(self, record: int) -> tuple[int, ...]:
        """The results' arguments of the kernels, after ``max_steps`` (and the human's, for the person's)."""
        table = 0 if self.table is None else self.table.data_ptr()
        paths = 0 if self.paths is None else self.paths.data_ptr()
        return (
            self.out.data_ptr(),
            self.steps.data_ptr(),
            self.D,
            self.coef.data_ptr(),
            table,
            record,
            paths,
        )


def run_kernel(
    pos0: Tensor,
    target: Tensor,
    seeds: Tensor,
    M0: Tensor,
    params: Tensor,
    N: int,
    max_steps: int,
    coef: Tensor | None = None,
    record: int = 0,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """The kernel on ``B`` flat trials: ``pos0, target`` (B, 2), ``seeds`` (2, B) int64, ``M0`` (P, 4),
    ``params`` (13,) or more: twist (4), sigma (2), v_max, dt, lo, hi, target_radius, gamma, tiny
    (:func:`kernel_params`; the batch kernel reads no further);
    ``coef`` (P, D, 4): the score coefficients for G(PO)MDP's step sums (None: none kept).

    ``record``: the first trials (learner 0's) whose positions are kept.

    Returns ``out`` (len(OUTPUTS), B) in the dtype of ``pos0``, ``steps`` (B,) int64, with
    ``coef`` the step table (P, max_steps, 1 + 6 D) (see native_src/kernel.h), and with ``record``
    the positions (record, max_steps + 1, 2), each held at its last one after its trial's end.
    """
    lib = load()
    dtype = pos0.dtype
    suffix = {torch.float64: "f64", torch.float32: "f32"}[dtype]
    args = [_cpu(t, dtype) for t in (pos0, target)]
    seeds = _cpu(seeds, torch.int64)
    M0, params = _cpu(M0, dtype), _cpu(params, dtype)
    B = args[0].shape[0]
    P = M0.shape[0]
    buf = _Buffers.make(lib, B, P, dtype, max_steps, coef, record)
    D = buf.D
    ptrs = [t.data_ptr() for t in (*args, seeds, M0, params)]
    results = (max_steps, *buf.pointers(record))
    # With step sums a thread takes whole learners (its rows are its own): no more threads than learners.
    threads = max(1, min(kernel_threads(), B // PARALLEL_MIN, P if D else B))
    if lib.tca_openmp():  # the threads of the OpenMP runtime torch uses
        codes = [getattr(lib, f"tca_rollout_all_{suffix}")(B, N, threads, *ptrs, *results)]
    else:  # ranges of trials in Python threads (ctypes releases the GIL)
        fn = getattr(lib, f"tca_rollout_{suffix}")
        bounds = [(N * (P * k // threads) if D else B * k // threads) for k in range(threads + 1)]
        chunks = list(itertools.pairwise(bounds))
        if threads == 1:
            codes = [fn(B, N, 0, B, *ptrs, *results)]
        else:
            codes = list(_pool(threads).map(lambda c: fn(B, N, *c, *ptrs, *results), chunks))
    if any(codes):
        raise RuntimeError(f"the native kernel failed (codes {codes})")
    return buf.out, buf.steps, buf.table, buf.paths


def run_person_kernel(
    pos0: Tensor,
    target: Tensor,
    seeds: Tensor,
    hseeds: Tensor | None,
    M0: Tensor,
    params: Tensor,
    human: Tensor,
    kind: int,
    noise: int,
    N: int,
    max_steps: int,
    coef: Tensor | None = None,
    record: int = 0,
    comp: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """The person's-clock kernel (native_src/person.h): each pair's ``N`` trials in turn, its human
    learning after every one. ``pos0, target`` (B, 2) pair-major (``i = p N + k``), ``seeds`` and
    ``hseeds`` (2, B) int64 (the policy's and the human's noise; ``hseeds`` None when ``noise`` is
    0), ``M0`` (P, 4), ``params`` (14,) as :func:`kernel_params` (its last entry: the error clamp);
    ``human`` (P, len(HUMAN_FIELDS)) in the kernel's dtype, its state columns updated in place;
    ``kind`` 0 (no learning), 1 (adaptive), 2 (pg); ``noise`` bits 1 planning, 2 execution, 4
    speed, 8 exploration; ``comp`` (B,) a contiguous CPU tensor of the trials' dtype that receives
    each trial's compensation as the trial met it (radians), or None.

    Returns what :func:`run_kernel` returns, for these trials.
    """
    lib = load()
    dtype = pos0.dtype
    suffix = {torch.float64: "f64", torch.float32: "f32"}[dtype]
    args = [_cpu(t, dtype) for t in (pos0, target)]
    seeds = _cpu(seeds, torch.int64)
    hs = _cpu(hseeds if hseeds is not None else torch.zeros(2, 1, dtype=torch.int64), torch.int64)
    M0, params = _cpu(M0, dtype), _cpu(params, dtype)
    if human.dtype != dtype or not human.is_contiguous() or human.device.type != "cpu":
        raise ValueError("the human's table must be a contiguous CPU tensor of the trials' dtype")
    B, P = args[0].shape[0], M0.shape[0]
    buf = _Buffers.make(lib, B, P, dtype, max_steps, coef, record)
    ptrs = [t.data_ptr() for t in (*args, seeds, hs, M0, params)]
    if comp is not None and (comp.dtype != dtype or not comp.is_contiguous() or comp.numel() != B):
        raise ValueError("comp must be a contiguous CPU tensor of the trials' dtype, one entry a trial")
    comp_ptr = 0 if comp is None else comp.data_ptr()
    rest = (max_steps, kind, noise, human.data_ptr(), *buf.pointers(record), comp_ptr)
    # A pair's trials are sequential: threads take 8 pairs at a time (native_src/person.h).
    threads = max(1, min(kernel_threads(), B // PARALLEL_MIN, P // 8))
    if lib.tca_openmp():
        code = getattr(lib, f"tca_person_all_{suffix}")(P, N, threads, *ptrs, *rest)
    else:
        code = getattr(lib, f"tca_person_{suffix}")(P, N, 0, P, *ptrs, *rest)
    if code:
        raise RuntimeError(f"the native person kernel failed (code {code})")
    return buf.out, buf.steps, buf.table, buf.paths


def native_rollout(
    task: ReachTask,
    human: Human,
    policy: RotationPolicy,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    step_sums: bool = False,
    record: int = 0,
) -> Rollout:
    """:func:`~torchcoadapt.engines.generic.generic_rollout` for the ideal human and the rotation
    policy, on the CPU; ``step_sums`` keeps G(PO)MDP's per-step sums in the kernel, ``record``
    the paths of learner 0's first trials.

    The same generator draws as the other engines (the trials, then the seeds), the same trials.
    """
    P = policy.population
    B = P * N
    pos0, target = task.points(task.draw(P, N, generator))  # (P, N, 2): task.reset's trials
    human.begin(N, generator)
    dtype = pos0.dtype
    seeds = trial_seeds(generator, (B,), pos0.device)  # (2, B): as the generic loop draws them
    # M0 (P, 1, 2, 2) the actions' mean matrix; K (P, D, 4) the scores' coefficients (the step sums' too)
    M0, K = mean_and_coefficients(policy)
    p = task.params
    params = kernel_params(task, human, policy, gamma, dtype)
    coef = K.to(dtype) if step_sums else None
    record = min(record, N)  # learner 0's trials are the flat batch's first N
    out, steps, table, paths = run_kernel(
        pos0.reshape(B, 2),
        target.reshape(B, 2),
        seeds,
        M0.reshape(P, 4),
        params,
        N,
        p.max_steps,
        coef,
        record,
    )
    return kernel_batch(task, pos0, target, M0, K, out, steps, table, paths, record)


def kernel_batch(
    task: ReachTask,
    pos0: Tensor,
    target: Tensor,
    M0: Tensor,
    K: Tensor,
    out: Tensor,
    steps: Tensor,
    table: Tensor | None,
    paths: Tensor | None,
    record: int,
) -> Rollout:
    """The :class:`Rollout` of a kernel's results (:func:`run_kernel`, or the person's clock's
    :func:`run_person_kernel`): ``pos0``, ``target`` (P, N, 2), ``M0`` (P, 1, 2, 2); the scores
    from the per-trial sums and ``K`` (P, D, 4), the policy's score coefficients
    (:func:`~torchcoadapt.model.scores.coefficient_scores`)."""
    P, N = pos0.shape[:2]
    p = task.params
    if out.device != pos0.device:
        out, steps = out.to(pos0.device), steps.to(pos0.device)
    c = dict(zip(OUTPUTS, out.reshape(len(OUTPUTS), P, N).unbind(0), strict=True))  # name -> (P, N)
    steps = steps.reshape(P, N)

    def rows(first: str, k: int) -> Tensor:
        """``k`` consecutive rows from ``first`` on, as a (P, N, k) view (no copy)."""
        at = OUTPUTS.index(first)
        return out[at : at + k].reshape(k, P, N).permute(1, 2, 0)

    sex = rows("sex_xx", 4).reshape(P, N, 2, 2)  # (P, N, 2, 2): (xx, xy, yx, yy)
    psi = coefficient_scores(K, sex)  # (P, N, D): from GaussianStats' sum e x^T
    sums = None
    if table is not None:
        D = K.shape[1]
        table = table.to(pos0.device)
        # An ended trial's last c^2 and c count from its step count on: the tails, summed up over t.
        table[..., 1 + 2 * D : 1 + 4 * D] += table[..., 1 + 4 * D :].cumsum(1)
        sums = StepSums.from_table(table[..., : 1 + 4 * D], N)
    return assemble(
        psi=psi,
        ret=c["ret"],
        reward_sum=c["reward_sum"],
        steps=steps,
        start=pos0,
        target=target,
        end_distance=c["dist"],  # the kernel's last |d_t|
        start_distance=c["d0"],  # and its first
        first_action=rows("a0x", 2),  # (P, N, 2)
        path_length=c["path_length"],
        target_radius=p.target_radius,
        engine="native",
        step_sums=sums,
        # (T + 1, K, 2) up to the last step any recorded trial took, as the generic loop keeps them
        paths=None
        if paths is None
        else paths[:, : int(steps[0, :record].max()) + 1].transpose(0, 1).to(pos0.device),
        path_targets=target[0, :record].clone() if record else None,
    )
