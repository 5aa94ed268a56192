"""Friction estimate: the axle force it inverts against the Magic Formula written out,
the inversion, and the estimate on plant data driving onto a low-friction patch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import hold, simulate

from jax4wis import friction, models, units, vehicle
from jax4wis.params import RoadParams, VehicleParams

P = VehicleParams()
T = P.tire


def _mf_lateral(alpha, fz, mu):
    """Pure-slip lateral Magic Formula of one tire, from the parameters' documented form:
    K = ky_a sin(2 atan(Fz / ky_b)), D = mu Fz (1 + pdy2 (Fz - fz0) / fz0), B = K / (C D),
    F = D sin(C atan(B a - E (B a - atan(B a)))), a = tan(alpha)."""
    c, e = float(T.c_y), float(T.e_y)
    k = float(T.ky_a) * np.sin(2 * np.arctan(fz / float(T.ky_b)))
    d = mu * fz * (1 + float(T.pdy2) * (fz - float(T.fz0)) / float(T.fz0))
    b = k / (c * d)
    ba = b * np.tan(alpha)
    return d * np.sin(c * np.arctan(ba - e * (ba - np.arctan(ba))))


def test_axle_force_is_the_magic_formula_and_increases_with_friction():
    fz = np.array([4300.0, 3900.0])
    for alpha in units.deg(np.array([0.5, 2.0, 5.0, 12.0])):
        mus = np.linspace(0.1, 1.2, 23)
        got = np.array([float(friction.axle_force(P, alpha, jnp.asarray(fz), m)) for m in mus])
        ref = np.array([_mf_lateral(alpha, fz, m).sum() for m in mus])
        np.testing.assert_allclose(got, ref, rtol=2e-3)
        assert np.all(np.diff(got) >= -1e-3), (alpha, got)


def test_axle_friction_inverts_the_force_where_the_tire_is_saturated():
    fz = jnp.asarray([4000.0, 4000.0])
    inv = jax.jit(lambda a, f: friction.axle_friction(P, a, f, fz))
    for mu in (0.15, 0.3, 0.5, 0.8):
        alpha = units.deg(8.0)          # past the peak below 0.5, near it above
        f = _mf_lateral(alpha, np.asarray(fz), mu).sum()
        np.testing.assert_allclose(float(inv(alpha, f)), mu, rtol=1e-3)
    # a force above the high-friction curve is clipped to the range
    assert float(inv(units.deg(8.0), 1e6)) == pytest.approx(friction.MU_MAX, rel=1e-4)


def test_linear_range_observes_nothing_and_the_estimate_relaxes_to_nominal():
    cfg = friction.FrictionConfig()
    fz = P.fz_static
    delta = jnp.full(4, units.deg(0.3))
    fy = models.linear_lateral_forces(P, delta, 22.0, 0.0, 0.0)
    seen, _ = friction.observe(cfg, P, 22.0, 0.0, 0.0, delta, fy, fz)
    assert not bool(seen)
    run = jax.jit(lambda mu0: jax.lax.fori_loop(0, 1000, lambda _, mu: friction.step(
        cfg, P, mu, 22.0, 0.0, 0.0, delta, jnp.zeros(4), fy, fz, 0.01), mu0))
    np.testing.assert_allclose(float(run(0.3)), cfg.mu_nominal, atol=0.01)  # 10 s, tau 2 s


def test_estimate_falls_to_the_patch_friction_on_plant_data():
    """Steady 3 deg front steer at 60 km/h onto a 0.25 patch from X = 20 m: with the
    plant's true forces, side-slip and loads, the estimate stays high on the dry road
    (the tires are in their linear range there, or beyond the 0.85 curve's knee at
    most) and follows the patch within half a second of reaching it."""
    mu_patch = 0.25
    road = RoadParams.patch(0.85, mu_patch, 20.0, 1e4)
    s0 = vehicle.initial_state(P, units.kmh(60.0))
    _, (s, out) = simulate(P, road, s0, hold(units.deg(3.0) * np.array([1, 1, 0, 0]), 80.0))
    cfg = friction.FrictionConfig()

    def body(mu, k):
        mu = friction.step(cfg, P, mu, s.vx[k], s.vy[k], s.r[k], s.delta[k], out.fx[k],
                           out.fy[k], out.fz[k], 0.01)
        return mu, mu

    _, mus = jax.lax.scan(body, jnp.asarray(cfg.mu_nominal, jnp.float32), jnp.arange(len(s.x)))
    mus, x = np.asarray(mus), np.asarray(s.x)
    on = np.flatnonzero(x > 20.0 + float(P.lf))
    assert len(on) > 80
    assert mus[x < 15.0].min() > 0.6, mus[x < 15.0].min()
    late = on[50:]                                   # 0.5 s after the front axle's arrival
    np.testing.assert_allclose(np.median(mus[late]), mu_patch, atol=0.06)
    ax = lambda f: np.stack([f[:, 0] + f[:, 1], f[:, 2] + f[:, 3]], 1)  # noqa: E731
    fx, fy, fz = (ax(np.asarray(v)) for v in (out.fx, out.fy, out.fz))
    util = np.max(np.hypot(fx, fy) / fz, 1)
    assert np.all(mus >= util[:len(mus)] - 1e-6)


def test_an_axle_under_drive_force_is_not_read():
    """Pure-slip inversion: a saturated axle with as much Fx as Fy would read as ice."""
    cfg = friction.FrictionConfig()
    fz = jnp.full(4, 4000.0)
    delta = jnp.asarray([units.deg(6.0)] * 2 + [0.0, 0.0])
    fy = jnp.asarray([1000.0, 1000.0, 0.0, 0.0])          # 0.25 of the load at 6 deg slip
    seen, mu = friction.observe(cfg, P, 20.0, 0.0, 0.0, delta, fy, fz)
    assert bool(seen) and float(mu) < 0.4
    seen, _ = friction.observe(cfg, P, 20.0, 0.0, 0.0, delta, fy, fz,
                               fx=jnp.asarray([900.0, 900.0, 0.0, 0.0]))
    assert not bool(seen)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="shortfall"):
        friction.FrictionConfig(shortfall=1.5)
    with pytest.raises(ValueError, match="fx_share"):
        friction.FrictionConfig(fx_share=-1.0)
    with pytest.raises(ValueError, match="tau_observe"):
        friction.FrictionConfig(tau_observe=0.0)
