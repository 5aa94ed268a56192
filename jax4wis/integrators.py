"""Fixed-step integrators as transforms: ``rk4(f, dt)`` turns ``f(x, *args) -> dx/dt``
into ``step(x, *args) -> x(t + dt)`` on any pytree state (cf. trajax.integrators)."""

import jax


def _axpy(a, dx, x):
    return jax.tree.map(lambda xi, di: xi + a * di, x, dx)


def euler(f, dt):
    """Explicit Euler step (first order; for comparisons)."""
    def step(x, *args):
        return _axpy(dt, f(x, *args), x)
    return step


def rk4(f, dt):
    """Classical fourth-order Runge-Kutta step with the arguments held over the step."""
    def step(x, *args):
        k1 = f(x, *args)
        k2 = f(_axpy(0.5 * dt, k1, x), *args)
        k3 = f(_axpy(0.5 * dt, k2, x), *args)
        k4 = f(_axpy(dt, k3, x), *args)
        return jax.tree.map(
            lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * (b + c) + d), x, k1, k2, k3, k4)
    return step
