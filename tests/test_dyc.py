"""DYC: the torque split, load estimate and desired yaw rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import N_STEPS, simulate

from jax4wis import dyc, models, units, vehicle
from jax4wis.params import RoadParams, VehicleParams

P = VehicleParams()
CFG = dyc.DYCGains()


def test_torque_split_reproduces_the_requested_yaw_moment_at_any_steer():
    rng = np.random.default_rng(0)
    deltas = [jnp.asarray(rng.uniform(-units.deg(30), units.deg(30), 4)) for _ in range(50)]
    # a rear arm -lr sin(d) - (t_w / 2) cos(d) crosses zero near -27 deg
    deltas.append(jnp.asarray([0.1, 0.1, -np.arctan(0.5 * 1.795 / 1.756), 0.0]))
    for delta in deltas:
        fz = jnp.asarray(rng.uniform(2000, 6000, 4))
        mz = float(rng.uniform(-3000, 3000))
        t = dyc.torque_split(P, mz, delta, fz)
        assert np.all(np.isfinite(np.asarray(t)))
        got = float(dyc.yaw_moment_of_forces(P, t / P.r_eff, delta))
        np.testing.assert_allclose(got, mz, rtol=1e-5, atol=1e-3)


def test_torque_split_is_eq_49_when_the_arms_are_equal():
    fz = jnp.asarray([5200.0, 4900.0, 3300.0, 3100.0])
    w = fz / fz.sum()
    arm = -P.wheel_y  # straight wheels
    t = dyc.torque_split(P, 1200.0, jnp.zeros(4), fz)
    np.testing.assert_allclose(np.asarray(t), np.asarray(w * 1200.0 / arm * P.r_eff), rtol=1e-5)


def test_positive_yaw_moment_request_turns_the_car_left():
    v = units.kmh(80.0)
    ff = float(P.f_rr * P.mass * P.g * P.r_eff / 4)
    split = dyc.torque_split(P, 1500.0, jnp.zeros(4), P.fz_static)
    cmds = vehicle.Command(jnp.zeros((N_STEPS, 4)), jnp.broadcast_to(split + ff, (N_STEPS, 4)))
    _, (st, _) = simulate(P, RoadParams.uniform(0.85), vehicle.initial_state(P, v), cmds)
    assert float(st.r[-1]) > 0.01 and float(st.y[-1]) > 0.5 and float(st.psi[-1]) > 0.0


def test_quasi_static_loads_balance_forces_and_moments():
    for ax, ay in ((0.0, 0.0), (-4.0, 0.0), (0.0, 6.0), (2.0, -5.0)):
        fz = np.asarray(models.quasi_static_loads(P, ax, ay), np.float64)
        m, g, h = float(P.mass), float(P.g), float(P.h_cg)
        np.testing.assert_allclose(fz.sum(), m * g, rtol=1e-6)
        # pitch: loads' moment about the CG balances the inertial force at CG height
        lf, lr = float(P.lf), float(P.lr)
        np.testing.assert_allclose(lf * fz[:2].sum() - lr * fz[2:].sum(), -m * ax * h,
                                   rtol=1e-5, atol=1e-2)
        # roll: right wheels gain in a left turn, by m ay h / track in total
        tw = float(P.track)
        np.testing.assert_allclose(0.5 * tw * (fz[1] + fz[3] - fz[0] - fz[2]), m * ay * h,
                                   rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(np.asarray(models.quasi_static_loads(P, 0.0, 0.0)),
                               np.asarray(P.fz_static), rtol=1e-6)


def _bicycle_steady_state(vx, delta_f, delta_r):
    """(beta, r) of the linear two-track-as-bicycle model at constant speed, solved from its
    force and moment balance (axle stiffness 2 C per Table I tire):
    m vx r = Fyf + Fyr, 0 = lf Fyf - lr Fyr, Fyf = 2 Cf (delta_f - beta - lf r / vx),
    Fyr = 2 Cr (delta_r - beta + lr r / vx)."""
    m, lf, lr = float(P.mass), float(P.lf), float(P.lr)
    cf, cr = 2.0 * float(P.cf), 2.0 * float(P.cr)
    a = np.array([[cf + cr, m * vx + (cf * lf - cr * lr) / vx],
                  [lf * cf - lr * cr, (lf**2 * cf + lr**2 * cr) / vx]])
    b = np.array([cf * delta_f + cr * delta_r, lf * cf * delta_f - lr * cr * delta_r])
    return np.linalg.solve(a, b)


def test_desired_yaw_rate_lags_the_four_wheel_steer_bicycle_model_and_is_friction_bounded():
    v = units.kmh(80.0)
    df, dr = units.deg(1.5), units.deg(0.3)   # r_o above the mu = 0.2 bound below
    delta = jnp.asarray([df, df, dr, dr])
    step = jax.jit(lambda r_t, mu: dyc.desired_yaw_rate(CFG, P, r_t, v, delta, mu, 0.01))
    r_t = 0.0
    for _ in range(200):
        r_t, r_des = step(r_t, 0.85)
    np.testing.assert_allclose(float(r_t), _bicycle_steady_state(v, df, dr)[1], rtol=1e-4)
    _, r_low = step(r_t, 0.2)
    np.testing.assert_allclose(float(r_low), 0.85 * 0.2 * units.G / v, rtol=1e-6)


def test_desired_yaw_rate_of_a_parallel_steer_is_zero_and_the_paper_form_is_front_only():
    v, d = units.kmh(80.0), units.deg(1.0)
    crab = jnp.full(4, d)
    _, r_des = dyc.desired_yaw_rate(CFG, P, 0.0, v, crab, 0.85, 1.0)   # r_o itself is 0
    assert abs(float(r_des)) < 1e-9
    r_t = 0.0
    for _ in range(200):
        r_t, _ = dyc.desired_yaw_rate(CFG, P, r_t, v, crab, 0.85, 0.01, rear_steer=False)
    np.testing.assert_allclose(float(r_t), _bicycle_steady_state(v, d, 0.0)[1], rtol=1e-4)
    with pytest.raises(ValueError, match="yaw_model"):
        dyc.DYCConfig(yaw_model="rear")
