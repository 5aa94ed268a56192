"""Estimators inside the closed loop: EKF (and sensor noise), the LSTM seam, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import closed_loop, ekf, mpc, scenarios, sensors, vehicle
from jax4wis.params import VehicleParams

P = VehicleParams()
N = 200  # 2 s at 100 Hz: the avoidance manoeuvre has begun


def _batch(seeds):
    scen = scenarios.paper_scenario(mu_low=0.2)
    b = jax.tree.map(lambda v: jnp.stack([v] * len(seeds)), scen)
    return b.replace(noise_seed=jnp.asarray(seeds, jnp.int32))


@pytest.fixture(scope="module")
def ekf_runs():
    """The loop with Table V case-1 noise on four copies of the paper scene, at noise
    gain 0 (no noise: ``Scenario.noise_gain``) with seed 0, then gain 1 with seeds 0, 0
    and 1; beside the loop, ekf.step on the readings of the loop's own states (actual
    steer and torque as inputs). One compiled, vmapped scan serves the clean and the
    noisy tests."""
    cfg = closed_loop.LoopConfig(controller="4wis", estimator="ekf", noise_case=1)

    def run(scen):
        def body(carry, _):
            c, st = carry
            s = c.plant
            z4 = jnp.zeros(4)
            y = ekf.measurement_vector(sensors.measure(
                s, vehicle.outputs(P, scen.road, s, vehicle.Command(z4, z4))))
            st = ekf.step(P, cfg.ekf, st, y, jnp.concatenate([s.delta, s.torque]), 0.01)
            c, log = closed_loop.step(P, mpc.TUNED, scen, c, cfg)
            fx, fy = ekf.forces(st)
            return (c, st), (log, fx, fy, jnp.arctan2(st.x[1], jnp.maximum(st.x[0], 1.0)))

        c0 = closed_loop.init(P, scen, cfg)
        return jax.lax.scan(body, (c0, c0.ekf), None, length=N)[1]

    batch = _batch([0, 0, 0, 1]).replace(noise_gain=jnp.asarray([0.0, 1.0, 1.0, 1.0]))
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(run))(batch))


@pytest.fixture(scope="module")
def ekf_noisy(ekf_runs):
    """Logs of the three noisy runs (seeds 0, 0, 1)."""
    return jax.tree.map(lambda v: v[1:], ekf_runs[0])


@pytest.fixture(scope="module")
def ekf_clean(ekf_runs):
    """(log, fx, fy, beta) of the noise-free run and the side-by-side filter."""
    return jax.tree.map(lambda v: v[0], ekf_runs)


def test_ekf_in_the_loop_is_the_filter_on_the_loop_measurements(ekf_clean):
    log, fx, fy, beta = ekf_clean
    np.testing.assert_allclose(log.fx_hat, fx, rtol=1e-4, atol=0.05)
    np.testing.assert_allclose(log.fy_hat, fy, rtol=1e-4, atol=0.05)
    np.testing.assert_allclose(log.beta_hat, beta, rtol=1e-4, atol=1e-7)


def test_ekf_in_a_noisy_loop_stays_finite_and_near_the_side_slip(ekf_noisy):
    """2 s of the paper scene with Table V case-1 noise. Measured: side-slip within
    4.8 deg of the truth; forces off by 100 N (Fx) and 2-5 kN (Fy) against 2-3.5 kN
    RMS true Fy, since the EKF's linear tire meets a plant at large slip."""
    log = ekf_noisy
    for leaf in log:
        assert np.isfinite(np.asarray(leaf, np.float64)).all()
    assert (log.meas_skipped == 0).all()
    assert np.abs(log.beta_hat - log.beta).max() < np.deg2rad(6.0)


def test_sensor_noise_is_keyed_by_the_scenario_seed(ekf_noisy, ekf_clean):
    log, clean = ekf_noisy, ekf_clean[0]
    np.testing.assert_array_equal(log.fx_hat[0], log.fx_hat[1])
    assert np.abs(log.fx_hat[0] - log.fx_hat[2]).max() > 1.0
    assert np.abs(clean.fx_hat - log.fx_hat[0]).max() > 1.0


def test_estimator_settings_are_checked():
    with pytest.raises(ValueError, match="noise_case"):
        closed_loop.LoopConfig(noise_case=3)
    with pytest.raises(ValueError, match="estimator"):
        closed_loop.LoopConfig(estimator="ukf")
    cfg = closed_loop.LoopConfig(estimator="lstm")
    with pytest.raises(ValueError, match="trained weights"):
        closed_loop.init(P, scenarios.paper_scenario(), cfg)


def test_stop_off_road_freezes_a_lost_run():
    """4wisd-dyc with the linear-tire guess leaves the road over the 0.2 patch; with
    ``stop_off_road`` its state is held from then on and no more QP iterations run."""
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="none", stop_off_road=True)
    scen = scenarios.paper_scenario(mu_low=0.2)
    log = jax.tree.map(np.asarray, jax.jit(
        lambda sc: closed_loop.simulate(P, mpc.TUNED, sc, 450, cfg)[1])(scen))
    off = log.off_road
    assert off.any() and not off[0], "the run should leave the road"
    k = int(np.argmax(off))
    assert log.y[k - 1] < scen.scene.edge_right or log.y[k - 1] > scen.scene.edge_left
    assert np.all(log.y[k:] == log.y[k - 1]) and np.all(log.x[k:] == log.x[k - 1])
    assert np.all(log.qp_iterations[k:] == 0)
    assert np.all(off[k:])


def test_the_logged_yaw_rate_reading_is_the_true_one_plus_table_v_noise(ekf_noisy, ekf_clean):
    """Log.r_meas is the reading at the step's start (Log.r is after it): without noise
    it equals the previous step's r; with case-1 noise its error has Table V's yaw-rate
    variance (0.02 (rad/s)^2 read from the table, not from sensors.py) within sampling
    error over 3 x 199 draws."""
    clean = ekf_clean[0]
    np.testing.assert_array_equal(clean.r_meas[1:], clean.r[:-1])
    err = (ekf_noisy.r_meas[:, 1:] - ekf_noisy.r[:, :-1]).ravel()
    assert abs(np.mean(err)) < 4 * 0.02 ** 0.5 / err.size ** 0.5
    np.testing.assert_allclose(np.std(err), 0.02 ** 0.5, rtol=0.12)
