"""Magic Formula tire: stiffness against Table I, peak against mu Fz, pure-slip curves
against the closed form, combined slip inside the friction ellipse."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import fastmath, tire
from jax4wis.params import TireParams, VehicleParams

TP = TireParams()
FORCES = jax.jit(tire.forces)


def _stiffness(fz, mu=0.85, h=1e-4):
    """Cornering stiffness from a central difference of the force itself."""
    with jax.enable_x64(True):
        f = lambda a: tire.forces(TP, a, 0.0, fz, mu)[1]  # noqa: E731
        return float((f(h) - f(-h)) / (2 * h))


@pytest.mark.parametrize("axle,table", [(0, 46235.0), (2, 31442.0)])
def test_cornering_stiffness_at_static_load_within_5pct_of_table_I(axle, table):
    fz = float(VehicleParams().fz_static[axle])
    k = _stiffness(fz)
    assert abs(k / table - 1) < 0.05, (k, table)
    # and it does not depend on road friction (carcass property, MF lambda_mu convention);
    # 1e-4 covers the difference quotient's truncation, larger where mu is low
    assert abs(_stiffness(fz, mu=0.2) / k - 1) < 1e-4


@pytest.mark.parametrize("mu", [0.85, 0.2])
@pytest.mark.parametrize("fz", [2000.0, 4000.0, 6500.0])
def test_peak_force_is_load_scaled_friction(mu, fz):
    s = jnp.linspace(0.0, 1.0, 20001)
    fx, _ = FORCES(TP, jnp.zeros_like(s), s, jnp.full_like(s, fz), jnp.full_like(s, mu))
    _, fy = FORCES(TP, s, jnp.zeros_like(s), jnp.full_like(s, fz), jnp.full_like(s, mu))
    dfz = (fz - 4000.0) / 4000.0
    np.testing.assert_allclose(float(fy.max()), mu * fz * (1 - 0.08 * dfz), rtol=2e-4)
    np.testing.assert_allclose(float(fx.max()), mu * fz * (1 - 0.06 * dfz), rtol=2e-4)


def test_combined_slip_reduces_each_force_and_keeps_signs():
    a = jnp.asarray(0.05)
    kap = jnp.linspace(-0.5, 0.5, 101)
    fx, fy = FORCES(TP, jnp.full_like(kap, a), kap, jnp.full_like(kap, 4000.0),
                    jnp.full_like(kap, 0.85))
    fy_pure = FORCES(TP, a, 0.0, 4000.0, 0.85)[1]
    assert np.all(np.asarray(fy) <= float(fy_pure) + 1e-3)
    assert np.all(np.sign(np.asarray(fx)) == np.sign(np.asarray(kap)))
    # odd symmetry in slip
    np.testing.assert_allclose(np.asarray(fx), -np.asarray(fx)[::-1], rtol=1e-5, atol=1e-3)


def test_finite_when_lifted_or_fully_sliding():
    big = jnp.asarray([0.0, 1e3, -1e3, 1e6])
    fx, fy = FORCES(TP, big, big[::-1], jnp.asarray([0.0, 0.0, 3000.0, -50.0]),
                    jnp.full(4, 0.85))
    assert np.all(np.isfinite(fx)) and np.all(np.isfinite(fy))
    assert float(fx[0]) == 0.0 and float(fy[1]) == 0.0  # no load, no force


def test_fast_atan_matches_numpy_in_float32():
    x = np.concatenate([np.linspace(-50, 50, 100001), np.geomspace(1e-7, 1e7, 2001),
                        -np.geomspace(1e-7, 1e7, 2001), [0.0]]).astype(np.float32)
    got = np.asarray(jax.jit(fastmath.atan)(x), np.float64)
    ref = np.arctan(x.astype(np.float64))
    assert np.max(np.abs(got - ref)) < 2e-7  # ~1 float32 ulp near pi/2
    g = np.asarray(jax.vmap(jax.grad(fastmath.atan))(jnp.asarray(x)), np.float64)
    np.testing.assert_allclose(g, 1.0 / (1.0 + x.astype(np.float64) ** 2), rtol=1e-5, atol=0)


def _mf_closed_form(b, c, d, e, s):
    """D sin(C atan(B s - E (B s - atan(B s)))) in float64 NumPy."""
    return d * np.sin(c * np.arctan(b * s - e * (b * s - np.arctan(b * s))))


@pytest.mark.parametrize("fz,mu", [(3201.4, 0.2), (5065.0, 0.85), (1500.0, 1.2)])
def test_pure_slip_curves_are_the_magic_formula(fz, mu):
    """With one slip zero the force is the pure-slip Magic Formula of params.TireParams:
    B = K / (C D), K_y = ky_a sin(2 atan(Fz / ky_b)), K_x = kx Fz, D = mu Fz (1 + pd2 dfz)."""
    s = np.concatenate([-np.geomspace(1e-4, 1.5, 60)[::-1], [0.0], np.geomspace(1e-4, 1.5, 60)])
    with jax.enable_x64(True):
        z = jnp.zeros_like(s)
        fx, _ = tire.forces(TP, z, s, jnp.full_like(s, fz), jnp.full_like(s, mu))
        _, fy = tire.forces(TP, s, z, jnp.full_like(s, fz), jnp.full_like(s, mu))
    t = {k: float(getattr(TP, k)) for k in ("ky_a", "ky_b", "c_y", "e_y", "kx", "c_x", "e_x",
                                             "fz0", "pdy2", "pdx2")}
    dfz = (fz - t["fz0"]) / t["fz0"]
    dy, dx = mu * fz * (1 + t["pdy2"] * dfz), mu * fz * (1 + t["pdx2"] * dfz)
    ky = t["ky_a"] * np.sin(2 * np.arctan(fz / t["ky_b"]))
    want_y = _mf_closed_form(ky / (t["c_y"] * dy), t["c_y"], dy, t["e_y"], s)
    want_x = _mf_closed_form(t["kx"] * fz / (t["c_x"] * dx), t["c_x"], dx, t["e_x"], s)
    # 1e-6 of the peak: the 1e-3 N floor in B's denominator and the 1e-6 floor of the
    # combined slip near zero slip
    np.testing.assert_allclose(np.asarray(fy), want_y, rtol=1e-6, atol=1e-6 * dy)
    np.testing.assert_allclose(np.asarray(fx), want_x, rtol=1e-6, atol=1e-6 * dx)


# every slip pair on a dense grid: small slips (the peaks on ice sit near 0.01) to 1.5
_SLIPS = np.concatenate([-np.geomspace(1e-4, 1.5, 50)[::-1], [0.0], np.geomspace(1e-4, 1.5, 50)])
_STATIC = (float(VehicleParams().fz_static[2]), float(VehicleParams().fz_static[0]))
_LOADS = np.geomspace(0.2 * _STATIC[0], 2.5 * _STATIC[1], 9)
_MUS = np.array([0.1, 0.2, 0.35, 0.5, 0.85, 1.2, 1.5])


def test_combined_slip_stays_inside_the_friction_ellipse():
    """Every slip pair (alpha, kappa in +-1.5) on mu 0.1-1.5 at loads 0.2-2.5 x static:
    (Fx / D_x)^2 + (Fy / D_y)^2 <= 1 with the pure-slip peaks D = mu Fz (1 + pd2 dfz),
    so sqrt(Fx^2 + Fy^2) <= max(D_x, D_y), which is within 3 % of mu Fz at loads from
    2500 N up (below, the load sensitivity pdy2 < 0 lifts the pure-slip peak itself:
    6.7 % at 640 N). The issue's example on mu 0.2 (1.318 mu Fz before) is inside."""
    a, k, fz, mu = (x.astype(np.float32) for x in np.meshgrid(_SLIPS, _SLIPS, _LOADS, _MUS,
                                                              indexing="ij"))
    fx, fy = FORCES(TP, a, k, fz, mu)
    fx, fy = np.asarray(fx, np.float64), np.asarray(fy, np.float64)
    fz, mu = fz.astype(np.float64), mu.astype(np.float64)
    dfz = (fz - float(TP.fz0)) / float(TP.fz0)
    dx = mu * fz * (1 + float(TP.pdx2) * dfz)
    dy = mu * fz * (1 + float(TP.pdy2) * dfz)
    ellipse = (fx / dx) ** 2 + (fy / dy) ** 2
    assert ellipse.max() <= 1 + 1e-5, ellipse.max()
    assert ellipse.max() > 0.95  # the grid reaches the limit
    ratio = np.hypot(fx, fy) / (mu * fz)
    assert ratio[fz >= 2500.0].max() <= 1.03, ratio[fz >= 2500.0].max()
    fx, fy = FORCES(TP, -0.025, -0.037, 3201.4, 0.2)
    assert float(jnp.hypot(fx, fy)) / (0.2 * 3201.4) <= 1.03
