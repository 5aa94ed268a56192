"""Vehicle-dynamics facts of the truth plant, each against a closed form or an
independent computation named in its docstring (docs/design.md section 3).

Every car-level fact comes from one batch of runs compiled once (``_runs``: constant
commands, 1 kHz logging, 4 s), and the linear facts from one batch of Jacobians
(``_linearised``), so the file costs two compiles.

Notation: m total mass, m_s sprung mass at height h_s above the ground-level roll and
pitch axes, m_u = 4 m_unsprung at the wheel-centre height R (r_unloaded), so that
m h_cg = m_s h_s + m_u R; L wheelbase, t track, K_phi = K_f + K_r the roll stiffness,
K_f = k_f t^2 / 2 + k_arb_f (k_f one front corner spring), C_f, C_r Table I's per-tire
cornering stiffness.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jax.flatten_util import ravel_pytree

from jax4wis import rollout, units, vehicle
from jax4wis.params import PlantConfig, RoadParams, VehicleParams, no_validation

P = VehicleParams()
G = float(P.g)
M = float(P.mass)
W = M * G
L = float(P.wheelbase)
T_W = float(P.track)
LF, LR = float(P.lf), float(P.lr)
DT = 1e-3
N = 4000  # 4 s at 1 kHz
CFG = PlantConfig(dt=DT, n_sub=1)
V80 = units.kmh(80.0)
DEG = math.pi / 180.0


def _hold_torque(v):
    """[N m] per-wheel torque that balances drag and rolling resistance at speed ``v``."""
    return (float(P.f_rr) * W / 4 + 0.125 * float(P.rho_air * P.cd_area) * v * v) * float(P.r_eff)


def _front(deg):
    return [deg * DEG, deg * DEG, 0.0, 0.0]


# name: (parameter overrides, mu outside the patch, (patch mu, x0, x1), speed [m/s],
#        steer command (4,) [rad], torque command (4,) [N m], initial-state overrides)
_FAR = (None, 1e5, 1e5 + 1.0)  # a patch nobody reaches: uniform road
CASES = {
    # braking in a turn (the 2 deg and -150 N m per wheel on mu 0.2, scaled with mu)
    **{f"brake_turn_{mu}": ({}, mu, _FAR, V80, _front(2.0), [-750.0 * mu] * 4, {})
       for mu in (0.1, 0.2, 0.5, 0.85, 1.2)},
    # a wheel lifts in a steady turn: CG raised, stiff rear bar, so that the inner rear
    # wheel leaves the road (as on many front-drive hatchbacks) and the car goes on
    # turning on three wheels (t / 2 h_cg = 1.2 > mu: no rollover)
    "lift": ({"h_cg": 0.75, "k_arb_r": 100000.0}, 1.0, _FAR, 20.0, _front(4.0),
             [_hold_torque(20.0)] * 4, {}),
    # defaults at full lock on mu 1.5 (transient lift-off)
    "full_lock": ({}, 1.5, _FAR, V80, _front(30.0), [0.0] * 4, {}),
    # steady turns for load transfer, roll gradient, understeer and sideslip gains
    "turn_dry": ({}, 0.85, _FAR, 20.0, _front(2.0), [_hold_torque(20.0)] * 4, {}),
    "turn_ice": ({}, 0.3, _FAR, 20.0, _front(3.0), [_hold_torque(20.0)] * 4, {}),
    "small_steer": ({}, 0.85, _FAR, V80, _front(0.5), [_hold_torque(V80)] * 4, {}),
    "four_ws": ({}, 0.85, _FAR, V80, None, [_hold_torque(V80)] * 4, {}),  # steer set below
    # steady braking (longitudinal transfer), coast-down
    "brake": ({}, 0.85, _FAR, 25.0, [0.0] * 4, [-300.0] * 4, {}),
    "coast": ({}, 0.85, _FAR, 30.0, [0.0] * 4, [0.0] * 4, {}),
    "rest": ({}, 0.85, _FAR, 0.0, [0.0] * 4, [0.0] * 4, {}),
    # on every friction level, 1.5 times the steer the linear bicycle needs for mu g:
    # steady yaw rate bounded by mu g / V
    **{f"limit_{mu}": ({}, mu, _FAR, 20.0,
                       _front(1.5 * (L / 400.0 + float(P.understeer_gradient)) * mu * G / DEG),
                       [_hold_torque(20.0)] * 4, {})
       for mu in (0.1, 0.3, 0.6, 1.2)},
    # low speed: kinematic steering
    "kinematic": ({}, 0.85, _FAR, 3.0, _front(5.0), [_hold_torque(3.0)] * 4, {}),
    # tire relaxation: steer already at 1 deg, lagged slips at zero
    "relax": ({}, 0.85, _FAR, V80, _front(1.0), [_hold_torque(V80)] * 4,
              {"delta": np.array(_front(1.0))}),
    # friction patch 0.85 -> 0.2 from X = 5 m on, straight
    "patch": ({}, 0.85, (0.2, 5.0, 1e4), 10.0, [0.0] * 4, [_hold_torque(10.0)] * 4, {}),
    # small step steer for the comparison with the linearised plant
    "step": ({}, 0.85, _FAR, V80, _front(0.5), [_hold_torque(V80)] * 4, {}),
}


def _zero_sideslip_ratio(v):
    """Rear/front steer ratio of zero steady sideslip, linear bicycle (per-tire C):
    delta_r / delta_f = (m V^2 l_f / (2 C_r L) - l_r) / (m V^2 l_r / (2 C_f L) + l_f)."""
    cf, cr = float(P.cf), float(P.cr)
    return (M * v * v * LF / (2 * cr * L) - LR) / (M * v * v * LR / (2 * cf * L) + LF)


_K4WS = _zero_sideslip_ratio(V80)
CASES["four_ws"] = CASES["four_ws"][:4] + (
    [DEG, DEG, _K4WS * DEG, _K4WS * DEG],) + CASES["four_ws"][5:]


@functools.lru_cache(maxsize=None)
def _runs():
    """{case name: (states, outputs)} as NumPy, logged every 1 ms over 4 s."""
    names = list(CASES)
    plist, roads, s0s, cmds = [], [], [], []
    for name in names:
        over, mu, (pmu, x0, x1), v, steer, torque, init = CASES[name]
        p = P.replace(**{k: jnp.asarray(val, jnp.float32) for k, val in over.items()})
        plist.append(p)
        roads.append(RoadParams.patch(mu, mu if pmu is None else pmu, x0, x1))
        s = vehicle.initial_state(p, v)
        s0s.append(s.replace(**{k: jnp.asarray(val, jnp.float32) for k, val in init.items()}))
        cmds.append(vehicle.Command(jnp.broadcast_to(jnp.asarray(steer, jnp.float32), (N, 4)),
                                    jnp.broadcast_to(jnp.asarray(torque, jnp.float32), (N, 4))))
    with no_validation():
        stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
        batch = [stack(x) for x in (plist, roads, s0s, cmds)]
    sim = jax.jit(jax.vmap(lambda p, r, s, c: rollout.simulate(p, r, s, c, CFG)[1]))
    st, out = jax.tree.map(np.asarray, sim(*batch))
    return {n: (jax.tree.map(lambda a: a[i], st), jax.tree.map(lambda a: a[i], out))
            for i, n in enumerate(names)}


def _params(name):
    return P.replace(**CASES[name][0])


def _late(a, seconds=0.2):
    """Mean over the last ``seconds`` of a logged (N, ...) array: the quasi-steady value."""
    return np.asarray(a, np.float64)[-int(seconds / DT):].mean(axis=0)


def _tire_resultant(st, out):
    """(N,) [N] magnitude of the sum of the four tire forces, body axes."""
    c, s = np.cos(st.delta), np.sin(st.delta)
    fx = (c * out.fx - s * out.fy).sum(-1)
    fy = (s * out.fx + c * out.fy).sum(-1)
    return np.hypot(fx, fy)


def _roll_stiffness(p):
    """(K_f, K_r) [N m/rad]: corner springs at +-t/2 plus the anti-roll bars."""
    k = np.asarray(p.spring_rate, np.float64)
    t = float(p.track)
    return k[0] * t * t / 2 + float(p.k_arb_f), k[2] * t * t / 2 + float(p.k_arb_r)


def _moment_terms(p):
    ms, hs = float(p.m_sprung), float(p.h_s)
    mu_r = 4.0 * float(p.m_unsprung) * float(p.r_unloaded)
    return ms, hs, mu_r


# ---------------------------------------------------------------------------
# friction limit under combined slip, car level


def test_braking_in_a_turn_stays_within_friction_on_every_road():
    """Coulomb bound on the whole car: |sum of tire forces| <= mu sum Fz = mu m g (3 %),
    braking in a turn on mu 0.1-1.2 (before issue 24: 1.17 mu g on mu 0.1, 1.14 on 0.2)."""
    worst = {}
    for mu in (0.1, 0.2, 0.5, 0.85, 1.2):
        st, out = _runs()[f"brake_turn_{mu}"]
        worst[mu] = float(np.max(_tire_resultant(st, out)) / (mu * W))
        assert worst[mu] > 0.6, (mu, worst[mu])  # the manoeuvre reaches the limit
    assert max(worst.values()) <= 1.03, worst


# ---------------------------------------------------------------------------
# lift-off


def test_lifted_wheel_loads_sum_to_weight_and_stay_below_the_axle():
    """Vertical equilibrium sum Fz = m g (1 %) while a wheel is off the road, and no
    wheel carries more than its axle's load from the pitch moment balance of the whole
    car, F_front = (m g l_r - m h_cg a_x + m_s g h_s theta) / L (quasi-steady, 1 %)."""
    for name in ("lift", "full_lock"):
        st, out = _runs()[name]
        p = _params(name)
        wp = float(p.mass * p.g)
        total = out.fz.sum(-1) / wp
        assert np.max(np.abs(total - 1.0)) <= 0.01, (name, total.min(), total.max())
    st, out = _runs()["lift"]
    p = _params("lift")
    fz = _late(out.fz)
    assert np.all(out.fz[-500:, 2] == 0.0) and np.all(fz[[0, 1, 3]] > 1000.0), fz  # RL is off
    ms, hs, _ = _moment_terms(p)
    wp, hcg = float(p.mass * p.g), float(p.h_cg)
    front = (wp * LR - float(p.mass) * hcg * _late(out.ax) + ms * G * hs * _late(st.pitch)) / L
    rear = wp - front
    assert max(fz[0], fz[1]) <= 1.01 * front, (fz, front)
    assert fz[3] <= 1.01 * rear, (fz, rear)
    assert fz[3] >= 0.99 * rear  # RR carries the whole rear axle


# ---------------------------------------------------------------------------
# load transfer


def test_lateral_load_transfer_is_the_whole_car_moment_balance():
    """Total lateral transfer (right-side gain) from the roll moment balance of the
    whole car about the ground line: dFz t = m h_cg a_y + m_s g h_s sin(phi) (1 %),
    m h_cg = m_s h_s + m_u R (the unsprung masses at their own height)."""
    for name in ("turn_dry", "turn_ice"):
        st, out = _runs()[name]
        ms, hs, _ = _moment_terms(P)
        fz, ay, phi = _late(out.fz), _late(out.ay), _late(st.roll)
        got = 0.5 * ((fz[1] + fz[3]) - (fz[0] + fz[2]))
        want = (M * float(P.h_cg) * ay + ms * G * hs * math.sin(phi)) / T_W
        assert ay > 2.0
        assert abs(got / want - 1) <= 0.01, (name, got, want, got / want)


def test_longitudinal_load_transfer_is_the_whole_car_moment_balance():
    """Front-axle gain under steady braking from the pitch moment balance of the whole
    car: dF_front L = -m h_cg a_x + m_s g h_s sin(theta) (1 %); drag acts at ground level."""
    st, out = _runs()["brake"]
    ms, hs, _ = _moment_terms(P)
    fz, ax, th = _late(out.fz, 0.5), _late(out.ax, 0.5), _late(st.pitch, 0.5)
    got = (fz[0] + fz[1]) - 2 * float(P.fz_static[0])
    want = (-M * float(P.h_cg) * ax + ms * G * hs * math.sin(th)) / L
    assert ax < -1.5 and float(st.vx[-1]) > 5.0  # braking hard, still moving
    assert abs(got / want - 1) <= 0.01, (got, want, got / want)


def test_front_axle_transfer_follows_the_roll_stiffness_split():
    """Front-axle lateral transfer: the sprung part shared by roll stiffness plus the
    front unsprung masses' own, dF_f t = K_f / K_phi (m_s h_s a_y + m_s g h_s sin(phi))
    + 2 m_unsprung R a_y (1 %); the rear takes the rest."""
    kf, kr = _roll_stiffness(P)
    ms, hs, mu_r = _moment_terms(P)
    for name in ("turn_dry", "turn_ice"):
        st, out = _runs()[name]
        fz, ay, phi = _late(out.fz), _late(out.ay), _late(st.roll)
        sprung = ms * hs * ay + ms * G * hs * math.sin(phi)
        want_f = (kf / (kf + kr) * sprung + 0.5 * mu_r * ay) / T_W
        want_r = (kr / (kf + kr) * sprung + 0.5 * mu_r * ay) / T_W
        got_f = 0.5 * (fz[1] - fz[0])
        got_r = 0.5 * (fz[3] - fz[2])
        assert abs(got_f / want_f - 1) <= 0.01, (name, got_f, want_f)
        assert abs(got_r / want_r - 1) <= 0.01, (name, got_r, want_r)


def test_roll_gradient_matches_the_closed_form():
    """Steady roll per lateral acceleration of the sprung mass on springs and bars about
    a ground-level axis: phi / a_y = m_s h_s / (K_phi - m_s g h_s) (1 %); 4.85 deg/g for
    the defaults (params.py's comment)."""
    st, out = _runs()["turn_dry"]
    kf, kr = _roll_stiffness(P)
    ms, hs, _ = _moment_terms(P)
    want = ms * hs / (kf + kr - ms * G * hs)
    got = _late(st.roll) / _late(out.ay)
    assert abs(got / want - 1) <= 0.01, (got, want)
    assert abs(np.rad2deg(want) * units.G - 4.85) < 0.01


# ---------------------------------------------------------------------------
# handling


def test_understeer_gradient_against_the_linear_bicycle():
    """Understeer gradient from the steady state, K = (delta - L r / V) / a_y with
    a_y = r V, against the linear bicycle's K = m (l_r C_r - l_f C_f) / (2 C_f C_r L):
    same sign (understeer) and within 25 %; the yaw-rate gain r / delta = V / (L + K V^2)
    within 5 %."""
    st, out = _runs()["small_steer"]
    r, v = _late(st.r), _late(st.vx)
    delta = 0.5 * DEG
    k_plant = (delta - L * r / v) / (r * v)
    k_bic = float(P.understeer_gradient)
    assert k_bic > 0 and k_plant > 0
    assert abs(k_plant / k_bic - 1) <= 0.25, (k_plant, k_bic)
    gain_bic = v / (L + k_bic * v * v)
    assert abs(r / delta / gain_bic - 1) <= 0.05, (r / delta, gain_bic)


def test_sideslip_gain_against_the_linear_bicycle():
    """Steady sideslip at the CG of the linear bicycle,
    beta / delta = (l_r - m l_f V^2 / (2 C_r L)) / (L + K V^2), within 15 %."""
    st, _ = _runs()["small_steer"]
    v = _late(st.vx)
    beta = _late(st.vy) / v
    k_bic = float(P.understeer_gradient)
    want = (LR - M * LF * v * v / (2 * float(P.cr) * L)) / (L + k_bic * v * v) * 0.5 * DEG
    assert np.sign(beta) == np.sign(want)
    assert abs(beta / want - 1) <= 0.15, (beta, want)


def test_four_wheel_steer_at_the_zero_sideslip_ratio_cancels_sideslip():
    """Rear steer at the linear bicycle's zero-sideslip ratio (see ``_zero_sideslip_ratio``,
    +0.51 at 80 km/h) leaves under 10 % of the front-steer-only sideslip per yaw rate."""
    st4, _ = _runs()["four_ws"]
    st2, _ = _runs()["small_steer"]
    b4 = _late(st4.vy) / _late(st4.vx) / _late(st4.r)
    b2 = _late(st2.vy) / _late(st2.vx) / _late(st2.r)
    assert 0.4 < _K4WS < 0.6
    assert abs(b4) <= 0.1 * abs(b2), (b4, b2)


def test_steady_yaw_rate_is_bounded_by_friction():
    """Turning needs a_y = r V + dv_y/dt <= mu g, so over a window the mean of r V is at
    most mu g plus the change of v_y over the window: |r| <= mu g / V (2 %) on mu
    0.1-1.2, averaged over the last 2 s of 1.5 times the steer the linear bicycle needs
    for mu g (at the limit the car yaws to and fro slowly on low mu), and at least 70 %
    of it."""
    for mu in (0.1, 0.3, 0.6, 1.2):
        st, _ = _runs()[f"limit_{mu}"]
        rv = abs(_late(np.asarray(st.r, np.float64) * st.vx, 2.0)) / (mu * G)
        assert 0.7 <= rv <= 1.02, (mu, rv)


def test_low_speed_steering_is_kinematic():
    """At walking speed the tires barely slip: r = V tan(delta) / L (1.5 %)."""
    st, _ = _runs()["kinematic"]
    r, v = _late(st.r), _late(st.vx)
    want = v * math.tan(5.0 * DEG) / L
    assert abs(r / want - 1) <= 0.015, (r, want)


def test_coast_down_deceleration():
    """Coasting: m_eff dV/dt = -(1/2 rho C_d A V^2 + f_rr m g), m_eff = m + 4 I_w / R_e^2
    (the wheels' spin inertia), at the speed the car has after 2 s (1 %); and the static
    loads m g l_r / 2L, m g l_f / 2L of a parked car."""
    _, at_rest = _runs()["rest"]
    np.testing.assert_allclose(at_rest.fz[-1], [W * LR / (2 * L)] * 2 + [W * LF / (2 * L)] * 2,
                               rtol=1e-6)
    st, out = _runs()["coast"]
    i0, i1 = int(1.9 / DT), int(2.1 / DT)
    v = float(st.vx[(i0 + i1) // 2])
    got = (float(st.vx[i1]) - float(st.vx[i0])) / ((i1 - i0) * DT)
    m_eff = M + 4 * float(P.iw) / float(P.r_eff) ** 2
    want = -(0.5 * float(P.rho_air * P.cd_area) * v * v + float(P.f_rr) * W) / m_eff
    assert abs(got / want - 1) <= 0.01, (got, want)


def test_tire_relaxation_time():
    """Lagged slip after a steer step follows the kinematic slip through a first-order
    lag, sigma_y d(alpha)/dt = V (alpha_kin - alpha): the time constant
    (alpha_kin - alpha) / (d alpha / dt) is sigma_y / V, 18 ms at 80 km/h (1 %), with
    alpha_kin = -v_cy / v_cx from the logged motion of the front-left contact point."""
    st, _ = _runs()["relax"]
    tau = float(P.tire.sigma_y) / V80
    assert abs(tau - 0.018) < 5e-4
    d, vx, vy, r = (np.asarray(a, np.float64)[:60] for a in (st.delta[:, 0], st.vx, st.vy,
                                                             st.r))
    vbx, vby = vx - r * T_W / 2, vy + r * LF
    kin = (np.sin(d) * vbx - np.cos(d) * vby) / (np.cos(d) * vbx + np.sin(d) * vby)
    alpha = np.asarray(st.alpha[:60, 0], np.float64)
    rate = (alpha[2:] - alpha[:-2]) / (2 * DT)
    est = (kin[1:-1] - alpha[1:-1]) / rate
    assert alpha[17] > 0.5 * kin[17]  # the slip builds up over the first time constant
    assert abs(np.median(est[3:40]) / tau - 1) <= 0.01, (np.median(est[3:40]), tau)


def test_patch_friction_reaches_each_contact_point_in_turn():
    """Driving straight onto a patch: each contact point sees the mid-edge friction when
    it crosses the edge; the rear axle L / V after the front (2 %), left and right at the
    same time, and every wheel ends on the patch's mu."""
    st, out = _runs()["patch"]
    mid = 0.5 * (0.85 + 0.2)
    t = np.arange(N) * DT + DT
    cross = [np.interp(-mid, -out.mu[:, i], t) for i in range(4)]
    i0, i1 = int(cross[0] / DT), int(cross[2] / DT)
    v = float(np.mean(st.vx[i0:i1]))
    assert abs(cross[0] - cross[1]) < 1e-4 and abs(cross[2] - cross[3]) < 1e-4
    assert abs((cross[2] - cross[0]) / (L / v) - 1) <= 0.02, (cross, L / v)
    np.testing.assert_allclose(out.mu[-1], 0.2, atol=1e-5)


# ---------------------------------------------------------------------------
# the linearised plant


def _flat_derivative(p, road):
    s0 = vehicle.initial_state(p, 10.0)
    _, unravel = ravel_pytree(s0)

    def f(x, u):
        cmd = vehicle.Command(u[:4], u[4:])
        return ravel_pytree(vehicle.derivative(p, road, unravel(x), cmd))[0]
    return f


@functools.lru_cache(maxsize=None)
def _linearised(speeds):
    """{speed: (A, B)} Jacobians of the plant at straight running with the hold torque."""
    road = RoadParams.uniform(0.85)
    f = _flat_derivative(P, road)

    def one(v):
        x0 = ravel_pytree(vehicle.initial_state(P, v))[0]
        tq = (float(P.f_rr) * W / 4 + 0.125 * float(P.rho_air * P.cd_area) * v * v) * float(
            P.r_eff)
        u0 = jnp.concatenate([jnp.zeros(4), jnp.full(4, 1.0) * tq])
        return jax.jacfwd(f, 0)(x0, u0), jax.jacfwd(f, 1)(x0, u0)

    a, b = jax.jit(jax.vmap(one))(jnp.asarray(speeds, jnp.float32))
    return {v: (np.asarray(a[i], np.float64), np.asarray(b[i], np.float64))
            for i, v in enumerate(speeds)}


_SPEEDS = (0.0, 1.0, 5.0, 10.0, 20.0, float(np.float32(V80)), 30.0, 40.0)
_R = 5  # yaw rate's index in the flat state (x, y, psi, vx, vy, r, ...)


def test_rk4_is_stable_for_the_stiffest_mode_at_1khz():
    """RK4's amplification R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 at z = lambda dt, for
    every eigenvalue lambda of the linearised plant at 0-40 m/s: |R(z)| <= 1 wherever
    Re lambda <= 0 (the stiffest, the slip-wheel-spin loop, stays well inside)."""
    worst = 0.0
    for v, (a, _) in _linearised(_SPEEDS).items():
        lam = np.linalg.eigvals(a)
        z = lam * DT
        amp = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
        stable = lam.real <= 1e-6
        assert np.all(amp[stable] <= 1 + 1e-6), (v, lam[stable][np.argmax(amp[stable])])
        # any growing mode is slow and RK4 follows it: |R(z)| within 1e-4 of exp(Re z)
        assert np.all(np.abs(amp[~stable] - np.exp(z[~stable].real)) < 1e-4), (v, lam)
        worst = max(worst, float(np.max(np.abs(z))))
    assert worst < 1.0, worst


def _step_metrics(t, y):
    """(T90, overshoot): first time y reaches 90 % of its final value (interpolated
    between samples) and peak / final - 1."""
    final = y[-1]
    k = int(np.argmax(y >= 0.9 * final))
    t90 = t[k - 1] + (0.9 * final - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1])
    return float(t90), float(y.max() / final - 1)


def test_step_steer_matches_the_plants_own_linear_model():
    """Yaw-rate step response to 0.5 deg of front steer at 80 km/h against the
    linearised plant's, y(t) = C int_0^t exp(A s) ds B u (by the matrix exponential of
    [[A, B u], [0, 0]]): T90 within 3 % and overshoot within 0.01."""
    st, _ = _runs()["step"]
    a, b = _linearised(_SPEEDS)[float(np.float32(V80))]
    n = a.shape[0]
    u = np.zeros(8)
    u[:2] = 0.5 * DEG
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = a, b @ u
    phi = scipy.linalg.expm(aug * DT)
    z = np.zeros(n + 1)
    z[n] = 1.0
    y = np.empty(3000)
    for k in range(3000):
        z = phi @ z
        y[k] = z[_R]
    t = (np.arange(3000) + 1) * DT
    r = np.asarray(st.r[:3000], np.float64)
    t90_lin, os_lin = _step_metrics(t, y)
    t90, os_ = _step_metrics(t, r)
    assert 0.05 < t90_lin < 1.0
    assert abs(t90 / t90_lin - 1) <= 0.03, (t90, t90_lin)
    assert abs(os_ - os_lin) <= 0.01, (os_, os_lin)
