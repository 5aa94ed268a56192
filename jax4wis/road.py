"""Road friction map mu(X, Y) (see :class:`jax4wis.params.RoadParams`)."""

import jax.numpy as jnp

from jax4wis.params import RoadParams


def _step(d, edge):
    """Smooth unit step: 0 well below d = 0, 1 well above, transition length ``edge``.

    (tanh, not a clipped cubic smoothstep, which is slower on XLA:CPU.)"""
    return 0.5 * (1.0 + jnp.tanh(2.0 * d / edge))


def friction(road: RoadParams, x, y):
    """mu at global positions.

    Args:
      road: friction map.
      x, y: (...) [m] global X and Y of the points (e.g. the four contact patches).
    Returns:
      (...) [-] friction coefficient.
    """
    x = jnp.asarray(x)[..., None]
    y = jnp.asarray(y)[..., None]
    w = (_step(x - road.patch_x0, road.edge) * _step(road.patch_x1 - x, road.edge)
         * _step(y - road.patch_y0, road.edge) * _step(road.patch_y1 - y, road.edge))
    return road.mu_base + jnp.sum((road.patch_mu - road.mu_base) * w, axis=-1)
