"""Magic Formula tire: stiffness against Table I, peak against mu Fz, combined slip."""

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
