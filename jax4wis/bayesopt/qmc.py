"""Scrambled Halton points (NumPy): the quasi-random designs and candidate sets.

Point ``i`` in dimension ``j`` (prime base ``b_j``) has the radical inverse

    h_j(i) = sum_k  pi_{j,k}(d_k(i)) * b_j^-(k+1),   i = sum_k d_k(i) b_j^k,

with an independent random permutation ``pi_{j,k}`` of the digits ``0..b_j-1`` for
every dimension and digit position (random-permutation scrambling, as
``scipy.stats.qmc.Halton(scramble=True)``). Enough digits are kept for float64
resolution, so the trailing permuted zeros converge. Scrambling removes the strong
correlations of plain Halton between dimensions with close large primes.
"""

from __future__ import annotations

import math

import numpy as np

_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73,
           79, 83, 89, 97, 101, 103, 107, 109, 113, 127, 131, 137, 139, 149, 151, 157, 163,
           167, 173, 179, 181, 191, 193, 197, 199, 211, 223, 227, 229)


def halton(n: int, d: int, seed: int, start: int = 0, stream: int = 0) -> np.ndarray:
    """(n, d) float64 scrambled Halton points in [0, 1), indices ``start .. start+n-1``.

    ``stream`` picks an independent scramble for the same ``seed`` (initial design and
    acquisition candidates use different streams).

    The same ``seed`` always gives the same permutations, so a prefix of a longer
    sequence equals the shorter one (``halton(5, d, s)[:3] == halton(3, d, s)``).
    """
    if not 1 <= d <= len(_PRIMES):
        raise ValueError(f"halton supports 1..{len(_PRIMES)} dimensions, got {d}")
    if n < 0 or start < 0:
        raise ValueError(f"need n >= 0 and start >= 0, got n={n}, start={start}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x4A1706, int(stream)]))
    idx = np.arange(start, start + n, dtype=np.int64)
    out = np.zeros((n, d))
    for j in range(d):
        b = _PRIMES[j]
        n_dig = int(math.ceil(53 / math.log2(b))) + 1
        perms = np.stack([rng.permutation(b) for _ in range(n_dig)])  # (n_dig, b)
        rest = idx.copy()
        scale = 1.0 / b
        acc = np.zeros(n)
        for k in range(n_dig):
            acc += perms[k, rest % b] * scale
            rest //= b
            scale /= b
        out[:, j] = acc
    return np.minimum(out, np.nextafter(1.0, 0.0))
