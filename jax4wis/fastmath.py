"""Cheaper elementary functions for the plant's hot path.

XLA:CPU's ``atan`` costs about six times a polynomial; the tire model calls it
16 times per RK4 stage per car. In float32, :func:`atan` uses Cephes' ``atanf``
range reduction and minimax polynomial (max error 1.6e-7 relative, about one
float32 ulp; a test checks it against NumPy); in float64 it is ``jnp.arctan``.
Its derivative is finite and correct everywhere, including at 0.
"""

import jax.numpy as jnp
import numpy as np

_T3 = 2.414213562373095   # tan(3 pi / 8)
_T1 = 0.4142135623730950  # tan(pi / 8)


def atan(x):
    """Elementwise arctangent, float32-fast."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.arctan(x)
    ax = jnp.abs(x)
    big = ax > _T3
    mid = ax > _T1
    s = jnp.where(x >= 0.0, 1.0, -1.0).astype(x.dtype)  # constant sign: no gradient
    xr = jnp.where(big, -1.0 / jnp.where(big, x, 1.0),
                   jnp.where(mid, (x - s) / (1.0 + s * x), x))
    y0 = jnp.where(big, s * np.float32(np.pi / 2), jnp.where(mid, s * np.float32(np.pi / 4), 0.0))
    z = xr * xr
    poly = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z
            - 3.33329491539e-1) * z * xr + xr
    return (y0 + poly).astype(x.dtype)
