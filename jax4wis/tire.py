"""Magic Formula tire with combined slip, load dependence, friction scaling and relaxation.

Slip conventions (the paper's, eq. 17-20): the lateral slip ``alpha`` is positive
when the tire pushes to the left of the wheel plane, ``F_y = +K_y alpha`` for
small slip; the longitudinal slip ``kappa = (omega R_e - v_cx) / |v_cx|`` is
positive under drive. Both are *lagged* slips, states of the plant that follow the
kinematic slips through the relaxation lengths (Pacejka, "Tire and Vehicle
Dynamics", ch. 7):

    sigma_y d(alpha)/dt = -v_cy             - v_eff alpha
    sigma_x d(kappa)/dt = (omega R_e - v_cx) - v_eff kappa,   v_eff = sqrt(v_cx^2 + v_low^2)

In steady state they equal the kinematic slips (with |v_cx| blended to v_eff, so
nothing divides by a speed at stand-still; 0.13 % off at 20 m/s). Forces are in the
wheel frame, WHEELS order when batched.
"""

import jax
import jax.numpy as jnp

from jax4wis import fastmath
from jax4wis.params import TireParams

_EPS_D = 1e-3  # [N] keeps B = K / (C D) finite when a wheel lifts off (Fz -> 0)


def _mf(b, c, d, e, s):
    """Pure-slip Magic Formula D sin(C atan(B s - E (B s - atan(B s))))."""
    bs = b * s
    return d * jnp.sin(c * fastmath.atan(bs - e * (bs - fastmath.atan(bs))))


def cornering_stiffness(tp: TireParams, fz):
    """K_y: (...) [N/rad] cornering stiffness at load ``fz`` [N].

    ky_a sin(2 atan(z)) written as ky_a 2 z / (1 + z^2) (the same function, no
    transcendental: this runs four times per RK4 stage per car).
    """
    z = fz / tp.ky_b
    return tp.ky_a * 2.0 * z / (1.0 + z * z)


def forces(tp: TireParams, alpha, kappa, fz, mu):
    """Tire forces in the wheel frame.

    Args:
      tp: tire parameters.
      alpha: (...) [-] lateral slip (tan of the slip angle, paper sign).
      kappa: (...) [-] longitudinal slip ratio.
      fz: (...) [N] vertical load, clipped at 0 (a lifted wheel carries nothing).
      mu: (...) [-] road friction under the tire.
    Returns:
      fx, fy: (...) [N] longitudinal and lateral force.
    """
    fz = jnp.maximum(fz, 0.0)
    dfz = (fz - tp.fz0) / tp.fz0
    # lateral, pure slip
    ky = cornering_stiffness(tp, fz)
    dy = mu * fz * (1.0 + tp.pdy2 * dfz)
    by = ky / (tp.c_y * dy + _EPS_D)
    fy0 = _mf(by, tp.c_y, dy, tp.e_y, alpha)
    # longitudinal, pure slip
    kx = tp.kx * fz
    dx = mu * fz * (1.0 + tp.pdx2 * dfz)
    bx = kx / (tp.c_x * dx + _EPS_D)
    fx0 = _mf(bx, tp.c_x, dx, tp.e_x, kappa)
    # combined slip, cos(atan(z)) = 1 / sqrt(1 + z^2) (shape factors r_Cx1 = r_Cy1 = 1)
    bxa = tp.rbx1 * jax.lax.rsqrt(1.0 + (tp.rbx2 * kappa) ** 2)
    byk = tp.rby1 * jax.lax.rsqrt(1.0 + (tp.rby2 * alpha) ** 2)
    gxa = jax.lax.rsqrt(1.0 + (bxa * alpha) ** 2)
    gyk = jax.lax.rsqrt(1.0 + (byk * kappa) ** 2)
    return fx0 * gxa, fy0 * gyk


def slip_rates(tp: TireParams, alpha, kappa, v_cx, v_cy, omega_re):
    """Time derivatives of the lagged slips.

    Args:
      alpha, kappa: (...) lagged slips (states).
      v_cx, v_cy: (...) [m/s] contact-point velocity in the wheel frame.
      omega_re: (...) [m/s] wheel circumferential speed omega * R_e.
    Returns:
      d alpha/dt, d kappa/dt: (...) [1/s].
    """
    v_eff = jnp.sqrt(v_cx * v_cx + tp.v_low * tp.v_low)
    dalpha = (-v_cy - v_eff * alpha) / tp.sigma_y
    dkappa = (omega_re - v_cx - v_eff * kappa) / tp.sigma_x
    return dalpha, dkappa
