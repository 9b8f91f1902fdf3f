"""The Kalman filter's likelihood and gradient in C (fit/native_src/kalman.c), when a compiler is here.

The torch filter (:func:`torchcoadapt.fit.kalman._filter`) is a sequential loop of tiny
operations over the trials, and autograd records every one of them: about 0.1 s for 16 rows of
500 trials, forward and backward. The C kernel runs the same recursion, in the same order of
operations, and carries the derivatives of each row's states and covariances with respect to its
7 parameters along (forward mode), so that one pass gives the log-likelihood and its gradient, in
about a millisecond. :class:`KalmanFunction` makes it an autograd function (its backward is the
gradient the pass already made; it is not differentiable twice: :func:`torchcoadapt.fit.fitting.hessians`
differentiates its gradient numerically).

Built on first use with the machine's C compiler (``$CC``, else ``cc``, ``gcc``, ``clang``) into
the native engine's kernel cache (:func:`torchcoadapt.engines.native.kernel_dir`: the user's own,
else a private directory), keyed by the source and the flags, written atomically; a cached file is
loaded only if it is the user's own and not writable by others. Without a compiler
:func:`available` is False and the fit uses the torch filter (same likelihood, slower).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import tempfile
from pathlib import Path

import torch
from torch import Tensor

from torchcoadapt.engines.native import compile_library, compilers, kernel_dir, trusted

SOURCE = Path(__file__).with_name("native_src") / "kalman.c"
FLAGS = ("-O2", "-shared", "-fPIC", "-fno-math-errno", "-ffp-contract=off")
"""IEEE arithmetic, no fused multiply-add: the kernel rounds as the torch filter does."""
ABI = 1

_LIB: ctypes.CDLL | None = None
_FAILED: str | None = None


def _build(compiler: str, target: Path) -> str | None:
    """Compile into ``target`` atomically; None on success, else the compiler's last line."""
    return compile_library(compiler, [*FLAGS, str(SOURCE), "-o", "{out}", "-lm"], target)


def _open(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.tca_fit_abi.restype = ctypes.c_int64
    if lib.tca_fit_abi() != ABI:
        raise OSError(f"{path} is a kernel of another version")
    fn = lib.tca_fit_kalman2
    fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int64] * 2 + [ctypes.c_void_p] * 11
    return lib


def load() -> ctypes.CDLL | None:
    """The kernel (built on first use), or None where it cannot be built or loaded (see :data:`_FAILED`)."""
    global _LIB, _FAILED
    if _LIB is not None or _FAILED is not None:
        return _LIB
    complaints = []
    for compiler in compilers():
        ident = hashlib.sha256(SOURCE.read_bytes() + repr((compiler, FLAGS)).encode()).hexdigest()[:16]
        target = kernel_dir() / f"fit-kalman-{ident}.so"
        if target.exists() and not trusted(target):  # someone else's file: never loaded
            target = Path(tempfile.mkdtemp(prefix="torchcoadapt-fit-")) / target.name
        if not target.exists() and (why := _build(compiler, target)) is not None:
            complaints.append(f"{Path(compiler).name}: {why}")
            continue
        try:
            _LIB = _open(target)
            return _LIB
        except (OSError, AttributeError) as err:
            complaints.append(f"{target}: {err}")
            target.unlink(missing_ok=True)
    _FAILED = "; ".join(complaints) or "no C compiler found (set CC)"
    return None


def unavailable_reason() -> str | None:
    """Why the C filter is not used here (None: it is)."""
    if os.environ.get("TORCHCOADAPT_FIT_TORCH"):
        return "TORCHCOADAPT_FIT_TORCH is set"
    return None if load() is not None else _FAILED


def available() -> bool:
    """Whether the C filter builds and loads here (and ``TORCHCOADAPT_FIT_TORCH`` is not set)."""
    return not os.environ.get("TORCHCOADAPT_FIT_TORCH") and load() is not None


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


def run(
    a: Tensor, b: Tensor, q: Tensor, r: Tensor, y: Tensor, e: Tensor, m: Tensor, *, predictions: bool = False
) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
    """The filter on float64 CPU tensors: ``a, b, q`` (S, 2), ``r`` (S,), ``y, e, m`` (N, S).
    Returns the log-likelihood (S,), its gradient (S, 7) with respect to
    ``(a_f, a_s, b_f, b_s, q_f, q_s, r)``, and, with ``predictions``, the one-step predictions and
    their variances (N, S)."""
    lib = load()
    assert lib is not None
    args = [t.detach().to("cpu", torch.float64).contiguous() for t in (a, b, q, r, y, e, m)]
    N, S = args[4].shape
    ll = torch.empty(S, dtype=torch.float64)
    grad = torch.empty(S, 7, dtype=torch.float64)
    mean = torch.empty(N, S, dtype=torch.float64) if predictions else None
    var = torch.empty(N, S, dtype=torch.float64) if predictions else None
    outs = [ll, grad, mean, var]
    lib.tca_fit_kalman2(S, N, *(_ptr(t) for t in args), *(None if t is None else _ptr(t) for t in outs))
    return ll, grad, mean, var


class KalmanFunction(torch.autograd.Function):
    """The log-likelihood (S,) of :func:`run` as an autograd function of ``a, b, q, r``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, a: Tensor, b: Tensor, q: Tensor, r: Tensor, y: Tensor, e: Tensor, m: Tensor
    ) -> Tensor:
        ll, grad, _, _ = run(a, b, q, r, y, e, m)
        ctx.save_for_backward(grad)
        return ll.to(a.device)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        d = grad.to(g.device) * g[:, None]
        return d[:, 0:2], d[:, 2:4], d[:, 4:6], d[:, 6], None, None, None
