"""Road-friction estimate from the estimated tire forces, loads and slips.

A tire's lateral force says nothing about the road's friction while the tire is in its
linear range (F = K alpha on any road); it does once the force falls short of what a
high-friction road would give at the same slip. Per axle, with the slip angle from the
estimated side-slip and yaw rate, the Magic Formula of ``tire.forces`` (pure slip, the
quasi-static loads) at friction mu gives the axle force F(alpha; mu), increasing in mu
(F = D h(K alpha / (C D)) with D proportional to mu and h(z) - z h'(z) >= 0). Where the
estimated force is clearly below F(alpha; MU_MAX) the axle *observes* the mu that solves
F(alpha; mu) = |F_hat| (bisection); elsewhere nothing is observed. The slip is read 1 deg
(``slip_margin``) smaller than estimated, so an error in the side-slip estimate up to that
much neither makes an observation nor lowers the friction read.

The estimate follows the lower of the axles' observations with time constant
``tau_observe`` and relaxes toward the nominal friction with ``tau_recover`` when nothing
is observed; it never drops below the larger axle's force utilisation
sqrt((sum Fx)^2 + (sum Fy)^2) / sum Fz (an axle cannot carry more than the road gives).
docs/design.md section 4.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jax4wis import tire
from jax4wis.params import MU_NOMINAL, VehicleParams

#: [-] the range of the estimate
MU_MIN, MU_MAX = 0.05, 1.2


@dataclasses.dataclass(frozen=True)
class FrictionConfig:
    """Settings of the friction estimate (module docstring). Attributes:
      tau_observe: [s] time constant toward an observed friction.
      tau_recover: [s] toward ``mu_nominal`` when no axle observes one.
      min_slip: [rad] axle slip below which the force is not read (2 deg: below it the
        force depends little on mu, so a small error in the estimated slip, or the tire's
        relaxation lag, would read as a very low friction; at 2 deg a 0.25 road's tire is
        about a third below the linear force, a 0.85 road's about 4 %).
      slip_margin: [rad] error allowed in the estimated slip (1 deg): an axle observes
        only if its force is short of the high-friction force at |alpha| - slip_margin,
        and reads the friction at that smaller slip (below the force's peak, the higher
        friction of the two).
      fx_share: [-] an axle is not read while its |sum Fx| exceeds this share of its
        |sum Fy|: the inversion is pure-slip, and drive or brake force lowers the lateral
        force at the same slip (combined slip), which would read as low friction.
      shortfall: [-] the force must be below (1 - shortfall) F(alpha; MU_MAX) to observe.
      mu_nominal: [-] the prior (and the start).
      iterations: bisection steps (2^-20 of the range).
    """

    tau_observe: float = 0.1
    tau_recover: float = 2.0
    min_slip: float = 0.035
    slip_margin: float = 0.017
    fx_share: float = 0.25
    shortfall: float = 0.15
    mu_nominal: float = MU_NOMINAL
    iterations: int = 20

    def __post_init__(self):
        for name in ("tau_observe", "tau_recover", "min_slip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if not 0 <= self.slip_margin < self.min_slip:
            raise ValueError(f"slip_margin: must be in [0, min_slip), got {self.slip_margin}")
        if not self.fx_share >= 0:
            raise ValueError(f"fx_share: must be >= 0, got {self.fx_share}")
        if not 0 < self.shortfall < 1:
            raise ValueError(f"shortfall: must be in (0, 1), got {self.shortfall}")
        if not MU_MIN <= self.mu_nominal <= MU_MAX:
            raise ValueError(f"mu_nominal: must be in [{MU_MIN}, {MU_MAX}], "
                             f"got {self.mu_nominal}")


def axle_force(params: VehicleParams, alpha, fz, mu):
    """[N] |lateral force| of two tires at slip ``alpha`` [rad] (both), loads ``fz`` (2,)
    [N] and friction ``mu`` (pure slip, the plant's Magic Formula)."""
    _, fy = tire.forces(params.tire, jnp.abs(jnp.tan(alpha)), 0.0, fz, mu)
    return jnp.sum(fy)


def axle_friction(params: VehicleParams, alpha, fy_abs, fz, iterations=20):
    """[-] the mu in [MU_MIN, MU_MAX] at which ``axle_force`` equals ``fy_abs`` [N]
    (MU_MIN or MU_MAX where it lies outside), by bisection."""
    lo = jnp.full_like(jnp.asarray(fy_abs, jnp.result_type(float)), MU_MIN)
    hi = jnp.full_like(lo, MU_MAX)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        above = axle_force(params, alpha, fz, mid) > fy_abs
        lo, hi = jnp.where(above, lo, mid), jnp.where(above, mid, hi)
    return 0.5 * (lo + hi)


def axle_slips(params: VehicleParams, vx, vy, r, delta):
    """(2,) [rad] front and rear axle slip angles at the mean steer of each axle."""
    vx = jnp.maximum(vx, 1.0)
    steer = jnp.stack([0.5 * (delta[0] + delta[1]), 0.5 * (delta[2] + delta[3])])
    xa = jnp.stack([params.lf, -params.lr])
    return steer - jnp.arctan2(vy + xa * r, vx)


def observe(cfg: FrictionConfig, params: VehicleParams, vx, vy, r, delta, fy, fz, fx=None):
    """(observed [bool], mu [-]): the lower of the axles' observed frictions (``fx`` (4,):
    the estimated longitudinal forces, for ``fx_share``; None: not checked)."""
    slip = axle_slips(params, vx, vy, r, delta)
    alpha = jnp.maximum(jnp.abs(slip) - cfg.slip_margin, 0.0)
    fy_s = jnp.stack([fy[0] + fy[1], fy[2] + fy[3]])
    fy_a = jnp.abs(fy_s)
    fz_a = jnp.stack([fz[:2], fz[2:]])
    f_hi = jnp.stack([axle_force(params, alpha[i], fz_a[i], MU_MAX) for i in range(2)])
    # a force against its slip is inconsistent data (an estimate's error), not friction
    ok = ((alpha > cfg.min_slip - cfg.slip_margin) & (slip * fy_s > 0)
          & (fy_a < (1.0 - cfg.shortfall) * f_hi))
    if fx is not None:
        fx_a = jnp.abs(jnp.stack([fx[0] + fx[1], fx[2] + fx[3]]))
        ok = ok & (fx_a <= cfg.fx_share * fy_a)
    mu = jnp.stack([axle_friction(params, alpha[i], fy_a[i], fz_a[i], cfg.iterations)
                    for i in range(2)])
    return jnp.any(ok), jnp.min(jnp.where(ok, mu, MU_MAX))


def step(cfg: FrictionConfig, params: VehicleParams, mu_hat, vx, vy, r, delta, fx, fy, fz,
         dt):
    """The estimate after one step of ``dt`` [s] from the estimated lateral velocity
    ``vy`` [m/s], yaw rate ``r``, steer ``delta`` (4,), estimated forces ``fx``, ``fy``
    (4,) and loads ``fz`` (4,) [N]."""
    seen, mu_obs = observe(cfg, params, vx, vy, r, delta, fy, fz, fx)
    target = jnp.where(seen, mu_obs, cfg.mu_nominal)
    tau = jnp.where(seen, cfg.tau_observe, cfg.tau_recover)
    mu = mu_hat + jnp.minimum(dt / tau, 1.0) * (target - mu_hat)
    # the floor from axle sums (an estimate's left-right split is its weakest part, and a
    # light inner wheel would inflate a per-wheel ratio)
    fx_a, fy_a = (jnp.stack([f[0] + f[1], f[2] + f[3]]) for f in (fx, fy))
    fz_a = jnp.stack([fz[0] + fz[1], fz[2] + fz[3]])
    util = jnp.max(jnp.sqrt(fx_a * fx_a + fy_a * fy_a) / jnp.maximum(fz_a, 1.0))
    return jnp.clip(jnp.maximum(mu, util), MU_MIN, MU_MAX)
