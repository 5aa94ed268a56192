"""Side-slip from estimated forces: the linear-tire axle inversion and the observer that
keeps the paper's eq. 21 integration from drifting, against closed forms written out here."""

import numpy as np
import pytest

from jax4wis import closed_loop, models, units
from jax4wis.params import VehicleParams

P = VehicleParams()
M, LF, LR = float(P.mass), float(P.lf), float(P.lr)
C = np.array([float(P.cf)] * 2 + [float(P.cr)] * 2)
X = np.array([LF, LF, -LR, -LR])


def _linear_forces(delta, vx, vy, r):
    """Per-tire linear lateral forces C_i (delta_i - (vy + x_i r) / vx), written out."""
    return C * (delta - (vy + X * r) / vx)


def _steady(delta, vx, beta):
    """The yaw rate at which eq. 21 (fx = 0, linear forces) holds beta constant:
    sum C_i (delta_i - tan beta - x_i r / vx) cos(delta_i - beta) = m vx r, solved for r."""
    c = np.cos(delta - beta)
    return np.sum(C * (delta - np.tan(beta)) * c) / (M * vx + np.sum(C * X * c) / vx)


def test_axle_inversion_recovers_the_lateral_velocity_of_linear_tires():
    rng = np.random.default_rng(3)
    for _ in range(20):
        vx, vy, r = rng.uniform(8, 35), rng.uniform(-1, 1), rng.uniform(-0.4, 0.4)
        df, dr = rng.uniform(-0.1, 0.1, 2)
        delta = np.array([df, df, dr, dr])
        vy_hat, per_axle = models.axle_lateral_velocity(P, vx, r, delta,
                                                        _linear_forces(delta, vx, vy, r))
        np.testing.assert_allclose(np.asarray(per_axle), [vy, vy], atol=1e-4)
        np.testing.assert_allclose(float(vy_hat), vy, atol=1e-4)


def _run(mode, bias, gain=2.0, seconds=5.0, dt=0.01):
    vx, beta0 = units.kmh(80.0), units.deg(1.5)
    delta = np.array([1.0, 1.0, 0.3, 0.3]) * units.deg(1.0)
    r = _steady(delta, vx, beta0)
    fy = _linear_forces(delta, vx, vx * np.tan(beta0), r) + bias
    fx, fz = np.zeros(4), np.full(4, 20000.0)    # light utilisation: fully trusted
    beta = beta0
    for _ in range(int(seconds / dt)):
        if mode == "integrate":
            beta, _ = models.sideslip_step(P, beta, vx, r, delta, fx, fy, dt)
        else:
            beta, _ = models.sideslip_observer_step(P, beta, vx, r, delta, fx, fy, fz, 1.0,
                                                    dt, gain)
    return float(beta) - beta0, dict(vx=vx, beta=beta0, delta=delta, fz=fz, dt=dt, gain=gain)


def test_without_force_error_both_hold_the_true_side_slip():
    for mode in ("integrate", "observer"):
        err, _ = _run(mode, 0.0)
        assert abs(err) < units.deg(1e-3)


def test_a_force_bias_drifts_the_integration_and_the_observer_settles_where_written():
    bias = 100.0                                  # N on every tire
    drift, _ = _run("integrate", bias)
    err, k = _run("observer", bias)
    # eq. 21: the bias adds 4 b cos(delta - beta) / (m vx) to beta_dot, for 5 s
    a = np.sum(bias * np.cos(k["delta"] - k["beta"])) / (M * k["vx"])
    np.testing.assert_allclose(drift, a * 5.0, rtol=0.02)
    # observer: the axle inversion reads the bias as vy error -vx 2 b / C_axle (weights
    # C_axle^2), and the discrete pull k_d = gain trust dt settles at
    # e = e_m + a (1 / (gain trust) - dt), trust = (1 - u / 0.5)^2
    ca = np.array([2 * C[0], 2 * C[2]])
    w = ca**2 / np.sum(ca**2)
    e_m = -np.sum(w * 2 * bias / ca)
    fy = _linear_forces(k["delta"], k["vx"], k["vx"] * np.tan(k["beta"]),
                        _steady(k["delta"], k["vx"], k["beta"])) + bias
    fy_a = np.array([fy[0] + fy[1], fy[2] + fy[3]])
    u = np.max(np.abs(fy_a) / (2 * k["fz"][0]))
    trust = (1 - u / 0.5) ** 2
    expect = e_m + a * (1.0 / (k["gain"] * trust) - k["dt"])
    np.testing.assert_allclose(err, expect, rtol=0.03)
    assert abs(err) < 0.1 * abs(drift)


def test_beyond_the_linear_range_the_observer_is_the_integration():
    vx, r, beta = 20.0, 0.3, 0.02
    delta = np.full(4, 0.05)
    fx, fy = np.zeros(4), np.array([3000.0, 3200.0, 2500.0, 2600.0])
    fz = np.full(4, 4000.0)                    # u = 6200 / (0.85 * 8000) > 0.5
    got = models.sideslip_observer_step(P, beta, vx, r, delta, fx, fy, fz, 0.85, 0.01, 5.0)
    ref = models.sideslip_step(P, beta, vx, r, delta, fx, fy, 0.01)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-6)


def test_loop_config_checks_the_side_slip_settings():
    with pytest.raises(ValueError, match="sideslip"):
        closed_loop.LoopConfig(sideslip="kalman")
    with pytest.raises(ValueError, match="sideslip_gain"):
        closed_loop.LoopConfig(sideslip_gain=-1.0)


def test_a_zero_gain_observer_is_the_integration_bit_for_bit():
    """``Scenario.sideslip_scale = 0`` zeroes the observer's gain: in the linear range,
    where the pull is strongest, every step is then eq. 21-22's exactly, so one compiled
    loop runs both side-slip estimates."""
    rng = np.random.default_rng(5)
    for _ in range(10):
        vx, r, beta = rng.uniform(8, 35), rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05)
        delta, fy = rng.uniform(-0.05, 0.05, 4), rng.uniform(-300, 300, 4)
        fx, fz = rng.uniform(-200, 200, 4), np.full(4, 4000.0)
        got = models.sideslip_observer_step(P, beta, vx, r, delta, fx, fy, fz, 0.85, 0.01,
                                            2.0 * 0.0)
        ref = models.sideslip_step(P, beta, vx, r, delta, fx, fy, 0.01)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
