"""The policy's exploration noise: a counter-based generator, the same in every engine.

Each trial gets two 32-bit seed words ``(s_a, s_b)`` drawn once per update from the run's
``torch.Generator`` (:func:`trial_seeds`); its noise at step ``t`` is then a pure function of
``(s_a, s_b, t)``, with no state between draws::

    c_k  = h(2 t + k + 1)                          k = 0, 1 (one word per uniform)
    b_k  = h(s_b xor h(s_a xor c_k))               the 32 random bits of uniform k
    u_1  = (2 (b_0 >> 9) + 1) 2^-24                in (0, 1): never 0, so log u_1 is finite
    u_2  = (b_1 >> 8) 2^-24                        in [0, 1)
    eps  = sqrt(-2 ln u_1) (cos 2 pi u_2, sin 2 pi u_2)     Box-Muller: eps ~ N(0, I)

``h`` is a 32-bit integer hash (:func:`hash32`: xor-shift-multiply, two rounds). Both uniforms
are multiples of ``2^-24``, exact in float32 and float64, so runs of either dtype share them;
the Box-Muller step is computed in the run's dtype.

Why counter-based: a draw depends on which trial and which step it is for, not on how many
draws came before. A kernel can therefore make the noise where it uses it, in parallel and
in any order (a compacted batch, a trial simulated to its end before the next one starts), and
every engine (``eager``, ``compiled``, ``native``, ``generic``) still simulates the same trials.
The integer arithmetic is exact everywhere; ``log``, ``cos`` and ``sin`` differ between math
libraries by a few units in the last place, which is why engines agree to a stated tolerance
rather than bit for bit (tests/test_engines.py).

Everything here works on int64 tensors holding values in ``[0, 2^32)``; products of such a
value with the hash's constants (both below ``2^31``) stay below ``2^63``, so nothing overflows.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

MASK32 = 0xFFFFFFFF
MUL1 = 0x21F0AAAD
MUL2 = 0x735A2D97
"""The hash's multipliers (both < 2^31): the two-round xor-shift-multiply hash with shifts
16, 15, 15 from C. Wellons' hash-prospector search, a low-bias 32-bit permutation."""

TWO_PI = 2 * math.pi


def hash32(x: Tensor | int) -> Tensor | int:
    """``h(x)`` for 32-bit words held in int64 (a tensor, or a Python int)::

    x ^= x >> 16;  x = (x * 0x21f0aaad) mod 2^32;  x ^= x >> 15;
    x = (x * 0x735a2d97) mod 2^32;  x ^= x >> 15
    """
    x = x ^ (x >> 16)
    x = (x * MUL1) & MASK32
    x = x ^ (x >> 15)
    x = (x * MUL2) & MASK32
    return x ^ (x >> 15)


def step_words(t: int) -> tuple[int, int]:
    """``(c_0, c_1)`` of step ``t``: the words that make its two uniforms."""
    return int(hash32(2 * t + 1)), int(hash32(2 * t + 2))


def trial_seeds(generator: torch.Generator, shape: tuple[int, ...], device: torch.device) -> Tensor:
    """Two seed words per trial, ``(2, *shape)`` int64 in ``[0, 2^32)``: one draw from ``generator``."""
    return torch.randint(0, 2**32, (2, *shape), generator=generator, device=device, dtype=torch.int64)


def step_words_of(t0: int, K: int, device: torch.device) -> Tensor:
    """:func:`step_words` of steps ``t0 .. t0 + K - 1`` as a (K, 2) int64 tensor (for compiled blocks)."""
    return torch.tensor([step_words(t) for t in range(t0, t0 + K)], dtype=torch.int64, device=device)


def uniforms(
    s_a: Tensor, s_b: Tensor, t: int | Tensor, dtype: torch.dtype, words: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``(u_1, u_2)`` of step ``t`` for seeds ``s_a, s_b`` (same shape): u_1 in (0, 1), u_2 in [0, 1).

    ``t`` is an int or an int64 tensor broadcastable to the seeds (each trial its own step);
    ``words``: the step's ``(c_0, c_1)`` already made (a (2,) tensor, or (2, K, 1) for K steps
    at once, giving (K, *shape)), in place of ``t``.
    """
    if words is not None:
        c0, c1 = words[0], words[1]
    elif isinstance(t, int):
        c0, c1 = step_words(t)
    else:
        c0, c1 = hash32(2 * t + 1), hash32(2 * t + 2)
    b0 = hash32(s_b ^ hash32(s_a ^ c0))
    b1 = hash32(s_b ^ hash32(s_a ^ c1))
    u1 = ((b0 >> 9) * 2 + 1).to(dtype) * 2.0**-24
    u2 = (b1 >> 8).to(dtype) * 2.0**-24
    return u1, u2


def gaussian(
    s_a: Tensor, s_b: Tensor, t: int | Tensor, dtype: torch.dtype, words: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``eps_t = (eps_x, eps_y)`` ~ N(0, I) of step ``t``, each shaped as the seeds, in ``dtype``.

    Box-Muller on :func:`uniforms`: ``sqrt(-2 ln u_1) (cos 2 pi u_2, sin 2 pi u_2)``.
    """
    u1, u2 = uniforms(s_a, s_b, t, dtype, words)
    radius = torch.sqrt(-2.0 * torch.log(u1))
    angle = TWO_PI * u2
    return radius * torch.cos(angle), radius * torch.sin(angle)


def gaussian_pairs(seeds: Tensor, t: int, dtype: torch.dtype) -> Tensor:
    """:func:`gaussian` of seeds ``(2, *shape)`` stacked last: ``(*shape, 2)``, the noise a policy adds."""
    eps_x, eps_y = gaussian(seeds[0], seeds[1], t, dtype)
    return torch.stack([eps_x, eps_y], -1)
