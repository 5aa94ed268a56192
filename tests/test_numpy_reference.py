"""The JAX truth plant against the independent NumPy implementation.

``jax4wis.testing.numpy_plant`` re-derives the plant from the documented
equations (mass matrix from the kinetic energy, LU solve instead of the unrolled
Cholesky). In float64 the two must agree to round-off on random, physically
sensible states, on a road with a low-friction patch, and over a short rollout.
"""

import ast
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax4wis import rollout as rollout_lib
from jax4wis import vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams
from jax4wis.testing import numpy_plant as npp

# Single evaluation, float64. Both sides do the same O(100) floating-point
# operations in different orders, with different but equal formulas (e.g.
# cos(atan z) vs 1/sqrt(1 + z^2)), and solve the 5x5 body system by different
# methods (Cholesky vs LU; M is well conditioned, cond ~8), so they differ by a
# few hundred eps (2.2e-16) at most: ~2e-15 observed. 1e-9 leaves a wide
# margin for other BLAS/libm builds and still fails on any changed coefficient
# (a 1e-4 change of one tire or road constant shows up as > 1e-7).
RTOL_EVAL = 1e-9
# Rollout, float64, 500 RK4 steps: the per-step round-off (~1e-15) accumulates
# and is amplified by the flow (stiff slip lags, a friction transition) to
# ~1e-13 observed. 1e-7 relative and absolute (SI units: 0.1 um, 0.1 urad, ...)
# keeps the same wide margin.
TOL_ROLLOUT = 1e-7

PATCH = dict(mu_base=0.85, mu_patch=0.2, x0=10.0, x1=30.0)
VP = VehicleParams()


def _road(kind):
    """Friction map with float64 leaves.

    ``RoadParams.patch`` stores float32 leaves, and the JAX map computes
    ``patch_mu - mu_base`` in that dtype (a 1e-8 relative rounding); both sides
    are given float64 copies of the same values instead.
    """
    if kind == "uniform":
        road = RoadParams.uniform(0.85)
    else:
        road = RoadParams.patch(PATCH["mu_base"], PATCH["mu_patch"], PATCH["x0"], PATCH["x1"])
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), road)


def _random_states(rng, n, near_edges=False):
    """(n, 30) states and (n, 8) commands in physically sensible ranges.

    With ``near_edges`` one random contact patch of each car is put within
    ~0.2 m (the edge length) of a patch border at X = 10 or 30 m.
    """
    u = lambda lo, hi, size=(n,): rng.uniform(lo, hi, size)  # noqa: E731
    x = np.zeros((n, npp.N_STATE))
    x[:, npp.X] = u(-20.0, 50.0)
    x[:, npp.Y] = u(-5.0, 5.0)
    x[:, npp.PSI] = u(-np.pi, np.pi)
    x[:, npp.VX] = u(0.0, 35.0)
    x[:, npp.VY] = u(-1.5, 1.5)
    x[:, npp.R] = u(-0.5, 0.5)
    x[:, npp.ROLL] = u(-0.05, 0.05)
    x[:, npp.PITCH] = u(-0.05, 0.05)
    x[:, npp.ROLL_RATE] = u(-0.3, 0.3)
    x[:, npp.PITCH_RATE] = u(-0.3, 0.3)
    rolling = x[:, npp.VX, None] / VP.r_eff
    x[:, npp.OMEGA] = rolling * (1.0 + u(-0.1, 0.1, (n, 4))) + u(-1.0, 1.0, (n, 4))
    x[:, npp.KAPPA] = u(-0.2, 0.2, (n, 4))
    x[:, npp.ALPHA] = u(-0.2, 0.2, (n, 4))
    x[:, npp.DELTA] = u(-0.3, 0.3, (n, 4))
    x[:, npp.TORQUE] = u(-800.0, 800.0, (n, 4))
    x[:, npp.UNSPRUNG_AX] = u(-10.0, 10.0)
    x[:, npp.UNSPRUNG_AY] = u(-10.0, 10.0)
    if near_edges:
        P = npp.NumpyParams.from_params(VP)  # for the wheel positions only
        i = rng.integers(0, 4, n)
        border = rng.choice([PATCH["x0"], PATCH["x1"]], n)
        c, s = np.cos(x[:, npp.PSI]), np.sin(x[:, npp.PSI])
        # X of contact patch i is X_O + x_i cos psi - y_i sin psi
        x[:, npp.X] = border + rng.normal(0.0, 0.1, n) - P.wheel_x[i] * c + P.wheel_y[i] * s
    # commands beyond the steer (0.52 rad) and torque (1000 N m) limits, and steps
    # large enough to hit the steer-rate limit
    cmd = np.concatenate([u(-0.6, 0.6, (n, 4)), u(-1200.0, 1200.0, (n, 4))], axis=1)
    return x, cmd


def _special_states():
    """Corner cases: stand-still, a lifted wheel, reversing, a level straight run, two
    and three wheels lifted (roll and pitch beyond what the car reaches, rates)."""
    x = np.zeros((7, npp.N_STATE))
    x[1, npp.VX] = 20.0
    x[1, npp.OMEGA] = 20.0 / VP.r_eff
    x[1, npp.ROLL] = 0.05
    x[1, npp.ROLL_RATE] = 4.0           # damper unloads the left wheels below zero
    x[2, npp.VX] = -3.0
    x[2, npp.OMEGA] = -3.0 / VP.r_eff
    x[2, npp.DELTA] = [0.2, 0.2, -0.1, -0.1]
    x[3, npp.VX] = 30.0
    x[3, npp.OMEGA] = 30.0 / VP.r_eff
    x[3, npp.X] = PATCH["x0"]
    x[4:, npp.VX] = 15.0
    x[4:, npp.OMEGA] = 15.0 / VP.r_eff * np.array([1.0, 1.05, 0.9, 1.1])
    x[4:, npp.ALPHA] = 0.1
    x[4:, npp.DELTA] = 0.2
    x[4, npp.ROLL], x[4, npp.ROLL_RATE] = 0.2, 1.0                    # both left wheels
    x[5, npp.ROLL], x[5, npp.PITCH], x[5, npp.PITCH_RATE] = 0.3, 0.25, 1.0  # all but FR
    x[6, npp.ROLL], x[6, npp.PITCH] = -0.15, -0.12                     # FR
    cmd = np.zeros((7, npp.N_CMD))
    cmd[1, npp.CMD_TORQUE] = 300.0
    cmd[2, npp.CMD_STEER] = [0.5, 0.5, 0.0, 0.0]
    return x, cmd


def _command(u):
    """(..., 8) array -> vehicle.Command."""
    u = jnp.asarray(u)
    return vehicle.Command(steer=u[..., npp.CMD_STEER], torque=u[..., npp.CMD_TORQUE])


def _assert_close(actual, desired, rtol, what):
    """Elementwise |a - d| <= rtol (|d| + max over the batch of |d|), per column.

    The absolute part scales with the column's typical size, so columns that
    are zero or cancel in some rows (e.g. yaw moment of a straight run) are
    compared at the precision of their non-zero rows.
    """
    actual, desired = np.asarray(actual), np.asarray(desired)
    scale = np.max(np.abs(desired), axis=0, keepdims=True)
    err = np.abs(actual - desired)
    bound = rtol * (np.abs(desired) + scale)
    bad = err > bound
    assert not np.any(bad), (
        f"{what}: {bad.sum()} elements differ; worst |a-d|/bound = {np.max(err / bound):.3g} "
        f"at {np.unravel_index(np.argmax(err / bound), err.shape)}")
    assert np.all(np.isfinite(actual)), what


def test_independence():
    """The reference imports no plant module except VehicleState in its converter."""
    tree = ast.parse(inspect.getsource(npp))
    forbidden = {"jax4wis.vehicle", "jax4wis.tire", "jax4wis.road", "jax4wis.rollout",
                 "jax4wis.integrators"}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            if names & forbidden:
                assert node.module == "jax4wis.vehicle" and [a.name for a in node.names] == [
                    "VehicleState"], ast.dump(node)
        if isinstance(node, ast.Import):
            assert not {a.name for a in node.names} & forbidden, ast.dump(node)


@pytest.mark.parametrize("road_kind", ["uniform", "patch"])
def test_derivative_matches_jax(road_kind):
    rng = np.random.default_rng(0 if road_kind == "uniform" else 1)
    with jax.enable_x64(True):
        road = _road(road_kind)
        parts = [_random_states(rng, 48), _special_states()]
        if road_kind == "patch":
            parts.append(_random_states(rng, 48, near_edges=True))
        x = np.concatenate([p[0] for p in parts])
        cmd = np.concatenate([p[1] for p in parts])

        evaluate = jax.jit(jax.vmap(vehicle.evaluate, in_axes=(None, None, 0, 0)))
        rates, out = evaluate(VP, road, npp.flat_to_state(jnp.asarray(x)), _command(cmd))
        xdot_jax = npp.state_to_flat(rates)
        assert xdot_jax.dtype == np.float64

        P = npp.NumpyParams.from_params(VP, road)
        xdot, out_np = npp.derivative(P, x, cmd)

    assert xdot.shape == (x.shape[0], npp.N_STATE) and xdot.dtype == np.float64
    if road_kind == "patch":  # the patch edges are really sampled
        mu = out_np["mu"]
        assert np.any((mu > 0.3) & (mu < 0.75)) and np.any(mu < 0.21) and np.any(mu > 0.84)
    lifted = (out_np["fz"] == 0.0).sum(axis=1)
    assert np.any(lifted == 1) and np.any(lifted == 2) and np.any(lifted == 3)  # wheels off
    np.testing.assert_allclose(out_np["fz"].sum(axis=1), VP.mass * VP.g, rtol=1e-12)
    for name, cols in npp.STATE_COLUMNS.items():
        _assert_close(xdot[:, cols], xdot_jax[:, cols], RTOL_EVAL, f"d {name}/dt")
    for name in vehicle.Outputs._fields:
        _assert_close(out_np[name], getattr(out, name), RTOL_EVAL, name)


def _rollout_case():
    """Four cars, 0.5 s of steer and torque commands at 100 Hz (T = 50)."""
    cfg = PlantConfig(dt=1e-3, n_sub=10)
    n_steps = 50
    speeds = np.array([8.0, 20.0, 30.0, 15.0])
    x0 = np.zeros((4, npp.N_STATE))
    x0[:, npp.X] = [0.0, 6.0, 20.0, -5.0]   # cars 1 and 2 enter / leave the patch
    x0[:, npp.Y] = [0.0, 1.0, -2.0, 0.5]
    x0[:, npp.PSI] = [0.0, 0.05, -0.1, 0.3]
    x0[:, npp.VX] = speeds
    x0[:, npp.OMEGA] = speeds[:, None] / VP.r_eff
    t = np.arange(n_steps) * cfg.control_dt
    cmds = np.zeros((n_steps, 4, npp.N_CMD))
    amp = np.array([0.15, 0.05, 0.03, 0.25])
    front = amp * np.sin(2.0 * np.pi * t[:, None] / 0.5)
    cmds[:, :, 0] = cmds[:, :, 1] = front
    cmds[:, :, 2] = cmds[:, :, 3] = -0.3 * front        # counter-steer at the rear
    cmds[t >= 0.1, 3, 0:2] = 0.4                        # steer step: rate-limited
    drive = 300.0 + 500.0 * np.sin(2.0 * np.pi * t[:, None] / 0.25 + np.arange(4))
    cmds[:, :, 4:8] = drive[:, :, None] + np.array([200.0, -200.0, 100.0, -100.0])
    cmds[t >= 0.3, 0, 4:8] = -1500.0                    # hard braking, torque-limited
    return cfg, x0, cmds


def test_rollout_matches_jax():
    cfg, x0, cmds = _rollout_case()
    with jax.enable_x64(True):
        road = _road("patch")
        sim = jax.jit(jax.vmap(
            lambda s, c: rollout_lib.simulate(VP, road, s, c, cfg)[1][0], in_axes=(0, 1)))
        states = sim(npp.flat_to_state(jnp.asarray(x0)), _command(cmds))
        traj_jax = np.swapaxes(npp.state_to_flat(states), 0, 1)   # (B, T, 30) -> (T, B, 30)
        P = npp.NumpyParams.from_params(VP, road)
        traj = npp.rollout(P, x0, cmds, cfg.dt, cfg.n_sub)

    assert traj.shape == cmds.shape[:2] + (npp.N_STATE,) and traj.dtype == np.float64
    # the case exercises what it is meant to: patch crossing and a skid under braking
    mu_final = npp.friction(P, traj[:, :, npp.X], traj[:, :, npp.Y])
    assert mu_final[0, 1] > 0.8 and mu_final[-1, 1] < 0.25 and mu_final[-1, 2] > 0.8
    np.testing.assert_allclose(traj, traj_jax, rtol=TOL_ROLLOUT, atol=TOL_ROLLOUT)


def test_float32():
    """float32 states give float32 results that match float64 to single precision."""
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        road = _road("patch")
    x, cmd = _random_states(rng, 16, near_edges=True)
    P = npp.NumpyParams.from_params(VP, road)
    xdot64, out64 = npp.derivative(P, x, cmd)
    xdot32, out32 = npp.derivative(P, x.astype(np.float32), cmd.astype(np.float32))
    assert xdot32.dtype == np.float32
    assert all(v.dtype == np.float32 for v in out32.values())
    _assert_close(xdot32, xdot64, 1e-3, "float32 derivative")
    cfg, x0, cmds = _rollout_case()
    traj32 = npp.rollout(P, x0.astype(np.float32), cmds[:5], cfg.dt, cfg.n_sub)
    traj64 = npp.rollout(P, x0, cmds[:5], cfg.dt, cfg.n_sub)
    assert traj32.dtype == np.float32
    _assert_close(traj32, traj64, 1e-3, "float32 rollout")
