"""L-BFGS with a parallel step-size ladder: a fixed-trip minimiser for tiny problems.

    ladder_lbfgs(fun, x0, steps, memory=6, n_ladder=8) -> (x_best, f_best)

Each iteration forms the L-BFGS direction ``d`` (two-loop recursion over the last
``memory`` accepted pairs, scaled by ``s.y / y.y``; steepest descent of unit length
before the first pair) and evaluates ``fun`` and its gradient at ``x + t a_j d`` for the
whole ladder ``a_j = 2, 1, 1/2, ..., 2^(2 - n_ladder)`` at once (vmapped). The lowest
value is accepted if it is below the current one (monotone descent; the pair enters the
memory when ``s.y > 0``). When no rung improves, the point is kept, the memory cleared
and the scale ``t`` multiplied by ``2^(1 - n_ladder)``, so the next ladder (steepest
descent) starts at the last one's bottom rung and goes on below it; a success resets
``t`` to 1.

Why: a line search is a ``while_loop`` whose trip count differs from start to start;
vmapped over many starts it runs to the slowest one, and on XLA:CPU its body (several
conds, each computed on both sides under vmap) costs more than the function itself for
the GP-EI acquisition (a few hundred flops per point). Here every iteration is the same
handful of batched ops, so ``jax.lax.scan`` over ``steps`` runs them back to back.
A non-finite value counts as +inf (never accepted) and a non-finite gradient as 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _two_loop(g, s_hist, y_hist, rho, gamma):
    """-H g for the L-BFGS inverse Hessian H (rows newest first; rho = 0 rows unused)."""
    q = g
    alphas = []
    for i in range(s_hist.shape[0]):
        a = rho[i] * jnp.dot(s_hist[i], q)
        q = q - a * y_hist[i]
        alphas.append(a)
    r = gamma * q
    for i in reversed(range(s_hist.shape[0])):
        b = rho[i] * jnp.dot(y_hist[i], r)
        r = r + s_hist[i] * (alphas[i] - b)
    return -r


def ladder_lbfgs(fun, x0, steps: int, memory: int = 6, n_ladder: int = 8, mask=None):
    """Minimise ``fun`` ((n,) -> ()) from ``x0`` in ``steps`` iterations.

    Args:
      fun: scalar function of an (n,) array, differentiable.
      x0: (n,) start.
      steps: iterations (static); each costs ``n_ladder`` value-and-gradient evaluations
        in one batch.
      memory: L-BFGS pairs kept.
      n_ladder: step sizes tried per iteration.
      mask: optional (n,) 0/1 array: coordinates with 0 are held at ``x0``.
    Returns:
      (x, f): the best point found (never worse than ``x0``) and its value.
    """
    if steps < 0 or memory < 1 or n_ladder < 1:
        raise ValueError("need steps >= 0, memory >= 1 and n_ladder >= 1")
    dtype = x0.dtype
    mask = jnp.ones_like(x0) if mask is None else jnp.asarray(mask, dtype)
    ladder = 2.0 ** (1.0 - jnp.arange(n_ladder, dtype=dtype))

    def value_and_grad(x):
        f, g = jax.value_and_grad(fun)(x)
        f = jnp.where(jnp.isfinite(f), f, jnp.inf)
        return f, jnp.where(jnp.isfinite(g), g, 0.0) * mask

    f0, g0 = value_and_grad(x0)
    n = x0.shape[0]
    zeros = jnp.zeros((memory, n), dtype)
    init = (x0, f0, g0, zeros, zeros, jnp.zeros((memory,), dtype),
            jnp.ones((), dtype), jnp.ones((), dtype))

    def body(carry, _):
        x, f, g, s_hist, y_hist, rho, gamma, scale = carry
        have_pairs = rho[0] > 0
        gnorm = jnp.sqrt(jnp.dot(g, g))
        d_sd = -g / jnp.maximum(gnorm, jnp.finfo(dtype).tiny)
        d_qn = _two_loop(g, s_hist, y_hist, rho, gamma)
        # not a descent direction (rounding, a bad pair): fall back to steepest descent
        d = jnp.where(have_pairs & (jnp.dot(d_qn, g) < 0), d_qn, d_sd) * mask
        xs = x[None, :] + (scale * ladder)[:, None] * d[None, :]
        fs, gs = jax.vmap(value_and_grad)(xs)
        j = jnp.argmin(fs)
        ok = fs[j] < f
        x_new, f_new, g_new = xs[j], fs[j], gs[j]
        s, y = x_new - x, g_new - g
        sy = jnp.dot(s, y)
        push = ok & (sy > 1e-12 * jnp.sqrt(jnp.dot(s, s) * jnp.dot(y, y)))
        s_hist = jnp.where(push, jnp.roll(s_hist, 1, axis=0).at[0].set(s), s_hist)
        y_hist = jnp.where(push, jnp.roll(y_hist, 1, axis=0).at[0].set(y), y_hist)
        rho = jnp.where(push, jnp.roll(rho, 1).at[0].set(1.0 / jnp.where(push, sy, 1.0)),
                        rho)
        gamma = jnp.where(push, sy / jnp.where(push, jnp.dot(y, y), 1.0), gamma)
        # failure: forget the curvature, continue the ladder below its last rung
        rho = jnp.where(ok, rho, 0.0)
        scale = jnp.where(ok, 1.0, scale * ladder[-1] / 2.0)
        gamma = jnp.where(ok, gamma, 1.0)
        x = jnp.where(ok, x_new, x)
        f = jnp.where(ok, f_new, f)
        g = jnp.where(ok, g_new, g)
        return (x, f, g, s_hist, y_hist, rho, gamma, scale), None

    (x, f, *_), _ = jax.lax.scan(body, init, None, length=steps)
    return x, f
