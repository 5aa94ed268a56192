"""Closed loop (work in progress): contracts and the metrics it reports."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from jax4wis import apf, closed_loop, metrics, mpc, scenarios, units
from jax4wis.params import RoadParams, VehicleParams

P = VehicleParams()
N = 100  # 1 s at 100 Hz


@pytest.fixture(scope="module")
def straight_runs():
    """Two runs with the obstacle out of reach: all controllers should just keep lane and speed."""
    cfg = closed_loop.LoopConfig(controller="4wisd-dyc")
    scen = scenarios.Scenario(
        road=RoadParams.patch(0.85, 0.5, 5.0, 15.0),
        scene=apf.Scene(obstacle_x=jnp.asarray(1e4)), speed=jnp.asarray(units.kmh(80.0)))
    batch = jax.tree.map(lambda v: jnp.stack([v, v]), scen)
    batch = batch.replace(speed=jnp.asarray([units.kmh(60.0), units.kmh(80.0)]))
    run = jax.jit(jax.vmap(lambda sc: closed_loop.simulate(P, mpc.MPCWeights(), sc, N, cfg)))
    return batch, run(batch)[1]


def test_no_obstacle_keeps_lane_and_speed(straight_runs):
    batch, log = straight_runs
    for leaf in log:
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert np.all(np.asarray(log.qp_status) == 1)
    # the APF lane equilibrium is 6 cm left of the lane centre (the nearer right road edge
    # pushes harder); the car follows the reference within 2 cm
    assert np.max(np.abs(np.asarray(log.y))) < 0.1
    assert np.max(np.abs(np.asarray(log.y - log.y_ref))) < 0.02
    np.testing.assert_allclose(np.asarray(log.vx[:, -1]), np.asarray(batch.speed), rtol=0.02)


def test_oracle_estimates_are_the_true_forces(straight_runs):
    _, log = straight_runs
    np.testing.assert_array_equal(np.asarray(log.fx_hat), np.asarray(log.fx))
    np.testing.assert_array_equal(np.asarray(log.fy_hat), np.asarray(log.fy))


def test_metrics_rederived_from_the_log(straight_runs):
    batch, log = straight_runs
    g = jax.tree.map(lambda v: np.asarray(v)[1], log)
    sc = jax.tree.map(lambda v: v[1], batch)
    m = metrics.compute(g, sc.scene, float(sc.speed), P, 0.01, 1.0)
    x_ref, y_ref = metrics.reference_path(sc.scene, float(sc.speed), 1.0)
    dep = np.max(np.abs(np.asarray(g.y, np.float64) - np.interp(g.x, x_ref, y_ref)))
    np.testing.assert_allclose(m["max_departure_m"], dep, rtol=1e-12)
    assert m["rmse_fx_N"]["FL"] == 0.0 and not m["collision"] and not m["left_road"]
    assert m["qp_not_converged_steps"] == 0
    d = np.rad2deg(np.asarray(g.delta[-1], np.float64))   # FL FR RL RR
    np.testing.assert_allclose(m["final_toe_deg"], max(abs(d[0] - d[1]), abs(d[2] - d[3])),
                               rtol=1e-12, atol=1e-12)


def test_hull_area_matches_scipy():
    """Random clouds, a phase-portrait-like curve, points on a square's edges (many on
    the hull, where the interior filter must keep them) and a handful of points."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 10.0, 1001)
    s, one, zero = rng.uniform(size=(4, 50)), np.ones(50), np.zeros(50)
    square = np.concatenate([np.stack(e, 1) for e in ((s[0], zero), (one, s[1]), (s[2], one),
                                                      (zero, s[3]))] + [rng.uniform(size=(100, 2))])
    clouds = [rng.normal(size=(200, 2)), rng.normal(size=(5, 2)),
              np.stack([0.02 * np.sin(t) * np.exp(-0.1 * t), 0.05 * np.cos(3 * t)], 1),
              square, rng.uniform(size=(2000, 2)) * [1e-3, 1e2]]
    for pts in clouds:
        assert metrics._hull_area(pts) == pytest.approx(ConvexHull(pts).volume, rel=1e-12)
    assert metrics._hull_area(np.stack([t, 2 * t], 1)) == 0.0   # collinear


def test_box_clearance_closed_forms():
    ox, oy, ol, ow = 60.0, 0.0, 4.5, 1.8
    half_l, half_w = 0.5 * (metrics.CAR_LENGTH + ol), 0.5 * (metrics.CAR_WIDTH + ow)
    x = np.array([60.0, 60.0 - half_l - 3.0, 60.0 + half_l + 3.0, 60.0])
    y = np.array([half_w + 0.5, 0.0, half_w + 4.0, 0.3])
    np.testing.assert_allclose(metrics.box_clearance(x, y, ox, oy, ol, ow),
                               [0.5, 3.0, 5.0, 0.3 - half_w])


def test_bad_loop_config():
    with pytest.raises(ValueError, match="controller"):
        closed_loop.LoopConfig(controller="rws")
    with pytest.raises(ValueError, match="estimator"):
        closed_loop.LoopConfig(estimator="kalman")
    assert closed_loop.LoopConfig(controller="fws").mpc_config.steer_mask == (1.0, 1.0, 0.0, 0.0)
    assert closed_loop.LoopConfig(controller="4wis").mpc_config.steer_mask == (1.0,) * 4


def test_paper_scenario_4wisd_dyc_clears_the_obstacle_and_stays_on_the_road():
    """The paper's scene (80 km/h, obstacle at 60 m, mu 0.85 with a 0.2 patch over the
    avoidance, and the dry road), 10 s, 4wisd-dyc with oracle forces, the oracle friction
    bound and planner (as reproduce runs it), the paper's weights at the default 0.05 s
    prediction step: no collision, on the road, no toe left at the end."""
    from jax4wis.dyc import DYCConfig

    cfg = closed_loop.LoopConfig(controller="4wisd-dyc", estimator="oracle",
                                 dyc=DYCConfig(mu_mode="oracle"))
    mus = (0.85, 0.2)
    scens = [scenarios.paper_scenario(mu_low=m, planner="oracle") for m in mus]
    n = 1000
    logs = jax.jit(jax.vmap(lambda sc: closed_loop.simulate(P, mpc.MPCWeights(), sc, n, cfg)[1]))(
        scenarios.stack(scens))
    for i, mu in enumerate(mus):
        g = jax.tree.map(lambda v, i=i: np.asarray(v)[i], logs)
        m = metrics.compute(g, scens[i].scene, float(scens[i].speed), P, 0.01, 10.0)
        assert not m["collision"], (mu, m["min_obstacle_clearance_m"])
        assert not m["left_road"], mu
        assert m["max_departure_m"] < 0.5, (mu, m["max_departure_m"])
        assert m["qp_not_converged_steps"] <= n // 100, (mu, m["qp_not_converged_steps"])
        assert g.x[-1] > 200.0  # it kept going at about 80 km/h
        d = np.rad2deg(g.delta[-1])
        assert abs(d[0] - d[1]) < 0.5 and abs(d[2] - d[3]) < 0.5, d


@pytest.mark.parametrize("controller", closed_loop.CONTROLLERS)
def test_no_toe_drift_on_a_straight_road(controller):
    """3 s of straight driving at 80 km/h with the tuned weights (Q = 50, R = 1) at their
    0.01 s prediction step, where the drift shows: with the toe term each axle's toe
    (left minus right steer) stays under 0.5 deg; without it, it drifts past 0.5 deg
    (1.6-20 deg measured), which the control model cannot see. (The default weights at
    0.05 s move the wheels too little to drift; their toe at the end of the paper scene
    is checked above and in reproduce's runs.)"""
    import dataclasses

    from jax4wis.dyc import DYCConfig

    scen = scenarios.Scenario(road=RoadParams.uniform(0.85),
                              scene=apf.for_speed(units.kmh(80.0), obstacle_x=1e4),
                              speed=jnp.asarray(units.kmh(80.0)))
    cfg = closed_loop.LoopConfig(controller=controller, dyc=DYCConfig(mu_mode="oracle"))
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, dt_pred=cfg.mpc.dt))
    ws = [mpc.TUNED, mpc.TUNED.replace(toe=0.0)]
    wb = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x, jnp.float32) for x in v]), *ws)
    delta = jax.jit(jax.vmap(lambda w: closed_loop.simulate(P, w, scen, 300, cfg)[1].delta))(wb)
    d = np.rad2deg(np.asarray(delta[:, -1], np.float64))
    toe = np.abs(np.stack([d[:, 0] - d[:, 1], d[:, 2] - d[:, 3]], 1))
    assert np.all(toe[0] < 0.5), toe
    assert np.max(toe[1]) > 0.5, toe


def test_force_rmse_is_over_the_steps_before_the_run_was_stopped(straight_runs):
    """A log whose car is frozen (off_road) from step 60: the RMSE is over steps 0-59."""
    batch, log = straight_runs
    g = jax.tree.map(lambda v: np.asarray(v)[1].astype(np.float64), log)
    rng = np.random.default_rng(0)
    fy_hat = g.fy + rng.normal(0.0, 100.0, g.fy.shape)
    fy_hat[60:] += 5000.0   # what a frozen car's estimate could be: not counted
    off = np.zeros(len(g.x))
    off[60:] = 1.0
    g = g._replace(fy_hat=fy_hat, off_road=off)
    sc = jax.tree.map(lambda v: v[1], batch)
    m = metrics.compute(g, sc.scene, float(sc.speed), P, 0.01, 1.0)
    want = np.sqrt(np.mean((g.fy[:60] - fy_hat[:60]) ** 2, axis=0))
    np.testing.assert_allclose([m["rmse_fy_N"][w] for w in ("FL", "FR", "RL", "RR")], want,
                               rtol=1e-12)
    assert m["rmse_steps"] == 60


def test_summary_counts_a_nonfinite_run_as_off_the_road():
    """``metrics.summarize``, the one rule of every sweep summary: rates over all runs, a
    non-finite run (None) off the road and not a collision; medians over the finite runs."""
    def run(dep, col, left, fy, fx, beta):
        return {"max_departure_m": dep, "collision": col, "left_road": left,
                "max_beta_error_deg": beta, "rmse_fy_N": dict(zip("ABCD", fy)),
                "rmse_fx_N": dict(zip("ABCD", fx))}
    ms = [run(0.1, False, False, [10, 20, 30, 40], [1, 2, 3, 4], 0.5),
          run(0.3, True, False, [50, 60, 70, 80], [5, 6, 7, 9], 1.5),
          run(2.0, False, True, [90, 90, 90, 90], [8, 8, 8, 8], 3.0), None]
    s = metrics.summarize(ms)
    assert (s["runs"], s["nonfinite_runs"]) == (4, 1)
    assert (s["collision_rate"], s["left_road_rate"], s["on_road_no_collision_rate"]) == (
        0.25, 0.5, 0.25)
    assert s["median_max_departure_m"] == 0.3 and s["median_max_beta_error_deg"] == 1.5
    assert s["p90_max_departure_m"] == pytest.approx(0.3 + 0.8 * 1.7)
    assert s["median_mean_fy_rmse_N"] == 65.0           # of 25, 65, 90
    assert (s["median_worst_fy_rmse_N"], s["median_worst_fx_rmse_N"]) == (80, 8)
    empty = metrics.summarize([None, None])
    assert empty["left_road_rate"] == 1.0 and empty["median_max_departure_m"] is None
    assert metrics.summarize([])["on_road_no_collision_rate"] is None
