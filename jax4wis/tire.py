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

Combined slip (normalised slips, the similarity idea of Pacejka's book, sec. 4.3):
each slip is measured in units of the slip at which its own pure-slip curve peaks,

    s_x = kappa / kappa_pk,   s_y = alpha / alpha_pk,   s = sqrt(s_x^2 + s_y^2),

where kappa_pk = X_x / B_x and alpha_pk = X_y / B_y move with the load and the road's
friction (B = K / (C D)); X solves X - E (X - atan X) = tan(pi / (2 C)), the input
at which D sin(C atan(.)) reaches D. The combined force is each pure-slip curve read
at the combined slip, pointed along (s_x, s_y):

    F_x = F_x0(s kappa_pk) s_x / s,   F_y = F_y0(s alpha_pk) s_y / s.

With one slip zero this is the pure-slip curve itself, so the cornering and
longitudinal stiffnesses are unchanged; and since |F_x0| <= D_x, |F_y0| <= D_y,
(F_x / D_x)^2 + (F_y / D_y)^2 <= (s_x^2 + s_y^2) / s^2 = 1: the resultant never
leaves the friction ellipse of the pure-slip peaks, on any road and at any load.
(The Magic Formula's cosine weighting functions with fixed B factors, which this
replaces, let the resultant reach 1.32 mu Fz on mu 0.2, where the peaks sit at small
slips and the fixed weights hardly reduce either force.)
"""

import jax.numpy as jnp

from jax4wis import fastmath
from jax4wis.params import TireParams

_EPS_D = 1e-3  # [N] keeps B = K / (C D) finite when a wheel lifts off (Fz -> 0)
_EPS_S = 1e-6  # [-] s = sqrt(s_x^2 + s_y^2 + _EPS_S^2): F / s finite at zero slip


def _mf(b, c, d, e, s):
    """Pure-slip Magic Formula D sin(C atan(B s - E (B s - atan(B s))))."""
    bs = b * s
    return d * jnp.sin(c * fastmath.atan(bs - e * (bs - fastmath.atan(bs))))


def peak_input(c, e, iterations=8):
    """X with X - E (X - atan X) = tan(pi / (2 C)): B s at the Magic Formula's peak.

    Newton's method from X = tan(pi / (2 C)); the left side is increasing in X for
    E < 1, convex for E <= 0 and concave for 0 < E < 1, so the iterates approach the
    root from one side (eight are far more than float64 needs). Needs 1 < C < 2.
    Scalars (tire parameters), so it costs nothing beside the per-wheel work.
    """
    target = jnp.tan(0.5 * jnp.pi / c)
    x = target
    for _ in range(iterations):
        f = x - e * (x - jnp.arctan(x)) - target
        x = x - f / (1.0 - e * x * x / (1.0 + x * x))
    return x


def cornering_stiffness(tp: TireParams, fz):
    """K_y: (...) [N/rad] cornering stiffness at load ``fz`` [N].

    ky_a sin(2 atan(z)) written as ky_a 2 z / (1 + z^2) (the same function, no
    transcendental: this runs four times per RK4 stage per car).
    """
    z = fz / tp.ky_b
    return tp.ky_a * 2.0 * z / (1.0 + z * z)


def peak_forces(tp: TireParams, fz, mu):
    """(D_x, D_y): (...) [N] pure-slip peak forces mu Fz (1 + pdx2 dfz), mu Fz (1 + pdy2 dfz)."""
    fz = jnp.maximum(fz, 0.0)
    dfz = (fz - tp.fz0) / tp.fz0
    return mu * fz * (1.0 + tp.pdx2 * dfz), mu * fz * (1.0 + tp.pdy2 * dfz)


def forces(tp: TireParams, alpha, kappa, fz, mu):
    """Tire forces in the wheel frame (combined slip as in the module docstring).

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
    dx, dy = peak_forces(tp, fz, mu)
    by = cornering_stiffness(tp, fz) / (tp.c_y * dy + _EPS_D)
    bx = tp.kx * fz / (tp.c_x * dx + _EPS_D)
    xy, xx = peak_input(tp.c_y, tp.e_y), peak_input(tp.c_x, tp.e_x)
    # normalised slips: 1 at each pure-slip peak
    sy = alpha * (by / xy)
    sx = kappa * (bx / xx)
    s = jnp.sqrt(sx * sx + sy * sy + _EPS_S * _EPS_S)
    inv_s = 1.0 / s
    # the pure-slip curves at the combined slip, with B s_pk = X: _mf(X, C, D, E, s)
    fx = _mf(xx, tp.c_x, dx, tp.e_x, s) * (sx * inv_s)
    fy = _mf(xy, tp.c_y, dy, tp.e_y, s) * (sy * inv_s)
    return fx, fy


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
