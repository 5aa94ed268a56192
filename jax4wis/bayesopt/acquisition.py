"""Expected improvement (minimisation) and its numerically stable logarithm.

For a Gaussian posterior f(u) ~ N(mu, sigma^2) and incumbent ``best``:

    z = (best - mu) / sigma
    EI = E[max(best - f, 0)] = sigma h(z),   h(z) = phi(z) + z Phi(z)
    ln EI = ln sigma + ln h(z)

EI underflows to 0 (and its gradient with it) for z below about -38 in float64, which
is most of the space late in a run; ln h stays finite and informative (Ament et al.,
"Unexpected improvements to expected improvement for Bayesian optimization",
NeurIPS 2023, BoTorch's LogEI). Branches of ``log_h``:

    z > -1:        ln(phi(z) + z Phi(z))                        (no cancellation)
    -20 < z <= -1: ln phi(z) + log1mexp(ln t + ln Phi(-t) - ln phi(t)),  t = -z
                   (h = phi(z) (1 - t R(t)), R the Mills ratio; ln Phi by log_ndtr)
    z <= -20:      ln phi(z) - 2 ln t + ln(1 - 3/t^2 + 15/t^4 - ...)   (asymptotic)

The asymptotic series (8 terms) is accurate to ~1e-13 relative at t = 20.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax.scipy.special import log_ndtr, ndtr

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_Z_MID = -1.0
_Z_TAIL = -20.0
# 1 - t R(t) = t^-2 sum_k c_k t^-2k with c_k = (-1)^k (2k + 1)!!
_SERIES = (1.0, -3.0, 15.0, -105.0, 945.0, -10395.0, 135135.0, -2027025.0)


def _log1mexp(a):
    """ln(1 - exp(a)) for a < 0, accurate on both sides of -ln 2."""
    return jnp.where(a > -math.log(2.0), jnp.log(-jnp.expm1(a)), jnp.log1p(-jnp.exp(a)))


def log_h(z):
    """ln(phi(z) + z Phi(z)), finite for every finite z; differentiable."""
    # each branch sees only inputs inside its range (double-where: finite gradients)
    hi = z > _Z_MID
    tail = z <= _Z_TAIL
    z_hi = jnp.where(hi, z, 0.0)
    z_mid = jnp.where(~hi & ~tail, z, -2.0)
    z_tail = jnp.where(tail, z, 2.0 * _Z_TAIL)
    log_phi = lambda v: -0.5 * v * v - _HALF_LOG_2PI  # noqa: E731
    out_hi = jnp.log(jnp.exp(log_phi(z_hi)) + z_hi * ndtr(z_hi))
    t = -z_mid
    out_mid = log_phi(z_mid) + _log1mexp(jnp.log(t) + log_ndtr(-t) - log_phi(t))
    t = -z_tail
    inv = 1.0 / (t * t)
    series = 0.0
    for c in reversed(_SERIES):
        series = series * inv + c
    out_tail = log_phi(z_tail) - 2.0 * jnp.log(t) + jnp.log(series)
    return jnp.where(hi, out_hi, jnp.where(tail, out_tail, out_mid))


def log_ei(mean, var, best):
    """ln EI for minimisation. mean, var: (...) posterior; best: () incumbent."""
    sigma = jnp.sqrt(var)
    return jnp.log(sigma) + log_h((best - mean) / sigma)


def ei(mean, var, best):
    """EI for minimisation, plain form (underflows to 0 far from the incumbent)."""
    sigma = jnp.sqrt(var)
    z = (best - mean) / sigma
    return sigma * (jnp.exp(-0.5 * z * z - _HALF_LOG_2PI) + z * ndtr(z))
