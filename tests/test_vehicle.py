"""Physics facts of the truth plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import N_STEPS, hold, simulate

from jax4wis import integrators, manoeuvres, rollout, units, vehicle
from jax4wis.params import RoadParams, VehicleParams

V80 = units.kmh(80.0)


def _random_states(params, key, n):
    ks = jax.random.split(key, 8)
    u = lambda k, lo, hi, shape=(n,): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa
    s = jax.vmap(lambda v: vehicle.initial_state(params, v))(u(ks[0], 0.0, 35.0))
    return s.replace(roll=u(ks[1], -0.06, 0.06), pitch=u(ks[2], -0.04, 0.04),
                     roll_rate=u(ks[3], -0.5, 0.5), pitch_rate=u(ks[4], -0.5, 0.5),
                     r=u(ks[5], -0.5, 0.5), alpha=u(ks[6], -0.2, 0.2, (n, 4)),
                     delta=u(ks[7], -0.3, 0.3, (n, 4)))


def test_wheel_loads_sum_to_weight(params):
    """Suspension loads sum to m g (elastic centre under the CG); so do the tire loads
    after lift-off, with wheels in the air (roll to 0.2 rad, 4 rad/s)."""
    s = _random_states(params, jax.random.key(0), 256)
    fz = jax.vmap(lambda x: vehicle.wheel_loads(params, x))(s)
    np.testing.assert_allclose(np.asarray(fz).sum(-1), params.mass * params.g, rtol=2e-6)
    s = s.replace(roll=s.roll * 3.0, roll_rate=s.roll_rate * 8.0, pitch_rate=s.pitch_rate * 4.0)
    raw = jax.vmap(lambda x: vehicle.wheel_loads(params, x))(s)
    fz = np.asarray(jax.vmap(lambda f: vehicle.lift_off(params, f))(raw))
    assert np.sum(np.asarray(raw) < 0) > 20 and np.all(fz >= 0)
    np.testing.assert_allclose(fz.sum(-1), params.mass * params.g, rtol=2e-6)
    lifted = np.asarray(raw) < 0
    assert np.all(fz[lifted] == 0.0)


def test_straight_driving_is_exactly_symmetric(params, dry):
    s0 = vehicle.initial_state(params, V80)
    _, (st, out) = simulate(params, dry, s0, hold(0.0, 120.0))
    for name in ("vy", "r", "roll", "roll_rate", "y", "psi"):
        assert np.all(np.asarray(getattr(st, name)) == 0.0), name
    assert np.all(np.asarray(out.fy) == 0.0)
    assert float(st.vx[-1]) > V80  # 120 N m per wheel exceeds the resistance: it speeds up


def test_mirrored_steer_gives_mirrored_response(params, dry):
    rng = np.random.default_rng(1)
    t = np.arange(N_STEPS) * 0.01
    steer = np.deg2rad(2.0) * np.sin(2 * np.pi * np.array([0.4, 0.5, 0.3, 0.6]) * t[:, None])
    torque = 80.0 + 60.0 * rng.standard_normal((N_STEPS, 4))
    mirror = [1, 0, 3, 2]
    s0 = vehicle.initial_state(params, V80)
    _, (a, _) = simulate(params, dry, s0, vehicle.Command(jnp.asarray(steer, jnp.float32),
                                                          jnp.asarray(torque, jnp.float32)))
    _, (b, _) = simulate(params, dry, s0, vehicle.Command(
        jnp.asarray(-steer[:, mirror], jnp.float32), jnp.asarray(torque[:, mirror], jnp.float32)))
    for name in ("vy", "r", "roll", "y", "psi"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert np.max(np.abs(x)) > 1e-3, name  # the manoeuvre excites it
        np.testing.assert_allclose(y, -x, atol=1e-5 * np.max(np.abs(x)), err_msg=name)
    np.testing.assert_allclose(np.asarray(b.vx), np.asarray(a.vx), rtol=1e-6)


def test_small_steer_yaw_rate_gain_matches_bicycle_model(params, dry):
    delta = units.deg(0.5)
    s0 = vehicle.initial_state(params, V80)
    _, torque = manoeuvres.commands(params, manoeuvres.make("step", 0.0), jnp.zeros(N_STEPS),
                                    V80, jax.random.key(0))
    _, (st, _) = simulate(params, dry, s0, vehicle.Command(
        jnp.zeros((N_STEPS, 4)).at[50:, :2].set(delta), torque))
    vx, r = float(st.vx[-1]), float(st.r[-1])
    assert abs(float(st.r[-1] - st.r[-20])) < 1e-3 * abs(r)  # settled
    wb = params.lf + params.lr
    k_us = params.mass * (params.lr * params.cr - params.lf * params.cf) / (
        2 * params.cf * params.cr * wb)
    r_bicycle = vx / (wb + k_us * vx**2) * delta
    assert abs(r / r_bicycle - 1) < 0.10, (r, r_bicycle)


@pytest.mark.parametrize("mu", [0.85, 0.2])
def test_ramp_steer_lateral_acceleration_bounded_by_friction(params, mu):
    road = RoadParams.uniform(mu)
    t = jnp.arange(N_STEPS) * 0.01
    man = manoeuvres.make("ramp", units.deg(8.0), t0=0.2, period=2.5)
    steer, torque = manoeuvres.commands(params, man, t, V80, jax.random.key(0))
    _, (st, out) = simulate(params, road, vehicle.initial_state(params, V80),
                            vehicle.Command(steer, torque))
    ay = np.abs(np.asarray(out.ay))
    assert ay.max() > 0.8 * mu * units.G  # the ramp reaches the limit
    assert ay.max() <= 1.05 * mu * units.G


def test_energy_never_rises_without_drive_torque(params, dry):
    t = jnp.arange(N_STEPS) * 0.01
    steer = units.deg(3.0) * jnp.sin(2 * jnp.pi * 0.5 * t)[:, None] * jnp.array([1, 1, 0.3, 0.3])
    for road in (dry, RoadParams.patch(0.85, 0.2, 20.0, 40.0)):
        _, (st, _) = simulate(params, road, vehicle.initial_state(params, V80),
                              vehicle.Command(steer, jnp.zeros((N_STEPS, 4))))
        e = np.asarray(vehicle.energy(params, st), np.float64)
        e0 = float(vehicle.energy(params, vehicle.initial_state(params, V80)))
        assert np.all(np.diff(np.concatenate([[e0], e])) <= 1e-7 * e0)


def test_free_body_conserves_energy():
    """No tire forces (mu ~ 0), no dampers, drag or rolling resistance: T + V is constant,
    which checks the roll/pitch/yaw coupling terms of the body equations."""
    with jax.enable_x64(True):
        p = VehicleParams(ride_damping=0.0, f_rr=0.0, cd_area=0.0)
        road = RoadParams.uniform(1e-12)
        s0 = vehicle.initial_state(p, 20.0).replace(
            r=jnp.asarray(0.3), roll_rate=jnp.asarray(0.5), pitch_rate=jnp.asarray(-0.3),
            vy=jnp.asarray(1.0), roll=jnp.asarray(0.02))
        cmds = vehicle.Command(jnp.zeros((200, 4)), jnp.zeros((200, 4)))
        _, (st, _) = jax.jit(rollout.simulate)(p, road, s0, cmds)
        e = np.asarray(vehicle.energy(p, st))
        e0 = float(vehicle.energy(p, s0))
        assert np.max(np.abs(st.roll)) > 0.01  # it really rolls and pitches
        assert np.max(np.abs(e - e0)) / e0 < 1e-9


@pytest.mark.parametrize("unroll", [False, True])
def test_rk4_order_on_harmonic_oscillator(unroll):
    """Both forms of the step (stage loop, default; stages written out) are fourth order."""
    f = lambda x, w: jnp.stack([x[1], -w * w * x[0]])  # noqa: E731
    errs = []
    with jax.enable_x64(True):
        for n in (20, 40, 80, 160):
            step = integrators.rk4(f, 1.0 / n, unroll=unroll)
            x = jax.lax.fori_loop(0, n, lambda _, x: step(x, 2.0), jnp.array([1.0, 0.0]))
            errs.append(abs(float(x[0]) - np.cos(2.0)))
    slopes = -np.diff(np.log2(errs))
    assert np.all(np.abs(slopes - 4) < 0.15), slopes


def test_rk4_order_on_the_plant(params):
    """Error against a fine-step solution falls ~16x per halving of dt (at and below the
    plant's 1 ms)."""
    with jax.enable_x64(True):
        road = RoadParams.uniform(0.85)
        s0 = vehicle.initial_state(params, V80).replace(r=jnp.asarray(0.1),
                                                          alpha=jnp.full(4, 0.01))
        cmd = vehicle.Command(jnp.array([0.02, 0.02, -0.005, -0.005]), jnp.full(4, 100.0))

        @jax.jit
        def run(dt, n):
            return jax.lax.fori_loop(
                0, n, lambda _, s: rollout.plant_step(params, road, s, cmd, dt), s0)

        t_end = 0.064
        ref = run(t_end / 1024, 1024)
        errs = []
        # dt = 2, 1, 0.5 ms: at 4 ms the lagged acceleration of the unsprung transfer,
        # driven by the stiff slip and wheel-spin loop (~200 rad/s), is not yet in
        # RK4's asymptotic range (2.8 from 4 to 2 ms, 3.8 from 2 to 1)
        for n in (32, 64, 128):
            s = run(t_end / n, n)
            errs.append(max(float(jnp.max(jnp.abs(a - b) / (jnp.abs(b) + 1.0)))
                            for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(ref))))
    slopes = -np.diff(np.log2(errs))
    assert np.all((slopes > 3.5) & (slopes < 4.5)), (errs, slopes)


def test_jit_vmap_equals_python_loop(params):
    masses = [1500.0, 1685.2, 1900.0]
    mus = [0.85, 0.5, 0.2]
    amps = [0.01, -0.02, 0.03]
    t = jnp.arange(N_STEPS) * 0.01

    def one(mass, mu, amp):
        steer = amp * jnp.sin(2 * jnp.pi * 0.5 * t)[:, None] * jnp.ones(4)
        return simulate(params.replace(mass=mass), RoadParams.uniform(mu),
                        vehicle.initial_state(params, V80),
                        vehicle.Command(steer, jnp.full((N_STEPS, 4), 80.0)))[1][0]

    batched = jax.jit(jax.vmap(one))(jnp.array(masses), jnp.array(mus), jnp.array(amps))
    for i in range(3):
        looped = one(jnp.asarray(masses[i]), jnp.asarray(mus[i]), jnp.asarray(amps[i]))
        for a, b in zip(jax.tree.leaves(looped), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=2e-5, atol=2e-5)


def test_gradients_match_finite_differences(params):
    """d(final Y)/d mu and d(final Y)/d(steer amplitude) through 1 s of the plant."""
    with jax.enable_x64(True):
        t = jnp.arange(100) * 0.01

        def final_y(mu, amp):
            road = RoadParams.patch(0.85, mu, 5.0, 60.0)
            steer = amp * jnp.sin(2 * jnp.pi * 0.8 * t)[:, None] * jnp.array([1, 1, 0.2, 0.2])
            s0 = vehicle.initial_state(params, V80)
            sT, _ = rollout.simulate(params, road, s0,
                                     vehicle.Command(steer, jnp.full((100, 4), 60.0)))
            return sT.y

        # forward mode (two inputs: it compiles in half the time of reverse mode); reverse
        # mode through the plant is checked by tests/test_diff_loop.py
        grad = jax.jit(jax.jacfwd(final_y, argnums=(0, 1)))
        f = jax.jit(final_y)
        mu0, amp0 = 0.3, units.deg(2.0)
        g_mu, g_amp = grad(mu0, amp0)
        h = 1e-5
        fd_mu = (f(mu0 + h, amp0) - f(mu0 - h, amp0)) / (2 * h)
        fd_amp = (f(mu0, amp0 + h) - f(mu0, amp0 - h)) / (2 * h)
    assert abs(float(g_mu)) > 1e-3 and abs(float(g_amp)) > 1e-3
    np.testing.assert_allclose(float(g_mu), float(fd_mu), rtol=1e-5)
    np.testing.assert_allclose(float(g_amp), float(fd_amp), rtol=1e-5)


@pytest.mark.parametrize("case", ["rest", "launch", "locked", "spin"])
def test_standstill_and_full_slip_stay_finite(params, case):
    speed, steer, torque, mu = {
        "rest": (0.0, 0.0, 0.0, 0.85),            # parked
        "launch": (0.0, 0.2, 600.0, 0.85),        # pull away steering from stand-still
        "locked": (V80, 0.05, -1000.0, 0.85),     # full regen braking locks the wheels
        "spin": (0.0, 0.0, 1000.0, 0.1),          # wheel spin on ice
    }[case]
    road = RoadParams.uniform(mu)
    _, (st, out) = simulate(params, road, vehicle.initial_state(params, speed),
                            hold(steer, torque))
    for leaf in jax.tree.leaves((st, out)):
        assert np.all(np.isfinite(np.asarray(leaf))), case
    if case == "rest":
        assert np.max(np.abs(np.asarray(st.vx))) < 1e-4
    if case == "locked":
        # it brakes hard (the rear wheels lock first and the car spins, so the body-axis
        # vx at the end depends on the spin's phase: the ground speed after 1 s)...
        assert float(np.hypot(st.vx[99], st.vy[99])) < 0.8 * V80
        assert np.min(np.asarray(st.kappa)) < -0.5  # ...with the wheels (nearly) locked
    if case == "spin":
        assert np.max(np.asarray(st.kappa)) > 0.5
