"""Fixed-step integrators as transforms: ``rk4(f, dt)`` turns ``f(x, *args) -> dx/dt``
into ``step(x, *args) -> x(t + dt)`` on any pytree state (cf. trajax.integrators)."""

import jax
import jax.numpy as jnp


def _axpy(a, dx, x):
    return jax.tree.map(lambda xi, di: xi + a * di, x, dx)


def euler(f, dt):
    """Explicit Euler step (first order; for comparisons)."""
    def step(x, *args):
        return _axpy(dt, f(x, *args), x)
    return step


def rk4(f, dt, unroll: bool = False):
    """Classical fourth-order Runge-Kutta step with the arguments held over the step.

    By default the four stages are one loop (``lax.fori_loop``) over a single call of
    ``f``, as diffrax's Runge-Kutta solvers scan over their stages: ``f`` then appears
    once in the compiled program instead of four times, so the program is smaller,
    compiles faster and runs faster (docs/performance.md). ``unroll=True`` writes the
    four calls out; the two differ by rounding only (the stage sums are accumulated in
    another order).
    """
    if unroll:
        def step(x, *args):
            k1 = f(x, *args)
            k2 = f(_axpy(0.5 * dt, k1, x), *args)
            k3 = f(_axpy(0.5 * dt, k2, x), *args)
            k4 = f(_axpy(dt, k3, x), *args)
            return jax.tree.map(
                lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * (b + c) + d),
                x, k1, k2, k3, k4)
        return step

    def step(x, *args):
        nxt = jnp.array([0.5, 0.5, 1.0, 0.0]) * dt          # next stage's offset along k
        weight = jnp.array([1.0, 2.0, 2.0, 1.0]) * (dt / 6.0)

        def stage(i, c):
            xi, acc = c
            k = f(xi, *args)
            acc = jax.tree.map(lambda s, d: s + weight[i].astype(d.dtype) * d, acc, k)
            return jax.tree.map(lambda x0, d: x0 + nxt[i].astype(d.dtype) * d, x, k), acc

        # the sum starts as 0 * x, not zeros_like(x): batched (vmap) and differentiated
        # as x is, so the loop's batching and JVP rules settle in one pass over f
        _, acc = jax.lax.fori_loop(0, 4, stage, (x, jax.tree.map(lambda v: 0 * v, x)))
        return jax.tree.map(lambda x0, d: x0 + d, x, acc)
    return step
