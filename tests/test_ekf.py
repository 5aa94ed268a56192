"""EKF: the generic filter against a closed-form Kalman filter, the vehicle filter on
plant data (convergence, skipped measurements, covariance)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import hold, simulate
from jax4wis import ekf, models, rollout, sensors, units, vehicle
from jax4wis.params import RoadParams


def _kf_numpy(a, b, c, q, r, x0, p0, us, ys):
    """Textbook linear Kalman filter (covariance form, K = P C^T S^-1)."""
    x, p, out = x0.copy(), p0.copy(), []
    for u, y in zip(us, ys):
        x = a @ x + b @ u
        p = a @ p @ a.T + q
        keep = np.isfinite(y)
        cc, rr = c[keep], r[np.ix_(keep, keep)]
        if keep.any():
            s = cc @ p @ cc.T + rr
            k = p @ cc.T @ np.linalg.inv(s)
            x = x + k @ (y[keep] - cc @ x)
            p = (np.eye(len(x)) - k @ cc) @ p
        out.append((x.copy(), p.copy()))
    return out


def test_on_a_linear_model_the_ekf_is_the_kalman_filter():
    rng = np.random.default_rng(0)
    n, m, k, t = 5, 3, 2, 40
    a = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    b = rng.normal(size=(n, k))
    c = rng.normal(size=(m, n))
    q = np.diag(rng.uniform(0.01, 0.1, n))
    r_diag = rng.uniform(0.1, 1.0, m)
    x0, p0 = rng.normal(size=n), np.eye(n)
    us, ys = rng.normal(size=(t, k)), rng.normal(size=(t, m))
    ys[7, 1] = np.nan      # one channel missing
    ys[13, :] = np.inf     # a whole measurement missing: predict only
    ref = _kf_numpy(a, b, c, q, np.diag(r_diag), x0, p0, us, ys)
    with jax.enable_x64(True):
        fd = lambda x, u: jnp.asarray(a) @ x + jnp.asarray(b) @ u  # noqa: E731
        h = lambda x, u: jnp.asarray(c) @ x  # noqa: E731

        @jax.jit
        def one(x, p, u, y):
            x, p = ekf.predict(fd, x, p, u, jnp.asarray(q))
            x, p, bad = ekf.update(h, x, p, u, y, jnp.asarray(r_diag))
            return x, p, bad

        x, p = jnp.asarray(x0), jnp.asarray(p0)
        for i in range(t):
            x, p, bad = one(x, p, jnp.asarray(us[i]), jnp.asarray(ys[i]))
            np.testing.assert_allclose(np.asarray(x), ref[i][0], rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(np.asarray(p), ref[i][1], rtol=1e-9, atol=1e-10)
            assert int(bad) == int((~np.isfinite(ys[i])).sum())


def _plant_record(params, steer_deg, torque, mu=0.85, speed=80 / 3.6, n=300):
    road = RoadParams.uniform(mu)
    s0 = vehicle.initial_state(params, speed)
    _, (s, out) = simulate(params, road, s0, hold(np.deg2rad(steer_deg) * np.array([1, 1, 0, 0]),
                                                   torque, n))
    y = ekf.measurement_vector(sensors.measure(s, out))
    u = jnp.concatenate([s.delta, s.torque], -1)
    return y, u, out


_run = jax.jit(lambda params, cfg, ys, us: ekf.run(params, cfg, ys, us, 0.01), static_argnums=1)


def test_force_estimates_converge_on_plant_data(params):
    """Steady cornering with drive torque (3 s, dry): after the transients the EKF's
    forces sit near the plant's. Its lateral model is a linear tire with Table I
    stiffness, the plant a load-dependent Magic Formula: a real mismatch. Measured:
    Fx within ~20 N; axle Fy totals within 4 %; single-wheel Fy 13-31 % off."""
    y, u, out = _plant_record(params, 1.5, 150.0)
    st, xs = _run(params, ekf.EKFConfig(), y, u)
    xs = np.asarray(xs)
    assert np.isfinite(xs).all() and int(st.skipped) == 0
    late = slice(200, 300)
    fx_err = np.abs(xs[late, 7:11] - np.asarray(out.fx)[late]).mean(0)
    fy_err = np.abs(xs[late, 11:15] - np.asarray(out.fy)[late]).mean(0)
    fy_true = np.abs(np.asarray(out.fy)[late]).mean(0)
    early_fx = np.abs(xs[:10, 7:11] - np.asarray(out.fx)[:10]).mean()
    assert fx_err.max() < 60.0 and fx_err.max() < 0.3 * early_fx, (fx_err, early_fx)
    axle = lambda f: np.stack([f[late, 0] + f[late, 1], f[late, 2] + f[late, 3]], -1)  # noqa
    fy_axle_err = np.abs(axle(xs[:, 11:15]) - axle(np.asarray(out.fy))).mean(0)
    fy_axle = np.abs(axle(np.asarray(out.fy))).mean(0)
    # axle totals are observable (ay and the yaw balance); the left-right split is
    # the linear tire's (no load transfer), so single wheels are off by ~20-30 %
    assert (fy_axle_err < 0.1 * fy_axle).all(), (fy_axle_err, fy_axle)
    assert (fy_err < 0.4 * fy_true).all(), (fy_err, fy_true)


def test_non_finite_measurement_is_skipped_and_counted(params):
    y, u, _ = _plant_record(params, 1.0, 100.0)
    cfg = ekf.EKFConfig()
    y_bad = np.array(y)
    y_bad[50, 2] = np.nan              # one channel
    y_bad[120:125] = np.nan            # whole measurements: predict only
    y_bad[200, 5:9] = np.inf
    st, xs = _run(params, cfg, jnp.asarray(y_bad), u)
    assert np.isfinite(np.asarray(xs)).all() and np.isfinite(np.asarray(st.p)).all()
    assert int(st.skipped) == 7
    # a step whose whole measurement is missing is exactly the prediction
    st0 = ekf.init(params, cfg, y[0], u[0])
    st1 = ekf.step(params, cfg, st0, jnp.full(9, jnp.nan), u[1], 0.01)
    fz = models.quasi_static_loads(params, 0.0, 0.0)
    x_pred = st0.x + 0.01 * ekf.derivative(params, cfg, st0.x, st0.u, fz)
    np.testing.assert_allclose(np.asarray(st1.x), np.asarray(x_pred), rtol=1e-6)
    assert int(st1.skipped) == 1


def test_covariance_stays_symmetric_positive_definite_over_a_long_run(params):
    """60 s of weaving over a low-friction patch, float64: every covariance is exactly
    symmetric and has a Cholesky factor (float32 rounding can push the smallest
    eigenvalue, about 1e-3 against a largest of about 1e3, slightly below zero)."""
    with jax.enable_x64(True):
        n = 6000
        t = np.arange(n) * 0.01
        steer = units.deg(2.0) * np.sin(2 * np.pi * 0.4 * t)[:, None] * np.array([1, 1, -0.3, -0.3])
        torque = 120.0 + 80.0 * np.sin(2 * np.pi * 0.13 * t)[:, None] * np.ones(4)
        road = RoadParams.patch(0.85, 0.3, 400.0, 700.0)
        s0 = vehicle.initial_state(params, 25.0)
        _, (s, out) = jax.jit(lambda r, s0, c: rollout.simulate(params, r, s0, c))(
            road, s0, vehicle.Command(jnp.asarray(steer), jnp.asarray(torque)))
        y = ekf.measurement_vector(sensors.measure(s, out))
        u = jnp.concatenate([s.delta, s.torque], -1)
        cfg = ekf.EKFConfig()

        def body(st, yu):
            st = ekf.step(params, cfg, st, yu[0], yu[1], 0.01)
            sym = jnp.max(jnp.abs(st.p - st.p.T))
            chol_ok = jnp.all(jnp.isfinite(jnp.linalg.cholesky(st.p)))
            return st, (sym, chol_ok, jnp.min(jnp.diag(st.p)))

        st, (sym, chol_ok, dmin) = jax.jit(lambda y, u: jax.lax.scan(
            body, ekf.init(params, cfg, y[0], u[0]), (y[1:], u[1:])))(y, u)
        assert float(jnp.max(sym)) == 0.0
        assert bool(jnp.all(chol_ok)) and float(jnp.min(dmin)) > 0
        assert np.isfinite(np.asarray(st.x)).all()


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="q_diag"):
        ekf.EKFConfig(q_diag=(1.0,) * 14)
    with pytest.raises(ValueError, match="r_diag"):
        ekf.EKFConfig(r_diag=(1.0,) * 8 + (0.0,))
    with pytest.raises(ValueError, match="finite"):
        ekf.EKFConfig(p0_diag=(1.0,) * 14 + (float("nan"),))
    with pytest.raises(ValueError, match="tire"):
        ekf.EKFConfig(tire="brush")


def test_magic_target_is_the_plants_force_at_its_settled_slips(params):
    """Steady cornering: the plant's lagged slips have settled, so the Magic Formula at
    the steady-state slips of the body motion (contact-point velocities) is the force the
    plant's tires make, given the plant's own loads."""
    road = RoadParams.uniform(0.85)
    s0 = vehicle.initial_state(params, 80 / 3.6)
    _, (s, out) = simulate(params, road, s0, hold(np.deg2rad(2.0) * np.array([1, 1, 0, 0]),
                                                   150.0, 300))
    k = 299
    fy = ekf.magic_lateral_forces(params, s.delta[k], s.vx[k], s.vy[k], s.r[k], s.omega[k],
                                  out.fz[k], 0.85)
    np.testing.assert_allclose(np.asarray(fy), np.asarray(out.fy[k]), rtol=0.02, atol=5.0)


def test_the_magic_formula_peer_splits_the_lateral_force_better_at_large_slip(params):
    """4 deg of front steer on a 0.5 road, 3 s: front slips well past the linear range.
    The paper's linear-tire EKF puts Fy where C alpha says (axle totals pulled by ay, the
    split not); the Magic-Formula peer, given the road's friction, models saturation and
    load transfer, so its single-wheel Fy must be closer to the plant's."""
    mu = 0.5
    road = RoadParams.uniform(mu)
    s0 = vehicle.initial_state(params, 60 / 3.6)
    _, (s, out) = simulate(params, road, s0, hold(np.deg2rad(4.0) * np.array([1, 1, 0, 0]),
                                                   100.0, 300))
    y = ekf.measurement_vector(sensors.measure(s, out))
    u = jnp.concatenate([s.delta, s.torque], -1)
    late = slice(150, 300)
    err = {}
    for name, cfg in (("linear", ekf.EKFConfig()), ("magic", ekf.EKFConfig.magic())):
        run = jax.jit(lambda ys, us, cfg=cfg: ekf.run(params, cfg, ys, us, 0.01, mu))
        _, xs = run(y, u)
        xs = np.asarray(xs)
        assert np.isfinite(xs).all()
        err[name] = np.abs(xs[late, 11:15] - np.asarray(out.fy)[late]).mean(0)
    assert err["magic"].mean() < 0.5 * err["linear"].mean(), err
